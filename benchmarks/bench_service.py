"""What the gRPC service costs over the pipeline, and how it scales with sessions.

    python benchmarks/bench_service.py            # ~2-3 minutes on a 2-core machine
    python benchmarks/bench_service.py --quick    # fewer frames, ~1 minute
    python benchmarks/bench_service.py --json bench.json

1. Transport share. The same synthetic frames (320x240) through the same pipeline,
   (a) in this process (``OnlineSegmenter.step`` on decoded arrays; the baseline), and
   (b) through the server (a subprocess on a free port) over gRPC, colour JPEG, depth
   16-bit PNG (the target's setting; then raw depth for comparison), one frame in
   flight at a time so nothing queues. Transport = encoding,
   the two network hops, decoding and result (de)serialisation: the frame's end-to-end
   latency minus its pipeline time. Shown against the in-process baseline and against
   the server's own pipeline time for the same frames (same moment: immune to other
   jobs on a shared machine). Target: <= 10 % of the frame time. The two are run in
   alternating rounds.
2. Scaling. 1, 2, 4, 8 concurrent sessions as fast as they go (backlog ``all``, two
   frames in flight per session): aggregate FPS and p99 latency.
3. Dropping. Backlog ``latest``, every session paced at half the single-session
   throughput of (2), 1, 2, 4, 8 sessions: offered vs processed FPS and the dropped
   share; the first load that drops frames is reported.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fapc.client._embedded import EmbeddedServer, embedded_config, shipped_weights_present
from fapc.client._report import write_json
from fapc.client.loadtest import LoadConfig, load_frames, run_load
from fapc.data.frame import Frame
from fapc.pipeline import OnlineSegmenter, SegmenterConfig
from fapc.server.app import load_model
from fapc.server.config import ServerConfig

WIDTH, HEIGHT = 320, 240
SESSIONS = (1, 2, 4, 8)


def in_process(frames: list[Frame], settings: Any, threads: int) -> list[float]:
    """Milliseconds of ``OnlineSegmenter.step`` per frame, one fresh scan, this process."""
    torch.set_num_threads(threads)
    model, _ = load_model(settings)
    seg = OnlineSegmenter(SegmenterConfig(
        points_per_frame=ServerConfig().segmenter.points_per_frame, device="auto"), model=model)
    times = []
    for frame in frames:
        t0 = time.perf_counter()
        seg.step(frame)
        times.append((time.perf_counter() - t0) * 1000.0)
    return times


ENCODINGS = (("jpeg", "png"), ("jpeg", "raw"))  # (colour, depth): the target's, then raw depth
OVERHEAD_STAGES = ("queue", "wire_decode", "result_encode")  # the server's non-pipeline stages


def through_grpc(target: str, frames: list[Frame], encoding: tuple[str, str]
                 ) -> tuple[list[float], list[float], dict[str, float]]:
    """(end-to-end latency ms, server pipeline ms) per frame, one frame in flight; and the
    server's mean ms of its own transport stages."""
    config = LoadConfig(sessions=1, frames=len(frames), warmup=0, in_flight=1,
                        encoding=encoding[0], depth_encoding=encoding[1], progress=False)
    report = asyncio.run(run_load(target, config, frames))
    if report["aggregate"]["errors"]:
        raise RuntimeError(f"transport run failed: {report['aggregate']['errors']}")
    cols = report["samples"]
    rows = [(lat, pipe) for lat, pipe, status in
            zip(cols["latency_ms"], cols["pipeline_ms"], cols["status"], strict=True)
            if status == "processed"]
    stages = report["server_timings_ms"]
    server_side = {k: stages[k]["mean"] for k in OVERHEAD_STAGES if k in stages}
    return [r[0] for r in rows], [r[1] for r in rows], server_side


def _shares(local: list[float], e2e: list[float], pipe: list[float],
            server_side: list[dict[str, float]]) -> dict[str, Any]:
    local_ms, e2e_ms = float(np.median(local)), float(np.median(e2e))
    e2e_arr, pipe_arr = np.asarray(e2e), np.asarray(pipe)
    diff = e2e_arr - pipe_arr
    return {
        "frames": len(e2e), "in_process_ms": local_ms, "grpc_ms": e2e_ms,
        "transport_ms": e2e_ms - local_ms, "share": (e2e_ms - local_ms) / e2e_ms,
        "server_pipeline_ms": float(np.median(pipe_arr)),
        "transport_same_frames_ms": float(np.median(diff)),
        "share_same_frames": float(np.median(diff / e2e_arr)),
        "server_side_ms": {k: float(np.mean([s[k] for s in server_side if k in s]))
                           for k in OVERHEAD_STAGES if any(k in s for s in server_side)},
    }


def transport(target: str, frames: list[Frame], settings: Any, threads: int, rounds: int,
              warmup: int) -> dict[str, Any]:
    """Alternating rounds: in process, then through gRPC with each encoding pair."""
    local: list[float] = []
    runs: dict[tuple[str, str], tuple[list[float], list[float], list[dict[str, float]]]] = {
        enc: ([], [], []) for enc in ENCODINGS}
    for _ in range(rounds):
        local += in_process(frames, settings, threads)[warmup:]
        for enc in ENCODINGS:
            lat, pipe, side = through_grpc(target, frames, enc)
            runs[enc][0].extend(lat[warmup:])
            runs[enc][1].extend(pipe[warmup:])
            runs[enc][2].append(side)
    return {f"{c}+{d}": _shares(local, *runs[(c, d)]) for c, d in ENCODINGS}


def scaling(target: str, frames: list[Frame], warmup: int) -> list[dict[str, Any]]:
    rows = []
    for n in SESSIONS:
        config = LoadConfig(sessions=n, frames=len(frames), warmup=warmup, in_flight=2,
                            progress=False)
        agg = asyncio.run(run_load(target, config, frames))["aggregate"]
        rows.append({"sessions": n, "fps": agg["fps"], "p50_ms": agg["latency_ms"]["p50"],
                     "p99_ms": agg["latency_ms"]["p99"], "errors": agg["errors"]})
    return rows


def dropping(target: str, frames: list[Frame], warmup: int, fps: float) -> list[dict[str, Any]]:
    rows = []
    for n in SESSIONS:
        config = LoadConfig(sessions=n, frames=len(frames), warmup=warmup, fps=fps,
                            policy="latest", progress=False)
        agg = asyncio.run(run_load(target, config, frames))["aggregate"]
        rows.append({"sessions": n, "offered_fps": n * fps, "fps": agg["fps"],
                     "dropped": agg["dropped"], "measured": agg["measured"],
                     "drop_fraction": agg["drop_fraction"], "p99_ms": agg["latency_ms"]["p99"],
                     "errors": agg["errors"]})
    return rows


def _transport_lines(name: str, t: dict[str, Any]) -> list[str]:
    side = ", ".join(f"{k} {v:.1f}" for k, v in t["server_side_ms"].items())
    return [
        f"   colour+depth {name}: medians over {t['frames']} frames",
        f"     in-process step (baseline)    {t['in_process_ms']:8.1f} ms",
        f"     through gRPC, end to end      {t['grpc_ms']:8.1f} ms   "
        f"({t['grpc_ms'] / t['in_process_ms']:.2f}x baseline)",
        f"     transport vs baseline         {t['transport_ms']:8.1f} ms   "
        f"share {100 * t['share']:5.1f} %",
        f"     server pipeline, same frames  {t['server_pipeline_ms']:8.1f} ms",
        f"     transport, same frames        {t['transport_same_frames_ms']:8.1f} ms   "
        f"share {100 * t['share_same_frames']:5.1f} %",
        f"     of which server side (mean ms): {side}",
    ]


def _fmt_table(result: dict[str, Any]) -> str:
    lines = [
        f"machine: {result['machine']['description']}; model {result['model']}; "
        f"server {result['server']['workers']} workers x {result['server']['torch_threads']} "
        f"torch threads; {WIDTH}x{HEIGHT} synthetic frames",
        "",
        "1. transport share (one session, one frame in flight; target <= 10 % with JPEG+PNG)",
    ]
    for name, t in result["transport"].items():
        lines += _transport_lines(name, t)
    lines += [
        "",
        "2. concurrent sessions, backlog all, 2 frames in flight each",
        f"   {'sessions':>8} {'agg FPS':>8} {'vs 1':>6} {'p50 ms':>8} {'p99 ms':>8}",
    ]
    base = result["scaling"][0]["fps"] or float("nan")
    for r in result["scaling"]:
        lines.append(f"   {r['sessions']:>8} {r['fps']:>8.1f} {r['fps'] / base:>6.2f} "
                     f"{r['p50_ms']:>8.0f} {r['p99_ms']:>8.0f}"
                     + (f"  errors {r['errors']}" if r["errors"] else ""))
    per = result["drop_fps_per_session"]
    lines += ["", f"3. backlog latest, each session paced at {per:.1f} FPS",
              f"   {'sessions':>8} {'offered':>8} {'done FPS':>8} {'dropped':>8} "
              f"{'p99 ms':>8}"]
    for r in result["dropping"]:
        lines.append(f"   {r['sessions']:>8} {r['offered_fps']:>8.1f} {r['fps']:>8.1f} "
                     f"{100 * r['drop_fraction']:>7.1f}% {r['p99_ms']:>8.0f}")
    first = next((r for r in result["dropping"] if r["dropped"] > 0), None)
    lines.append("   frames start to drop at " + (
        f"{first['sessions']} sessions ({first['offered_fps']:.1f} FPS offered)" if first
        else f"no load up to {SESSIONS[-1]} sessions"))
    return "\n".join(lines)


def _machine(note: str | None) -> dict[str, Any]:
    cores = os.cpu_count()
    description = note or f"{cores}-core CPU, {platform.processor() or platform.machine()}"
    return {"cpu_count": cores, "platform": platform.platform(), "description": description,
            "load_average_before": list(os.getloadavg())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer frames and rounds")
    parser.add_argument("--frames", type=int, default=None, help="frames per session")
    parser.add_argument("--json", metavar="OUT", help="also write every figure as JSON")
    parser.add_argument("--weights", default=None,
                        help="weights file or 'untrained' (default: shipped, else untrained)")
    parser.add_argument("--machine", default=None, help="how to describe the machine")
    args = parser.parse_args()
    frames_n = args.frames or (12 if args.quick else 30)
    warmup = 2 if args.quick else 5
    rounds = 1 if args.quick else 2
    weights = args.weights or ("" if shipped_weights_present() else "untrained")
    frames = load_frames(LoadConfig(frames=frames_n + warmup, warmup=warmup, width=WIDTH,
                                    height=HEIGHT, seed=7))
    server_config = embedded_config(weights=weights)
    result: dict[str, Any] = {"machine": _machine(args.machine),
                              "model": weights or "shipped", "frames": frames_n,
                              "warmup": warmup}
    with EmbeddedServer(server_config, mode="process") as server:
        workers, threads = server_config.pool_sizes()
        result["server"] = {"workers": workers, "torch_threads": threads,
                            "start_s": server.start_s}
        result["transport"] = transport(server.target, frames, server_config.model, threads,
                                        rounds, warmup)
        result["scaling"] = scaling(server.target, frames, warmup)
        per_session = max(1.0, round(result["scaling"][0]["fps"] / 2, 1))
        result["drop_fps_per_session"] = per_session
        result["dropping"] = dropping(server.target, frames, warmup, per_session)
    result["machine"]["load_average_after"] = list(os.getloadavg())
    print(_fmt_table(result))
    if args.json:
        write_json({"format": "bench_service/1", **result}, args.json)
        print(f"\nwrote {Path(args.json)}")


if __name__ == "__main__":
    main()
