"""Soak: N sessions streaming at a target FPS for minutes against a real server process.

    python benchmarks/bench_soak.py                      # 8 sessions x 1 FPS, 2 minutes
    python benchmarks/bench_soak.py --duration 30 --fps 2 --json soak.json

A ``fapc-server`` subprocess on a free port (the shipped weights when present, else the
untrained light network); every session replays its own copy of one synthetic scan
(320x240, JPEG colour, 16-bit PNG depth) paced at ``--fps`` through the asyncio client.
Every ``--window`` seconds: frames answered, errors, end-to-end latency p50/p99 (frames
whose result arrived in the window), the server's RSS (``/proc/<pid>/status``), the
maps' size (points and the sessions' own ``memory_bytes``) and RSS minus the maps —
which must stay flat: anything else growing is a leak. Sessions are closed only after
every one has streamed its scan, so the last window still holds all maps.

Baseline, measured first in the same run (it also warms the server up): one session
alone at the same FPS; each window's p99 is printed as a ratio to its p99.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fapc.client import AsyncClient, FapcError
from fapc.data.synthetic import SyntheticScan
from fapc.server.embedded import shipped_weights_present


@dataclass
class Window:
    """One window of the soak."""

    start_s: float
    frames: int = 0
    errors: Counter = field(default_factory=Counter)
    latencies_ms: list[float] = field(default_factory=list)
    rss_mb: float = 0.0
    map_points: int = 0
    map_mb: float = 0.0

    def row(self) -> dict:
        lat = np.asarray(self.latencies_ms) if self.latencies_ms else np.zeros(1)
        return {"t_s": self.start_s, "frames": self.frames, "errors": sum(self.errors.values()),
                "p50_ms": float(np.percentile(lat, 50)), "p99_ms": float(np.percentile(lat, 99)),
                "rss_mb": self.rss_mb, "map_points": self.map_points, "map_mb": self.map_mb,
                "rss_minus_maps_mb": self.rss_mb - self.map_mb}


def start_server(folder: Path, workers: int) -> tuple[subprocess.Popen, int]:
    """``fapc-server`` on a free port; (process, port) once its "server ready" line shows."""
    log = folder / "server.log"
    weights = [] if shipped_weights_present() else ["--weights", "untrained"]
    cmd = [sys.executable, "-m", "fapc.server", "--host", "127.0.0.1", "--port", "0",
           "--metrics-port", "-1", "--workers", str(workers), "--log-level", "WARNING",
           *weights]
    with log.open("wb") as out:
        process = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=out)
    # WARNING level hides "server ready": find the port from /proc instead
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"server exited: {log.read_text()[-2000:]}")
        port = _listening_port(process.pid)
        if port:
            return process, port
        time.sleep(0.3)
    raise TimeoutError("server did not start")


def _listening_port(pid: int) -> int | None:
    """The TCP port ``pid`` listens on (Linux /proc), or None."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            parts = line.split()
            if parts[3] == "0A" and parts[9] in inodes:  # LISTEN
                return int(parts[1].rsplit(":", 1)[1], 16)
    return None


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return 0.0


class Soak:
    """The sessions, the windows, and the sampler."""

    def __init__(self, args: argparse.Namespace, target: str, pid: int):
        self.args = args
        self.target = target
        self.pid = pid
        self.windows: list[Window] = []
        self.t0 = 0.0

    def window(self) -> Window:
        index = int((time.perf_counter() - self.t0) // self.args.window)
        while len(self.windows) <= index:
            self.windows.append(Window(len(self.windows) * self.args.window))
        return self.windows[index]

    async def baseline(self, client: AsyncClient, frames: list) -> list[float]:
        """Latencies of one session alone at the same FPS (warms the server up too)."""
        session = await client.create_session(frames[0].intrinsics, name="soak-baseline")
        out = [r.latency_ms or 0.0 async for r in client.stream(session, frames,
                                                                fps=self.args.fps)]
        await client.close_session(session)
        return out[2:]  # the first frames compile kernels

    async def session(self, client: AsyncClient, frames: list, number: int):
        session = await client.create_session(frames[0].intrinsics, name=f"soak-{number}")
        await asyncio.sleep(number / (self.args.fps * self.args.sessions))  # stagger
        sent = 0
        while sent < len(frames):
            try:
                async for result in client.stream(session, frames[sent:], fps=self.args.fps):
                    window = self.window()
                    window.frames += 1
                    window.latencies_ms.append(result.latency_ms or 0.0)
                    sent += 1
            except FapcError as e:  # counted, then the stream is reopened after the frame
                self.window().errors[e.code.name if e.code else "ERROR"] += 1
                sent += 1
        return session

    async def sample_once(self, client: AsyncClient) -> None:
        infos = await client.list_sessions()
        window = self.window()
        window.rss_mb = rss_mb(self.pid)
        window.map_points = sum(i.map_points for i in infos)
        window.map_mb = sum(i.memory_bytes for i in infos) / 2**20

    async def sample(self, client: AsyncClient, stop: asyncio.Event) -> None:
        while not stop.is_set():
            await self.sample_once(client)
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), 1.0)

    async def run(self, frames: list) -> list[float]:
        """The soak; returns the baseline's latencies."""
        async with AsyncClient(self.target) as client:
            base = await self.baseline(client, frames[:max(20, int(20 * self.args.fps))])
            self.t0 = time.perf_counter()
            stop = asyncio.Event()
            sampler = asyncio.create_task(self.sample(client, stop))
            sessions = await asyncio.gather(*(self.session(client, list(frames), i)
                                              for i in range(self.args.sessions)))
            stop.set()
            await sampler
            await self.sample_once(client)  # every map still open
            for session in sessions:
                await client.close_session(session)
        return base


def report(windows: list[Window], base_ms: list[float], args: argparse.Namespace,
           info: dict) -> dict:
    rows = [w.row() for w in windows if w.rss_mb]  # windows the sampler saw
    base_p99 = float(np.percentile(base_ms, 99))
    print(f"soak: {args.sessions} sessions x {args.fps:g} FPS for {args.duration:g} s, "
          f"{info['machine']}, {info['weights']} weights")
    print(f"baseline: 1 session alone at {args.fps:g} FPS: p50 "
          f"{np.percentile(base_ms, 50):.1f} ms, p99 {base_p99:.1f} ms ({len(base_ms)} frames)")
    print(f"{'t (s)':>6} {'frames':>7} {'errors':>6} {'p50 ms':>8} {'p99 ms':>8} "
          f"{'p99/base':>8} {'RSS MB':>8} {'points':>9} {'maps MB':>8} {'RSS-maps':>8}")
    for r in rows:
        print(f"{r['t_s']:>6.0f} {r['frames']:>7} {r['errors']:>6} {r['p50_ms']:>8.1f} "
              f"{r['p99_ms']:>8.1f} {r['p99_ms'] / base_p99:>8.2f} "
              f"{r['rss_mb']:>8.1f} {r['map_points']:>9} {r['map_mb']:>8.1f} "
              f"{r['rss_minus_maps_mb']:>8.1f}")
    first, last = rows[0], rows[-1]
    summary = {
        "baseline_p99_ms": base_p99,
        "frames": sum(r["frames"] for r in rows), "errors": sum(r["errors"] for r in rows),
        "errors_by_code": dict(sum((w.errors for w in windows), Counter())),
        "rss_growth_mb": last["rss_mb"] - first["rss_mb"],
        "map_growth_mb": last["map_mb"] - first["map_mb"],
        "rss_minus_maps_growth_mb": last["rss_minus_maps_mb"] - first["rss_minus_maps_mb"],
        "p99_max_over_base": max(r["p99_ms"] for r in rows) / base_p99,
    }
    print(f"frames {summary['frames']}, errors {summary['errors']} "
          f"{summary['errors_by_code'] or ''}; first to last window: RSS "
          f"{summary['rss_growth_mb']:+.1f} MB, maps {summary['map_growth_mb']:+.1f} MB, "
          f"RSS-maps {summary['rss_minus_maps_growth_mb']:+.1f} MB; worst window p99 "
          f"{summary['p99_max_over_base']:.2f}x the baseline's")
    return {"config": vars(args), "machine": info, "windows": rows, "summary": summary}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--sessions", type=int, default=8)
    p.add_argument("--fps", type=float, default=1.0, help="target FPS of each session")
    p.add_argument("--duration", type=float, default=120.0, help="seconds of streaming")
    p.add_argument("--window", type=float, default=10.0, help="seconds per table row")
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--workers", type=int, default=0, help="server workers (0 = cores)")
    p.add_argument("--json", help="write the windows and summary here")
    args = p.parse_args()
    num_frames = math.ceil(args.duration * args.fps)
    frames = list(SyntheticScan(7, num_frames=num_frames, width=args.width,
                                height=args.height))
    info = {"machine": f"{platform.machine()}, {os.cpu_count()} cores, "
                       f"load {os.getloadavg()[0]:.1f} at start",
            "weights": "shipped" if shipped_weights_present() else "untrained"}
    with tempfile.TemporaryDirectory() as folder:
        process, port = start_server(Path(folder), args.workers)
        try:
            soak = Soak(args, f"127.0.0.1:{port}", process.pid)
            base_ms = asyncio.run(soak.run(frames))
        finally:
            process.terminate()
            process.wait(30)
    info["load_end"] = round(os.getloadavg()[0], 1)
    out = report(soak.windows, base_ms, args, info)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2, default=str))
    return 0 if out["summary"]["errors"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
