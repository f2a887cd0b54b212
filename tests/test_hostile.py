"""What a hostile or careless client found from outside (issue 20), through a real server on
port 0: frame indices past int32, unparseable unary requests, camera sizes past the
server's limit, GetMap with tiny chunks. Each test failed before its fix.
"""

from __future__ import annotations

import asyncio
from dataclasses import replace

import grpc
import numpy as np
import pytest
from _servers import (
    HEADER,
    actor_held,
    get_map,
    make_config,
    new_session,
    request,
    serving,
    snap_config,
    stream,
)

from fapc.client import session_config
from fapc.data.frame import Intrinsics
from fapc.data.synthetic import SyntheticScan
from fapc.server import LimitsConfig, codec
from fapc.server.codec import MIN_CHUNK_POINTS
from fapc.server.snapshots import decode_snapshot, encode_snapshot
from fapc.v1 import service_pb2 as pb

W, H = 80, 60
OVER_INT32 = (2**31, 2**31 + 1, 2**32 - 1, 2**32, 2**63 - 1, 2**63, 2**64 - 1)


@pytest.fixture(scope="module")
def scan():
    return SyntheticScan(6, num_frames=6, width=W, height=H)


@pytest.fixture(scope="module")
def frames(scan):
    return list(scan)


def indexed(frame, sid: str, index: int, pose_invalid: bool = False) -> pb.FrameRequest:
    msg = request(frame, sid)
    msg.index = index
    if pose_invalid:  # answered SKIPPED without a step: the path that recorded the index
        msg.pose.Clear()
        msg.pose.invalid = True
    return msg


async def _until_empty(stub) -> None:
    for _ in range(2000):  # a bound on a hang, not a timing assertion
        if not (await stub.ListSessions(pb.ListSessionsRequest())).sessions:
            return
        await asyncio.sleep(0.01)
    raise AssertionError("the idle reaper did not expire the sessions")


# ---------------------------------------------------------------- 1. frame indices


@pytest.mark.parametrize("backlog", ["all", "latest"])
async def test_an_index_over_int32_is_refused_before_a_skip_or_drop_records_it(
        model, scan, frames, backlog):
    """An index of 2^63 with pose.invalid was answered SKIPPED and recorded (and, under
    ``latest``, one replaced by a newer frame was recorded DROPPED): GetSession, CloseSession
    and ListSessions then failed UNKNOWN for every caller, and the idle reaper stopped at
    that session, so no other one expired either."""
    async with serving(model, make_config(idle_timeout_s=1.0)) as s:
        sid = await new_session(s.stub, scan, backlog=backlog, frame_errors="report")
        bad = [indexed(frames[0], sid, i, pose_invalid=n % 2 == 0)
               for n, i in enumerate(OVER_INT32)]
        session = s.server.servicer.sessions.get(sid)
        async with actor_held(session):  # frames pile up: under latest, all but the last dropped
            call = s.stub.StreamFrames(iter([*bad, indexed(frames[1], sid, 5)]),
                                       metadata=((HEADER, sid),))
            await asyncio.sleep(0.5)
        results = [r async for r in call]
        assert [r.index for r in results] == [*OVER_INT32, 5]
        for r in results[:-1]:
            assert r.status == pb.FRAME_STATUS_REJECTED, r
            assert r.error.code == grpc.StatusCode.INVALID_ARGUMENT.value[0]
            assert "index" in r.error.message and "2147483647" in r.error.message
        assert results[-1].status == pb.FRAME_STATUS_PROCESSED
        info = await s.stub.GetSession(pb.SessionRef(session_id=sid))
        assert (info.last_frame_index, info.frames_rejected) == (5, len(OVER_INT32))
        bystander = await new_session(s.stub, scan)  # after it: the reaper reaches it second
        listed = await s.stub.ListSessions(pb.ListSessionsRequest())
        assert {x.session_id for x in listed.sessions} == {bystander, sid}
        await _until_empty(s.stub)  # the reaper expires both


async def test_an_index_over_int32_ends_an_end_stream_session_invalid_argument(
        model, scan, frames):
    async with serving(model) as s:
        sid = await new_session(s.stub, scan)
        results, error = await stream(s.stub, sid, [request(frames[0], sid),
                                                    indexed(frames[1], sid, 2**63, True)])
        assert [r.index for r in results] == [0]
        assert error.code() == grpc.StatusCode.INVALID_ARGUMENT and "index" in error.details()
        closed = await s.stub.CloseSession(pb.SessionRef(session_id=sid))
        assert closed.last_frame_index == 0


async def test_a_snapshot_holding_an_index_over_int32_is_refused_not_resumed(
        model, scan, frames, tmp_path):
    """A release that took such indices snapshotted them (a drain): resuming one answered
    UNKNOWN and left a session no listing or reaper could get past."""
    async with serving(model, snap_config(tmp_path, every_frames=1)) as s:
        sid = await new_session(s.stub, scan)
        await stream(s.stub, sid, [request(frames[0], sid)])
    path = tmp_path / "snaps" / f"{sid}.snap"
    snap = decode_snapshot(path.read_bytes(), "test")
    path.write_bytes(encode_snapshot(replace(snap, last_index=2**63)))
    async with serving(model, snap_config(tmp_path)) as s:
        with pytest.raises(grpc.aio.AioRpcError) as e:
            await s.stub.ResumeSession(pb.SessionRef(session_id=sid))
        assert e.value.code() == grpc.StatusCode.DATA_LOSS
        assert "last_index 9223372036854775808 is not a frame index" in e.value.details()
        assert not (await s.stub.ListSessions(pb.ListSessionsRequest())).sessions


# ---------------------------------------------------------------- 2. unparseable requests

UNARY = ("CreateSession", "GetSession", "CloseSession", "ListSessions", "GetServerInfo",
         "ResumeSession")


async def _raw_call(channel, method: str, data: bytes, **kw) -> grpc.aio.AioRpcError:
    """The error of ``method`` sent ``data`` as its request (bytes in and out)."""
    path = f"/fapc.v1.SegmentationService/{method}"
    with pytest.raises(grpc.aio.AioRpcError) as e:
        if method == "GetMap":
            async for _ in channel.unary_stream(path)(data, **kw):
                pass
        else:
            await channel.unary_unary(path)(data, **kw)
    return e.value


@pytest.mark.parametrize("data", [b"\xff\xff\xff\x0f", b"\x0a\x02\xc3\x28"],
                         ids=["bad-tag", "bad-utf8"])
async def test_unparseable_unary_requests_are_invalid_argument(model, data):
    """They answered UNKNOWN "Unexpected <class 'DecodeError'>" (StreamFrames answered
    INVALID_ARGUMENT)."""
    async with serving(model) as s:
        for method in (*UNARY, "GetMap"):
            if data[0] == 0x0A and method in ("ListSessions", "GetServerInfo"):
                continue  # field 1 is unknown to these empty messages: a valid request
            error = await _raw_call(s.channel, method, data)
            assert error.code() == grpc.StatusCode.INVALID_ARGUMENT, (method, error)
            assert f"{method}: the request is not a valid protobuf message" in (
                error.details())
        assert (await s.stub.GetServerInfo(pb.GetServerInfoRequest())).serving


# ---------------------------------------------------------------- 3. camera sizes


async def test_a_camera_over_max_frame_pixels_is_refused_at_create_session(model, scan):
    """CreateSession took 30000 x 30000 (and 4294967295 squared): one 1.76 MB frame of such
    a session then held a worker for 43.6 s and took 12.5 GB."""
    limit = LimitsConfig().max_frame_pixels
    async with serving(model) as s:
        created = await s.stub.CreateSession(session_config(scan.intrinsics))
        assert created.limits.max_frame_pixels == limit == 1920 * 1440
        for w, h, ok in ((1920, 1440, True), (1, limit, True), (1921, 1440, False),
                         (1, limit + 1, False), (30000, 30000, False),
                         (2**32 - 1, 2**32 - 1, False)):
            k = Intrinsics(500.0, 500.0, w / 2, h / 2, w, h)
            if ok:
                await s.stub.CreateSession(session_config(k, points_per_frame=64))
                continue
            with pytest.raises(grpc.aio.AioRpcError) as e:
                await s.stub.CreateSession(session_config(k))
            assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
            assert f"intrinsics: {w}x{h} is {w * h} pixels, over the server's " \
                   f"max_frame_pixels {limit}" == e.value.details()


async def test_a_session_over_this_servers_max_frame_pixels_is_not_resumed(model, scan, frames,
                                                                         tmp_path):
    async with serving(model, snap_config(tmp_path, every_frames=1)) as s:
        sid = await new_session(s.stub, scan)
        await stream(s.stub, sid, [request(frames[0], sid)])
    small = snap_config(tmp_path)
    small = replace(small, limits=replace(small.limits, max_frame_pixels=W * H - 1))
    async with serving(model, small) as s:
        with pytest.raises(grpc.aio.AioRpcError) as e:
            await s.stub.ResumeSession(pb.SessionRef(session_id=sid))
        assert e.value.code() == grpc.StatusCode.FAILED_PRECONDITION
        assert f"{W}x{H} pixels > limits.max_frame_pixels {W * H - 1}" in e.value.details()


# ---------------------------------------------------------------- 4. GetMap chunks


async def test_tiny_map_chunks_are_read_as_the_floor_so_a_map_is_few_messages(
        model, scan, frames):
    """max_points_per_chunk = 1 made a 10k-point map 10k messages per call: ten such calls
    held another session's frames (5 FPS) back from 115 ms to a median of 9.8 s."""
    async with serving(model) as s:
        sid = await new_session(s.stub, scan, points_per_frame=2048)
        await stream(s.stub, sid, [request(f, sid) for f in frames[:4]])
        whole = await get_map(s.stub, sid)
        total = len(whole["labels"])
        assert total > 2 * MIN_CHUNK_POINTS
        tiny = await get_map(s.stub, sid, per_chunk=1)
        assert len(tiny["chunks"]) == -(-total // MIN_CHUNK_POINTS)
        assert set(tiny["chunks"][:-1]) == {MIN_CHUNK_POINTS}
        assert all(np.array_equal(whole[k], tiny[k]) for k in ("xyz", "labels", "color"))
        asked = await get_map(s.stub, sid, per_chunk=MIN_CHUNK_POINTS + 7)  # honoured
        assert asked["chunks"][0] == MIN_CHUNK_POINTS + 7


def test_map_chunks_stay_under_the_message_limit_and_max_chunk_bytes():
    per_point = codec.MAP_BYTES_PER_POINT
    assert codec.map_chunk_points(16 << 20, 0) * per_point <= codec.MAX_CHUNK_BYTES
    assert codec.map_chunk_points(2**31 - 1, 10**9) * per_point <= codec.MAX_CHUNK_BYTES
    assert codec.map_chunk_points(64 * 1024, 0) * per_point <= 64 * 1024
    assert codec.map_chunk_points(10_000, 1) * per_point <= 10_000  # the limit wins
    assert codec.map_chunk_points(16 << 20, 1) == MIN_CHUNK_POINTS
