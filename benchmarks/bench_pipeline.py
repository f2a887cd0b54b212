"""Per-frame cost of the online segmenter: stage timings, FPS, flatness, bytes per point.

    python benchmarks/bench_pipeline.py [--frames 60] [--width 320 --height 240]
        [--points 4096] [--paper-frames 3] [--weights PATH] [--threads N] [--device cuda]
        [--runtime auto|torch|onnxruntime|openvino]

Streams one synthetic scan (``fapc.data.synthetic.SyntheticScan``) through
``OnlineSegmenter`` with the light model (shipped weights when present, else random
init: the cost does not depend on the weights), then with Euclidean kNN instead of the
octree neighbourhood and with the paper's FuseNet config (a few frames only: it is
~100x slower on CPU), all in this run, and prints medians per stage and the ratios.
Then the optional label image (``step(frame, label_image=True)``, ``render_labels``) on the
finished map from each of the scan's last views: the "surface" render (the default) against
the "splat" one as the baseline, both measured here. The rows run with the world up the
scan declares (+z), and once more with it estimated from the frames (``world`` is the
stage that brings each pose to the internal frame and estimates up and floor). The light
encoder runs on ``--runtime`` (the default "auto": ONNX Runtime on CPU where installed);
where that is not torch, the light octree row runs once more with the torch encoder. Each
row's total / encoder2d, its FPS beside the encoder's alone and the sum of the point
stages (tree_update, neighbours, point_conv, memory_update) close the table.

``--device cuda`` runs every row on the GPU and adds the light octree on the CPU as the
baseline of the ratios, measured in the same run; stage timings on CUDA wait for the
stage's kernels (``OnlineSegmenter`` synchronises at the end of each GPU stage).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np
import torch

from fapc._malloc import keep_freed_memory
from fapc.data.synthetic import SyntheticScan
from fapc.model import DEFAULT_WEIGHTS, FAPCNet, ModelConfig, load_weights
from fapc.model.runtime import RUNTIMES
from fapc.pipeline import TIMING_KEYS, OnlineSegmenter, SegmenterConfig
from fapc.pipeline.types import RENDERS


def light_model(weights: str | None, device: str = "cpu",
                runtime: str = "auto") -> tuple[FAPCNet, str]:
    path = weights or (str(DEFAULT_WEIGHTS) if DEFAULT_WEIGHTS.exists() else None)
    if path:
        return load_weights(path, device, runtime), path
    torch.manual_seed(0)
    model = FAPCNet(ModelConfig.light()).to(device).eval()
    model.use_runtime(runtime)
    return model, "random init"


def stream(model: FAPCNet, frames: list, config: SegmenterConfig) -> tuple[list, OnlineSegmenter]:
    seg = OnlineSegmenter(config, model=model)
    seg.step(frames[0])  # warm-up: numba compilation, allocator
    seg = OnlineSegmenter(config, model=model)
    outs = []
    for frame in frames:
        outs.append(seg.step(frame))
    return outs, seg


POINT_STAGES = ("tree_update", "neighbours", "point_conv", "memory_update")


def medians(outs: list) -> dict[str, float]:
    return {k: statistics.median(o.timings_ms[k] for o in outs) for k in TIMING_KEYS}


def print_table(rows: dict[str, dict[str, float]]) -> None:
    names = list(rows)
    print(f"{'stage (median ms)':<20}" + "".join(f"{n:>16}" for n in names))
    for key in TIMING_KEYS:
        print(f"{key:<20}" + "".join(f"{rows[n][key]:>16.2f}" for n in names))
    print(f"{'FPS (1000/total)':<20}" + "".join(f"{1000 / rows[n]['total']:>16.1f}" for n in names))


def flatness(outs: list, parts: int = 4) -> list[tuple[int, float]]:
    """(map points at the end of each quarter, median total ms in it); fewer parts when
    there are fewer frames than parts."""
    parts = max(1, min(parts, len(outs)))
    chunk = max(1, len(outs) // parts)
    return [(outs[min(i + chunk, len(outs)) - 1].map_points,
             statistics.median(o.timings_ms["total"] for o in outs[i:i + chunk]))
            for i in range(0, chunk * parts, chunk)]


def render_times(seg: OnlineSegmenter, frames: list, views: int = 10) -> dict[str, float]:
    """Median ms of each label-image render of the finished map, from the last views."""
    out = {}
    for method in RENDERS:
        times = []
        for frame in frames[-views:]:
            t = time.perf_counter()
            seg.render_labels(frame.intrinsics, frame.pose, frame.depth, method=method)
            times.append((time.perf_counter() - t) * 1000)
        out[method] = statistics.median(times)
    return out


def world_times(given: list, estimated: list, seg: OnlineSegmenter) -> None:
    """The world stage with the up given and estimated: median, and mean over the frames
    before the estimate was fixed (where estimation does its work)."""
    fixed = seg.world.state.frames if not seg.world_info.up_fixed else None
    ms = [o.timings_ms["world"] for o in estimated]
    print(f"world frame stage, median ms per frame: up given {medians(given)['world']:.2f}, "
          f"up estimated {statistics.median(ms):.2f} (mean of the first 5 frames "
          f"{statistics.mean(ms[:5]):.2f}); estimate {seg.world_info.up} "
          f"{'fixed' if fixed is None else 'not fixed'}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--points", type=int, default=4096)
    p.add_argument("--paper-frames", type=int, default=3, help="0 = skip the paper config")
    p.add_argument("--weights", default=None, help="light weights (default: shipped)")
    p.add_argument("--seed", type=int, default=9001, help="synthetic scene number")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0 = default)")
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"),
                   help="where the rows run; cuda adds a CPU baseline row")
    p.add_argument("--runtime", default="auto", choices=RUNTIMES,
                   help="the light encoder's (model.runtime); another one than torch adds "
                        "the light octree row with the torch encoder")
    args = p.parse_args(argv)
    keep_freed_memory()  # as fapc and fapc-server run (fapc/_malloc.py)
    if args.device == "cuda" and not torch.cuda.is_available():
        p.error("--device cuda: CUDA is not available")
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    t = time.perf_counter()
    scan = SyntheticScan(args.seed, args.frames, args.width, args.height)
    frames = list(scan)
    print(f"scene {scan.name} ({scan.room_type}), {len(frames)} frames {args.width}x"
          f"{args.height}, rendered in {time.perf_counter() - t:.1f} s; torch threads "
          f"{torch.get_num_threads()}")
    dev = args.device
    model, source = light_model(args.weights, dev, args.runtime)
    print(f"light model: {source}; {args.points} points per frame; device {dev}"
          + (f" ({torch.cuda.get_device_name()})" if dev == "cuda" else "")
          + f"; encoder runtime {model.runtime}")
    config = SegmenterConfig(points_per_frame=args.points, device=dev, world_up=scan.world_up)
    runs: dict[str, dict[str, float]] = {}
    baseline = "light octree"
    if dev == "cuda":
        baseline = "light octree cpu"
        cpu_model, _ = light_model(args.weights, "cpu")
        cpu_outs, _ = stream(cpu_model, frames, SegmenterConfig(points_per_frame=args.points,
                                                                device="cpu",
                                                                world_up=scan.world_up))
        runs[baseline] = medians(cpu_outs)
    suffix = " cuda" if dev == "cuda" else ""
    outs, seg = stream(model, frames, config)
    runs["light octree" + suffix] = medians(outs)
    if model.runtime != "torch":
        torch_model, _ = light_model(args.weights, dev, "torch")
        runs["light torch enc" + suffix] = medians(stream(torch_model, frames, config)[0])
    knn_outs, _ = stream(model, frames, SegmenterConfig(points_per_frame=args.points,
                                                        device=dev, neighbourhood="euclidean",
                                                        world_up=scan.world_up))
    runs["light euclidean" + suffix] = medians(knn_outs)
    est_outs, est_seg = stream(model, frames, SegmenterConfig(points_per_frame=args.points,
                                                              device=dev))
    runs["light up estimated" + suffix] = medians(est_outs)
    if args.paper_frames > 0:
        torch.manual_seed(0)
        paper = FAPCNet(ModelConfig.paper()).to(dev).eval()
        paper_outs, _ = stream(paper, frames[: args.paper_frames], config)
        runs["paper (FuseNet)" + suffix] = medians(paper_outs)
    print()
    print_table(runs)
    base = runs[baseline]["total"]
    print()
    for name, row in runs.items():
        print(f"ratio total {name} / {baseline}: {row['total'] / base:.2f}")
    print()
    for name, row in runs.items():
        print(f"{name}: total / encoder2d {row['total'] / row['encoder2d']:.2f}; whole step "
              f"{1000 / row['total']:.1f} FPS, the encoder alone {1000 / row['encoder2d']:.1f} "
              f"FPS; point stages {sum(row[k] for k in POINT_STAGES):.2f} ms")
    print()
    world_times(outs, est_outs, est_seg)
    print()
    print(f"flatness (light octree{suffix}): map points at end of quarter -> median total ms")
    for points, ms in flatness(outs):
        print(f"  {points:>8d} points  {ms:8.2f} ms")
    q = flatness(outs)
    print(f"  last/first quarter time ratio: {q[-1][1] / q[0][1]:.2f} for a map "
          f"{q[-1][0] / max(q[0][0], 1):.1f}x larger")
    print()
    print(f"bytes per map point (tree + feature memory, allocated): "
          f"{seg.bytes_per_point():.1f} at {seg.num_points} points")
    sizes = np.array([seg.tree.slot(s)[0].nbytes for s in seg.tree.slot_names])
    print(f"  of which feature-memory slots: {int(sizes.sum())} bytes per point "
          f"({', '.join(seg.tree.slot_names)})")
    print()
    rendered = render_times(seg, frames)
    print(f"label image of the finished map ({seg.num_points} points), median ms per view:")
    for method, ms in rendered.items():
        print(f"  {method:<8} {ms:8.2f} ms   ratio to splat {ms / rendered['splat']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
