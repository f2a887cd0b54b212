"""Cold start of ``fapc-server``: process start -> health SERVING -> first frame answered.

    python benchmarks/bench_cold_start.py [--server PATH/fapc-server] [--starts 2] [--json OUT]

Starts the server ``--starts`` times one after the other (shipped weights, a free port,
metrics off) and for each start measures, from the process's start: when health first
answers SERVING (polled every 50 ms), and the client-measured latency of the first frames
of a synthetic 320x240 scan sent then, one at a time (4096 points per frame, a label image
each). Run it with the ``fapc-server`` of a fresh install and an empty numba cache, and the
first start is the cold one (the kernels compile), the next ones load them from the cache.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc

from fapc.client import Client
from fapc.data.synthetic import SyntheticScan

FRAMES = 6


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def until_serving(target: str, t0: float, proc: subprocess.Popen) -> float:
    """Seconds from ``t0`` to the first SERVING answer of the whole server's health."""
    with grpc.insecure_channel(target) as channel:
        stub = health_pb2_grpc.HealthStub(channel)
        while proc.poll() is None:
            try:
                reply = stub.Check(health_pb2.HealthCheckRequest(service=""), timeout=1)
                if reply.status == health_pb2.HealthCheckResponse.SERVING:
                    return time.perf_counter() - t0
            except grpc.RpcError:
                pass
            time.sleep(0.05)
    raise RuntimeError(f"the server exited with {proc.returncode}")


def one_start(server: str, frames: list) -> dict:
    port = free_port()
    t0 = time.perf_counter()
    proc = subprocess.Popen([server, "--host", "127.0.0.1", "--port", str(port),
                             "--metrics-port", "-1", "--log-format", "json"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        serving_s = until_serving(f"127.0.0.1:{port}", t0, proc)
        with Client(f"127.0.0.1:{port}") as client:
            session = client.create_session(frames[0].intrinsics, points_per_frame=4096,
                                            label_image=True)
            latencies = []
            for frame in frames:  # one at a time: each latency is the frame's own
                (result,) = client.stream(session, [frame])
                latencies.append(round(result.latency_ms, 1))
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=60)
    warm = [json.loads(line) for line in err.splitlines() if '"warm-up done"' in line]
    return {"serving_s": round(serving_s, 2), "first_frame_ms": latencies[0],
            "next_frames_ms": latencies[1:],
            "warm_up_s": warm[0].get("seconds") if warm else None}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--server", default=shutil.which("fapc-server"),
                        help="the fapc-server to start (default: the one on PATH)")
    parser.add_argument("--starts", type=int, default=2)
    parser.add_argument("--json", help="write the figures here too")
    args = parser.parse_args()
    frames = list(SyntheticScan(9001, num_frames=FRAMES, width=320, height=240))
    runs = []
    for i in range(args.starts):
        runs.append(one_start(args.server, frames))
        print(f"start {i + 1}: {runs[-1]}", flush=True)
    report = {"server": args.server, "load_average": os.getloadavg(), "cores": os.cpu_count(),
              "python": sys.version.split()[0], "starts": runs}
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
