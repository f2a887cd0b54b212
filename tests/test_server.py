"""The server through its real gRPC surface: life cycle, parallel sessions, bad input.

A real grpc.aio server on port 0, the generated stub (the contract itself, so malformed
requests can be sent), real JPEG/PNG frames of synthetic scans, and the untrained light
network (real computation; the tests check the service, not accuracy).
"""

from __future__ import annotations

import asyncio
import contextlib
from dataclasses import replace

import grpc
import numpy as np
import pytest
from _servers import (
    HEADER,
    POINTS,
    WorkersHeld,
    actor_held,
    get_map,
    make_config,
    new_session,
    request,
    serving,
    stream,
)

from fapc.client import session_config
from fapc.data.synthetic import SyntheticScan
from fapc.pipeline import OnlineSegmenter, SegmenterConfig
from fapc.server import LimitsConfig, codec
from fapc.server.config import ModelSettings
from fapc.v1 import service_pb2 as pb
from fapc.wire import decode_color, decode_depth, decode_label_image, encode_label_image

W, H = 80, 60


@pytest.fixture(scope="module")
def scan():
    return SyntheticScan(3, num_frames=6, width=W, height=H)


@pytest.fixture(scope="module")
def frames(scan):
    return list(scan)


def arrays(result: pb.FrameResult):
    n = result.num_points
    return (np.frombuffer(result.point_ids.data, "<i8"), np.frombuffer(result.xyz.data,
            "<f4").reshape(n, 3), np.frombuffer(result.labels.data, "u1"),
            np.frombuffer(result.confidence.data, "<f4"))


def same_map(a, b) -> bool:
    return all(np.array_equal(a[k], b[k]) for k in ("xyz", "color", "labels", "confidence",
                                                     "observations", "frames_observed",
                                                     "point_ids"))


# ---------------------------------------------------------------- life cycle


async def test_session_life_cycle_matches_the_pipeline_in_process(model, scan, frames):
    async with serving(model) as s:
        created = await s.stub.CreateSession(session_config(scan.intrinsics,
                                                            points_per_frame=POINTS, name="x"))
        sid = created.session_id
        assert len(sid) >= 20 and created.config.points_per_frame == POINTS
        assert created.limits.max_sessions == LimitsConfig().max_sessions
        reqs = [request(f, sid) for f in frames[:3]]
        results, error = await stream(s.stub, sid, reqs)
        assert error is None and [r.index for r in results] == [0, 1, 2]
        assert all(r.status == pb.FRAME_STATUS_PROCESSED for r in results)

        # the same decoded frames through the pipeline in this process: identical answers
        seg = OnlineSegmenter(SegmenterConfig(points_per_frame=POINTS, max_points=5_000_000,
                                              intrinsics=scan.intrinsics), model=model)
        for req, frame, res in zip(reqs, frames[:3], results, strict=True):
            decoded = replace(frame, color=decode_color(req.color),
                              depth=decode_depth(req.depth, 0.001))
            ref = seg.step(decoded)
            ids, xyz, labels, conf = arrays(res)
            assert res.num_points == len(ref.point_ids) > 0
            np.testing.assert_array_equal(ids, ref.point_ids)
            np.testing.assert_array_equal(xyz, ref.xyz)
            np.testing.assert_array_equal(labels, ref.labels)
            np.testing.assert_array_equal(conf, ref.confidence)
            assert res.map_points == ref.map_points
            assert {"queue", "wire_decode", "encoder2d", "total", "server_total"} <= set(
                res.timings_ms)

        info = await s.stub.GetSession(pb.SessionRef(session_id=sid))
        assert (info.frames_processed, info.last_frame_index, info.name) == (3, 2, "x")
        assert info.map_points == seg.num_points and info.memory_bytes > 0
        whole = await get_map(s.stub, sid)
        ref_map = seg.map_points()
        np.testing.assert_array_equal(whole["xyz"].reshape(-1, 3), ref_map.xyz)
        np.testing.assert_array_equal(whole["labels"], ref_map.labels)
        chunked = await get_map(s.stub, sid, per_chunk=100)  # read as MIN_CHUNK_POINTS
        assert same_map(whole, chunked) and len(whole["labels"]) < codec.MIN_CHUNK_POINTS
        assert list(chunked["chunks"]) == [len(whole["labels"])]

        listed = await s.stub.ListSessions(pb.ListSessionsRequest())
        assert [x.session_id for x in listed.sessions] == [sid]
        closed = await s.stub.CloseSession(pb.SessionRef(session_id=sid))
        assert closed.frames_processed == 3  # the final counters, not those of a freed map
        assert (closed.map_points, closed.memory_bytes) == (info.map_points, info.memory_bytes)
        with pytest.raises(grpc.aio.AioRpcError) as e:
            await s.stub.GetSession(pb.SessionRef(session_id=sid))
        assert e.value.code() == grpc.StatusCode.NOT_FOUND and "closed" in e.value.details()
        assert not (await s.stub.ListSessions(pb.ListSessionsRequest())).sessions


async def ids_and_labels(stub, frames) -> list[tuple[list, list]]:
    """Each result's point ids and labels, ``frames`` streamed through a new session."""
    sid = (await stub.CreateSession(session_config(frames[0].intrinsics,
                                                   points_per_frame=POINTS))).session_id
    results, error = await stream(stub, sid, [request(f, sid) for f in frames])
    assert error is None
    return [(arrays(r)[0].tolist(), arrays(r)[2].tolist()) for r in results]


async def test_four_parallel_sessions_equal_one_at_a_time(model):
    scans = [list(SyntheticScan(seed, num_frames=3, width=W, height=H)) for seed in range(4)]

    async with serving(model) as s:
        parallel = await asyncio.gather(*(ids_and_labels(s.stub, f) for f in scans))
        sequential = [await ids_and_labels(s.stub, f) for f in scans]
    assert parallel == sequential
    assert all(len(r) == 3 and r[0][0] for r in parallel)


async def test_the_batched_encoder_answers_as_each_session_alone(model):
    """model.batch_wait_ms: frames of sessions streaming at once share the encoder's
    forwards, and every session gets the answers of a server without batching."""
    scans = [list(SyntheticScan(seed, num_frames=3, width=W, height=H)) for seed in range(2)]

    async with serving(model) as s:
        alone = await asyncio.gather(*(ids_and_labels(s.stub, f) for f in scans))
    batched_config = replace(make_config(), model=ModelSettings(batch_wait_ms=50.0))
    try:
        async with serving(model, batched_config) as s:
            batched = await asyncio.gather(*(ids_and_labels(s.stub, f) for f in scans))
            assert model.batcher is not None and model.batcher.max_batch == 2  # workers
            assert model.batcher.inputs >= 6  # every frame (and the warm-up) went through it
    finally:
        model.use_batching(1, 0)
    assert batched == alone and all(len(r) == 3 for r in alone)


async def test_label_image_and_invalid_pose(model, scan, frames):
    async with serving(model) as s:
        sid = await new_session(s.stub, scan, label_image=True)
        skipped = request(frames[1], sid)
        skipped.pose.Clear()
        skipped.pose.invalid = True
        results, error = await stream(s.stub, sid, [request(frames[0], sid), skipped])
        assert error is None
        image = results[0].label_image
        assert (image.width, image.height) == (W, H) and image.png.startswith(b"\x89PNG")
        assert results[1].status == pb.FRAME_STATUS_SKIPPED and results[1].num_points == 0
        assert results[1].map_points == results[0].map_points


@pytest.mark.parametrize("render", ["surface", "splat"])
async def test_label_image_is_the_segmenters_render_of_the_configured_kind(model, scan, frames,
                                                                          render):
    config = make_config()
    config = replace(config, segmenter=replace(config.segmenter, render=render))
    async with serving(model, config) as s:
        sid = await new_session(s.stub, scan, label_image=True)
        req = request(frames[0], sid)
        results, error = await stream(s.stub, sid, [req])
        assert error is None
    seg = OnlineSegmenter(SegmenterConfig(points_per_frame=POINTS, max_points=5_000_000,
                                          intrinsics=scan.intrinsics, render=render), model=model)
    decoded = replace(frames[0], color=decode_color(req.color),
                      depth=decode_depth(req.depth, 0.001))
    want = seg.step(decoded, label_image=True).label_image
    np.testing.assert_array_equal(decode_label_image(results[0].label_image), want)
    other = "splat" if render == "surface" else "surface"
    assert not np.array_equal(want, seg.render_labels(decoded.intrinsics, decoded.pose,
                                                      decoded.depth, method=other))


async def test_sessions_sample_pixel_features_as_configured(model, scan, frames):
    """segmenter.pixel_sampling reaches every session's segmenter: the answers are those
    of an in-process segmenter with the same setting, not the depth-guided default's."""
    config = make_config()
    assert config.segmenter.pixel_sampling == "depth"
    config = replace(config, segmenter=replace(config.segmenter, pixel_sampling="bilinear"))
    async with serving(model, config) as s:  # the references run with the server's threads
        sid = await new_session(s.stub, scan)
        req = request(frames[0], sid)
        results, error = await stream(s.stub, sid, [req])
        assert error is None
        decoded = replace(frames[0], color=decode_color(req.color),
                          depth=decode_depth(req.depth, 0.001))
        answers = {}
        for sampling in ("depth", "bilinear"):
            seg = OnlineSegmenter(SegmenterConfig(points_per_frame=POINTS,
                                                  max_points=5_000_000,
                                                  intrinsics=scan.intrinsics,
                                                  pixel_sampling=sampling), model=model)
            answers[sampling] = seg.step(decoded).confidence
    np.testing.assert_array_equal(arrays(results[0])[3], answers["bilinear"])
    assert not np.array_equal(answers["depth"], answers["bilinear"])


# ---------------------------------------------------------------- bad input


def _corrupt_jpeg(r):
    r.color.data = b"\xff\xd8\xff\xe0" + bytes(range(256)) * 4


def _corrupt_png(r):
    r.depth.data = r.depth.data[:40] + b"\x00" * 200


def _nan_pose(r):
    r.pose.matrix[5] = float("nan")


def _non_rigid(r):
    r.pose.matrix[0] = 2.0


def _short_pose(r):
    del r.pose.matrix[5:]


def _far_pose(r):
    r.pose.matrix[3] += 1e6  # rigid and finite, a million metres from the map


def _farther_pose(r):
    r.pose.matrix[3] += 1e30  # where the interval keys would overflow int64


BAD_FRAMES = {
    "corrupt jpeg": (_corrupt_jpeg, grpc.StatusCode.INVALID_ARGUMENT, "color: corrupt JPEG"),
    "corrupt png": (_corrupt_png, grpc.StatusCode.INVALID_ARGUMENT, "depth"),
    "nan pose": (_nan_pose, grpc.StatusCode.INVALID_ARGUMENT, "pose has NaN"),
    "non-rigid pose": (_non_rigid, grpc.StatusCode.INVALID_ARGUMENT, "rigid"),
    "short pose": (_short_pose, grpc.StatusCode.INVALID_ARGUMENT, "pose.matrix"),
    "index 2^31": (lambda r: setattr(r, "index", 2**31), grpc.StatusCode.INVALID_ARGUMENT,
                   "index: frame 2147483648 is over 2147483647 (2^31 - 1)"),
    "far pose": (_far_pose, grpc.StatusCode.INVALID_ARGUMENT, "out of the map's reach"),
    "farther pose": (_farther_pose, grpc.StatusCode.INVALID_ARGUMENT, "out of the map's reach"),
    "empty frame": (lambda r: (r.ClearField("color"), r.ClearField("depth")),
                    grpc.StatusCode.INVALID_ARGUMENT, "depth: is missing"),
}


@pytest.mark.parametrize("case", sorted(BAD_FRAMES))
async def test_bad_frame_ends_the_call_and_leaves_the_map_unchanged(model, scan, frames, case):
    spoil, code, text = BAD_FRAMES[case]
    async with serving(model) as s:
        sid = await new_session(s.stub, scan)
        ok, error = await stream(s.stub, sid, [request(f, sid) for f in frames[:2]])
        assert error is None and len(ok) == 2
        before = await get_map(s.stub, sid)
        bad = request(frames[2], sid)
        spoil(bad)
        results, error = await stream(s.stub, sid, [bad, request(frames[3], sid)])
        assert results == [] and error is not None
        assert error.code() == code and text in error.details(), error.details()
        assert same_map(before, await get_map(s.stub, sid))
        # the session stays usable: the same index, sent correctly, is fused
        results, error = await stream(s.stub, sid, [request(frames[2], sid)])
        assert error is None and results[0].status == pb.FRAME_STATUS_PROCESSED
        assert results[0].map_points >= before["labels"].size


async def test_resolution_mismatch_and_all_zero_depth(model, scan, frames):
    big = SyntheticScan(3, num_frames=1, width=2 * W, height=2 * H)[0]
    zero = replace(frames[1], depth=np.zeros_like(frames[1].depth))
    async with serving(model) as s:
        sid = await new_session(s.stub, scan)
        await stream(s.stub, sid, [request(frames[0], sid)])
        before = await get_map(s.stub, sid)
        for frame, text in ((replace(big, index=1), "does not match the session's 80x60"),
                            (zero, "no valid reading")):
            _, error = await stream(s.stub, sid, [request(frame, sid)])
            assert error.code() == grpc.StatusCode.INVALID_ARGUMENT and text in error.details()
            assert same_map(before, await get_map(s.stub, sid))


async def test_frames_before_a_bad_one_are_answered_and_later_ones_discarded(model, scan,
                                                                               frames):
    async with serving(model) as s:
        sid = await new_session(s.stub, scan)
        bad = request(frames[1], sid)
        _corrupt_jpeg(bad)
        results, error = await stream(s.stub, sid, [request(frames[0], sid), bad,
                                                    request(frames[2], sid)])
        assert [r.index for r in results] == [0]
        assert error.code() == grpc.StatusCode.INVALID_ARGUMENT
        info = await s.stub.GetSession(pb.SessionRef(session_id=sid))
        assert (info.frames_processed, info.frames_rejected, info.last_frame_index) == (1, 1, 0)


async def test_report_policy_answers_bad_frames_in_stream(model, scan, frames):
    async with serving(model) as s:
        sid = await new_session(s.stub, scan, frame_errors="report")
        bad = request(frames[1], sid)
        _nan_pose(bad)
        dup = request(frames[1], sid)
        dup.index = 0
        far = request(frames[3], sid)
        _far_pose(far)
        results, error = await stream(s.stub, sid, [
            request(frames[0], sid), bad, request(frames[2], sid), request(frames[2], sid),
            far, request(frames[4], sid)])
        assert error is None
        assert [pb.FrameStatus.Name(r.status)[13:] for r in results] == [
            "PROCESSED", "REJECTED", "PROCESSED", "REJECTED", "REJECTED", "PROCESSED"]
        assert [r.index for r in results] == [0, 1, 2, 2, 3, 4]
        assert results[1].error.code == grpc.StatusCode.INVALID_ARGUMENT.value[0]
        assert "pose" in results[1].error.message and results[1].num_points == 0
        # an index repeated within the stream is a bad frame too, not the end of the call
        assert results[3].error.code == grpc.StatusCode.FAILED_PRECONDITION.value[0]
        assert "not after the session's last frame 2" in results[3].error.message
        assert results[4].error.code == grpc.StatusCode.INVALID_ARGUMENT.value[0]
        assert "out of the map's reach" in results[4].error.message
        info = await s.stub.GetSession(pb.SessionRef(session_id=sid))
        assert (info.frames_processed, info.frames_rejected) == (3, 3)
        results, error = await stream(s.stub, sid, [dup])
        assert results[0].error.code == grpc.StatusCode.FAILED_PRECONDITION.value[0]


async def test_a_rejected_frame_can_be_sent_again_under_its_index(model, scan, frames):
    """frame_errors=report: the corrected frame of a rejected index, in the same stream,
    is fused (it was refused "indices must increase"); a fused index stays taken."""
    async with serving(model) as s:
        sid = await new_session(s.stub, scan, frame_errors="report")
        bad = request(frames[1], sid)
        bad.pose.matrix[3] = float("nan")
        results, error = await stream(s.stub, sid, [
            request(frames[0], sid), bad, request(frames[1], sid), request(frames[1], sid),
            request(frames[2], sid)])
        assert error is None
        assert [(r.index, pb.FrameStatus.Name(r.status)[13:]) for r in results] == [
            (0, "PROCESSED"), (1, "REJECTED"), (1, "PROCESSED"), (1, "REJECTED"),
            (2, "PROCESSED")]
        assert "pose" in results[1].error.message
        assert results[3].error.code == grpc.StatusCode.FAILED_PRECONDITION.value[0]
        assert "not after the session's last frame 1" in results[3].error.message
        info = await s.stub.GetSession(pb.SessionRef(session_id=sid))
        assert (info.frames_processed, info.frames_rejected, info.last_frame_index) == (3, 2, 2)


async def test_a_dropped_frame_out_of_order_is_refused_not_dropped(model, scan, frames):
    """backlog=latest: a frame replaced before it started is DROPPED only when its index
    comes after the session's last frame; an older index is a bad frame like any other."""
    async with serving(model) as s:
        sid = await new_session(s.stub, scan, backlog="latest", frame_errors="report")
        results, _ = await stream(s.stub, sid, [request(frames[3], sid)])
        assert results[0].status == pb.FRAME_STATUS_PROCESSED
        session = s.server.servicer.sessions.get(sid)
        async with actor_held(session):  # 4 and 2 are replaced before they start
            call = s.stub.StreamFrames(iter([indexed(frames[4], sid, 4),
                                             indexed(frames[2], sid, 2),
                                             indexed(frames[5], sid, 6)]),
                                       metadata=((HEADER, sid),))
            while session.waiting() < 3:
                await asyncio.sleep(0.01)
        results = [r async for r in call]
    assert [(r.index, pb.FrameStatus.Name(r.status)[13:]) for r in results] == [
        (4, "DROPPED"), (2, "REJECTED"), (6, "PROCESSED")]
    assert "not after" in results[1].error.message
    assert (session.last_index, session.frames_dropped) == (6, 1)


def indexed(frame, sid, index):
    return request(replace(frame, index=index), sid)


@pytest.mark.parametrize("index", [1, 0])  # duplicate, out of order
async def test_duplicate_or_out_of_order_index(model, scan, frames, index):
    async with serving(model) as s:
        sid = await new_session(s.stub, scan)
        await stream(s.stub, sid, [request(f, sid) for f in frames[:2]])
        before = await get_map(s.stub, sid)
        again = replace(frames[2], index=index)
        results, error = await stream(s.stub, sid, [request(again, sid)])
        assert error.code() == grpc.StatusCode.FAILED_PRECONDITION
        assert "index" in error.details() and "after the session's last frame 1" in (
            error.details())
        assert same_map(before, await get_map(s.stub, sid))
        # within one stream, too
        results, error = await stream(s.stub, sid, [request(frames[3], sid),
                                                    request(frames[3], sid)])
        assert [r.index for r in results] == [3]
        assert error.code() == grpc.StatusCode.FAILED_PRECONDITION


async def _cancel_while_stepping(s, sid: str, frame) -> WorkersHeld:
    """Send ``frame`` and cancel its stream once its step was handed to the worker pool,
    whose workers are all held (the step waits for one); the caller releases them."""
    held = WorkersHeld(s.server.servicer)
    call = s.stub.StreamFrames(iter([request(frame, sid)]), metadata=((HEADER, sid),))
    reader = asyncio.ensure_future(call.read())

    async def stepping():
        info = await s.stub.GetServerInfo(pb.GetServerInfoRequest())
        return info.load.busy_workers == 1
    while not await stepping():
        await asyncio.sleep(0.01)
    call.cancel()
    with contextlib.suppress(asyncio.CancelledError, grpc.aio.AioRpcError):
        await reader
    return held


@pytest.mark.parametrize("then", ["resume", "re-send"])
async def test_a_frame_stepped_when_its_stream_is_cancelled_is_fused_once(model, scan, frames,
                                                                        then):
    """A cancelled call does not stop the step its frame began: a resume must count that
    frame, and a re-send of it must be refused."""
    async with serving(model) as s:
        sid = await new_session(s.stub, scan)
        await stream(s.stub, sid, [request(f, sid) for f in frames[:2]])
        held = await _cancel_while_stepping(s, sid, frames[2])
        if then == "resume":
            pending = asyncio.ensure_future(s.stub.ResumeSession(pb.SessionRef(session_id=sid)))
        else:
            pending = asyncio.ensure_future(stream(s.stub, sid, [request(frames[2], sid)]))
        await asyncio.sleep(0.3)
        done_early = pending.done()
        held.release()
        answer = await pending
        assert not done_early  # it waited for the frame in the worker
        if then == "resume":
            assert answer.last_frame_index == 2 and not answer.resumed
        else:
            results, error = answer
            assert results == [] and error.code() == grpc.StatusCode.FAILED_PRECONDITION
            assert "not after the session's last frame 2" in error.details()
        info = await s.stub.GetSession(pb.SessionRef(session_id=sid))
        assert (info.frames_processed, info.last_frame_index) == (3, 2)
        once = await get_map(s.stub, sid)
        async with serving(model) as fresh:  # the same three frames, each fused once
            other = await new_session(fresh.stub, scan)
            await stream(fresh.stub, other, [request(f, other) for f in frames[:3]])
            assert same_map(once, await get_map(fresh.stub, other))


async def test_unknown_and_closed_session_ids(model, scan, frames):
    async with serving(model) as s:
        _, error = await stream(s.stub, "no-such-session",
                                [request(frames[0], "no-such-session")])
        assert error.code() == grpc.StatusCode.NOT_FOUND and "unknown" in error.details()
        sid = await new_session(s.stub, scan)
        await s.stub.CloseSession(pb.SessionRef(session_id=sid))
        _, error = await stream(s.stub, sid, [request(frames[0], sid)])
        assert error.code() == grpc.StatusCode.NOT_FOUND and "closed" in error.details()
        with pytest.raises(grpc.aio.AioRpcError) as e:
            await s.stub.GetMap(pb.GetMapRequest(session_id=sid)).read()
        assert e.value.code() == grpc.StatusCode.NOT_FOUND
        huge = "x" * 1_000_000  # echoed whole, it made a 1 MB error and a 1 MB log line
        for call in (s.stub.GetSession(pb.SessionRef(session_id=huge)),
                     s.stub.ResumeSession(pb.SessionRef(session_id=huge))):
            with pytest.raises(grpc.aio.AioRpcError) as e:
                await call
            assert e.value.code() == grpc.StatusCode.NOT_FOUND
            assert len(e.value.details()) < 300 and "(1000000 characters)" in e.value.details()


async def test_oversized_message_is_refused_and_the_session_survives(model, scan, frames):
    config = make_config(max_message_bytes=64 * 1024)
    async with serving(model, config) as s:
        sid = await new_session(s.stub, scan)
        await stream(s.stub, sid, [request(frames[0], sid)])
        before = await get_map(s.stub, sid)
        huge = request(frames[1], sid, encoding="raw")
        huge.color.data = bytes(100 * 1024)
        results, error = await stream(s.stub, sid, [huge])
        assert error.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert "larger than max" in error.details()
        assert same_map(before, await get_map(s.stub, sid))
        results, error = await stream(s.stub, sid, [request(frames[1], sid)])
        assert error is None and results[0].status == pb.FRAME_STATUS_PROCESSED


async def test_results_fit_the_message_limit_or_are_refused_before_fusing(model, scan, frames):
    """A result over max_message_bytes would be fused and never delivered: the session
    config (or the frame's own label-image request) that could make one is refused."""
    async with serving(model) as s:  # the bound holds: real results at most their bound
        sid = await new_session(s.stub, scan, label_image=True)
        results, _ = await stream(s.stub, sid, [request(f, sid) for f in frames])
        bound = codec.result_bytes_bound(POINTS, True, W, H, True)
        assert max(r.ByteSize() for r in results) <= bound
    for w, h in ((80, 60), (640, 480), (1, 1)):  # an 8-bit PNG of noise, the worst case
        noise = np.random.default_rng(0).integers(0, 256, (h, w), dtype=np.uint8)
        png = len(encode_label_image(noise).png)
        assert (w + 1) * h <= png + 100 and png + codec.MESSAGE_OVERHEAD <= (
            codec.result_bytes_bound(0, False, w, h, True))
    limit = 14000  # frames (about 9 kB) and 256 points fit, 256 points and an image do not
    async with serving(model, make_config(max_message_bytes=limit)) as s:
        with pytest.raises(grpc.aio.AioRpcError) as e:
            await new_session(s.stub, scan, label_image=True)
        assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert "label image: a result could take" in e.value.details()
        assert f"max_message_bytes {limit}" in e.value.details()
        sid = await new_session(s.stub, scan)
        results, error = await stream(s.stub, sid, [request(frames[0], sid)])
        assert error is None and results[0].status == pb.FRAME_STATUS_PROCESSED
        results, error = await stream(s.stub, sid, [request(frames[1], sid,
                                                            want_label_image=True)])
        assert error.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert "frame 1: want_label_image" in error.details()
        info = await s.stub.GetSession(pb.SessionRef(session_id=sid))
        assert (info.frames_processed, info.last_frame_index) == (1, 0)


def _with(config: pb.SessionConfig, **fields) -> pb.SessionConfig:
    for name, value in fields.items():
        setattr(config, name, value)
    return config


async def test_max_sessions_and_bad_session_config(model, scan):
    async with serving(model, make_config(max_sessions=2)) as s:
        await new_session(s.stub, scan)
        await new_session(s.stub, scan)
        with pytest.raises(grpc.aio.AioRpcError) as e:
            await new_session(s.stub, scan)
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert "max_sessions" in e.value.details()
        for bad, text in ((pb.SessionConfig(), "intrinsics"),
                          (session_config(scan.intrinsics, model="other"), "model"),
                          (session_config(scan.intrinsics, points_per_frame=10**6),
                           "points_per_frame"),
                          *((_with(session_config(scan.intrinsics), depth_scale=v),
                             "depth_scale: must be a finite number > 0")
                            for v in (float("inf"), float("nan"), -1.0)),
                          (_with(session_config(scan.intrinsics), backlog=7),
                           "backlog: 7 is not a BacklogPolicy"),
                          (_with(session_config(scan.intrinsics), frame_errors=9),
                           "frame_errors: 9 is not a FrameErrorPolicy")):
            with pytest.raises(grpc.aio.AioRpcError) as e:
                await s.stub.CreateSession(bad)
            assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
            assert text in e.value.details()


async def test_a_second_stream_takes_the_session_over(model, scan, frames):
    """A reconnecting client's new stream replaces the old one (which a silently dead
    connection would otherwise hold until keepalive notices): the old call ends ABORTED,
    the new one continues the scan."""
    async with serving(model) as s:
        sid = await new_session(s.stub, scan)
        gate = asyncio.Event()

        async def slow():
            yield request(frames[0], sid)
            await gate.wait()

        first = s.stub.StreamFrames(slow(), metadata=((HEADER, sid),))
        assert (await first.read()).index == 0
        results, error = await stream(s.stub, sid, [request(frames[1], sid)])
        assert error is None and [r.index for r in results] == [1]
        with pytest.raises(grpc.aio.AioRpcError) as e:
            await first.read()
        assert e.value.code() == grpc.StatusCode.ABORTED and "taken over" in e.value.details()
        gate.set()
        info = await s.stub.GetSession(pb.SessionRef(session_id=sid))
        assert info.frames_processed == 2 and not info.streaming


async def test_a_stream_without_a_frame_takes_nothing_over(model, scan, frames):
    """A call whose first message is not a protobuf (or that sends none) never attaches:
    the session's live stream goes on."""
    async with serving(model) as s:
        sid = await new_session(s.stub, scan)
        queue: asyncio.Queue = asyncio.Queue()

        async def live():
            while (item := await queue.get()) is not None:
                yield item

        good = s.stub.StreamFrames(live(), metadata=((HEADER, sid),))
        await queue.put(request(frames[0], sid))
        assert (await good.read()).status == pb.FRAME_STATUS_PROCESSED
        raw = s.channel.stream_stream("/fapc.v1.SegmentationService/StreamFrames",
                                      request_serializer=bytes, response_deserializer=bytes)
        for metadata in (((HEADER, sid),), ()):
            with pytest.raises(grpc.aio.AioRpcError) as e:
                await raw(iter([b"\xff\xff\xff\xff not protobuf"]), metadata=metadata).read()
            assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT, e.value.details()
            assert "not a valid protobuf message" in e.value.details()
        results, error = await stream(s.stub, sid, [])  # no frame at all: OK, nothing done
        assert (results, error) == ([], None)
        _, error = await stream(s.stub, "no-such-session", [])
        assert error.code() == grpc.StatusCode.NOT_FOUND
        await queue.put(request(frames[1], sid))
        assert (await good.read()).status == pb.FRAME_STATUS_PROCESSED  # still attached
        info = await s.stub.GetSession(pb.SessionRef(session_id=sid))
        assert info.streaming and info.frames_processed == 2
        await queue.put(None)


async def test_point_budget_caps_the_map(model, scan, frames):
    async with serving(model, make_config(max_points_per_session=5000)) as s:
        capped = await s.stub.CreateSession(session_config(scan.intrinsics, max_points=10**9))
        assert capped.config.max_points == 5000  # the server's limit caps a request
        sid = await new_session(s.stub, scan, max_points=300)
        results, error = await stream(s.stub, sid, [request(f, sid) for f in frames[:3]])
        assert error is None and results[0].map_points > 0
        assert max(r.map_points for r in results) <= 300
        assert len((await get_map(s.stub, sid))["labels"]) <= 300


async def test_the_server_wide_point_budget_is_held_by_each_session(model, scan):
    """limits.max_points_total: each session holds room for its max_points from its
    creation on, so the maps together can never outgrow it."""
    config = make_config(max_points_per_session=5000, max_points_total=12000)
    async with serving(model, config) as s:
        created = await s.stub.CreateSession(session_config(scan.intrinsics))
        assert created.limits.max_points_total == 12000  # the bound is in the contract
        await s.stub.CloseSession(pb.SessionRef(session_id=created.session_id))
        first = await new_session(s.stub, scan)  # 5000 held
        await new_session(s.stub, scan)  # 10000 held
        with pytest.raises(grpc.aio.AioRpcError) as e:
            await new_session(s.stub, scan)
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        assert "max_points_total" in e.value.details()
        assert "ask for at most 2000" in e.value.details()
        small = await s.stub.CreateSession(session_config(scan.intrinsics, max_points=2000))
        assert small.config.max_points == 2000
        await s.stub.CloseSession(pb.SessionRef(session_id=first))  # its room is free again
        await new_session(s.stub, scan)


async def test_limits_that_let_the_maps_outgrow_memory_are_warned_of(model, caplog):
    caplog.set_level("WARNING", logger="fapc.server.sessions")
    async with serving(model, make_config(max_points_per_session=10**12)):
        pass
    warned = [r for r in caplog.records if "outgrow this machine's memory" in r.getMessage()]
    assert len(warned) == 1 and "max_points_total" in warned[0].fix
    caplog.clear()
    async with serving(model, make_config(max_points_per_session=10**12,
                                          max_points_total=10_000)):
        pass
    assert not [r for r in caplog.records if "outgrow" in r.getMessage()]


async def test_session_id_from_metadata_and_conflicts(model, scan, frames):
    async with serving(model) as s:
        sid = await new_session(s.stub, scan)
        other = await new_session(s.stub, scan)
        # the id only in the metadata: accepted
        results, error = await stream(s.stub, sid, [request(frames[0])])
        assert error is None and results[0].status == pb.FRAME_STATUS_PROCESSED
        # metadata and first message disagree
        _, error = await stream(s.stub, sid, [request(frames[1], other)])
        assert error.code() == grpc.StatusCode.FAILED_PRECONDITION
        assert "x-fapc-session" in error.details()
        # the id changes mid-stream: the frames before are answered, then the call ends
        results, error = await stream(s.stub, sid, [request(frames[1], sid),
                                                    request(frames[2], other)])
        assert [r.index for r in results] == [1]
        assert error.code() == grpc.StatusCode.FAILED_PRECONDITION
        assert "changed mid-stream" in error.details()
        info = await s.stub.GetSession(pb.SessionRef(session_id=other))
        assert info.frames_processed == 0
