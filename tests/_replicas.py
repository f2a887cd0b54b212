"""``fapc-server`` subprocesses for the process-level tests (scale-out, fuzzing)."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Replica:
    process: subprocess.Popen
    port: int
    log: Path

    @property
    def target(self) -> str:
        return f"127.0.0.1:{self.port}"


def start_replica(folder: Path, name: str, extra: tuple[str, ...] = ()) -> Replica:
    """A ``fapc-server`` subprocess on a free port (read from its "server ready" log line)."""
    log = folder / f"{name}.log"
    cmd = [sys.executable, "-m", "fapc.server", "--host", "127.0.0.1", "--port", "0",
           "--weights", "untrained", "--metrics-port", "-1", "--workers", "1",
           "--torch-threads", "1", "--grace", "5", *extra]
    with log.open("wb") as out:
        process = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=out, cwd=folder)
    return Replica(process, 0, log)


def wait_ready(replica: Replica, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if replica.process.poll() is not None:
            raise RuntimeError(f"replica exited: {replica.log.read_text()[-2000:]}")
        for line in replica.log.read_text().splitlines():
            with_port = line.startswith("{") and json.loads(line)
            if with_port and with_port.get("msg", with_port.get("message")) == "server ready":
                replica.port = int(with_port["port"])
                return
        time.sleep(0.2)
    raise TimeoutError(f"replica not ready: {replica.log.read_text()[-2000:]}")


def is_serving(target: str) -> bool:
    """The replica's gRPC health check says SERVING."""
    with grpc.insecure_channel(target) as channel:
        reply = health_pb2_grpc.HealthStub(channel).Check(
            health_pb2.HealthCheckRequest(service=""), timeout=5)
        return reply.status == health_pb2.HealthCheckResponse.SERVING


def stop(process: subprocess.Popen) -> None:
    if process.poll() is None:
        process.send_signal(signal.SIGTERM)
        try:
            process.wait(15)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
