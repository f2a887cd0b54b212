"""Benchmark of the global-local tree against the cKDTree a user would otherwise write.

    python benchmarks/bench_gltree.py [--quick] [--points FILE.npz] [--json OUT]

Sections (all in one run, timings on whatever machine runs it):
  compile   first-call time of the numba kernels, cold (empty cache) and from the disk cache
  P sweep   per-frame update and K=16 n-ring gather, median and p95, for P = 512 ... 16384
            points per frame of a rendered synthetic scan (``SyntheticScan``), beside the
            baseline: a scipy cKDTree over the map, rebuilt every frame, queried for the
            fuse decision (L1 nearest within the fuse threshold) and for K=16 neighbours
  gather    n-ring ("direction", "breadth") and Euclidean kNN gathers for K = 8, 16, 32
  growth    per-frame update + gather as the map grows from 1e4 to 2e6 points (a long hall
            walked by a depth camera, ``fapc.gltree.stream.hall_stream``), by decile
With ``--points FILE.npz`` (``points``: (F, P, 3) float32 metres) only that stream is timed,
ours and the baseline, so other implementations can be timed on the same frames.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from fapc.gltree import GLTree, GLTreeConfig
from fapc.gltree.stream import HallStreamConfig, frame_points, hall_stream

K_GATHER = 16
SWEEP_P = (512, 2048, 8192, 16384)

_COMPILE_SNIPPET = """
import time
t = time.perf_counter()
import numpy as np
from fapc.gltree import GLTree
tree = GLTree()
res = tree.update(np.random.default_rng(0).uniform(0, 1, (64, 3)).astype(np.float32), 0)
tree.ring_neighbours(res.ids, 16); tree.ring_neighbours(res.ids, 16, rule="breadth")
tree.knn(res.ids, 16); GLTree.from_bytes(tree.to_bytes())
print(time.perf_counter() - t)
"""


def first_call_seconds(cache_dir: str | None) -> float:
    """Seconds from import to the first answers of every kernel, in a fresh interpreter."""
    env = dict(os.environ)
    if cache_dir is not None:
        env["NUMBA_CACHE_DIR"] = cache_dir
    out = subprocess.run([sys.executable, "-c", _COMPILE_SNIPPET], env=env, check=True,
                         capture_output=True, text=True)
    return float(out.stdout.strip().splitlines()[-1])


class Baseline:
    """The map a user would otherwise write: points in a list, a cKDTree rebuilt per frame."""

    def __init__(self, fuse_threshold: float) -> None:
        self.tau = fuse_threshold
        self.xyz = np.zeros((0, 3), np.float32)
        self.kd: cKDTree | None = None

    def step(self, pts: np.ndarray) -> None:
        if self.kd is not None:
            d, _ = self.kd.query(pts, k=1, p=1, distance_upper_bound=self.tau)
            new = pts[~(d < self.tau)]
        else:
            new = pts
        self.xyz = np.concatenate([self.xyz, new])
        self.kd = cKDTree(self.xyz)
        self.kd.query(pts, k=min(K_GATHER, len(self.xyz)))


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3


def _replay(frames, baseline: bool) -> tuple[np.ndarray, GLTree]:
    """One pass over ``frames`` from an empty map: (F, 3) ms of [our update, our K=16
    gather over the frame's points, baseline step], and our final tree."""
    tree = GLTree(GLTreeConfig())
    base = Baseline(tree.config.fuse_threshold) if baseline else None
    times = np.full((len(frames), 3), np.nan)
    for i, pts in enumerate(frames):
        t0 = time.perf_counter()
        res = tree.update(pts, i)
        times[i, 0] = _ms(t0)
        t0 = time.perf_counter()
        tree.ring_neighbours(res.ids[res.ids >= 0], K_GATHER)
        times[i, 1] = _ms(t0)
        if base is not None:
            t0 = time.perf_counter()
            base.step(pts)
            times[i, 2] = _ms(t0)
    return times, tree


def run_stream(frames, replays: int, baseline: bool = True, first_skip: int = 0) -> dict:
    """Time ours and the baseline on ``frames``; every frame's time is the best of
    ``replays`` replays of the whole stream (the work is deterministic; the minimum filters
    out the other jobs sharing this machine), then median and p95 over frames."""
    runs = []
    for _ in range(replays):
        times, tree = _replay(frames, baseline)
        runs.append(times[first_skip:])
    best = np.min(runs, axis=0)  # (F, 3)
    ours = best[:, 0] + best[:, 1]
    out = {"frames": len(best), "replays": replays,
           "points_per_frame": int(max(len(f) for f in frames)),
           "update_median_ms": float(np.median(best[:, 0])),
           "update_p95_ms": float(np.percentile(best[:, 0], 95)),
           "gather_median_ms": float(np.median(best[:, 1])),
           "total_median_ms": float(np.median(ours)),
           "total_p95_ms": float(np.percentile(ours, 95)),
           "single_pass_total_median_ms": float(np.median(runs[0][:, 0] + runs[0][:, 1]))}
    if baseline:
        out["baseline_median_ms"] = float(np.median(best[:, 2]))
        out["speedup_vs_baseline"] = out["baseline_median_ms"] / out["total_median_ms"]
    out["map_points"] = tree.num_points
    out["bytes_per_point"] = tree.nbytes_per_point()
    out["tree"] = tree
    return out


def sweep(num_frames: int, seed: int, replays: int) -> list[dict]:
    """The P sweep on one rendered synthetic scan (frames rendered once, resampled per P)."""
    from fapc.data.synthetic import SyntheticScan

    scan = list(SyntheticScan(seed, num_frames, 320, 240))
    rows = []
    for p in SWEEP_P:
        frames = list(frame_points(scan, p, seed))
        row = run_stream(frames, replays, first_skip=min(5, num_frames // 4))
        rows.append(row)
    return rows


def gather_table(tree: GLTree, ids: np.ndarray, repeats: int) -> list[dict]:
    """Median ms of each gather over ``ids`` for K = 8, 16, 32."""
    rows = []
    for k in (8, 16, 32):
        row = {"K": k, "queries": len(ids)}
        for name, fn in (("ring_direction", lambda k=k: tree.ring_neighbours(ids, k)),
                         ("ring_breadth", lambda k=k: tree.ring_neighbours(ids, k, "breadth")),
                         ("knn", lambda k=k: tree.knn(ids, k))):
            times = []
            for _ in range(repeats):
                t0 = time.perf_counter()
                fn()
                times.append(time.perf_counter() - t0)
            row[f"{name}_ms"] = float(np.median(times) * 1e3)
        rows.append(row)
    return rows


def growth(target: int, replays: int, start: int = 10_000) -> dict:
    """Per-frame update + gather time while the map grows from ``start`` to ``target``
    points (best of ``replays`` replays per frame), by decile of the frames."""
    cfg = HallStreamConfig(points_per_frame=8192, width=160, height=120, step=0.12)
    frames, sizes, n = [], [], 0
    probe = GLTree(GLTreeConfig())
    for i, pts in enumerate(hall_stream(10**7, cfg)):  # the stream, and the map size it makes
        frames.append(pts)
        sizes.append(probe.num_points)
        probe.update(pts, i)
        n = probe.num_points
        if n >= target:
            break
    kd_samples, next_kd = [], start
    for i, size in enumerate(sizes):  # the baseline's per-frame cost at a few map sizes
        if size >= next_kd:
            xyz = probe.xyz[:size]
            t0 = time.perf_counter()
            cKDTree(xyz).query(frames[i], k=K_GATHER)
            kd_samples.append({"map_points": size, "baseline_ms": _ms(t0)})
            next_kd = max(2 * next_kd, size + 1)
    del probe
    runs = []
    for _ in range(replays):
        times, tree = _replay(frames, baseline=False)
        runs.append(times)
    best = np.min(runs, axis=0)
    keep = np.asarray(sizes) >= start
    per_frame, sizes = (best[:, 0] + best[:, 1])[keep], np.asarray(sizes)[keep]
    deciles = []
    for part_sizes, part in zip(np.array_split(sizes, 10), np.array_split(per_frame, 10),
                                strict=True):
        deciles.append({"map_from": int(part_sizes[0]), "map_to": int(part_sizes[-1]),
                        "median_ms": float(np.median(part))})
    return {"frames": int(keep.sum()), "replays": replays, "map_points": n,
            "bytes_per_point": tree.nbytes_per_point(), "deciles": deciles,
            "last_over_first": deciles[-1]["median_ms"] / deciles[0]["median_ms"],
            "baseline_samples": kd_samples}


def print_stream_rows(rows: list[dict]) -> None:
    print(f"{'P':>6} {'frames':>6} {'upd med':>8} {'upd p95':>8} {'gath16':>7} {'total':>7} "
          f"{'1-pass':>7} {'cKDTree':>8} {'speedup':>7} {'map pts':>8} {'B/pt':>6}")
    nan = float("nan")
    for r in rows:
        print(f"{r['points_per_frame']:>6} {r['frames']:>6} {r['update_median_ms']:>8.2f} "
              f"{r['update_p95_ms']:>8.2f} {r['gather_median_ms']:>7.2f} "
              f"{r['total_median_ms']:>7.2f} {r['single_pass_total_median_ms']:>7.2f} "
              f"{r.get('baseline_median_ms', nan):>8.1f} "
              f"{r.get('speedup_vs_baseline', nan):>6.1f}x {r['map_points']:>8} "
              f"{r['bytes_per_point']:>6.1f}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short run (about a minute)")
    parser.add_argument("--points", type=Path, help=".npz with points (F, P, 3) float32")
    parser.add_argument("--json", type=Path, help="write the results here as JSON")
    parser.add_argument("--seed", type=int, default=0, help="synthetic scan seed")
    parser.add_argument("--replays", type=int, default=None,
                        help="replays per stream, best per frame (default 3, --quick 2)")
    args = parser.parse_args(argv)
    replays = args.replays or (2 if args.quick else 3)
    result: dict = {"machine": f"{os.cpu_count()} CPUs visible, {platform.processor() or ''}"
                               f" {platform.machine()}",
                    "load_average_at_start": os.getloadavg()[0],
                    "python": sys.version.split()[0]}
    print(f"machine: {result['machine']}; load average {result['load_average_at_start']:.1f}; "
          f"each frame's time is the best of {replays} replays of its stream")

    if args.points is not None:
        with np.load(args.points) as z:
            frames = [np.asarray(f, np.float32) for f in z["points"]]
        row = run_stream(frames, replays)
        row.pop("tree")
        print(f"stream {args.points}: {len(frames)} frames (ms)")
        print_stream_rows([row])
        result.update(row)
        return _finish(result, args.json)

    with tempfile.TemporaryDirectory() as cold:
        result["compile_cold_s"] = first_call_seconds(cold)
    result["compile_cached_s"] = first_call_seconds(None)
    print(f"first call (import + every kernel): cold compile {result['compile_cold_s']:.1f} s, "
          f"from the numba disk cache {result['compile_cached_s']:.2f} s")

    rows = sweep(20 if args.quick else 80, args.seed, replays)
    print(f"\nP sweep (ms): SyntheticScan(seed={args.seed}) 320x240; total = update + K=16 "
          "ring gather; 1-pass = total without replays; cKDTree rebuilt per frame")
    print_stream_rows(rows)
    tree = next(r for r in rows if r["points_per_frame"] == 8192)["tree"]
    ids = np.arange(0, tree.num_points, max(1, tree.num_points // 8192))[:8192]
    result["sweep"] = [{k: v for k, v in r.items() if k != "tree"} for r in rows]

    result["gather"] = gather_table(tree, ids, 3 if args.quick else 9)
    print(f"\ngather over {len(ids)} map points of the P=8192 map (median ms)")
    print(f"{'K':>3} {'ring direction':>14} {'ring breadth':>12} {'kNN':>8}")
    for g in result["gather"]:
        print(f"{g['K']:>3} {g['ring_direction_ms']:>14.2f} {g['ring_breadth_ms']:>12.2f} "
              f"{g['knn_ms']:>8.2f}")

    target = 200_000 if args.quick else 2_000_000
    result["growth"] = grow = growth(target, replays)
    print(f"\ngrowth: hall stream, P=8192, update + K=16 gather per frame, {grow['frames']} "
          f"frames to {grow['map_points']} points, {grow['bytes_per_point']:.1f} B/pt")
    for d in grow["deciles"]:
        print(f"  map {d['map_from']:>8} .. {d['map_to']:>8}: {d['median_ms']:6.2f} ms")
    print(f"  last decile / first decile: {grow['last_over_first']:.2f}")
    for s in grow["baseline_samples"]:
        print(f"  cKDTree build + K=16 query at {s['map_points']:>8} points: "
              f"{s['baseline_ms']:7.1f} ms")
    return _finish(result, args.json)


def _finish(result: dict, path: Path | None) -> int:
    if path is not None:
        path.write_text(json.dumps(result, indent=2) + "\n")
        print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
