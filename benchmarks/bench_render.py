"""Benchmark of the synthetic scan renderer and of making a training set.

    python benchmarks/bench_render.py [--quick] [--json OUT]

Sections (one run, timings on whatever machine runs it):
  per frame  median ms per 320x240 and 640x480 view over one scan of each room type:
             ``cast`` (nearest hit per pixel, screen-space culled), ``render`` (cast +
             normals, texture, shading, label/instance images), ``frame`` (render + sensor
             noise, what ``SyntheticScan[i]`` costs); beside two baselines measured in the
             same run on the same views: the same numpy caster without culling (every ray
             against every primitive), and the naive per-ray reference of
             ``tests/test_synthetic_render.py`` timed on a 16x12 image and extrapolated per
             pixel
  data set   ``write_dataset`` of a few 50-frame scans at 320x240 (render, noise, JPEG/PNG
             encoding, files), extrapolated to a 50-scene training set
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from fapc.data.synthetic import ROOM_TYPES, SyntheticScan, scannet_intrinsics, write_dataset
from fapc.data.synthetic.render import cast_rays

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from test_synthetic_render import reference_cast  # noqa: E402  (the tests' slow reference)

RESOLUTIONS = ((320, 240), (640, 480))


def _median_ms(fn, calls: list) -> float:
    times = []
    for args in calls:
        t = time.perf_counter()
        fn(*args)
        times.append(time.perf_counter() - t)
    return float(np.median(times) * 1000)


def per_frame(frames: int, naive_views: int) -> list[dict]:
    """One row per resolution: ms per view of ours and the baselines."""
    scans = [SyntheticScan(seed, frames, 320, 240) for seed in range(len(ROOM_TYPES))]
    views = [(scan, i) for scan in scans for i in range(frames)]
    rows = []
    for width, height in RESOLUTIONS:
        k = scannet_intrinsics(width, height)
        calls = [(scan.scene, scan.true_poses[i]) for scan, i in views]
        cast = _median_ms(lambda s, p, k=k: cast_rays(s.arrays, k, p), calls)
        render = _median_ms(lambda s, p, k=k: s.render(k, p), calls)
        sized = [SyntheticScan(seed, frames, width, height) for seed in range(len(ROOM_TYPES))]
        frame = _median_ms(lambda scan, i: scan[i], [(s, i) for s in sized for i in range(frames)])
        few = calls[:: max(len(calls) // 5, 1)][:5]
        unculled = _median_ms(lambda s, p, k=k: cast_rays(s.arrays, k, p, cull=False), few)
        rows.append({"width": width, "height": height, "views": len(calls),
                     "cast_ms": cast, "render_ms": render, "frame_ms": frame,
                     "unculled_cast_ms": unculled,
                     "naive_cast_ms": naive_per_pixel_ms(calls[:naive_views]) * width * height,
                     "primitives_mean": float(np.mean([len(s.scene.primitives) for s in scans]))})
    return rows


def naive_per_pixel_ms(calls: list) -> float:
    """ms per pixel of the per-ray reference caster on 16x12 images of these views."""
    k = scannet_intrinsics(16, 12)
    total = 0.0
    for scene, pose in calls:
        t = time.perf_counter()
        reference_cast(scene, k, pose)
        total += time.perf_counter() - t
    return total * 1000 / (len(calls) * k.width * k.height)


def data_set(scenes: int, frames: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        write_dataset(tmp, scenes, frames, 320, 240, seed=900)
        seconds = time.perf_counter() - t
    per_frame_s = seconds / (scenes * frames)
    return {"scenes": scenes, "frames": frames, "seconds": seconds,
            "ms_per_frame": per_frame_s * 1000,
            "minutes_for_50x50": per_frame_s * 50 * 50 / 60}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer views (a smoke run)")
    parser.add_argument("--json", type=Path, help="also write the results here")
    args = parser.parse_args(argv)
    frames, naive = (3, 2) if args.quick else (10, 4)
    rows = per_frame(frames, naive)
    load = os.getloadavg()[0]
    print(f"per frame: median over {rows[0]['views']} views (5 room types, "
          f"{rows[0]['primitives_mean']:.0f} primitives per scene on average); wall clock, "
          f"load average {load:.1f} on {os.cpu_count()} CPUs")
    print(f"{'size':>9} {'cast':>9} {'render':>9} {'frame':>9} | {'unculled':>10} "
          f"{'naive':>11} | {'unculled/cast':>13} {'naive/cast':>10}")
    for r in rows:
        print(f"{r['width']:>4}x{r['height']:<4} {r['cast_ms']:>7.1f}ms {r['render_ms']:>7.1f}ms "
              f"{r['frame_ms']:>7.1f}ms | {r['unculled_cast_ms']:>8.1f}ms "
              f"{r['naive_cast_ms']:>9.0f}ms | {r['unculled_cast_ms'] / r['cast_ms']:>12.1f}x "
              f"{r['naive_cast_ms'] / r['cast_ms']:>9.0f}x")
    ds = data_set(1 if args.quick else 2, 10 if args.quick else 50)
    print(f"\ndata set: write_dataset {ds['scenes']} x {ds['frames']} frames at 320x240 in "
          f"{ds['seconds']:.1f} s = {ds['ms_per_frame']:.0f} ms/frame (render, noise, encode, "
          f"write); a 50-scene x 50-frame set: {ds['minutes_for_50x50']:.1f} min")
    if args.json:
        args.json.write_text(json.dumps({"per_frame": rows, "data_set": ds}, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
