"""Drive the fapc-server image for real: health, a session, a drained stop, a resume.

Two containers of the image share a snapshot folder mounted as a volume. A client (the
library, reconnecting) streams a synthetic scan to the first; mid-scan the first gets
``docker stop`` (SIGTERM), drains (snapshot, streams end UNAVAILABLE with the resume
trailer) and the client resumes the session on the second from the volume. The drill
checks the first's logs, that no frame was lost, and that the resumed map equals an
uninterrupted run of the same frames on the second.

    python docker/smoke.py [--image fapc-server:cpu] [--frames 24] [--network bridge|host]

With ``--proxy HOST:PORT`` (compose.yaml up) it instead streams sessions through the proxy,
stops the replica holding the first mid-scan and checks that its sessions resumed on the
others with every frame:

    python docker/smoke.py --proxy localhost:50051 --frames 16 --fps 3 --stop-after 4

tests/test_docker_build.py runs :func:`drill` (opt-in: ``FAPC_TEST_DOCKER=1``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import NamedTuple

import numpy as np

from fapc.client import Client, ReconnectPolicy
from fapc.data.synthetic import SyntheticScan

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_IMAGE = "fapc-server:cpu"
SERVER_ENV = {  # one worker, one torch thread: the drill runs beside other work
    "FAPC_WORKERS_WORKERS": "1",
    "FAPC_WORKERS_TORCH_THREADS": "1",
    "FAPC_GRACE_S": "20",
    "FAPC_SNAPSHOTS_STORE": "dir",
    "FAPC_SNAPSHOTS_PATH": "/snapshots",
}


class Replica(NamedTuple):
    name: str  # container name
    port: int  # gRPC port on the host's loopback


class DrainEvidence(NamedTuple):
    """What the stopped container's JSON logs say about its drain of one session."""

    signal: bool  # "signal received: draining"
    snapshot_why: str  # "why" of the session's last "snapshot written" ("" = none)
    stream_status: str  # code of the StreamFrames call that ended during the drain
    stream_detail: str
    stopped: bool  # "server stopped"


class DrillReport(NamedTuple):
    healthy_s: float  # docker run -> HEALTHCHECK healthy, first container
    session: str
    frames: int  # frames of the scan
    indices: tuple[int, ...]  # result indices the caller got, in order
    reconnects: int
    frames_resent: int
    frames_lost: int
    stop_s: float  # docker stop of the first container, wall time
    exit_code: int  # the first container's exit status
    drain: DrainEvidence
    snapshot_files: tuple[str, ...]  # files in the mounted snapshot folder after the drain
    resumed_on_second: bool  # "session resumed" for the session in the second's logs
    map_points: int  # GetMap of the resumed session
    reference_points: int  # GetMap of an uninterrupted session of the same frames
    maps_equal: bool  # same xyz, colours, labels and observation counts


def docker(*args: str, timeout: float = 120) -> str:
    """``docker args...`` -> stdout; ``RuntimeError`` with stderr when it fails."""
    done = subprocess.run(["docker", *args], capture_output=True, text=True, timeout=timeout)
    if done.returncode != 0:
        raise RuntimeError(f"docker {' '.join(args)}: {done.stderr.strip()}")
    return done.stdout.strip()


def daemon_answers() -> bool:
    try:
        docker("info", "--format", "{{.ServerVersion}}", timeout=20)
    except (OSError, RuntimeError, subprocess.TimeoutExpired):
        return False
    return True


def ensure_image(image: str, offline: bool) -> None:
    """Reuse ``image`` or build it (docker/build_offline.sh when ``offline``)."""
    try:
        docker("image", "inspect", image)
        return
    except RuntimeError:
        pass
    if offline:
        cmd = [str(ROOT / "docker" / "build_offline.sh"), "all"]
        env = {**os.environ, "SERVER_IMAGE": image}
    else:
        cmd = ["docker", "build", "-f", "docker/Dockerfile", "-t", image, "."]
        env = None
    subprocess.run(cmd, cwd=ROOT, env=env, check=True, timeout=3600)


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_replica(image: str, name: str, snapshots: Path, network: str = "bridge") -> Replica:
    """``docker run -d`` of the image on a free loopback port, ``snapshots`` at /snapshots."""
    if network not in ("bridge", "host"):
        raise ValueError(f"network must be 'bridge' or 'host', got {network!r}")
    port = free_port()
    env = dict(SERVER_ENV)
    if network == "host":  # the container's ports are the host's: pick them
        net = ["--network", "host"]
        env.update(FAPC_PORT=str(port), FAPC_METRICS_PORT="-1")
    else:
        net = ["-p", f"127.0.0.1:{port}:50051"]
    flags = [x for k, v in env.items() for x in ("-e", f"{k}={v}")]
    docker("run", "-d", "--name", name, *net, "-v", f"{snapshots}:/snapshots",
           "--stop-timeout", "30", *flags, image)
    return Replica(name, port)


def wait_healthy(name: str, timeout_s: float = 120) -> float:
    """Seconds until the container's HEALTHCHECK says healthy; ``RuntimeError`` otherwise."""
    start = time.monotonic()
    while time.monotonic() - start < timeout_s:
        state = json.loads(docker("inspect", "-f", "{{json .State}}", name))
        health = (state.get("Health") or {}).get("Status", "")
        if health == "healthy":
            return time.monotonic() - start
        if not state["Running"] or health == "unhealthy":
            raise RuntimeError(f"{name}: {health or state['Status']}; logs:\n"
                               + docker_logs(name)[-2000:])
        time.sleep(1.0)
    raise RuntimeError(f"{name}: not healthy after {timeout_s} s")


def docker_logs(name: str) -> str:
    done = subprocess.run(["docker", "logs", name], capture_output=True, text=True, timeout=60)
    return done.stdout + done.stderr


def log_records(name: str) -> list[dict]:
    """The container's JSON log lines (``--log-format json``), other lines skipped."""
    records = []
    for line in docker_logs(name).splitlines():
        if line.startswith("{"):
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return records


def drain_evidence(records: list[dict], session: str) -> DrainEvidence:
    msgs = [r.get("msg", "") for r in records]
    snaps = [r for r in records if r.get("msg") == "snapshot written"
             and r.get("session") == session]
    failed = [r for r in records if r.get("msg") == "call failed"
              and r.get("method") == "StreamFrames"]
    return DrainEvidence(
        signal="signal received: draining" in msgs,
        snapshot_why=snaps[-1].get("why", "") if snaps else "",
        stream_status=failed[-1].get("code", "") if failed else "",
        stream_detail=failed[-1].get("detail", "") if failed else "",
        stopped="server stopped" in msgs,
    )


def stop(name: str) -> tuple[float, int]:
    """``docker stop`` (SIGTERM, the image's STOPSIGNAL) -> (seconds, exit code)."""
    start = time.monotonic()
    docker("stop", "-t", "30", name, timeout=60)
    elapsed = time.monotonic() - start
    return elapsed, int(docker("inspect", "-f", "{{.State.ExitCode}}", name))


class _Stopper:
    """Stops a container from a thread once the stream has had ``after`` results."""

    def __init__(self, name: str, after: int):
        self.name, self.after = name, after
        self.thread: threading.Thread | None = None
        self.result: tuple[float, int] | None = None

    def seen(self, count: int) -> None:
        if count == self.after and self.thread is None:
            self.thread = threading.Thread(target=self._run, daemon=True)
            self.thread.start()

    def _run(self) -> None:
        self.result = stop(self.name)

    def join(self) -> tuple[float, int]:
        if self.thread is None:
            raise RuntimeError("the stream ended before the stop was due")
        self.thread.join(90)
        if self.result is None:
            raise RuntimeError(f"docker stop {self.name} did not finish")
        return self.result


def _maps_equal(a, b) -> bool:
    return (len(a) == len(b) and np.array_equal(a.xyz, b.xyz)
            and np.array_equal(a.color, b.color) and np.array_equal(a.labels, b.labels)
            and np.array_equal(a.observations, b.observations))


def drill(image: str = DEFAULT_IMAGE, frames: int = 24, stop_after: int = 8,
          fps: float = 4.0, network: str = "bridge", keep: bool = False) -> DrillReport:
    """The whole drill (module docstring); containers removed at the end unless ``keep``."""
    if not 0 < stop_after < frames:
        raise ValueError(f"stop_after must be in (0, frames={frames}), got {stop_after}")
    tag = uuid.uuid4().hex[:8]
    names = (f"fapc-smoke-a-{tag}", f"fapc-smoke-b-{tag}")
    scan = list(SyntheticScan(seed=3, num_frames=frames))
    with tempfile.TemporaryDirectory(prefix="fapc-smoke-") as tmp:
        snapshots = Path(tmp)
        snapshots.chmod(0o777)  # the image runs as uid 10001
        try:
            first = start_replica(image, names[0], snapshots, network)
            second = start_replica(image, names[1], snapshots, network)
            healthy_s = wait_healthy(first.name)
            wait_healthy(second.name)
            return _drive(first, second, scan, stop_after, fps, healthy_s, snapshots)
        finally:
            if not keep:
                for name in names:
                    subprocess.run(["docker", "rm", "-f", name], capture_output=True,
                                   timeout=60)


def _drive(first: Replica, second: Replica, scan: list, stop_after: int, fps: float,
           healthy_s: float, snapshots: Path) -> DrillReport:
    stopper = _Stopper(first.name, stop_after)
    target = f"ipv4:127.0.0.1:{first.port},127.0.0.1:{second.port}"
    policy = ReconnectPolicy(attempts=12, backoff_s=0.2, max_backoff_s=2.0)
    with Client(target, timeout=60) as client:
        replay = client.replay(scan, fps=fps, reconnect=policy)
        indices = []
        for result in replay:
            indices.append(result.frame_index)
            stopper.seen(len(indices))
        stop_s, exit_code = stopper.join()
        recovery = replay.recovery
        resumed = client.get_map(replay.session_id)
    with Client(f"127.0.0.1:{second.port}", timeout=60) as client:
        reference = client.replay(scan, reconnect=None)
        for _ in reference:
            pass
        uninterrupted = client.get_map(reference.session_id)
    sid = replay.session_id
    second_logs = log_records(second.name)
    return DrillReport(
        healthy_s=healthy_s, session=sid, frames=len(scan), indices=tuple(indices),
        reconnects=recovery.reconnects, frames_resent=recovery.frames_resent,
        frames_lost=recovery.frames_lost, stop_s=stop_s, exit_code=exit_code,
        drain=drain_evidence(log_records(first.name), sid),
        snapshot_files=tuple(sorted(p.name for p in snapshots.iterdir())),
        resumed_on_second=any(r.get("msg") == "session resumed" and r.get("session") == sid
                              for r in second_logs),
        map_points=len(resumed), reference_points=len(uninterrupted),
        maps_equal=_maps_equal(resumed, uninterrupted),
    )


class ProxyReport(NamedTuple):
    placement: dict[str, str]  # session -> replica (container) that created it
    stopped: str  # the replica stopped mid-scan (the first session's)
    moved: dict[str, str]  # its sessions -> the replica that resumed them
    indices_complete: bool  # every session got every frame's result once, in order
    reconnects: int  # over all sessions
    frames_lost: int  # over all sessions
    exit_code: int  # the stopped replica's


def _replicas_logging(replicas: list[str], msg: str) -> dict[str, str]:
    """session -> the replica whose logs have ``msg`` for it (the last one listed wins)."""
    found = {}
    for name in replicas:
        for r in log_records(name):
            if r.get("msg") == msg and "session" in r:
                found[r["session"]] = name
    return found


def _session_worker(target: str, scan: list, fps: float, out: dict, key: int) -> None:
    policy = ReconnectPolicy(attempts=12, backoff_s=0.2, max_backoff_s=2.0)
    with Client(target, timeout=60) as client:
        replay = client.replay(scan, fps=fps, reconnect=policy)
        out[key] = {"session": replay.session_id, "indices": []}
        for result in replay:
            out[key]["indices"].append(result.frame_index)
        out[key]["recovery"] = replay.recovery


def proxy_drill(target: str, replicas: list[str], sessions: int = 3, frames: int = 16,
                fps: float = 3.0, stop_after: int = 4) -> ProxyReport:
    """Sessions through the proxy at ``target``; the replica of the first is stopped after
    its ``stop_after``-th result; all sessions must finish with every frame."""
    scan = list(SyntheticScan(seed=4, num_frames=frames))
    out: dict[int, dict] = {}
    threads = [threading.Thread(target=_session_worker, args=(target, scan, fps, out, k),
                                daemon=True) for k in range(sessions)]
    for t in threads:
        t.start()
    deadline = time.monotonic() + 120
    while len(out.get(0, {}).get("indices", ())) < stop_after:
        if time.monotonic() > deadline or not threads[0].is_alive():
            raise RuntimeError(f"the first session did not reach {stop_after} results")
        time.sleep(0.1)
    placement = _replicas_logging(replicas, "session created")
    victim = placement[out[0]["session"]]
    _, exit_code = stop(victim)
    for t in threads:
        t.join(300)
    if len(out) != sessions or any("recovery" not in v for v in out.values()):
        raise RuntimeError(f"a session did not finish: {out}")
    resumed = _replicas_logging([r for r in replicas if r != victim], "session resumed")
    ours = {v["session"] for v in out.values()}
    return ProxyReport(
        placement={sid: placement.get(sid, "") for sid in ours},
        stopped=victim,
        moved={sid: resumed.get(sid, "") for sid in ours if placement.get(sid) == victim},
        indices_complete=all(v["indices"] == list(range(frames)) for v in out.values()),
        reconnects=sum(v["recovery"].reconnects for v in out.values()),
        frames_lost=sum(v["recovery"].frames_lost for v in out.values()),
        exit_code=exit_code,
    )


def _print(report: NamedTuple) -> None:
    for key, value in report._asdict().items():
        print(f"{key:18} {value}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--image", default=DEFAULT_IMAGE)
    parser.add_argument("--frames", type=int, default=24)
    parser.add_argument("--stop-after", type=int, default=8,
                        help="docker stop the first container after this many results")
    parser.add_argument("--fps", type=float, default=4.0)
    parser.add_argument("--network", choices=["bridge", "host"], default="bridge")
    parser.add_argument("--keep", action="store_true", help="leave the containers")
    parser.add_argument("--proxy", metavar="HOST:PORT",
                        help="instead: sessions through this proxy (compose.yaml running)")
    parser.add_argument("--replicas", default="fapc_fapc-1_1,fapc_fapc-2_1,fapc_fapc-3_1",
                        help="--proxy: the replicas' container names")
    parser.add_argument("--sessions", type=int, default=3, help="--proxy: sessions")
    args = parser.parse_args(argv)
    if args.proxy:
        proxied = proxy_drill(args.proxy, args.replicas.split(","), args.sessions,
                              args.frames, args.fps, args.stop_after)
        _print(proxied)
        ok = (proxied.indices_complete and proxied.frames_lost == 0 and proxied.exit_code == 0
              and all(proxied.moved.values()) and bool(proxied.moved))
        print("proxy drill", "passed" if ok else "FAILED")
        return 0 if ok else 1
    report = drill(args.image, args.frames, args.stop_after, args.fps, args.network, args.keep)
    _print(report)
    ok = (report.indices == tuple(range(report.frames)) and report.frames_lost == 0
          and report.reconnects >= 1 and report.exit_code == 0 and report.drain.signal
          and report.drain.snapshot_why == "drain" and report.resumed_on_second
          and report.maps_equal)
    print("drill", "passed" if ok else "FAILED")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
