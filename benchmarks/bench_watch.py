"""What observers (WatchSession) cost the session they watch, and how late they see a frame.

    python benchmarks/bench_watch.py                 # ~2 minutes on a 2-core machine
    python benchmarks/bench_watch.py --quick         # fewer frames and rounds
    python benchmarks/bench_watch.py --json watch.json

The server runs in a subprocess on a free port (the shipped weights, 320x240 synthetic
frames, encoded once before the runs); the observers run in a process of their own, as
they would on another machine, so they do not slow the streaming client's reading in its
event loop (which holds the server back once two results wait to be sent). Each round
streams the same frames on a new session as fast as the server answers (backlog
``all``), twice: with no observer, and with 4 observers attached before the first frame
(each asking for the colour images, as ``fapc view`` does), one of which never reads after
the map so far. The two kinds of run alternate, so a shared machine's changing load hits
both alike.

- FPS: the session's frames over the time from the first frame sent to the last result
  received; the ratio of the runs with observers to those without (median of the
  rounds). Target: >= 0.95.
- CPU: the server's, the streaming client's and the observers' process's CPU time per
  frame (Linux ``/proc``), medians of the runs: what the observers cost, whatever the
  machine's load, which moves the FPS of single runs by more than they do.
- Observer latency: for each frame and each reading observer, the time from the
  streaming client's receipt of the frame's result to the observer's receipt of that
  frame's update (``time.perf_counter``, the system's monotonic clock, read in both
  processes; negative when the update came first): median and p90 over all. Target:
  median <= 50 ms on loopback.
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing
import os
import platform
import statistics
import time
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import grpc
import numpy as np

from fapc.client import frame_request, session_config
from fapc.client._report import write_json
from fapc.client.loadtest import LoadConfig, load_frames
from fapc.server.embedded import EmbeddedServer, embedded_config, shipped_weights_present
from fapc.v1 import service_pb2 as pb
from fapc.v1 import service_pb2_grpc as pb_grpc
from fapc.wire import SESSION_HEADER

WIDTH, HEIGHT = 320, 240
OBSERVERS = 4  # one of them never reads


async def _observe(stub: Any, sid: str, seen: dict[int, float] | None,
                   attached: asyncio.Event) -> None:
    """One observer: ``seen`` frame index -> receipt time; None: never reads after the map."""
    call = stub.WatchSession(pb.WatchRequest(session_id=sid, color=True))
    await call.read()  # the map so far (empty): attached
    attached.set()
    try:
        if seen is None:
            await asyncio.Event().wait()  # until cancelled
        while (msg := await call.read()) != grpc.aio.EOF:
            seen[msg.frame.result.index] = time.perf_counter()
    except grpc.aio.AioRpcError as e:
        if e.code() != grpc.StatusCode.NOT_FOUND:  # the close ends every observer
            raise
    finally:
        call.cancel()


async def _observers(target: str, sid: str, conn: Connection) -> list[dict[int, float]]:
    """:data:`OBSERVERS` observers of ``sid`` ("attached" sent on ``conn`` once they all
    are) until the close; what the reading ones received."""
    async with grpc.aio.insecure_channel(target, options=[
            ("grpc.max_receive_message_length", 64 << 20)]) as channel:
        stub = pb_grpc.SegmentationServiceStub(channel)
        seen: list[dict[int, float]] = [{} for _ in range(OBSERVERS - 1)]
        attached = [asyncio.Event() for _ in range(OBSERVERS)]
        tasks = [asyncio.ensure_future(_observe(stub, sid, s, a))
                 for s, a in zip([*seen, None], attached, strict=True)]
        for event in attached:
            await event.wait()
        conn.send("attached")
        await asyncio.gather(*tasks[:-1])
        tasks[-1].cancel()
        return seen


def observer_main(target: str, conn: Connection) -> None:
    """The observers' process: for each session id received, its observers; then the
    receipts and this process's CPU seconds."""
    while (sid := conn.recv()) is not None:
        t0 = cpu_s()
        seen = asyncio.run(_observers(target, sid, conn))
        conn.send((seen, cpu_s() - t0))


async def one_run(target: str, requests: list[pb.FrameRequest], intrinsics: Any,
                  observers: Connection | None) -> dict[str, Any]:
    """One session streamed, with the observers of the process at ``observers`` attached
    (None: none): its FPS, and per frame the result's receipt and each reading
    observer's (``time.perf_counter`` is the system's monotonic clock: one clock for both
    processes)."""
    async with grpc.aio.insecure_channel(target, options=[
            ("grpc.max_receive_message_length", 64 << 20)]) as channel:
        stub = pb_grpc.SegmentationServiceStub(channel)
        sid = (await stub.CreateSession(session_config(intrinsics))).session_id
        if observers is not None:
            observers.send(sid)
            assert await asyncio.to_thread(observers.recv) == "attached"
        for r in requests:
            r.session_id = sid
        got: dict[int, float] = {}
        t0 = time.perf_counter()
        async for result in stub.StreamFrames(iter(requests), metadata=((SESSION_HEADER, sid),)):
            got[result.index] = time.perf_counter()
        seconds = time.perf_counter() - t0
        await stub.CloseSession(pb.SessionRef(session_id=sid))
    seen, observer_cpu = (await asyncio.to_thread(observers.recv)) if observers else ([], 0.0)
    lat = [(s[i] - got[i]) * 1000.0 for s in seen for i in got if i in s]
    return {"observers": OBSERVERS if observers else 0, "fps": len(got) / seconds,
            "latency_ms": lat, "observer_cpu_ms": observer_cpu / len(got) * 1000.0,
            "updates_received": sum(len(s) for s in seen),
            "updates_expected": len(got) * len(seen)}


def cpu_s(pid: int | None = None) -> float:
    """CPU seconds (user + system) of process ``pid`` (Linux /proc), or of this one."""
    if pid is None:
        t = os.times()
        return t.user + t.system
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime, stime


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else float("nan")


def measured(target: str, requests: list[pb.FrameRequest], intrinsics: Any,
             observers: Connection | None, server_pid: int | None) -> dict[str, Any]:
    """:func:`one_run` with the CPU time per frame it took the server and the streaming
    client (this process)."""
    server0, client0 = cpu_s(server_pid), cpu_s()
    run = asyncio.run(one_run(target, requests, intrinsics, observers))
    run["server_cpu_ms"] = (cpu_s(server_pid) - server0) / len(requests) * 1000.0
    run["client_cpu_ms"] = (cpu_s() - client0) / len(requests) * 1000.0
    return run


def run(target: str, requests: list[pb.FrameRequest], intrinsics: Any, rounds: int,
        warmup: list[pb.FrameRequest], server_pid: int | None) -> dict[str, Any]:
    asyncio.run(one_run(target, warmup, intrinsics, None))  # first calls out of the figures
    parent, child = multiprocessing.get_context("spawn").Pipe()
    process = multiprocessing.get_context("spawn").Process(
        target=observer_main, args=(target, child), name="bench-watch-observers", daemon=True)
    process.start()
    runs = []
    try:
        for _ in range(rounds):
            for observers in (None, parent):
                runs.append(measured(target, requests, intrinsics, observers, server_pid))
    finally:
        parent.send(None)
        process.join(30)
    plain = [r["fps"] for r in runs if r["observers"] == 0]
    watched = [r["fps"] for r in runs if r["observers"] == OBSERVERS]
    ratios = [w / p for p, w in zip(plain, watched, strict=True)]
    lat = [x for r in runs for x in r["latency_ms"]]
    cpu = {f"{who}_cpu_ms_{kind}": statistics.median(
        r[f"{who}_cpu_ms"] for r in runs if (r["observers"] > 0) == (kind == "with"))
        for who in ("server", "client") for kind in ("without", "with")}
    cpu["observers_cpu_ms"] = statistics.median(r["observer_cpu_ms"] for r in runs
                                                if r["observers"])
    return {"rounds": rounds, "fps_without": plain, "fps_with": watched, **cpu,
            "fps_ratio_median": statistics.median(ratios), "fps_ratios": ratios,
            "latency_ms": {"p50": _pct(lat, 50), "p90": _pct(lat, 90), "max": max(lat),
                           "n": len(lat)},
            "updates_received": sum(r["updates_received"] for r in runs),
            "updates_expected": sum(r["updates_expected"] for r in runs)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer frames and rounds")
    parser.add_argument("--frames", type=int, default=None, help="frames per session")
    parser.add_argument("--rounds", type=int, default=None, help="pairs of runs")
    parser.add_argument("--json", metavar="OUT", help="also write every figure as JSON")
    args = parser.parse_args()
    frames_n = args.frames or (15 if args.quick else 40)
    rounds = args.rounds or (2 if args.quick else 8)
    frames = load_frames(LoadConfig(frames=frames_n + 3, warmup=3, width=WIDTH, height=HEIGHT,
                                    seed=7))
    requests = [frame_request(f, encoding="jpeg") for f in frames]
    weights = "" if shipped_weights_present() else "untrained"
    machine = {"cpu_count": os.cpu_count(), "platform": platform.platform(),
               "load_average_before": list(os.getloadavg())}
    with EmbeddedServer(embedded_config(weights=weights), mode="process") as server:
        result = run(server.target, requests[3:], frames[0].intrinsics, rounds, requests[:3],
                     server.pid)
    machine["load_average_after"] = list(os.getloadavg())
    result = {"machine": machine, "model": weights or "shipped", "frames": frames_n,
              "observers": OBSERVERS, **result}
    lat = result["latency_ms"]
    print(f"machine  {machine['cpu_count']} cores, load {machine['load_average_before'][0]:.2f}"
          f" before, {machine['load_average_after'][0]:.2f} after")
    print(f"fps      without observers {statistics.median(result['fps_without']):.2f}, with "
          f"{OBSERVERS} (one never reading) {statistics.median(result['fps_with']):.2f}: "
          f"ratio {result['fps_ratio_median']:.3f} (median of {rounds} rounds; "
          + ", ".join(f"{r:.3f}" for r in result["fps_ratios"]) + ")")
    print(f"cpu      per frame, server {result['server_cpu_ms_without']:.1f} ms without "
          f"observers, {result['server_cpu_ms_with']:.1f} with; the streaming client "
          f"{result['client_cpu_ms_without']:.1f} and {result['client_cpu_ms_with']:.1f}; the "
          f"observers' process {result['observers_cpu_ms']:.1f} (medians)")
    print(f"latency  stream result -> observer update: p50 {lat['p50']:.1f} ms, p90 "
          f"{lat['p90']:.1f}, max {lat['max']:.1f} ({lat['n']} updates; "
          f"{result['updates_received']} of {result['updates_expected']} sent, the rest "
          "missed)")
    if args.json:
        write_json({"format": "bench_watch/1", **result}, args.json)
        print(f"wrote    {Path(args.json)}")


if __name__ == "__main__":
    main()
