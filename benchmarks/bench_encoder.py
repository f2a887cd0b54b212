"""The 2D encoder on each CPU runtime: torch eager, torch.compile, ONNX Runtime, OpenVINO.

    python benchmarks/bench_encoder.py [--frames 20] [--paper-frames 2] [--rounds 2]
        [--threads 1] [--no-compile] [--compile-paper]

The light encoder (shipped weights) and the paper's FuseNet (seeded random init: the cost
does not depend on the weights) on the same frames of one synthetic scan (scene 9001,
320x240), inputs prepared once as the segmenter prepares them. Every runtime runs every
frame in each round, the order rotated between rounds, so the machine's load falls on
all alike; the figures are medians over frames and rounds of wall and thread CPU time
(the CPU time leaves out what other jobs on a shared machine take), and the largest
absolute difference of any feature from torch eager's over all frames. The ONNX files
are exported here (TorchScript exporter; the dynamo exporter where that fails, as for
FuseNet's max-unpooling) and their preparation times printed.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import torch

from fapc._malloc import keep_freed_memory
from fapc.data.synthetic import SyntheticScan
from fapc.model import DEFAULT_WEIGHTS, FAPCNet, ModelConfig, load_weights, prepare_inputs
from fapc.model.runtime import onnxruntime_run, openvino_run

Inputs = list[tuple[torch.Tensor, torch.Tensor]]


def frame_inputs(model: FAPCNet, frames: list) -> Inputs:
    enc, cpu = model.config.encoder, torch.device("cpu")
    return [prepare_inputs(f.color, f.depth, enc, cpu, f.intrinsics, f.pose, 0.0)
            for f in frames]


def export(encoder: torch.nn.Module, probe: tuple, path: Path) -> str:
    """Write ``encoder`` as ONNX to ``path``; which exporter did it."""
    for dynamo in (False, True):
        try:
            with torch.no_grad(), warnings.catch_warnings():
                warnings.simplefilter("ignore")  # the exporters' deprecation notes
                torch.onnx.export(encoder, probe, str(path), input_names=["rgb", "depth"],
                                  output_names=["features"], opset_version=17 + dynamo,
                                  dynamo=dynamo)
            return "dynamo" if dynamo else "torchscript"
        except Exception as err:  # the TorchScript exporter lacks max_unpool2d
            if dynamo:
                raise
            print(f"  TorchScript export failed ({type(err).__name__}); trying dynamo")
    raise AssertionError("unreachable")


def runtimes(encoder: torch.nn.Module, inputs: Inputs, threads: int, compile_: bool,
             folder: Path) -> dict[str, Callable]:
    """name -> run(rgb, depth) for every runtime that prepares, timing the preparation."""
    out: dict[str, Callable] = {}

    def eager(rgb, depth):
        with torch.inference_mode():
            return encoder(rgb, depth)

    out["torch eager"] = eager
    if compile_:
        t = time.perf_counter()
        compiled = torch.compile(encoder)
        with torch.inference_mode():
            compiled(*inputs[0])
        print(f"  torch.compile: {time.perf_counter() - t:.1f} s to compile")

        def run_compiled(rgb, depth):
            with torch.inference_mode():
                return compiled(rgb, depth)

        out["torch.compile"] = run_compiled
    path = folder / "encoder.onnx"
    t = time.perf_counter()
    how = export(encoder, inputs[0], path)
    print(f"  ONNX export ({how}): {time.perf_counter() - t:.1f} s")
    for name, build in (("onnxruntime", onnxruntime_run), ("openvino", openvino_run)):
        t = time.perf_counter()
        try:
            out[name] = build(path, threads)
        except ImportError as err:
            print(f"  {name}: not installed ({err})")
            continue
        print(f"  {name}: {time.perf_counter() - t:.2f} s to load")
    return out


def measure(runs: dict[str, Callable], inputs: Inputs, rounds: int) -> list[tuple]:
    """Rows (name, wall median ms, CPU median ms, max abs diff from torch eager)."""
    names = list(runs)
    wall: dict[str, list[float]] = {n: [] for n in names}
    cpu: dict[str, list[float]] = {n: [] for n in names}
    outputs: dict[str, list[torch.Tensor]] = {}
    for r in range(rounds):
        for name in names[r % len(names):] + names[: r % len(names)]:
            got = []
            for rgb, depth in inputs:
                w, c = time.perf_counter(), time.thread_time()
                got.append(runs[name](rgb, depth))
                cpu[name].append((time.thread_time() - c) * 1000)
                wall[name].append((time.perf_counter() - w) * 1000)
            outputs.setdefault(name, got)
    ref = outputs["torch eager"]
    return [(n, statistics.median(wall[n]), statistics.median(cpu[n]),
             max(float((a - b).abs().max()) for a, b in zip(outputs[n], ref, strict=True)),
             max(float(b.abs().max()) for b in ref)) for n in names]


def print_rows(title: str, rows: list[tuple]) -> None:
    base = rows[0][2]
    print(f"\n{title}")
    print(f"{'runtime':<14}{'wall ms':>10}{'CPU ms':>10}{'x torch':>9}{'max |diff|':>12}"
          f"{'max |torch|':>13}")
    for name, w, c, diff, scale in rows:
        print(f"{name:<14}{w:>10.2f}{c:>10.2f}{base / c:>9.2f}{diff:>12.2e}{scale:>13.2f}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--frames", type=int, default=20, help="light encoder frames per round")
    p.add_argument("--paper-frames", type=int, default=2, help="FuseNet frames; 0 = skip")
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--threads", type=int, default=1, help="torch and runtime threads")
    p.add_argument("--no-compile", action="store_true", help="skip torch.compile (~1 min)")
    p.add_argument("--compile-paper", action="store_true", help="torch.compile FuseNet too")
    args = p.parse_args(argv)
    keep_freed_memory()  # as fapc and fapc-server run (fapc/_malloc.py)
    torch.set_num_threads(args.threads)
    frames = list(SyntheticScan(9001, max(args.frames, args.paper_frames), 320, 240))
    print(f"scene 9001, 320x240, {args.rounds} rounds, {args.threads} thread(s)")
    light = load_weights(DEFAULT_WEIGHTS, "cpu", runtime="torch")
    torch.manual_seed(0)
    paper = FAPCNet(ModelConfig.paper()).eval()
    configs = [("light encoder (shipped weights), input 160x120", light, args.frames,
                not args.no_compile)]
    if args.paper_frames:
        configs.append(("paper FuseNet (random init), input 320x240", paper,
                        args.paper_frames, args.compile_paper))
    with tempfile.TemporaryDirectory() as tmp:
        for i, (title, model, count, compile_) in enumerate(configs):
            print(f"\n{title}: preparing")
            inputs = frame_inputs(model, frames[:count])
            folder = Path(tmp) / str(i)
            folder.mkdir()
            runs = runtimes(model.encoder, inputs, args.threads, compile_, folder)
            print_rows(title, measure(runs, inputs, args.rounds))
    return 0


if __name__ == "__main__":
    sys.exit(main())
