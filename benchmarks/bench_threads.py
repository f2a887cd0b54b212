"""Two sessions stepped in two threads, as the server's workers run them, against the same
work in one thread.

    python benchmarks/bench_threads.py [--frames N] [--no-label-image] [--json OUT]

The server steps its sessions in a thread pool (``server.workers`` threads, 1 torch thread
each). torch releases the GIL while it computes; the GLTree update, the n-ring gather and
the surface label vote are numba kernels, which run in parallel only if they release it
too (``nogil=True``). Two synthetic scans (scenes 9001 and 9002, shipped light weights,
4096 points per frame, a label image per frame unless ``--no-label-image``) are stepped
one after the other in one thread (the baseline), then side by side in two threads. The
speedup of the wall time is at most the number of free cores; each stage's median shows
where the threads wait for each other.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import torch

from fapc._malloc import keep_freed_memory
from fapc.data.synthetic import SyntheticScan
from fapc.pipeline import TIMING_KEYS, OnlineSegmenter, SegmenterConfig

SCENES = (9001, 9002)


def step_all(frames: list, label_image: bool) -> list:
    """Every frame of one scan through a fresh segmenter: the per-frame timings (ms)."""
    seg = OnlineSegmenter(SegmenterConfig())
    timings = []
    for frame in frames:
        t = time.perf_counter()
        out = seg.step(frame, label_image=label_image)
        timings.append({**out.timings_ms, "wall": (time.perf_counter() - t) * 1e3})
    return timings


def run(scans: list[list], label_image: bool, threads: int) -> tuple[float, list]:
    """Wall seconds for stepping every scan, and the per-frame timings of all of them."""
    t = time.perf_counter()
    if threads == 1:
        results = [step_all(frames, label_image) for frames in scans]
    else:
        with ThreadPoolExecutor(threads) as pool:
            results = list(pool.map(lambda frames: step_all(frames, label_image), scans))
    return time.perf_counter() - t, [row for rows in results for row in rows]


def medians(rows: list) -> dict[str, float]:
    keys = [*TIMING_KEYS, "wall"]
    return {k: statistics.median(r[k] for r in rows if k in r) for k in keys}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=30, help="frames per scan")
    p.add_argument("--no-label-image", action="store_true", help="no label image per frame")
    p.add_argument("--json", default=None, metavar="OUT", help="also write the figures")
    args = p.parse_args(argv)
    keep_freed_memory()  # as fapc and fapc-server run (fapc/_malloc.py)
    torch.set_num_threads(1)  # as each server worker runs
    label_image = not args.no_label_image
    scans = [list(SyntheticScan(seed, args.frames, 320, 240)) for seed in SCENES]
    print(f"{len(scans)} scans x {args.frames} frames 320x240, shipped light weights, "
          f"1 torch thread, label image per frame: {label_image}; {os.cpu_count()} cores; "
          f"load {os.getloadavg()[0]:.2f}")
    run([scans[0][:3]], label_image, 1)  # numba and torch warm-up
    serial_s, serial = run(scans, label_image, 1)
    threaded_s, threaded = run(scans, label_image, len(scans))
    one, two = medians(serial), medians(threaded)
    print(f"\n{'stage (median ms)':<18} {'1 thread':>9} {'2 threads':>10} {'ratio':>6}")
    for key in one:
        print(f"{key:<18} {one[key]:9.2f} {two[key]:10.2f} {two[key] / one[key]:6.2f}")
    frames = sum(len(s) for s in scans)
    print(f"\nwall for {frames} frames: 1 thread {serial_s:.2f} s ({frames / serial_s:.1f} FPS), "
          f"2 threads {threaded_s:.2f} s ({frames / threaded_s:.1f} FPS); "
          f"speedup {serial_s / threaded_s:.2f}x")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"frames": frames, "label_image": label_image, "serial_s": serial_s,
                       "threaded_s": threaded_s, "serial_ms": one, "threaded_ms": two,
                       "cores": os.cpu_count()}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
