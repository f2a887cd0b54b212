"""What the gRPC service costs over the pipeline, and how it scales with sessions.

    python benchmarks/bench_service.py            # ~1 minute on a 2-core machine
    python benchmarks/bench_service.py --quick    # fewer frames, ~40 s
    python benchmarks/bench_service.py --json bench.json

1. Transport share. The same synthetic frames (320x240) through the same pipeline,
   (a) in this process (``OnlineSegmenter.step`` on decoded arrays; the baseline), and
   (b) through the server (a subprocess on a free port) over gRPC, colour JPEG, depth
   16-bit PNG (the target's setting; then raw depth for comparison), one frame in
   flight at a time so nothing queues. The two are paired frame by frame: frame i is
   stepped in process, then sent through gRPC and awaited, then frame i+1, so the load
   of other jobs on a shared machine hits both alike. Transport = encoding, the two
   network hops, decoding and result (de)serialisation: the frame's end-to-end latency
   minus its in-process step (medians of the per-frame differences), and also minus
   the server's own pipeline time for that frame. Target: <= 10 % of the frame time.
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
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import numpy as np
import torch

from fapc.client._aio import AsyncClient
from fapc.client._report import write_json
from fapc.client.loadtest import LoadConfig, load_frames, run_load
from fapc.data.frame import Frame
from fapc.pipeline import OnlineSegmenter, SegmenterConfig
from fapc.server.app import load_model
from fapc.server.config import ServerConfig
from fapc.server.embedded import EmbeddedServer, embedded_config, shipped_weights_present

WIDTH, HEIGHT = 320, 240
SESSIONS = (1, 2, 4, 8)


ENCODINGS = (("jpeg", "png"), ("jpeg", "raw"))  # (colour, depth): the target's, then raw depth
OVERHEAD_STAGES = ("queue", "wire_decode", "result_encode")  # the server's non-pipeline stages


def local_segmenter(settings: Any, threads: int) -> OnlineSegmenter:
    """The server's pipeline in this process: same weights, points per frame, threads."""
    torch.set_num_threads(threads)
    model, _ = load_model(settings)
    config = SegmenterConfig(points_per_frame=ServerConfig().segmenter.points_per_frame,
                             device="auto")
    return OnlineSegmenter(config, model=model)


async def paired(target: str, frames: list[Frame], seg: OnlineSegmenter,
                 encoding: tuple[str, str]) -> dict[str, list[float]]:
    """Frame by frame: the step in process, then the same frame through gRPC, lock-step.

    Pairing each frame's two measurements, moments apart, keeps the changing load of a
    shared machine out of their difference. Returns per-frame ms lists: ``local``,
    ``e2e`` (client latency), ``pipeline`` (the server's step) and each server stage of
    :data:`OVERHEAD_STAGES`.
    """
    out: dict[str, list[float]] = {k: [] for k in ("local", "e2e", "pipeline",
                                                   *OVERHEAD_STAGES)}
    queue: asyncio.Queue[Frame | None] = asyncio.Queue()

    async def feed() -> AsyncIterator[Frame]:
        while (frame := await queue.get()) is not None:
            yield frame

    async with AsyncClient(target) as client:
        session = await client.create_session(frames[0].intrinsics)
        results = client.stream(session, feed(), encoding=encoding[0],
                                depth_encoding=encoding[1]).__aiter__()
        for frame in frames:
            t0 = time.perf_counter()
            seg.step(frame)
            out["local"].append((time.perf_counter() - t0) * 1000.0)
            await queue.put(frame)
            result = await results.__anext__()
            if result.status != "processed":
                raise RuntimeError(f"frame {frame.index}: {result.status} {result.error}")
            out["e2e"].append(result.latency_ms)
            out["pipeline"].append(result.timings_ms["total"])
            for k in OVERHEAD_STAGES:
                out[k].append(result.timings_ms.get(k, float("nan")))
        await queue.put(None)
        await results.aclose()
        await client.close_session(session)
    return out


def _shares(m: dict[str, list[float]]) -> dict[str, Any]:
    local, e2e, pipe = (np.asarray(m[k]) for k in ("local", "e2e", "pipeline"))
    return {
        "frames": len(e2e),
        "in_process_ms": float(np.median(local)),
        "grpc_ms": float(np.median(e2e)),
        "transport_ms": float(np.median(e2e - local)),
        "share": float(np.median((e2e - local) / e2e)),
        "server_pipeline_ms": float(np.median(pipe)),
        "transport_same_frames_ms": float(np.median(e2e - pipe)),
        "share_same_frames": float(np.median((e2e - pipe) / e2e)),
        "server_side_ms": {k: float(np.nanmean(m[k])) for k in OVERHEAD_STAGES},
    }


def transport(target: str, frames: list[Frame], settings: Any, threads: int, warmup: int
              ) -> dict[str, Any]:
    """Per encoding pair: a fresh local scan and a fresh session, frames paired."""
    out = {}
    for enc in ENCODINGS:
        m = asyncio.run(paired(target, frames, local_segmenter(settings, threads), enc))
        out["+".join(enc)] = _shares({k: v[warmup:] for k, v in m.items()})
    return out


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
        f"     transport vs in-process step  {t['transport_ms']:8.1f} ms   "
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
        "1. transport share (one session, one frame in flight, paired with the in-process "
        "step frame by frame; target <= 10 % with JPEG+PNG)",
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
    parser.add_argument("--quick", action="store_true", help="fewer frames (a smoke run)")
    parser.add_argument("--frames", type=int, default=None, help="frames per session")
    parser.add_argument("--json", metavar="OUT", help="also write every figure as JSON")
    parser.add_argument("--weights", default=None,
                        help="weights file or 'untrained' (default: shipped, else untrained)")
    parser.add_argument("--machine", default=None, help="how to describe the machine")
    args = parser.parse_args()
    frames_n = args.frames or (12 if args.quick else 30)
    warmup = 2 if args.quick else 5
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
                                        warmup)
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
