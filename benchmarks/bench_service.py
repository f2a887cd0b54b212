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
3. Overload. Backlog ``latest``, every session paced at half the single-session
   throughput of (2), 1, 2, 4, 8 and 16 sessions: offered and processed (answered with
   labels) FPS, the ratio to the best processed FPS of the sweep, the dropped share, and
   the cores the load generator itself took. Its frames are encoded once, before the
   run, and shared by every session: encoding a 320x240 frame takes the client ~5-9 ms,
   and on the server's 2 cores an encode of every offered frame (most of them dropped)
   took more of the cores as sessions were added than the server's whole handling of the
   dropped ones (~0.5 ms each). ``--rounds N`` repeats the sweep (ascending, then
   descending) and reports each count's median round.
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

import grpc
import numpy as np
import torch

from fapc.client import frame_request, session_config
from fapc.client._aio import AsyncClient
from fapc.client._report import write_json
from fapc.client.loadtest import LoadConfig, load_frames, run_load
from fapc.data.frame import Frame
from fapc.pipeline import OnlineSegmenter, SegmenterConfig
from fapc.server.app import load_model
from fapc.server.config import ServerConfig
from fapc.server.embedded import EmbeddedServer, embedded_config, shipped_weights_present
from fapc.v1 import service_pb2 as pb
from fapc.v1 import service_pb2_grpc as pb_grpc
from fapc.wire import SESSION_HEADER

WIDTH, HEIGHT = 320, 240
SESSIONS = (1, 2, 4, 8)
OVERLOAD_SESSIONS = (1, 2, 4, 8, 16)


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


async def _paced_session(stub: Any, requests: list[Any], intrinsics: Any, fps: float
                         ) -> list[tuple[float, int, float]]:
    """One ``latest`` session sent the shared pre-encoded ``requests`` on a fixed schedule
    (frame i due at start + i/fps); per result (read time, status, its frame's due time)."""
    created = await stub.CreateSession(session_config(intrinsics, backlog="latest"))
    t0 = time.perf_counter() + 0.05

    async def paced() -> AsyncIterator[Any]:
        for i, request in enumerate(requests):
            await asyncio.sleep(max(0.0, t0 + i / fps - time.perf_counter()))
            yield request
    out = []
    async for r in stub.StreamFrames(paced(), metadata=((SESSION_HEADER, created.session_id),)):
        out.append((time.perf_counter(), r.status, t0 + r.index / fps))
    await stub.CloseSession(pb.SessionRef(session_id=created.session_id))
    return out


async def _overload_run(target: str, requests: list[Any], intrinsics: Any, sessions: int,
                        fps: float, warmup: int) -> dict[str, Any]:
    channels = [grpc.aio.insecure_channel(target) for _ in range(sessions)]
    cpu0, wall0 = time.process_time(), time.perf_counter()
    try:
        logs = await asyncio.gather(*(_paced_session(
            pb_grpc.SegmentationServiceStub(c), requests, intrinsics, fps) for c in channels))
    finally:
        for c in channels:
            await c.close()
    cores = (time.process_time() - cpu0) / (time.perf_counter() - wall0)
    measured = [r for log in logs for r in log[warmup:]]
    start = min(log[warmup - 1][0] for log in logs)  # the union window, as the report's
    end = max(log[-1][0] for log in logs)
    done = [r for r in measured if r[1] == pb.FRAME_STATUS_PROCESSED]
    latency = [(t - due) * 1000.0 for t, _, due in done]
    return {"sessions": sessions, "offered_fps": sessions * fps,
            "fps": len(done) / (end - start),
            "drop_fraction": 1 - len(done) / len(measured),
            "p99_ms": float(np.percentile(latency, 99)) if latency else float("nan"),
            "client_cores": cores}


def overload(target: str, frames: list[Frame], warmup: int, fps: float, rounds: int
             ) -> list[dict[str, Any]]:
    """Paced ``latest`` sessions, :data:`OVERLOAD_SESSIONS`, the counts interleaved over
    ``rounds``; each count's median round, with its ratio to the best."""
    requests = [frame_request(f) for f in frames]  # encoded once, shared by all sessions
    runs: dict[int, list[dict[str, Any]]] = {n: [] for n in OVERLOAD_SESSIONS}
    for k in range(rounds):  # ascending, then descending: a drifting load hits all alike
        for n in OVERLOAD_SESSIONS[::-1] if k % 2 else OVERLOAD_SESSIONS:
            runs[n].append(asyncio.run(_overload_run(target, requests, frames[0].intrinsics,
                                                     n, fps, max(1, warmup))))
    rows = [sorted(r, key=lambda x: x["fps"])[(len(r) - 1) // 2] for r in runs.values()]
    best = max(r["fps"] for r in rows)
    for r, n in zip(rows, OVERLOAD_SESSIONS, strict=True):
        r["vs_best"] = r["fps"] / best
        r["fps_rounds"] = [x["fps"] for x in runs[n]]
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
    lines += ["", f"3. overload: backlog latest, each session paced at {per:.1f} FPS, frames "
              f"encoded once (median of {result['rounds']} rounds)",
              f"   {'sessions':>8} {'offered':>8} {'done FPS':>8} {'vs best':>7} "
              f"{'dropped':>8} {'p99 ms':>8} {'client cores':>12}"]
    for r in result["overload"]:
        lines.append(f"   {r['sessions']:>8} {r['offered_fps']:>8.1f} {r['fps']:>8.1f} "
                     f"{r['vs_best']:>7.2f} {100 * r['drop_fraction']:>7.1f}% "
                     f"{r['p99_ms']:>8.0f} {r['client_cores']:>12.2f}")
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
    parser.add_argument("--rounds", type=int, default=1,
                        help="repeat the overload sweep, counts interleaved; median reported")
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
        result["rounds"] = args.rounds
        result["overload"] = overload(server.target, frames, warmup, per_session, args.rounds)
    result["machine"]["load_average_after"] = list(os.getloadavg())
    print(_fmt_table(result))
    if args.json:
        write_json({"format": "bench_service/1", **result}, args.json)
        print(f"\nwrote {Path(args.json)}")


if __name__ == "__main__":
    main()
