"""The 2D encoder batched across sessions, against each session encoding alone.

    python benchmarks/bench_batching.py [--sessions 2 4] [--wait-ms 2 10] [--frames N]
        [--device cpu|cuda] [--runtime auto|torch|onnxruntime|openvino] [--rounds R]

As the server runs them: one thread per session (``server.workers`` = sessions), each
stepping its own scan's frames in order on one shared model, 1 torch thread each on the
CPU. The baseline (no batching) and each ``--wait-ms`` setting (``model.batch_wait_ms``;
batches of up to as many frames as there are sessions) run in the same process, in
alternating rounds; the table gives each setting's aggregate FPS, its ratio to the
baseline, the median wall time of one frame's encoder and step, and the frames per
forward the batches reached. Labels of the batched runs are compared with the baseline's.
"""

from __future__ import annotations

import argparse
import os
import statistics
import threading
import time

import numpy as np
import torch

from fapc._malloc import keep_freed_memory
from fapc.data.synthetic import SyntheticScan
from fapc.model import DEFAULT_WEIGHTS, load_weights
from fapc.pipeline import OnlineSegmenter, SegmenterConfig


def run(model, scans: list[list], device: str) -> dict:
    """Every scan through its own segmenter, one thread each: FPS, medians, labels."""
    config = SegmenterConfig(device=device)
    segs = [OnlineSegmenter(config, model=model) for _ in scans]
    rows: list[list] = [[] for _ in scans]

    def stream(i: int) -> None:
        for frame in scans[i]:
            out = segs[i].step(frame)
            rows[i].append((out.timings_ms["encoder2d"], out.timings_ms["total"], out.labels))

    before = (model.batcher.forwards, model.batcher.inputs) if model.batcher else (0, 0)
    threads = [threading.Thread(target=stream, args=(i,)) for i in range(len(scans))]
    t = time.perf_counter()
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    wall = time.perf_counter() - t
    flat = [r for session in rows for r in session]
    batched = model.batcher
    per_forward = ((batched.inputs - before[1]) / max(batched.forwards - before[0], 1)
                   if batched else 1.0)
    return {"fps": len(flat) / wall, "encoder": statistics.median(r[0] for r in flat),
            "step": statistics.median(r[1] for r in flat), "per_forward": per_forward,
            "labels": [[r[2] for r in session] for session in rows]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--sessions", type=int, nargs="+", default=[2, 4])
    p.add_argument("--wait-ms", type=float, nargs="+", default=[2.0, 10.0])
    p.add_argument("--frames", type=int, default=20, help="frames per session")
    p.add_argument("--rounds", type=int, default=2, help="alternating rounds per setting")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--runtime", default="auto", help="the encoder's runtime (model.runtime)")
    args = p.parse_args(argv)
    keep_freed_memory()
    if args.device == "cpu":
        torch.set_num_threads(1)  # as each server worker runs
    model = load_weights(DEFAULT_WEIGHTS, args.device, runtime=args.runtime)
    scans = [list(SyntheticScan(9001 + i, args.frames, 320, 240))
             for i in range(max(args.sessions))]
    print(f"{args.frames} frames a session, 320x240, shipped light weights, encoder on "
          f"{model.runtime}, {args.device}; {os.cpu_count()} cores; load "
          f"{os.getloadavg()[0]:.2f}")
    model.use_batching(1, 0)
    run(model, [s[:3] for s in scans[:2]], args.device)  # numba, torch, runtime warm-up
    print(f"\n{'sessions':>8} {'batching':>12} {'FPS':>7} {'ratio':>6} {'encoder ms':>10} "
          f"{'step ms':>8} {'frames/forward':>14} {'labels':>9}")
    for n in args.sessions:
        settings = [0.0, *args.wait_ms]
        results: dict[float, list[dict]] = {w: [] for w in settings}
        for _ in range(args.rounds):
            for wait in settings:
                model.use_batching(n if wait else 1, wait)
                results[wait].append(run(model, scans[:n], args.device))
        base = statistics.median(r["fps"] for r in results[0.0])
        for wait in settings:
            rs = results[wait]
            fps = statistics.median(r["fps"] for r in rs)
            same = all(np.array_equal(a, b) for r in rs
                       for sa, sb in zip(r["labels"], results[0.0][0]["labels"], strict=True)
                       for a, b in zip(sa, sb, strict=True))
            name = f"{wait:g} ms wait" if wait else "off"
            print(f"{n:>8} {name:>12} {fps:>7.2f} {fps / base:>6.2f} "
                  f"{statistics.median(r['encoder'] for r in rs):>10.2f} "
                  f"{statistics.median(r['step'] for r in rs):>8.2f} "
                  f"{statistics.median(r['per_forward'] for r in rs):>14.2f} "
                  f"{'same' if same else 'differ':>9}")
    print(f"\nload {os.getloadavg()[0]:.2f} at the end")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
