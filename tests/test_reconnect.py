"""The reconnecting clients against real in-process servers: the async client moved
between two servers sharing a store by a drain, the sync stream's give-up path, and
results lost with a cut connection (a TCP proxy in front of the server)."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest
import torch
from _proxy import Proxy
from _servers import ThreadServer, make_config, snap_config

from fapc.client import AsyncClient, Client, ReconnectPolicy, ServerUnavailable
from fapc.data import DatasetError
from fapc.data.synthetic import SyntheticScan
from fapc.server import create_server


@pytest.fixture(scope="module")
def scan():
    return SyntheticScan(4, num_frames=8, width=80, height=60)


@pytest.fixture(scope="module")
def frames(scan):
    return list(scan)


async def test_async_client_resumes_on_the_other_server_after_a_drain(model, scan, frames,
                                                                      tmp_path):
    """Two servers on one store behind one two-address target: draining the first mid-scan
    moves the session to the second without the caller doing anything; same map as an
    uninterrupted run."""
    config = snap_config(tmp_path, every_frames=0)
    threads = torch.get_num_threads()
    # one torch thread throughout: a stopping server restores the thread count it found,
    # and a step on another thread count may round float16 confidences differently
    torch.set_num_threads(1)
    a, port_a = await create_server(config, model=model, model_name="untrained")
    b, port_b = await create_server(config, model=model, model_name="untrained")
    stopping = None
    try:
        async with AsyncClient(f"ipv4:127.0.0.1:{port_a},127.0.0.1:{port_b}") as c:
            session, results = await c.replay(frames, fps=20, points_per_frame=256,
                                              reconnect=ReconnectPolicy(backoff_s=0.05))
            assert a.servicer.sessions.get(session.id)  # created on the first address
            seen = []
            async for r in results:
                seen.append(r.frame_index)
                if r.frame_index == 2:
                    stopping = asyncio.create_task(a.stop(5.0))
            await stopping
            info, got = await c.get_session(session), await c.get_map(session)
        assert seen == list(range(len(frames)))
        assert results.recovery.reconnects == 1 and results.recovery.frames_lost == 0
        assert results.recovery.resumed_at[0] >= 2
        assert info.frames_processed == len(frames)
        async with AsyncClient(f"127.0.0.1:{port_b}") as ref:
            other, plain = await ref.replay(frames, points_per_frame=256, reconnect=None)
            assert len([r async for r in plain]) == len(frames)
            want = await ref.get_map(other)
        for name in ("xyz", "color", "labels", "confidence", "observations"):
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name))
    finally:
        await b.stop(0)
        if stopping is None:
            await a.stop(0)
        torch.set_num_threads(threads)


def test_sync_stream_gives_up_after_its_attempts_when_nothing_can_resume(model, scan, frames):
    """A drained server and no other replica: the stream tries ResumeSession
    ``attempts`` times, then raises ServerUnavailable (reconnect=None raises at once)."""
    server = ThreadServer(model, make_config())
    with Client(f"127.0.0.1:{server.port}") as c:
        session = c.create_session(scan.intrinsics, points_per_frame=256)
        policy = ReconnectPolicy(attempts=2, backoff_s=0.05, max_backoff_s=0.1)
        results = c.stream(session, frames, fps=10, reconnect=policy)
        assert next(results).frame_index == 0
        server.stop()
        with pytest.raises(ServerUnavailable, match="not resumed after 2 tries"):
            list(results)
        assert results.recovery.reconnects == 0
    with pytest.raises(ValueError, match="window_frames"):
        ReconnectPolicy(window_frames=0)
    with pytest.raises(ValueError, match="backoff_s must be a finite number >= 0, got nan"):
        ReconnectPolicy(backoff_s=float("nan"))  # passed both comparisons, then slept nan s


# ---------------------------------------------------------------- results lost on the way

def _wait_for(what, ok, timeout: float = 60.0):
    """Poll ``what()`` until ``ok`` of it (a bound on a hang, not a timing assertion)."""
    deadline = time.monotonic() + timeout
    while not ok(value := what()):
        assert time.monotonic() < deadline, f"still {value}"
        time.sleep(0.02)
    return value


def _lose_answers_then_cut(proxy: Proxy, direct: Client, sid: str, after: int) -> None:
    """Throw away what the server sends until it has fused a frame after ``after``, then
    cut the connection; the client reconnects once the server's stream has ended."""
    proxy.drop_downstream()
    _wait_for(lambda: direct.get_session(sid), lambda i: i.last_frame_index > after)
    proxy.cut()
    _wait_for(lambda: direct.get_session(sid), lambda i: not i.streaming)
    proxy.admit()


def _check_unanswered(seen: list[int], recovery, info, frames: int, after: int) -> None:
    """Frames the resumed state has but whose results never came are counted, and every
    frame is either yielded or counted."""
    (resumed_at,) = recovery.resumed_at
    assert resumed_at > after  # the server fused frames whose answers were thrown away
    unanswered = tuple(range(after + 1, resumed_at + 1))
    assert recovery.unanswered_indices == unanswered
    assert recovery.frames_unanswered == len(unanswered)
    assert seen == [i for i in range(frames) if i not in unanswered]
    assert recovery.frames_lost == 0 and info.frames_processed == frames  # each fused once


@pytest.fixture
def proxied(model):
    server = ThreadServer(model, make_config())
    proxy = Proxy(server.port)
    with Client(f"127.0.0.1:{server.port}") as direct:
        yield proxy, direct
    proxy.close()
    server.stop()


def test_sync_stream_counts_frames_fused_but_never_answered(proxied, scan, frames, caplog):
    proxy, direct = proxied
    with Client(proxy.target) as c:
        session = c.create_session(scan.intrinsics, points_per_frame=256)
        results = c.stream(session, frames, fps=10, reconnect=ReconnectPolicy(backoff_s=0.05))
        seen = []
        for r in results:
            seen.append(r.frame_index)
            if r.frame_index == 2:
                _lose_answers_then_cut(proxy, direct, session.id, after=2)
    _check_unanswered(seen, results.recovery, direct.get_session(session), len(frames), 2)
    assert "never answered" in caplog.text


async def test_async_stream_counts_frames_fused_but_never_answered(proxied, scan, frames):
    proxy, direct = proxied
    async with AsyncClient(proxy.target) as c:
        session = await c.create_session(scan.intrinsics, points_per_frame=256)
        results = c.stream(session, frames, fps=10, reconnect=ReconnectPolicy(backoff_s=0.05))
        seen = []
        async for r in results:
            seen.append(r.frame_index)
            if r.frame_index == 2:
                await asyncio.to_thread(_lose_answers_then_cut, proxy, direct, session.id, 2)
    _check_unanswered(seen, results.recovery, direct.get_session(session), len(frames), 2)


def test_sync_stream_raises_the_sources_error_even_when_the_connection_then_drops(
        proxied, scan, frames):
    """The frame source fails while the connection is being lost: the stream resumes the
    session and still raises the source's error after the frames before (it does not end
    as if the source had simply run out, nor ask the failed source for more frames)."""
    proxy, direct = proxied

    def source(sid: str):
        yield from frames[:3]
        _wait_for(lambda: direct.get_session(sid), lambda i: i.last_frame_index == 2)
        proxy.cut()  # the call ends UNAVAILABLE, the client resumes once admitted
        _wait_for(lambda: direct.get_session(sid), lambda i: not i.streaming)
        proxy.admit()
        raise DatasetError("depth file is missing", path="depth/3.png", frame=3)

    with Client(proxy.target) as c:
        session = c.create_session(scan.intrinsics, points_per_frame=256)
        results = c.stream(session, source(session.id), reconnect=ReconnectPolicy(backoff_s=0.05))
        seen = []
        with pytest.raises(DatasetError, match=r"depth/3\.png"):
            for r in results:
                seen.append(r.frame_index)
    assert seen == [i for i in range(3) if i not in results.recovery.unanswered_indices]
    assert results.recovery.reconnects == 1
    assert direct.get_session(session).frames_processed == 3


async def test_async_stream_sends_every_frame_of_a_live_source_after_a_reconnect(proxied, scan,
                                                                                 frames):
    """A live source (the next frame comes when the camera gives it) waited on when the
    connection drops: the first frame it gives after the resume goes out on the new call,
    not to the ended call's sender (which would drop it: neither fused nor counted)."""
    proxy, direct = proxied
    camera: asyncio.Queue[None] = asyncio.Queue()  # one item = the camera gives a frame

    async def live():
        for frame in frames:
            await camera.get()
            yield frame

    async def frames_after_the_resume(results):
        while results.recovery.reconnects == 0:
            await asyncio.sleep(0.01)
        await asyncio.sleep(0.3)  # the new call is waiting for the camera
        for _ in frames[3:]:
            camera.put_nowait(None)

    for _ in frames[:3]:
        camera.put_nowait(None)
    async with AsyncClient(proxy.target) as c:
        session = await c.create_session(scan.intrinsics, points_per_frame=256)
        results = c.stream(session, live(), reconnect=ReconnectPolicy(backoff_s=0.05))
        feeder = asyncio.create_task(frames_after_the_resume(results))
        seen = []
        async for r in results:
            seen.append(r.frame_index)
            if r.frame_index == 2:  # the sender now waits for the camera
                await asyncio.to_thread(_cut_until_detached, proxy, direct, session.id)
        await feeder
    assert results.recovery.reconnects == 1 and results.recovery.unanswered_indices == ()
    assert seen == list(range(len(frames)))
    assert direct.get_session(session).frames_processed == len(frames)


def _cut_until_detached(proxy: Proxy, direct: Client, sid: str) -> None:
    proxy.cut()
    _wait_for(lambda: direct.get_session(sid), lambda i: not i.streaming)
    proxy.admit()
