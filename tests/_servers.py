"""In-process servers for the service tests: a real grpc.aio server on a free port, the
generated stub, and the calls the tests make through it."""

from __future__ import annotations

import asyncio
import contextlib
import fcntl
import os
import threading
from dataclasses import replace

import grpc
import numpy as np

from fapc.client import frame_request, session_config
from fapc.server import LimitsConfig, MetricsConfig, ServerConfig, WorkersConfig, create_server
from fapc.server.config import SnapshotConfig
from fapc.v1 import service_pb2 as pb
from fapc.v1 import service_pb2_grpc as pb_grpc

HEADER = "x-fapc-session"
POINTS = 256


def make_config(**limits) -> ServerConfig:
    return ServerConfig(
        host="127.0.0.1", port=0, grace_s=1.0, metrics=MetricsConfig(port=-1),
        workers=WorkersConfig(workers=2, torch_threads=1), limits=LimitsConfig(**limits),
    )


class Served:
    def __init__(self, server, port):
        self.server, self.port = server, port
        self.channel = grpc.aio.insecure_channel(f"127.0.0.1:{port}")
        self.stub = pb_grpc.SegmentationServiceStub(self.channel)


@contextlib.asynccontextmanager
async def serving(model, config: ServerConfig | None = None):
    server, port = await create_server(config or make_config(), model=model,
                                       model_name="untrained")
    served = Served(server, port)
    try:
        yield served
    finally:
        await served.channel.close()
        await server.stop(0)


async def new_session(stub, scan, **kw) -> str:
    kw.setdefault("points_per_frame", POINTS)
    return (await stub.CreateSession(session_config(scan.intrinsics, **kw))).session_id


def request(frame, sid="", **kw) -> pb.FrameRequest:
    return frame_request(frame, session_id=sid, **kw)


async def stream(stub, sid, requests):
    """(results, error or None) of one StreamFrames call."""
    call = stub.StreamFrames(iter(list(requests)), metadata=((HEADER, sid),))
    results = []
    try:
        async for r in call:
            results.append(r)
    except grpc.aio.AioRpcError as e:
        return results, e
    return results, None


async def get_map(stub, sid, per_chunk=0) -> dict[str, np.ndarray]:
    chunks = [c async for c in stub.GetMap(pb.GetMapRequest(session_id=sid,
                                                            max_points_per_chunk=per_chunk))]
    out = {}
    for name, dtype in (("xyz", "<f4"), ("color", "u1"), ("labels", "u1"),
                        ("confidence", "<f4"), ("observations", "<i4"),
                        ("frames_observed", "<i4"), ("point_ids", "<i8")):
        parts = [np.frombuffer(getattr(c, name).data, dtype) for c in chunks]
        out[name] = np.concatenate(parts) if parts else np.zeros(0, dtype)
    out["chunks"] = np.array([c.num_points for c in chunks])
    return out


def snap_config(tmp_path, **kw):
    snaps = SnapshotConfig(store="dir", path=str(tmp_path / "snaps"), **kw)
    return replace(make_config(), snapshots=snaps)


class ThreadServer:
    """A server on its own event loop in a daemon thread, for the sync client."""

    def __init__(self, model, config: ServerConfig):
        self.loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(model, config), daemon=True)
        self._thread.start()
        assert self._ready.wait(60), "server did not start"

    def _run(self, model, config):
        asyncio.set_event_loop(self.loop)
        self.server, self.port = self.loop.run_until_complete(
            create_server(config, model=model, model_name="untrained"))
        self._ready.set()
        self.loop.run_forever()

    def stop(self):
        asyncio.run_coroutine_threadsafe(self.server.stop(0), self.loop).result(30)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(30)


@contextlib.asynccontextmanager
async def actor_held(session):
    """The session's actor kept at work between two frames, as a long frame step keeps it
    (a job of its own mailbox that waits): frames pile up in its mailbox meanwhile."""
    gate = asyncio.Event()
    held = asyncio.ensure_future(session.ask(gate.wait))
    while not session.busy:
        await asyncio.sleep(0.01)
    try:
        yield
    finally:
        gate.set()
        await held


class WorkersHeld:
    """Every worker thread of a server's pool busy (as with other sessions' long steps),
    until :meth:`release`: a frame's step waits in the pool for one."""

    def __init__(self, servicer):
        self._release = threading.Event()
        started = threading.Semaphore(0)

        def hold():
            started.release()
            self._release.wait()
        self._held = [servicer.pool.submit(hold) for _ in range(servicer.workers)]
        for _ in self._held:
            started.acquire()

    def release(self):
        self._release.set()
        for future in self._held:
            future.result()


@contextlib.contextmanager
def store_lock_held(folder, sid):
    """The folder store's lock of ``sid`` held, as another replica's claim or write holds
    it (a real ``flock`` on the store's own lock file)."""
    fd = os.open(folder / f"{sid}.lock", os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)
