"""WatchSession through a real server: observers change nothing for the streaming client,
follow the map exactly when they keep up, are told what they missed when they do not, are
limited, and end NOT_FOUND at the close and UNAVAILABLE at the drain."""

from __future__ import annotations

import asyncio

import grpc
import numpy as np
import pytest
from _servers import HEADER, get_map, make_config, new_session, request, serving, stream

from fapc.data.synthetic import SyntheticScan
from fapc.server.errors import ServiceError
from fapc.server.watch import Observer
from fapc.v1 import service_pb2 as pb

W, H = 80, 60
FRAMES = 6


@pytest.fixture(scope="module")
def scan():
    return SyntheticScan(25, num_frames=FRAMES, width=W, height=H)


@pytest.fixture(scope="module")
def frames(scan):
    return list(scan)


def watch(stub, sid, **kw):
    return stub.WatchSession(pb.WatchRequest(session_id=sid, **kw))


async def attached(stub, sid, **kw):
    """A WatchSession call whose observer is attached: its map so far (one chunk) read."""
    call = watch(stub, sid, **kw)
    first = await call.read()
    assert first.WhichOneof("update") == "map"
    return call, first.map


def without_timings(results):
    out = []
    for r in results:
        r = pb.FrameResult.FromString(r.SerializeToString())
        r.ClearField("timings_ms")
        out.append(r.SerializeToString(deterministic=True))
    return out


async def read_frames(call, count):
    """The frame updates until ``count`` frames are accounted for (sent or missed)."""
    updates, seen = [], 0
    while seen < count:
        msg = await call.read()
        assert msg.WhichOneof("update") == "frame"
        updates.append(msg.frame)
        seen += 1 + msg.frame.missed
    return updates


def apply(chunk: pb.MapChunk, updates) -> dict[str, np.ndarray]:
    """The observer's copy of the map: the map so far, then each update's touched points."""
    n = max([chunk.total_points] + [u.result.map_points for u in updates])
    xyz, labels = np.zeros((n, 3), np.float32), np.full(n, 255, np.uint8)
    conf = np.zeros(n, np.float32)
    for u in updates:
        r = u.result
        ids = np.frombuffer(r.point_ids.data, "<i8")
        xyz[ids] = np.frombuffer(r.xyz.data, "<f4").reshape(-1, 3)
        labels[ids] = np.frombuffer(r.labels.data, "u1")
        conf[ids] = np.frombuffer(r.confidence.data, "<f4")
    return {"xyz": xyz, "labels": labels, "confidence": conf}


async def test_observers_change_nothing_and_one_that_keeps_up_has_getmaps_map(model, scan,
                                                                            frames):
    async with serving(model) as s:
        alone = await new_session(s.stub, scan, points=False)
        plain, error = await stream(s.stub, alone, [request(f, alone) for f in frames])
        assert error is None
        sid = await new_session(s.stub, scan, points=False)
        fast, chunk = await attached(s.stub, sid)
        slow, _ = await attached(s.stub, sid, color=True)  # never read again until the close
        assert (await s.stub.GetSession(pb.SessionRef(session_id=sid))).observers == 2
        reading = asyncio.ensure_future(read_frames(fast, FRAMES))
        watched, error = await stream(s.stub, sid, [request(f, sid) for f in frames])
        assert error is None
        assert without_timings(watched) == without_timings(plain)  # no points asked: none
        assert all(not r.HasField("xyz") for r in watched)
        updates = await reading
        assert [u.missed for u in updates] == [0] * FRAMES
        assert [u.result.index for u in updates] == [f.index for f in frames]
        assert all(u.result.num_points > 0 and u.pose.matrix and not u.HasField("color")
                   for u in updates)  # points whatever ResultOptions; colour not asked
        mine, theirs = apply(chunk, updates), await get_map(s.stub, sid)
        assert np.array_equal(mine["labels"], theirs["labels"])
        assert np.array_equal(mine["confidence"], theirs["confidence"])
        np.testing.assert_allclose(mine["xyz"], theirs["xyz"].reshape(-1, 3), atol=1e-5)

        await s.stub.CloseSession(pb.SessionRef(session_id=sid))
        with pytest.raises(grpc.aio.AioRpcError) as e:
            await fast.read()
        assert e.value.code() == grpc.StatusCode.NOT_FOUND
        assert "closed by the client" in e.value.details()
        late = []  # what the slow one was sent: every frame sent or counted missed
        with pytest.raises(grpc.aio.AioRpcError) as e:
            while (msg := await slow.read()) != grpc.aio.EOF:
                late.append(msg.frame)
        assert e.value.code() == grpc.StatusCode.NOT_FOUND
        assert sum(1 + u.missed for u in late) == FRAMES
        assert late[-1].result.index == frames[-1].index and late[-1].color.data
        info = await s.stub.GetServerInfo(pb.GetServerInfoRequest())
        assert info.load.observers == 0


async def test_the_map_so_far_comes_first_in_chunks(model, scan, frames):
    async with serving(model) as s:
        sid = await new_session(s.stub, scan)
        await stream(s.stub, sid, [request(f, sid) for f in frames[:3]])
        call = watch(s.stub, sid, max_points_per_chunk=1)  # read as GetMap's smallest chunk
        whole = await get_map(s.stub, sid, per_chunk=1)
        chunks = [(await call.read()).map for _ in whole["chunks"]]
        assert [c.num_points for c in chunks] == list(whole["chunks"])
        labels = np.concatenate([np.frombuffer(c.labels.data, "u1") for c in chunks])
        assert np.array_equal(labels, whole["labels"])
        nomap = watch(s.stub, sid, map=False)
        results, _ = await stream(s.stub, sid, [request(frames[3], sid)])
        for c in (call, nomap):  # the next message of both is the frame's
            assert (await c.read()).frame.result.index == results[0].index
        call.cancel()
        nomap.cancel()


async def test_observer_limits_per_session_and_in_all(model, scan):
    config = make_config(max_observers_per_session=1, max_observers=2)
    async with serving(model, config) as s:
        one, two, three = [await new_session(s.stub, scan) for _ in range(3)]
        created = await s.stub.CreateSession(pb.SessionConfig(
            intrinsics=(await s.stub.GetSession(pb.SessionRef(session_id=one))).config.intrinsics))
        assert (created.limits.max_observers_per_session, created.limits.max_observers) == (1, 2)
        first, _ = await attached(s.stub, one)
        with pytest.raises(grpc.aio.AioRpcError) as e:
            await watch(s.stub, one).read()
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert "max_observers_per_session 1" in e.value.details()
        await attached(s.stub, two)
        with pytest.raises(grpc.aio.AioRpcError) as e:
            await watch(s.stub, three).read()
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert "max_observers 2" in e.value.details()
        first.cancel()  # a vanished observer frees its place
        for _ in range(400):  # a bound on a hang, not a timing
            if not (await s.stub.GetSession(pb.SessionRef(session_id=one))).observers:
                break
            await asyncio.sleep(0.05)
        again, _ = await attached(s.stub, one)
        again.cancel()


async def test_no_observers_allowed_and_unknown_sessions(model, scan):
    async with serving(model, make_config(max_observers_per_session=0)) as s:
        sid = await new_session(s.stub, scan)
        with pytest.raises(grpc.aio.AioRpcError) as e:
            await watch(s.stub, sid).read()
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert "max_observers_per_session 0" in e.value.details()
        with pytest.raises(grpc.aio.AioRpcError) as e:
            await watch(s.stub, "0" * 32).read()
        assert e.value.code() == grpc.StatusCode.NOT_FOUND


async def test_observers_end_unavailable_when_the_server_drains(model, scan, frames):
    async with serving(model) as s:
        sid = await new_session(s.stub, scan)
        call, _ = await attached(s.stub, sid)
        gate = asyncio.Event()

        async def one_then_wait():
            yield request(frames[0], sid)
            await gate.wait()

        frames_call = s.stub.StreamFrames(one_then_wait(), metadata=((HEADER, sid),))
        await frames_call.read()
        assert (await call.read()).frame.result.index == frames[0].index
        stopping = asyncio.create_task(s.server.stop(grace=5.0))
        with pytest.raises(grpc.aio.AioRpcError) as e:
            await call.read()
        assert e.value.code() == grpc.StatusCode.UNAVAILABLE and "draining" in e.value.details()
        gate.set()
        await stopping


async def test_a_slow_observer_is_sent_the_newest_and_told_what_it_missed():
    """The mailbox itself: three offers unread are one update, two missed."""
    observer = Observer(color=False)
    for index in range(3):
        observer.offer(pb.FrameUpdate(result=pb.FrameResult(index=index)))
    observer.end(ServiceError(grpc.StatusCode.NOT_FOUND, "closed"))
    got = []
    with pytest.raises(ServiceError):
        async for update in observer.updates():
            got.append((update.frame.result.index, update.frame.missed))
    assert got == [(2, 2)]
