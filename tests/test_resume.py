"""Sessions surviving their server, with real ``fapc-server`` processes on free ports.

Replicas share one snapshot store: a folder (the SIGKILL scenarios) or a real Redis
(SIGTERM). The client's target lists
two replicas (``ipv4:127.0.0.1:A,127.0.0.1:B``, gRPC's pick-first: A while it serves,
then B), so the reconnecting client reaches "another replica through the same target"
as it would behind a proxy. Each scenario's final map is compared exactly with a run of
the same frames that was never interrupted (the replicas run the same seeded untrained
network on one torch thread).
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from fapc.client import Client, ReconnectPolicy
from fapc.data.synthetic import SyntheticScan
from fapc.server.snapshot_redis import RedisStore
from fapc.server.snapshots import decode_snapshot

FRAMES = 14
POINTS = 256
FPS = 10.0  # paced, so a signal sent at one result lands while later frames are in flight
EVERY = 4  # snapshots after frames 3, 7, 11
COMMON = ["--host", "127.0.0.1", "--weights", "untrained", "--metrics-port", "-1",
          "--grace", "5", "--workers", "1", "--torch-threads", "1", "--log-level", "INFO"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Replica:
    """One ``fapc-server`` process; its JSON log goes to a file (a pipe could fill up)."""

    def __init__(self, name: str, store: list[str], folder: Path):
        self.name, self.port = name, _free_port()
        self.log_path = folder / f"{name}.log"
        with open(self.log_path, "w") as log:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "fapc.server", "--port", str(self.port), *COMMON,
                 "--set", f"snapshots.every_frames={EVERY}", *store],
                stdout=subprocess.DEVNULL, stderr=log)

    def wait_serving(self, timeout: float = 120.0) -> None:
        """Poll health (a bound on a hang, not a timing assertion)."""
        deadline = time.monotonic() + timeout
        with grpc.insecure_channel(f"127.0.0.1:{self.port}") as channel:
            stub = health_pb2_grpc.HealthStub(channel)
            while time.monotonic() < deadline and self.proc.poll() is None:
                with contextlib.suppress(grpc.RpcError):
                    if stub.Check(health_pb2.HealthCheckRequest(), timeout=1).status == \
                            health_pb2.HealthCheckResponse.SERVING:
                        return
                time.sleep(0.2)
        raise AssertionError(f"replica {self.name} did not serve:\n{self.log()[-2000:]}")

    def log(self) -> str:
        return self.log_path.read_text()

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(30)


@contextlib.contextmanager
def fleet(names: list[str], store: list[str], folder: Path):
    """Replicas started together (their model loads overlap), killed at the end."""
    replicas = {n: Replica(n, store, folder) for n in names}
    try:
        for r in replicas.values():
            r.wait_serving()
        yield replicas
    finally:
        for r in replicas.values():
            r.kill()


@pytest.fixture(scope="module")
def dir_fleet(tmp_path_factory):
    folder = tmp_path_factory.mktemp("replicas")
    store = ["--set", "snapshots.store=dir", "--set", f"snapshots.path={folder / 'store'}"]
    with fleet(["b", "kill_held", "kill_small"], store, folder) as replicas:
        yield replicas


@pytest.fixture(scope="module")
def frames():
    return list(SyntheticScan(6, num_frames=FRAMES, width=80, height=60))


def target(*replicas: Replica) -> str:
    return "ipv4:" + ",".join(f"127.0.0.1:{r.port}" for r in replicas)


def reference_map(replica: Replica, frames):
    """The map of an uninterrupted run of ``frames`` on ``replica``."""
    with Client(target(replica)) as c:
        replay = c.replay(frames, points_per_frame=POINTS, reconnect=None)
        assert [r.status for r in replay] == ["processed"] * len(frames)
        out = c.get_map(replay.session_id)
        c.close_session(replay.session_id)
        return out


def interrupted_run(first: Replica, second: Replica, frames, at: int, sig: int,
                    window: int = 64):
    """Replay through both replicas; ``sig`` to ``first`` when result ``at`` arrives.
    Returns (indices yielded, recovery, map, session info)."""
    with Client(target(first, second)) as c:
        replay = c.replay(frames, fps=FPS, points_per_frame=POINTS,
                          reconnect=ReconnectPolicy(window_frames=window, backoff_s=0.1))
        seen = []
        for r in replay:
            seen.append(r.frame_index)
            if r.frame_index == at:
                first.proc.send_signal(sig)  # at once: frames after `at` are still to come
        first.proc.wait(60)
        created = f'"msg": "session created", "session": "{replay.session_id}"'
        assert created in first.log()  # the scan started on `first`
        return seen, replay.recovery, c.get_map(replay.session_id), \
            c.get_session(replay.session_id)


def assert_same_map(a, b) -> None:
    assert len(a) == len(b) > 0
    for name in ("xyz", "color", "labels", "confidence", "observations"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_sigkill_resumes_from_the_last_snapshot_and_resends_held_frames(dir_fleet, frames):
    a, b = dir_fleet["kill_held"], dir_fleet["b"]
    seen, recovery, got, info = interrupted_run(a, b, frames, at=9, sig=signal.SIGKILL)
    assert a.proc.returncode == -signal.SIGKILL
    assert seen == list(range(FRAMES))
    assert recovery.resumed_at == (7,)  # the snapshot after frame 7; 8, 9 were re-sent
    assert recovery.frames_lost == 0 and recovery.frames_resent >= 2
    assert info.frames_processed == FRAMES
    assert_same_map(got, reference_map(b, frames))


def test_sigkill_reports_the_acknowledged_frames_it_no_longer_holds(dir_fleet, frames):
    """A one-frame window: frames acknowledged after the last snapshot are gone with the
    server; the client counts them, and the map is that of a scan without them."""
    a, b = dir_fleet["kill_small"], dir_fleet["b"]
    seen, recovery, got, info = interrupted_run(a, b, frames, at=9, sig=signal.SIGKILL,
                                                window=1)
    assert seen == list(range(FRAMES))
    assert recovery.resumed_at == (7,)
    lost = set(recovery.lost_indices)
    assert 8 in lost and lost <= {8, 9} and recovery.frames_lost == len(lost)
    assert info.frames_processed == FRAMES - len(lost)
    kept = [f for f in frames if f.index not in lost]
    assert_same_map(got, reference_map(b, kept))


def test_sigterm_mid_scan_continues_on_another_replica_with_the_same_map(
        redis_url, frames, tmp_path):
    """Replicas sharing a Redis store: the drained replica snapshots after the frame it
    was working on, the client resumes on the other and re-sends what was not answered."""
    prefix = f"fapc:test-resume:{os.getpid()}:"
    store = ["--set", "snapshots.store=redis", "--set", f"snapshots.redis_url={redis_url}",
             "--set", f"snapshots.redis_prefix={prefix}"]
    with fleet(["a", "b"], store, tmp_path) as replicas:
        a, b = replicas["a"], replicas["b"]
        seen, recovery, got, info = interrupted_run(a, b, frames, at=4, sig=signal.SIGTERM)
        assert a.proc.returncode == 0, a.log()[-2000:]
        assert seen == list(range(FRAMES))
        assert recovery.reconnects == 1 and recovery.frames_lost == 0
        assert recovery.resumed_at[0] >= 4  # drained after the frame in progress
        assert info.frames_processed == FRAMES and info.last_frame_index == FRAMES - 1
        assert '"msg": "session resumed"' in b.log()
        assert_same_map(got, reference_map(b, frames))
        # created on a (epoch 1), resumed on b (2): b's snapshots carry b's claim
        snaps = RedisStore(redis_url, prefix=prefix)
        assert snaps.current(info.id) == 2
        assert decode_snapshot(snaps.get(info.id), "t").epoch == 2
