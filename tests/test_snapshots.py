"""Session snapshots in process: the blob, the stores (a folder and a real Redis), exact
restore, and the server's snapshot policy, ResumeSession, drain and close behaviour
through a real grpc.aio server on port 0. The reconnecting clients: test_reconnect.py;
real server processes: test_resume.py."""

from __future__ import annotations

import asyncio
import contextlib
import errno
import os
import signal
from dataclasses import replace

import grpc
import numpy as np
import pytest
from _redis import redis_binary, start_redis
from _replicas import free_port
from _servers import (
    HEADER,
    WorkersHeld,
    get_map,
    make_config,
    new_session,
    request,
    serving,
    snap_config,
    store_lock_held,
    stream,
)

from fapc.client import session_config
from fapc.data.synthetic import SyntheticScan
from fapc.pipeline import OnlineSegmenter, SegmenterConfig
from fapc.server import create_server
from fapc.server.config import SnapshotConfig
from fapc.server.errors import SnapshotCorrupt, SnapshotStoreError
from fapc.server.resume import Snapshotter, restored_session
from fapc.server.session import Session, progress
from fapc.server.snapshot_redis import RedisStore
from fapc.server.snapshots import (
    HEAD_BYTES,
    LocalDirStore,
    SessionSnapshot,
    decode_snapshot,
    encode_snapshot,
    header_owner,
)
from fapc.v1 import service_pb2 as pb
from fapc.v1 import service_pb2_grpc as pb_grpc
from fapc.wire import decode_color, decode_depth

W, H = 80, 60


@pytest.fixture(scope="module")
def scan():
    return SyntheticScan(4, num_frames=8, width=W, height=H)


@pytest.fixture(scope="module")
def frames(scan):
    return list(scan)


def decoded(frame):
    """The frame as the server sees it after JPEG/PNG (what the reference must step)."""
    msg = request(frame)
    return replace(frame, color=decode_color(msg.color), depth=decode_depth(msg.depth, 0.001))


def segmenter(model, scan) -> OnlineSegmenter:
    return OnlineSegmenter(SegmenterConfig(points_per_frame=256, intrinsics=scan.intrinsics),
                           model=model)


def session_with(seg: OnlineSegmenter, scan, last_index: int) -> Session:
    k = scan.intrinsics
    config = pb.SessionConfig(model="untrained", points_per_frame=256, name="scan 4")
    config.intrinsics.fx, config.intrinsics.fy = k.fx, k.fy
    config.intrinsics.cx, config.intrinsics.cy = k.cx, k.cy
    config.intrinsics.width, config.intrinsics.height = k.width, k.height
    return Session(id="s" * 24, config=config, intrinsics=k, segmenter=seg, principal="alice",
                   frames_processed=last_index + 1, frames_rejected=2, last_index=last_index)


def assert_same_map(a: OnlineSegmenter, b: OnlineSegmenter) -> None:
    for x, y in zip(a.map_points(), b.map_points(), strict=True):
        np.testing.assert_array_equal(x, y)


# ------------------------------------------------------------------ blob and stores


def test_snapshot_restores_the_session_exactly_and_the_scan_continues_identically(
        model, scan, frames, tmp_path):
    """Round trip through the folder store: counters, config, owner equal; continuing the
    restored session gives the same map as never stopping (the pipeline's state is exact)."""
    seg = segmenter(model, scan)
    frames = [decoded(f) for f in frames]
    for f in frames[:4]:
        seg.step(f)
    session = session_with(seg, scan, last_index=3)
    store = LocalDirStore(tmp_path / "snaps")
    session.epoch = store.claim(session.id)
    store.put(session.id, encode_snapshot(session.state_snapshot()), session.epoch)
    snap = decode_snapshot(store.get(session.id), "test")
    back = restored_session(snap, model, "untrained")
    assert (back.id, back.principal, back.last_index, back.frames_processed,
            back.frames_rejected, snap.epoch) == (session.id, "alice", 3, 4, 2, 1)
    assert back.config == session.config and back.intrinsics == scan.intrinsics
    assert back.snapshot_index == 3 and back.snapshot_mark == progress(back)
    assert_same_map(seg, back.segmenter)
    for f in frames[4:]:
        a, b = seg.step(f), back.segmenter.step(f)
        np.testing.assert_array_equal(a.point_ids, b.point_ids)
        np.testing.assert_array_equal(a.labels, b.labels)
        np.testing.assert_array_equal(a.confidence, b.confidence)
    assert_same_map(seg, back.segmenter)


def _snapshot(state=b"state bytes") -> SessionSnapshot:
    return SessionSnapshot(session_id="abc", principal="", config=b"\x08\x01",
                           created_unix=1.5, frames_processed=3, frames_dropped=1,
                           frames_rejected=0, frames_skipped=1, last_index=4,
                           taken_unix=2.5, state=state)


def test_local_store_replaces_atomically_and_leaves_no_temporary_file(tmp_path):
    store = LocalDirStore(tmp_path)
    epoch = store.claim("abc")
    store.put("abc", encode_snapshot(_snapshot(b"one")), epoch)
    two = encode_snapshot(replace(_snapshot(b"two"), principal="alice"))
    store.put("abc", two, epoch)
    assert decode_snapshot(store.get("abc"), "t").state == b"two"
    assert store.get("abc", 12) == two[:12]
    assert header_owner(store.get("abc", HEAD_BYTES)) == "alice"
    assert store.get("abd", HEAD_BYTES) is None and header_owner(b"FAPCSNAP") is None
    assert sorted(p.name for p in tmp_path.iterdir()) == ["abc.lock", "abc.owner", "abc.snap"]
    store.delete("abc", epoch)
    assert store.get("abc") is None and list(tmp_path.iterdir()) == []
    with pytest.raises(ValueError, match="session_id"):
        store.put("../escape", b"x", 1)


@pytest.mark.parametrize("damage, match", [
    (lambda b: b[:-1] + bytes([b[-1] ^ 1]), "checksum mismatch"),
    (lambda b: b[:60], "checksum mismatch"),
    (lambda b: b[:20], "truncated"),
    (lambda b: b"GARBAGE!" + b[8:], "bad magic"),
])
def test_a_damaged_snapshot_is_a_clear_error(damage, match):
    blob = encode_snapshot(_snapshot())
    assert decode_snapshot(blob, "x") == _snapshot()
    with pytest.raises(SnapshotCorrupt, match=match) as e:
        decode_snapshot(damage(blob), "snapshot of session abc")
    assert "snapshot of session abc" in str(e.value)


def test_redis_store_round_trip_is_exact(redis_url, model, scan, frames):
    seg = segmenter(model, scan)
    for f in frames[:3]:
        seg.step(decoded(f))
    blob = encode_snapshot(session_with(seg, scan, last_index=2).state_snapshot())
    store = RedisStore(redis_url, prefix=f"fapc:test:{os.getpid()}:")
    epoch = store.claim("s" * 24)
    store.put("s" * 24, blob, epoch)
    assert store.get("s" * 24) == blob
    assert store.get("s" * 24, HEAD_BYTES) == blob[:HEAD_BYTES] and len(blob) > HEAD_BYTES
    assert header_owner(store.get("s" * 24, HEAD_BYTES)) == "alice"
    assert store.get("t" * 24, 8) is None  # GETRANGE of a missing key: no snapshot
    back = restored_session(decode_snapshot(store.get("s" * 24), "redis"), model, "untrained")
    assert_same_map(seg, back.segmenter)
    store.delete("s" * 24, epoch)
    assert store.get("s" * 24) is None and store.current("s" * 24) == 0
    with pytest.raises(SnapshotStoreError, match="cannot reach the server"):  # "redis": the URL
        RedisStore(f"redis://127.0.0.1:{free_port()}/0", timeout_s=0.5).ping()


# ------------------------------------------------------------------ the server's policy


def test_due_after_n_frames_or_t_seconds_since_the_last_snapshot(scan, tmp_path):
    config = SnapshotConfig(store="dir", path=str(tmp_path), every_frames=3, every_s=10.0)
    policy = Snapshotter(config, LocalDirStore(tmp_path), pool=None)
    s = Session(id="x", config=pb.SessionConfig(), intrinsics=scan.intrinsics, segmenter=None)
    assert not policy.due(s)
    s.frames_processed, s.frames_skipped, s.last_index = 2, 1, 2
    assert policy.due(s)  # 3 frames (fused or skipped) since none
    s.snapshot_mark, s.snapshot_at = progress(s), 100.0
    assert not policy.due(s, now=200.0)  # nothing new, however long ago
    s.frames_processed, s.last_index = 3, 3
    assert not policy.due(s, now=105.0) and policy.due(s, now=110.0)


async def test_results_carry_the_snapshot_index_from_the_first_then_every_n_frames(
        model, scan, frames, tmp_path):
    async with serving(model, snap_config(tmp_path, every_frames=3)) as s:
        sid = await new_session(s.stub, scan)
        results, error = await stream(s.stub, sid, [request(f, sid) for f in frames[:7]])
        assert error is None
        marks = [r.snapshot_index if r.HasField("snapshot_index") else None for r in results]
        assert marks == [0, 0, 2, 2, 2, 5, 5]
        info = await s.stub.GetSession(pb.SessionRef(session_id=sid))
        assert info.snapshot_index == 5
        snap = decode_snapshot((tmp_path / "snaps" / f"{sid}.snap").read_bytes(), "t")
        assert snap.last_index == 5 and snap.frames_processed == 6
        registry = s.server.servicer.metrics.registry
        assert registry.get_sample_value(
            "fapc_snapshots_total", {"why": "periodic", "result": "written"}) == 3


async def test_a_session_is_resumable_elsewhere_from_its_first_result_on(model, scan, frames,
                                                                        tmp_path):
    """With the default every_frames (30), a server killed after frame 25 left nothing to
    resume: the first snapshot came after frame 29, and no result had said so."""
    async with serving(model, snap_config(tmp_path)) as s:  # every_frames: the default
        sid = await new_session(s.stub, scan)
        results, _ = await stream(s.stub, sid, [request(f, sid) for f in frames[:3]])
        assert [r.snapshot_index for r in results] == [0, 0, 0]
        async with serving(model, snap_config(tmp_path)) as other:  # as after a SIGKILL
            resumed = await other.stub.ResumeSession(pb.SessionRef(session_id=sid))
            assert resumed.resumed and resumed.last_frame_index == 0


async def test_resume_takes_over_an_open_session_or_says_not_found(model, scan, frames,
                                                                     tmp_path):
    async with serving(model, snap_config(tmp_path, every_frames=0)) as s:
        sid = await new_session(s.stub, scan)
        await stream(s.stub, sid, [request(f, sid) for f in frames[:2]])
        again = await s.stub.ResumeSession(pb.SessionRef(session_id=sid))
        assert (again.session_id, again.last_frame_index, again.resumed) == (sid, 1, False)
        for unknown in ("f" * 32, "../x"):
            with pytest.raises(grpc.aio.AioRpcError) as e:
                await s.stub.ResumeSession(pb.SessionRef(session_id=unknown))
            assert e.value.code() == grpc.StatusCode.NOT_FOUND
            assert "no snapshot" in e.value.details()
    async with serving(model) as s:  # no store at all
        with pytest.raises(grpc.aio.AioRpcError) as e:
            await s.stub.ResumeSession(pb.SessionRef(session_id=sid))
        assert e.value.code() == grpc.StatusCode.NOT_FOUND and "snapshots" in e.value.details()


async def test_drain_snapshots_then_ends_the_stream_telling_the_client_to_resume(
        model, scan, frames, tmp_path):
    """The drained stream's status comes after its snapshot is in the store; another
    server on the same store resumes the session with the same map."""
    config = snap_config(tmp_path, every_frames=0)
    async with serving(model, config) as a:
        sid = await new_session(a.stub, scan)
        gate = asyncio.Event()

        async def open_stream():
            for f in frames[:3]:
                yield request(f, sid)
            await gate.wait()  # the client keeps the stream open

        call = a.stub.StreamFrames(open_stream(), metadata=((HEADER, sid),))
        assert [(await call.read()).index for _ in range(3)] == [0, 1, 2]
        before = await get_map(a.stub, sid)
        idle = await new_session(a.stub, scan)  # open, never streamed: snapshotted too
        await a.server.servicer.drain()
        with contextlib.suppress(grpc.aio.AioRpcError):
            await call.read()
        assert await call.code() == grpc.StatusCode.UNAVAILABLE
        assert ("x-fapc-resume", "1") in tuple(await call.trailing_metadata())
        gate.set()
        assert decode_snapshot((tmp_path / "snaps" / f"{sid}.snap").read_bytes(),
                               "t").last_index == 2
        assert (tmp_path / "snaps" / f"{idle}.snap").exists()
        with pytest.raises(grpc.aio.AioRpcError) as e:
            await a.stub.ResumeSession(pb.SessionRef(session_id=sid))
        assert e.value.code() == grpc.StatusCode.UNAVAILABLE
    async with serving(model, config) as b:
        resumed = await b.stub.ResumeSession(pb.SessionRef(session_id=sid))
        assert (resumed.last_frame_index, resumed.resumed) == (2, True)
        registry = b.server.servicer.metrics.registry
        assert registry.get_sample_value("fapc_sessions_resumed_total") == 1
        after = await get_map(b.stub, sid)
        for name in ("xyz", "color", "labels", "confidence", "observations"):
            np.testing.assert_array_equal(before[name], after[name])
        results, error = await stream(b.stub, sid, [request(f, sid) for f in frames[3:5]])
        assert error is None and [r.index for r in results] == [3, 4]


async def test_a_hung_store_does_not_hold_the_stop_past_its_grace(model, scan, frames,
                                                                   tmp_path):
    """Redis stopped mid-run (SIGSTOP: connections open, nothing answered): each drain
    snapshot would wait out the 5 s socket timeout; one after another, 4 sessions took
    20 s, past a Kubernetes termination grace. They are taken together, for the grace."""
    binary = redis_binary()
    if binary is None:
        pytest.skip("no redis-server here; CI runs this")
    proc, url = start_redis(binary, tmp_path)
    config = replace(make_config(), grace_s=1.0, snapshots=SnapshotConfig(
        store="redis", redis_url=url, every_frames=0,
        redis_prefix=f"fapc:test-hung:{os.getpid()}:"))
    server, port = await create_server(config, model=model, model_name="untrained")
    stopped = False
    try:
        async with grpc.aio.insecure_channel(f"127.0.0.1:{port}") as channel:
            stub = pb_grpc.SegmentationServiceStub(channel)
            for _ in range(4):
                sid = await new_session(stub, scan)
                await stream(stub, sid, [request(frames[0], sid)])
        proc.send_signal(signal.SIGSTOP)
        async with asyncio.timeout(4.5):  # a bound on the hang: under one socket timeout
            await server.stop()
        stopped = True
    finally:
        proc.send_signal(signal.SIGCONT)
        if not stopped:
            await server.stop(0)
        proc.terminate()
        proc.wait()


async def test_close_deletes_the_snapshot_unless_kept_and_idle_expiry_keeps_one(
        model, scan, frames, tmp_path):
    folder = tmp_path / "snaps"
    for keep in (False, True):
        async with serving(model, snap_config(tmp_path, every_frames=1,
                                              keep_on_close=keep)) as s:
            sid = await new_session(s.stub, scan)
            await stream(s.stub, sid, [request(frames[0], sid)])
            assert (folder / f"{sid}.snap").exists()
            await s.stub.CloseSession(pb.SessionRef(session_id=sid))
            assert (folder / f"{sid}.snap").exists() == keep
    async with serving(model, snap_config(tmp_path, every_frames=0)) as s:
        sid = await new_session(s.stub, scan)
        await stream(s.stub, sid, [request(f, sid) for f in frames[:2]])
        s.server.servicer.sessions.get(sid).last_active -= 10**6
        assert await s.server.servicer.expire_idle() == 1
        assert decode_snapshot((folder / f"{sid}.snap").read_bytes(), "t").last_index == 1
        _, error = await stream(s.stub, sid, [request(frames[2], sid)])  # a late frame:
        assert error.code() == grpc.StatusCode.NOT_FOUND  # told how to go on
        assert error.details() == (f"session {sid} was closed after the idle timeout (its "
                                   "snapshot is kept: ResumeSession continues it)")
        resumed = await s.stub.ResumeSession(pb.SessionRef(session_id=sid))
        assert (resumed.last_frame_index, resumed.resumed) == (1, True)


async def test_a_session_whose_final_snapshot_fails_stays_open_until_it_is_written(
        model, scan, frames, tmp_path):
    """Idle expiry and a kept close promise a snapshot to resume from: while the store
    cannot take it (here its volume is away), the session is kept, not thrown away."""
    folder, away = tmp_path / "snaps", tmp_path / "away"
    async with serving(model, snap_config(tmp_path, every_frames=0,
                                          keep_on_close=True)) as s:
        servicer = s.server.servicer
        idle, closing = await new_session(s.stub, scan), await new_session(s.stub, scan)
        for sid in (idle, closing):
            await stream(s.stub, sid, [request(f, sid) for f in frames[:3]])
        folder.rename(away)  # the store's volume unmounted
        servicer.sessions.get(idle).last_active -= 10**6
        assert await servicer.expire_idle() == 0
        with pytest.raises(grpc.aio.AioRpcError) as e:
            await s.stub.CloseSession(pb.SessionRef(session_id=closing))
        assert e.value.code() == grpc.StatusCode.UNAVAILABLE
        assert "stays open (nothing lost)" in e.value.details()
        for sid in (idle, closing):  # both still here, with their frames
            info = await s.stub.GetSession(pb.SessionRef(session_id=sid))
            assert (info.frames_processed, info.last_frame_index) == (3, 2)
        away.rename(folder)  # back: the reaper's next round and a retried close succeed
        assert await servicer.expire_idle() == 1
        await s.stub.CloseSession(pb.SessionRef(session_id=closing))
        assert servicer.sessions.sessions() == []
    async with serving(model, snap_config(tmp_path)) as s:
        for sid in (idle, closing):
            resumed = await s.stub.ResumeSession(pb.SessionRef(session_id=sid))
            assert (resumed.last_frame_index, resumed.resumed) == (2, True)


async def test_a_full_disk_keeps_the_previous_snapshot_and_the_session_going(
        model, scan, frames, tmp_path, monkeypatch):
    """ENOSPC while a snapshot is made durable (injected at fsync, where a full or
    over-quota volume reports it): no partial or temporary file, the last good snapshot
    stays, results say so (snapshot_index stuck), and the next write after space is
    freed lands."""
    folder = tmp_path / "snaps"
    async with serving(model, snap_config(tmp_path, every_frames=1)) as s:
        sid = await new_session(s.stub, scan)
        results, _ = await stream(s.stub, sid, [request(frames[0], sid)])
        assert results[0].snapshot_index == 0
        fsync = os.fsync

        def full(fd):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

        monkeypatch.setattr(os, "fsync", full)
        results, error = await stream(s.stub, sid, [request(f, sid) for f in frames[1:3]])
        assert error is None and [r.snapshot_index for r in results] == [0, 0]
        assert s.server.servicer.snapshots.failed == 2
        assert sorted(p.name for p in folder.iterdir()) == [f"{sid}.{x}"
                                                           for x in ("lock", "owner", "snap")]
        assert decode_snapshot((folder / f"{sid}.snap").read_bytes(), "t").last_index == 0
        monkeypatch.setattr(os, "fsync", fsync)
        results, error = await stream(s.stub, sid, [request(frames[3], sid)])
        assert error is None and results[0].snapshot_index == 3


def test_a_delete_is_made_durable_by_an_fsync_of_the_folder(tmp_path, monkeypatch):
    """Unlinks, like renames, live in the directory: without its fsync a power loss can
    bring a closed session's snapshot back."""
    store = LocalDirStore(tmp_path / "snaps")
    sid = "d" * 32
    epoch = store.claim(sid)
    store.put(sid, b"blob", epoch)
    synced, fsync = [], os.fsync

    def record(fd):
        synced.append(os.path.samestat(os.fstat(fd), os.stat(store.path)))
        fsync(fd)

    monkeypatch.setattr(os, "fsync", record)
    store.delete(sid, epoch)
    assert store.get(sid) is None and True in synced


async def test_a_corrupt_snapshot_is_data_loss_naming_the_checksum(model, scan, frames,
                                                                   tmp_path):
    config = snap_config(tmp_path, every_frames=1)
    async with serving(model, config) as s:
        sid = await new_session(s.stub, scan)
        await stream(s.stub, sid, [request(frames[0], sid)])
    path = tmp_path / "snaps" / f"{sid}.snap"
    blob = bytearray(path.read_bytes())
    blob[len(blob) // 2] ^= 0xFF
    path.write_bytes(bytes(blob))
    async with serving(model, config) as s:
        with pytest.raises(grpc.aio.AioRpcError) as e:
            await s.stub.ResumeSession(pb.SessionRef(session_id=sid))
        assert e.value.code() == grpc.StatusCode.DATA_LOSS
        assert "checksum mismatch" in e.value.details() and sid in e.value.details()


async def test_a_server_whose_redis_store_is_unreachable_does_not_start(model):
    url = f"redis://127.0.0.1:{free_port()}/0"
    config = replace(make_config(), snapshots=SnapshotConfig(store="redis", redis_url=url))
    with pytest.raises(OSError, match="cannot reach") as e:
        await create_server(config, model=model, model_name="untrained")
    assert url in str(e.value)


@pytest.mark.parametrize("path, why", [("/proc", "cannot write in it"),
                                       ("/proc/no/such", "cannot create it")])
async def test_a_server_whose_store_folder_cannot_be_written_does_not_start(model, path, why):
    """A read-only volume (procfs stands in: not writable even by root) used to pass the
    start and serve, and then fail every CreateSession."""
    config = replace(make_config(), snapshots=SnapshotConfig(store="dir", path=path))
    with pytest.raises(OSError, match=why) as e:
        await create_server(config, model=model, model_name="untrained")
    assert f"snapshot store {path}" in str(e.value)


# ------------------------------------------------------------------ races with a resume



async def test_a_resume_waiting_for_an_idle_close_resumes_the_closed_session_from_the_store(
        model, scan, frames, tmp_path):
    """ResumeSession found the session open here, then waited for its lock while the idle
    reaper closed it (its final snapshot written): it used to answer OK, resumed=false,
    for a session gone from this replica, and the client's next stream was NOT_FOUND
    although the store holds the session."""
    folder = tmp_path / "snaps"
    async with serving(model, snap_config(tmp_path, every_frames=0)) as s:
        servicer = s.server.servicer
        sid = await new_session(s.stub, scan)
        await stream(s.stub, sid, [request(f, sid) for f in frames[:2]])
        servicer.sessions.get(sid).last_active -= 10**6
        with store_lock_held(folder, sid):  # the final snapshot's write waits for it
            reaping = asyncio.create_task(servicer.expire_idle())
            while not servicer.sessions.get(sid).busy:  # its actor writes the final snapshot
                await asyncio.sleep(0.01)
            resuming = asyncio.ensure_future(
                s.stub.ResumeSession(pb.SessionRef(session_id=sid)))
            await asyncio.sleep(0.5)  # the resume now waits for the close in progress
        assert await reaping == 1
        resumed = await resuming
        assert (resumed.last_frame_index, resumed.resumed) == (1, True)
        results, error = await stream(s.stub, sid, [request(f, sid) for f in frames[2:4]])
        assert error is None and [r.index for r in results] == [2, 3]


async def test_rejected_frames_alone_are_in_the_next_snapshot(model, scan, frames, tmp_path):
    """A frame rejected after the last snapshot changes the session's counters only: the
    drain's snapshot used to be skipped as "nothing new", and the resumed session had
    fewer frames_rejected than the one that drained."""
    config = snap_config(tmp_path, every_frames=1)
    async with serving(model, config) as a:
        sid = await new_session(a.stub, scan, frame_errors="report")
        bad = request(frames[2], sid)
        bad.depth.data = b"not a png"
        results, error = await stream(a.stub, sid, [request(frames[0], sid),
                                                    request(frames[1], sid), bad])
        assert error is None and results[-1].status == pb.FRAME_STATUS_REJECTED
        before = await a.stub.GetSession(pb.SessionRef(session_id=sid))
        assert before.frames_rejected == 1
        await a.server.servicer.drain()
    async with serving(model, config) as b:
        await b.stub.ResumeSession(pb.SessionRef(session_id=sid))
        after = await b.stub.GetSession(pb.SessionRef(session_id=sid))
        assert (after.frames_processed, after.frames_rejected, after.last_frame_index) == (
            before.frames_processed, before.frames_rejected, before.last_frame_index)


async def test_a_stream_attaching_while_the_drain_begins_fuses_nothing_after_it(
        model, scan, frames, tmp_path):
    """A StreamFrames that passed the draining check and was still checking the session's
    epoch (a store read, queued on busy workers) when the drain began used to attach
    after the drain had ended the streams and snapshotted the sessions: its frames were
    fused and acknowledged on a replica about to stop, in no snapshot."""
    config = replace(snap_config(tmp_path, every_frames=0),
                     workers=replace(make_config().workers, workers=1))
    async with serving(model, config) as s:
        servicer = s.server.servicer
        sid = await new_session(s.stub, scan)
        await stream(s.stub, sid, [request(frames[0], sid)])
        held = WorkersHeld(servicer)  # the one worker busy, as with another session's step
        try:
            attaching = asyncio.ensure_future(
                stream(s.stub, sid, [request(f, sid) for f in frames[1:4]]))
            await asyncio.sleep(0.5)  # its epoch check waits behind the busy worker
            draining = asyncio.create_task(servicer.drain())
            await asyncio.sleep(0.2)
        finally:
            held.release()
        await draining
        results, error = await attaching
        snap = decode_snapshot((tmp_path / "snaps" / f"{sid}.snap").read_bytes(), "t")
        acknowledged = [r.index for r in results]
        assert all(i <= snap.last_index for i in acknowledged), (acknowledged, snap.last_index)
        assert error is not None and error.code() == grpc.StatusCode.UNAVAILABLE


async def test_a_session_created_while_the_drain_begins_is_refused_not_left_unresumable(
        model, scan, frames, tmp_path):
    """CreateSession still claiming the new id in the store (waiting for its lock) when
    the drain began: the drain skipped the session (not claimed yet), then the call
    answered OK with an id whose session was in no snapshot, so the client's resume on
    another replica was NOT_FOUND."""
    folder, proposed = tmp_path / "snaps", "c" * 32
    config = snap_config(tmp_path, every_frames=0)
    async with serving(model, config) as a:
        servicer = a.server.servicer
        with store_lock_held(folder, proposed):  # the claim waits for it
            creating = asyncio.ensure_future(a.stub.CreateSession(
                session_config(scan.intrinsics, points_per_frame=256),
                metadata=((HEADER, proposed),)))
            while not servicer.sessions.sessions():
                await asyncio.sleep(0.01)
            await servicer.drain()
        try:
            created = await creating
        except grpc.aio.AioRpcError as e:
            assert e.code() == grpc.StatusCode.UNAVAILABLE and "draining" in e.details()
            assert servicer.sessions.sessions() == []
            assert not (folder / f"{proposed}.owner").exists()  # its claim released
            return
    async with serving(model, config) as b:  # the id it answered resumes elsewhere
        resumed = await b.stub.ResumeSession(pb.SessionRef(session_id=created.session_id))
        assert resumed.resumed


async def test_a_session_active_again_while_the_reaper_works_is_not_closed_as_idle(
        model, scan, frames, tmp_path):
    """The idle reaper lists the idle sessions, then closes them one after another, each
    after its final snapshot (a store write). A session that a client streamed to in the
    meantime used to be closed all the same, its stream's next frame NOT_FOUND ("closed
    after the idle timeout") while the client was sending frames."""
    folder = tmp_path / "snaps"
    async with serving(model, snap_config(tmp_path, every_frames=0)) as s:
        servicer = s.server.servicer
        first, second = await new_session(s.stub, scan), await new_session(s.stub, scan)
        for sid in (first, second):
            await stream(s.stub, sid, [request(frames[0], sid)])
            servicer.sessions.get(sid).last_active -= 10**6
        with store_lock_held(folder, first):  # the first one's final snapshot waits
            reaping = asyncio.create_task(servicer.expire_idle())
            while not servicer.sessions.get(first).busy:
                await asyncio.sleep(0.01)
            results, error = await stream(s.stub, second,
                                          [request(f, second) for f in frames[1:3]])
            assert error is None and [r.index for r in results] == [1, 2]
        assert await reaping == 1
        info = await s.stub.GetSession(pb.SessionRef(session_id=second))
        assert (info.frames_processed, info.last_frame_index) == (3, 2)
