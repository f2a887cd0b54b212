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


def run_stream(frames, baseline: bool = True, first_skip: int = 0) -> dict:
    """Time ours (update, then K=16 rings of the frame's points) and the baseline per frame."""
    tree = GLTree(GLTreeConfig())
    base = Baseline(tree.config.fuse_threshold) if baseline else None
    upd, gat, ref = [], [], []
    for i, pts in enumerate(frames):
        t0 = time.perf_counter()
        res = tree.update(pts, i)
        t1 = time.perf_counter()
        tree.ring_neighbours(res.ids[res.ids >= 0], K_GATHER)
        t2 = time.perf_counter()
        upd.append(t1 - t0)
        gat.append(t2 - t1)
        if base is not None:
            t3 = time.perf_counter()
            base.step(pts)
            ref.append(time.perf_counter() - t3)
    upd, gat = np.array(upd[first_skip:]) * 1e3, np.array(gat[first_skip:]) * 1e3
    tot = upd + gat
    out = {
        "frames": len(upd), "points_per_frame": int(max(len(f) for f in frames)),
        "update_median_ms": float(np.median(upd)), "update_p95_ms": float(np.percentile(upd, 95)),
        "gather_median_ms": float(np.median(gat)), "total_median_ms": float(np.median(tot)),
        "total_p95_ms": float(np.percentile(tot, 95)),
        "map_points": tree.num_points, "bytes_per_point": tree.nbytes_per_point(),
    }
    if ref:
        ref_ms = np.array(ref[first_skip:]) * 1e3
        out["baseline_median_ms"] = float(np.median(ref_ms))
        out["speedup_vs_baseline"] = out["baseline_median_ms"] / out["total_median_ms"]
    out["tree"] = tree
    return out


def sweep(num_frames: int, seed: int) -> list[dict]:
    """The P sweep on one rendered synthetic scan (frames rendered once, resampled per P)."""
    from fapc.data.synthetic import SyntheticScan

    scan = list(SyntheticScan(seed, num_frames, 320, 240))
    rows = []
    for p in SWEEP_P:
        frames = list(frame_points(scan, p, seed))
        row = run_stream(frames, first_skip=min(5, num_frames // 4))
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


def growth(target: int, start: int = 10_000) -> dict:
    """Per-frame update + gather time while the map grows from ``start`` to ``target``."""
    cfg = HallStreamConfig(points_per_frame=8192, width=160, height=120, step=0.12)
    tree = GLTree(GLTreeConfig())
    sizes, times = [], []
    kd_samples = []
    next_kd = start
    for i, pts in enumerate(hall_stream(10**7, cfg)):
        n_before = tree.num_points
        t0 = time.perf_counter()
        res = tree.update(pts, i)
        tree.ring_neighbours(res.ids[res.ids >= 0], K_GATHER)
        dt = time.perf_counter() - t0
        if n_before >= start:
            sizes.append(n_before)
            times.append(dt * 1e3)
        if n_before >= next_kd:  # the baseline's per-frame cost at a few map sizes
            t0 = time.perf_counter()
            kd = cKDTree(tree.xyz)
            kd.query(pts, k=K_GATHER)
            kd_samples.append({"map_points": n_before,
                               "baseline_ms": (time.perf_counter() - t0) * 1e3})
            next_kd = max(next_kd * 2, n_before + 1)
        if tree.num_points >= target:
            break
    sizes, times = np.array(sizes), np.array(times)
    deciles = []
    for part_sizes, part_times in zip(np.array_split(sizes, 10), np.array_split(times, 10),
                                      strict=True):
        deciles.append({"map_from": int(part_sizes[0]), "map_to": int(part_sizes[-1]),
                        "median_ms": float(np.median(part_times))})
    return {"frames": len(times), "map_points": tree.num_points,
            "bytes_per_point": tree.nbytes_per_point(), "deciles": deciles,
            "last_over_first": deciles[-1]["median_ms"] / deciles[0]["median_ms"],
            "baseline_samples": kd_samples}


def print_stream_rows(rows: list[dict]) -> None:
    print(f"{'P':>6} {'frames':>6} {'update med':>10} {'update p95':>10} {'gather16':>9} "
          f"{'total med':>9} {'cKDTree':>9} {'speedup':>7} {'map pts':>8} {'B/pt':>6}")
    for r in rows:
        print(f"{r['points_per_frame']:>6} {r['frames']:>6} {r['update_median_ms']:>8.2f}ms "
              f"{r['update_p95_ms']:>8.2f}ms {r['gather_median_ms']:>7.2f}ms "
              f"{r['total_median_ms']:>7.2f}ms {r.get('baseline_median_ms', float('nan')):>7.1f}ms "
              f"{r.get('speedup_vs_baseline', float('nan')):>6.1f}x {r['map_points']:>8} "
              f"{r['bytes_per_point']:>6.1f}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="short run (about a minute)")
    parser.add_argument("--points", type=Path, help=".npz with points (F, P, 3) float32")
    parser.add_argument("--json", type=Path, help="write the results here as JSON")
    parser.add_argument("--seed", type=int, default=0, help="synthetic scan seed")
    args = parser.parse_args(argv)
    result: dict = {"machine": f"{os.cpu_count()} CPUs visible", "python": sys.version.split()[0]}

    if args.points is not None:
        with np.load(args.points) as z:
            frames = [np.asarray(f, np.float32) for f in z["points"]]
        row = run_stream(frames)
        row.pop("tree")
        print(f"stream {args.points}: {len(frames)} frames")
        print_stream_rows([row])
        result.update(row)
        return _finish(result, args.json)

    with tempfile.TemporaryDirectory() as cold:
        result["compile_cold_s"] = first_call_seconds(cold)
    result["compile_cached_s"] = first_call_seconds(None)
    print(f"first call (import + every kernel): cold compile {result['compile_cold_s']:.1f} s, "
          f"from the numba disk cache {result['compile_cached_s']:.2f} s")

    rows = sweep(20 if args.quick else 80, args.seed)
    print(f"\nP sweep: SyntheticScan(seed={args.seed}), 320x240, cKDTree rebuilt per frame")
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
    result["growth"] = grow = growth(target)
    print(f"\ngrowth: hall stream, P=8192, update + K=16 gather per frame, {grow['frames']} "
          f"frames to {grow['map_points']} points, {grow['bytes_per_point']:.1f} B/pt")
    for d in grow["deciles"]:
        print(f"  map {d['map_from']:>8} .. {d['map_to']:>8}: {d['median_ms']:6.2f} ms")
    print(f"  last decile / first decile: {grow['last_over_first']:.2f}")
    for s in grow["baseline_samples"]:
        print(f"  cKDTree rebuild + K=16 query at {s['map_points']:>8} points: "
              f"{s['baseline_ms']:7.1f} ms")
    return _finish(result, args.json)


def _finish(result: dict, path: Path | None) -> int:
    if path is not None:
        path.write_text(json.dumps(result, indent=2) + "\n")
        print(f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
