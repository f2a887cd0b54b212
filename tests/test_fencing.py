"""Fencing tokens: a replica that lost a session cannot overwrite its new owner's snapshot.

Store level (a folder and a real Redis): claims count up atomically, also from threads
and from two processes; a write or delete with a stale epoch is refused and leaves the
stored bytes as they were. Service level, real grpc.aio servers on free ports sharing
one store: replica A serves a session, replica B resumes it and fuses more frames, then
A writes (its periodic policy, a drain, idle expiry, a close): A is fenced, its stream
ends FAILED_PRECONDITION, the store keeps B's snapshot and a third replica resuming it
gets B's map. Before any write, A's reads and new streams find the claim too and are
refused the same way; an unreachable store fences nobody. A snapshot written before
fencing (no epoch, no ownership record) resumes.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
import json
import shutil
import struct
import subprocess
import sys
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace

import grpc
import numpy as np
import pytest
from _redis import redis_binary, start_redis
from _servers import (
    HEADER,
    POINTS,
    get_map,
    make_config,
    new_session,
    request,
    serving,
    store_lock_held,
    stream,
)

from fapc.client import session_config
from fapc.data.synthetic import SyntheticScan
from fapc.server.config import SnapshotConfig
from fapc.server.errors import SnapshotFenced, SnapshotStoreError
from fapc.server.snapshot_redis import RedisStore, redacted
from fapc.server.snapshots import MAGIC, LocalDirStore, decode_snapshot
from fapc.v1 import service_pb2 as pb

SID = "f" * 32


@pytest.fixture(scope="module")
def scan():
    return SyntheticScan(5, num_frames=10, width=80, height=60)


@pytest.fixture(scope="module")
def frames(scan):
    return list(scan)


@pytest.fixture(params=["dir", "redis"])
def snapshots(request, tmp_path) -> SnapshotConfig:
    """The shared store's settings: a folder, or a real Redis under a fresh key prefix."""
    # fence_check_s 0: these tests see what writes and reads find; the periodic check of
    # attached streams has its own test
    if request.param == "dir":
        return SnapshotConfig(store="dir", path=str(tmp_path / "store"), every_frames=2,
                              fence_check_s=0)
    url = request.getfixturevalue("redis_url")
    return SnapshotConfig(store="redis", redis_url=url, every_frames=2, fence_check_s=0,
                          redis_prefix=f"fapc:test-fencing:{uuid.uuid4().hex}:")


def open_store(config: SnapshotConfig):
    if config.store == "dir":
        return LocalDirStore(config.path)
    return RedisStore(config.redis_url, prefix=config.redis_prefix, ttl_s=config.ttl_s)


# ------------------------------------------------------------------ store level


def test_claims_count_up_and_a_stale_write_or_delete_changes_nothing(snapshots):
    store = open_store(snapshots)
    assert store.current(SID) == 0  # never claimed
    with pytest.raises(SnapshotFenced):
        store.put(SID, b"unclaimed", 1)
    assert store.get(SID) is None
    first = store.claim(SID)
    store.put(SID, b"first owner", first)
    second = store.claim(SID)
    assert (first, second, store.current(SID)) == (1, 2, 2)
    for stale_write in (lambda: store.put(SID, b"stale", first),
                        lambda: store.delete(SID, first)):
        with pytest.raises(SnapshotFenced) as e:
            stale_write()
        assert (e.value.session_id, e.value.epoch, e.value.current) == (SID, 1, 2)
        assert SID in str(e.value) and "epoch 2" in str(e.value) and "epoch 1" in str(e.value)
        assert store.get(SID) == b"first owner" and store.current(SID) == 2
    store.put(SID, b"second owner", second)
    assert store.get(SID) == b"second owner"
    store.delete(SID, second)
    assert store.get(SID) is None and store.current(SID) == 0


def test_claim_unused_takes_only_an_id_the_store_has_no_record_of(snapshots):
    store = open_store(snapshots)
    fresh, known = "1" * 32, "2" * 32
    store.claim(known)
    assert store.claim_unused(fresh) and store.current(fresh) == 1
    assert not store.claim_unused(fresh) and store.current(fresh) == 1  # nothing written
    assert not store.claim_unused(known) and store.current(known) == 1
    store.put(fresh, b"snap", 1)
    store.delete(fresh, 1)  # a closed session's id is unused again
    assert store.claim_unused(fresh)


@pytest.mark.parametrize("url, shown", [
    ("redis://:pw@h:1/0", "redis://:***@h:1/0"), ("redis://u:pw@h/2", "redis://u:***@h/2"),
    ("redis://h:1/0", "redis://h:1/0"), ("rediss://u@h:1", "rediss://u@h:1")])
def test_a_redis_url_is_shown_without_its_password(url, shown):
    assert redacted(url) == shown


def test_the_redis_password_is_in_no_description_or_error(tmp_path):
    binary = redis_binary()
    if binary is None:
        pytest.skip("no redis-server here; CI runs this")
    proc, url = start_redis(binary, tmp_path, password="s3cret-pw")
    try:
        store = RedisStore(url)
        store.claim(SID)  # the password works
        assert "s3cret-pw" not in store.describe() and ":***@" in store.describe()
    finally:
        proc.terminate()
        proc.wait()
    with pytest.raises(SnapshotStoreError) as e:  # what a client's UNAVAILABLE carries
        store.claim(SID)
    assert "s3cret-pw" not in str(e.value) and ":***@" in str(e.value)


def test_currents_reads_every_epoch_at_once_and_names_a_damaged_one(snapshots):
    store = open_store(snapshots)
    a, b, never, damaged = ("a" * 24, "b" * 24, "c" * 24, "d" * 24)
    for sid in (a, b, b, damaged):
        store.claim(sid)
    assert store.currents([]) == []
    assert store.currents([a, b, never]) == [store.current(a), 2, 0] == [1, 2, 0]
    if snapshots.store == "dir":
        store.owner_file(damaged).write_text("not a record")
    else:
        store._redis.set(store.owner_key(damaged), b"x")
    with pytest.raises(SnapshotStoreError):
        store.current(damaged)
    assert store.currents([a, damaged, b]) == [1, None, 2]  # only that one unknown


def test_a_folder_store_whose_folder_is_gone_reads_as_an_error_not_as_unclaimed(tmp_path):
    """An unmounted volume must not read as "epoch 0", which would fence every session."""
    store = LocalDirStore(tmp_path / "store")
    store.claim(SID)
    shutil.rmtree(tmp_path / "store")
    with pytest.raises(SnapshotStoreError, match="folder is gone"):
        store.current(SID)
    with pytest.raises(SnapshotStoreError, match="folder is gone"):
        store.currents([SID])


def test_a_refused_folder_write_leaves_no_temporary_file(tmp_path):
    store = LocalDirStore(tmp_path)
    store.put(SID, b"one", store.claim(SID))
    store.claim(SID)
    with pytest.raises(SnapshotFenced):
        store.put(SID, b"two", 1)
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"{SID}.{x}"
                                                          for x in ("lock", "owner", "snap")]
    (tmp_path / f"{SID}.owner").write_text("not a record")
    with pytest.raises(OSError, match="ownership record"):
        store.claim(SID)  # a damaged record is an error, never read as "no owner"


def test_redis_epochs_expire_with_their_snapshots(redis_url):
    store = RedisStore(redis_url, prefix=f"fapc:test-fencing:{uuid.uuid4().hex}:", ttl_s=60)
    epoch = store.claim(SID)
    assert 0 < store._redis.pttl(store.owner_key(SID)) <= 60_000
    store.put(SID, b"x", epoch)
    assert 0 < store._redis.pttl(store.key(SID)) <= 60_000
    assert 0 < store._redis.pttl(store.owner_key(SID)) <= 60_000


def test_a_redis_claim_gives_the_snapshot_its_time_to_live_again(redis_url):
    """A resume claims the session and reads its snapshot; until the new owner writes,
    that snapshot is the session's only copy, and it kept the old writer's expiry."""
    store = RedisStore(redis_url, prefix=f"fapc:test-fencing:{uuid.uuid4().hex}:", ttl_s=60)
    store.put(SID, b"x", store.claim(SID))
    store._redis.pexpire(store.key(SID), 500)  # the old writer's last put, long ago
    store.claim(SID)  # the resume
    assert store._redis.pttl(store.key(SID)) > 50_000
    assert store.get(SID) == b"x"


def test_a_redis_store_without_expiry_keeps_the_epoch_a_store_with_one_claimed(redis_url):
    """Replicas rolled from ttl_s > 0 to ttl_s 0 (or running both): a write without expiry
    made its snapshot permanent but left the epoch the expiry an earlier claim or write
    gave it, so the epoch vanished under a live session, whose next write was refused as
    "closed or expired by another replica" (the session dropped, its frames since lost)."""
    prefix = f"fapc:test-fencing:{uuid.uuid4().hex}:"
    expiring, lasting = (RedisStore(redis_url, prefix=prefix, ttl_s=t) for t in (0.3, 0))
    epoch = expiring.claim(SID)
    expiring.put(SID, b"one", epoch)
    lasting.put(SID, b"two", epoch)  # the session's replica now runs ttl_s 0
    resumed = expiring.claim(SID)  # ... and a resume on one that still expires
    lasting.put(SID, b"three", resumed)
    time.sleep(0.5)
    lasting.put(SID, b"four", resumed)  # not fenced: the epoch is still there
    assert (lasting.get(SID), lasting.current(SID)) == (b"four", resumed)


def test_concurrent_claims_from_threads_never_share_an_epoch(snapshots):
    store = open_store(snapshots)
    with ThreadPoolExecutor(8) as pool:
        epochs = list(pool.map(lambda _: store.claim(SID), range(200)))
    assert sorted(epochs) == list(range(1, 201))


CLAIMER = """
import os, sys, time
from fapc.server.snapshots import LocalDirStore
store, go, n = LocalDirStore(sys.argv[1]), sys.argv[2], int(sys.argv[3])
while not os.path.exists(go):
    time.sleep(0.002)
print(" ".join(str(store.claim("shared")) for _ in range(n)))
"""


def test_concurrent_claims_from_two_processes_never_share_an_epoch(tmp_path):
    go, n = tmp_path / "go", 60
    procs = [subprocess.Popen([sys.executable, "-c", CLAIMER, str(tmp_path / "store"), str(go),
                               str(n)], stdout=subprocess.PIPE, text=True) for _ in range(2)]
    go.touch()  # both start claiming together
    outs = [p.communicate(timeout=120)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0]
    mine = [[int(x) for x in out.split()] for out in outs]
    assert all(e == sorted(e) for e in mine)  # each process sees its epochs increase
    assert sorted(mine[0] + mine[1]) == list(range(1, 2 * n + 1))


# ------------------------------------------------------------------ service level


class OpenStream:
    """A StreamFrames call whose requests the test sends one at a time."""

    def __init__(self, stub, sid: str):
        self.queue: asyncio.Queue = asyncio.Queue()

        async def requests():
            while (item := await self.queue.get()) is not None:
                yield item

        self.call = stub.StreamFrames(requests(), metadata=((HEADER, sid),))

    async def frame(self, req) -> pb.FrameResult:
        await self.queue.put(req)
        return await self.call.read()

    async def status(self, bound_s: float = 60.0) -> tuple[grpc.StatusCode, str, tuple]:
        """How the call ended (``bound_s``: a bound on a hang, not a timing assertion)."""
        try:
            async with asyncio.timeout(bound_s):
                with contextlib.suppress(grpc.aio.AioRpcError):
                    while await self.call.read() is not grpc.aio.EOF:
                        pass
        except TimeoutError:
            self.call.cancel()
            raise AssertionError(f"the stream did not end within {bound_s} s") from None
        return (await self.call.code(), await self.call.details(),
                tuple(await self.call.trailing_metadata() or ()))


def config_with(snapshots: SnapshotConfig):
    return replace(make_config(), snapshots=snapshots)


def fenced_count(served, why: str) -> float | None:
    return served.server.servicer.metrics.registry.get_sample_value(
        "fapc_snapshots_fenced_total", {"why": why})


async def a_then_b(a, b, scan, frames) -> tuple[str, OpenStream, dict]:
    """A serves frames 0-3 (snapshots after 1 and 3) and keeps its stream open; B resumes
    the session and fuses 4-7 (snapshots after 5 and 7). Returns (id, A's stream, B's map)."""
    sid = await new_session(a.stub, scan)
    on_a = OpenStream(a.stub, sid)
    results = [await on_a.frame(request(f, sid)) for f in frames[:4]]
    assert [r.index for r in results] == [0, 1, 2, 3] and results[-1].snapshot_index == 3
    resumed = await b.stub.ResumeSession(pb.SessionRef(session_id=sid))
    assert (resumed.last_frame_index, resumed.resumed) == (3, True)
    results, error = await stream(b.stub, sid, [request(f, sid) for f in frames[4:8]])
    assert error is None and results[-1].snapshot_index == 7
    return sid, on_a, await get_map(b.stub, sid)


async def a_writes(a, on_a: OpenStream, sid: str, frames, how: str) -> tuple[str, str]:
    """A, which lost the session to B, fuses frame 4 of its own and then writes (``how``).
    Returns the status code name and message A answered the write with."""
    assert (await on_a.frame(request(frames[4], sid))).index == 4
    if how == "periodic":  # frame 5 makes two since A's last snapshot: due
        await on_a.queue.put(request(frames[5], sid))
        code, details, _ = await on_a.status()
        return code.name, details
    if how == "drain":
        await a.server.servicer.drain()
        code, details, trailers = await on_a.status()
        assert ("x-fapc-resume", "1") not in trailers  # not "resume elsewhere": it moved
        return code.name, details
    await on_a.queue.put(None)  # the client ends A's stream: the session stays open on A
    assert (await on_a.status())[0] == grpc.StatusCode.OK
    if how == "idle":
        a.server.servicer.sessions.get(sid).last_active -= 10**6
        assert await a.server.servicer.expire_idle() == 1
        return "", ""
    with pytest.raises(grpc.aio.AioRpcError) as e:
        await a.stub.CloseSession(pb.SessionRef(session_id=sid))
    return e.value.code().name, e.value.details()


@pytest.mark.parametrize("how", ["periodic", "drain", "idle", "close"])
async def test_a_replica_that_lost_the_session_cannot_overwrite_the_new_owners_snapshot(
        model, scan, frames, snapshots, how):
    config = config_with(snapshots)
    async with serving(model, config) as a, serving(model, config) as b:
        sid, on_a, b_map = await a_then_b(a, b, scan, frames)
        code, details = await a_writes(a, on_a, sid, frames, how)
        if how != "idle":  # the idle reaper has no caller to answer
            assert code == "FAILED_PRECONDITION"
            assert details == f"session {sid} is now served by another replica (epoch 2 > 1)"
        assert fenced_count(a, "close" if how == "close" else how) == 1
        with pytest.raises(grpc.aio.AioRpcError) as e:  # dropped from A's memory
            await a.stub.GetSession(pb.SessionRef(session_id=sid))
        assert e.value.code() == grpc.StatusCode.NOT_FOUND
        assert "moved to another replica (epoch 2 > 1)" in e.value.details()
        assert a.server.servicer.sessions.sessions() == []
        snap = decode_snapshot(open_store(snapshots).get(sid), "test")
        assert (snap.last_index, snap.frames_processed, snap.epoch) == (7, 8, 2)  # B's
    async with serving(model, config) as c:
        resumed = await c.stub.ResumeSession(pb.SessionRef(session_id=sid))
        assert (resumed.last_frame_index, resumed.resumed) == (7, True)
        c_map = await get_map(c.stub, sid)
    for name in ("xyz", "color", "labels", "confidence", "observations"):
        np.testing.assert_array_equal(c_map[name], b_map[name], err_msg=name)


async def test_a_new_session_never_takes_an_id_known_to_the_store(model, scan, frames,
                                                                   snapshots):
    """A proposed id live on another replica (or resumable from the store after its idle
    timeout) is not adopted: claiming it would fence that session out."""
    config = config_with(snapshots)
    async with serving(model, config) as a, serving(model, config) as b:
        sid = await new_session(a.stub, scan)
        on_a = OpenStream(a.stub, sid)
        assert (await on_a.frame(request(frames[0], sid))).snapshot_index == 0
        call = b.stub.CreateSession(session_config(scan.intrinsics, points_per_frame=POINTS),
                                    metadata=((HEADER, sid),))
        other = (await call).session_id
        assert other != sid and len(other) == 32
        assert (await on_a.frame(request(frames[1], sid))).index == 1  # A still serves it
        store = open_store(snapshots)
        assert (store.current(sid), store.current(other)) == (1, 1)
        free = "9" * 32  # an id nobody used is adopted as before
        adopted = await b.stub.CreateSession(session_config(scan.intrinsics),
                                             metadata=((HEADER, free),))
        assert adopted.session_id == free
        await on_a.queue.put(None)
        assert (await on_a.status())[0] == grpc.StatusCode.OK
        a.server.servicer.sessions.get(sid).last_active -= 10**6
        assert await a.server.servicer.expire_idle() == 1  # its snapshot stays, resumable
    async with serving(model, config) as c:
        again = await c.stub.CreateSession(session_config(scan.intrinsics),
                                           metadata=((HEADER, sid),))
        assert again.session_id != sid
        resumed = await c.stub.ResumeSession(pb.SessionRef(session_id=sid))
        assert (resumed.last_frame_index, resumed.resumed) == (1, True)


async def test_resuming_on_the_replica_that_lost_the_session_takes_the_stores_state(
        model, scan, frames, snapshots):
    """A still has the session open but stale: its ResumeSession drops that copy and
    restores B's snapshot (claiming epoch 3), and now B is the one fenced."""
    config = config_with(snapshots)
    async with serving(model, config) as a, serving(model, config) as b:
        sid, on_a, b_map = await a_then_b(a, b, scan, frames)
        await on_a.queue.put(None)
        again = await a.stub.ResumeSession(pb.SessionRef(session_id=sid))
        assert (again.last_frame_index, again.resumed) == (7, True)
        for name in ("xyz", "labels", "observations"):
            np.testing.assert_array_equal((await get_map(a.stub, sid))[name], b_map[name])
        assert fenced_count(a, "resume") == 1
        results, error = await stream(b.stub, sid, [request(f, sid) for f in frames[8:10]])
        assert results == []  # B's new stream finds the claim before fusing a frame
        assert error.code() == grpc.StatusCode.FAILED_PRECONDITION
        assert "another replica (epoch 3 > 2)" in error.details()
        assert fenced_count(b, "stream") == 1
        assert decode_snapshot(open_store(snapshots).get(sid), "t").last_index == 7


async def a_reads(a, sid: str, frames, call: str) -> None:
    """One call of ``call`` to A for ``sid`` (raises its AioRpcError)."""
    if call == "GetSession":
        await a.stub.GetSession(pb.SessionRef(session_id=sid))
    elif call == "GetMap":
        await get_map(a.stub, sid)
    else:
        results, error = await stream(a.stub, sid, [request(frames[8], sid)])
        assert results == []  # no frame was fused on the stale copy
        raise error


@pytest.mark.parametrize(("call", "why"), [("GetSession", "read"), ("GetMap", "read"),
                                           ("StreamFrames", "stream")])
async def test_a_replica_that_lost_the_session_answers_no_call_from_its_stale_copy(
        model, scan, frames, snapshots, call, why):
    """A has written nothing since B's claim, so no write has fenced it yet: a read or a
    new stream finds the store's epoch moved on (one store read), is refused and drops
    A's copy, instead of answering A's stale map or fusing frames that would be lost."""
    config = config_with(snapshots)
    async with serving(model, config) as a, serving(model, config) as b:
        sid, on_a, b_map = await a_then_b(a, b, scan, frames)
        await on_a.queue.put(None)  # the client left A: the session stays open there
        assert (await on_a.status())[0] == grpc.StatusCode.OK
        with pytest.raises(grpc.aio.AioRpcError) as e:
            await a_reads(a, sid, frames, call)
        assert e.value.code() == grpc.StatusCode.FAILED_PRECONDITION
        assert e.value.details() == f"session {sid} is now served by another replica (epoch 2 > 1)"
        assert fenced_count(a, why) == 1
        assert a.server.servicer.sessions.sessions() == []  # dropped from A's memory
        with pytest.raises(grpc.aio.AioRpcError) as e:
            await a_reads(a, sid, frames, call)
        assert e.value.code() == grpc.StatusCode.NOT_FOUND
        assert "moved to another replica (epoch 2 > 1)" in e.value.details()
        assert decode_snapshot(open_store(snapshots).get(sid), "t").last_index == 7  # B's
        np.testing.assert_array_equal((await get_map(b.stub, sid))["labels"], b_map["labels"])


async def test_a_replica_that_lost_the_session_no_longer_lists_it(model, scan, frames,
                                                                   snapshots):
    config = config_with(snapshots)
    async with serving(model, config) as a, serving(model, config) as b:
        mine = await new_session(a.stub, scan)  # stays A's
        sid, on_a, _ = await a_then_b(a, b, scan, frames)
        await on_a.queue.put(None)
        assert (await on_a.status())[0] == grpc.StatusCode.OK
        listed = await a.stub.ListSessions(pb.ListSessionsRequest())
        assert [s.session_id for s in listed.sessions] == [mine]
        assert fenced_count(a, "read") == 1
        assert [s.id for s in a.server.servicer.sessions.sessions()] == [mine]
        listed = await b.stub.ListSessions(pb.ListSessionsRequest())
        assert [s.session_id for s in listed.sessions] == [sid]


async def test_a_stream_left_attached_to_the_replica_that_lost_the_session_is_ended(
        model, scan, frames, snapshots):
    """The client's stream stays open on A, sending nothing, while B resumes the session:
    A's periodic check of its attached streams (one store request) finds B's claim, ends
    the stream FAILED_PRECONDITION and drops A's copy, without waiting for a write."""
    config = config_with(replace(snapshots, fence_check_s=0.2))
    async with serving(model, config) as a, serving(model, config) as b:
        mine = await new_session(a.stub, scan)
        still_mine = OpenStream(a.stub, mine)  # attached to A and still A's: left alone
        assert (await still_mine.frame(request(frames[0], mine))).index == 0
        sid, on_a, _ = await a_then_b(a, b, scan, frames)
        code, details, trailers = await on_a.status(bound_s=30)
        assert code == grpc.StatusCode.FAILED_PRECONDITION
        assert details == f"session {sid} is now served by another replica (epoch 2 > 1)"
        assert ("x-fapc-resume", "1") not in trailers
        assert fenced_count(a, "attached") == 1
        assert [s.id for s in a.server.servicer.sessions.sessions()] == [mine]
        assert (await still_mine.frame(request(frames[1], mine))).index == 1
        await still_mine.queue.put(None)
        assert (await still_mine.status())[0] == grpc.StatusCode.OK
        assert decode_snapshot(open_store(snapshots).get(sid), "t").last_index == 7  # B's


def test_the_attached_stream_check_is_configurable_and_checked():
    assert SnapshotConfig().fence_check_s == 2.0
    with pytest.raises(ValueError, match="fence_check_s must be a finite number >= 0"):
        SnapshotConfig(store="dir", path="x", fence_check_s=-1)


async def test_reads_of_a_session_nobody_else_claimed_are_answered(model, scan, frames,
                                                                  snapshots):
    """The check costs the owner nothing but the store read: its reads and a new stream
    are served, and nothing is counted as fenced."""
    config = config_with(snapshots)
    async with serving(model, config) as a:
        sid = await new_session(a.stub, scan)
        results, error = await stream(a.stub, sid, [request(f, sid) for f in frames[:2]])
        assert error is None and len(results) == 2
        info = await a.stub.GetSession(pb.SessionRef(session_id=sid))
        assert info.frames_processed == 2
        assert len((await get_map(a.stub, sid))["labels"]) == info.map_points > 0
        results, error = await stream(a.stub, sid, [request(frames[2], sid)])
        assert error is None and [r.index for r in results] == [2]
        listed = await a.stub.ListSessions(pb.ListSessionsRequest())
        assert [s.session_id for s in listed.sessions] == [sid]
        assert all(fenced_count(a, why) is None for why in ("read", "stream", "resume"))


async def test_an_unreachable_store_fences_nobody(model, scan, frames, tmp_path):
    """The epoch check cannot reach the store (its Redis is gone): the replica keeps the
    session and answers from memory, as it does when a write fails."""
    binary = redis_binary()
    if binary is None:
        pytest.skip("no redis-server here (apt-get install redis-server); CI runs this")
    proc, url = start_redis(binary, tmp_path)
    config = config_with(SnapshotConfig(store="redis", redis_url=url, every_frames=100))
    try:
        async with serving(model, config) as a:
            sid = await new_session(a.stub, scan)
            results, error = await stream(a.stub, sid, [request(f, sid) for f in frames[:2]])
            assert error is None and len(results) == 2
            other = await new_session(a.stub, scan)
            attached = OpenStream(a.stub, other)
            assert (await attached.frame(request(frames[0], other))).index == 0
            proc.kill()
            proc.wait(10)
            assert await a.server.servicer.check_streams() == 0  # attached streams kept too
            assert (await attached.frame(request(frames[1], other))).index == 1
            await attached.queue.put(None)
            assert (await attached.status())[0] == grpc.StatusCode.OK
            info = await a.stub.GetSession(pb.SessionRef(session_id=sid))
            assert info.frames_processed == 2
            assert len((await get_map(a.stub, sid))["labels"]) == info.map_points > 0
            results, error = await stream(a.stub, sid, [request(frames[2], sid)])
            assert error is None and [r.index for r in results] == [2]
            listed = await a.stub.ListSessions(pb.ListSessionsRequest())
            assert sorted(s.session_id for s in listed.sessions) == sorted([sid, other])
            assert a.server.servicer.sessions.get(sid).fenced is None
    finally:
        proc.kill()
        proc.wait(10)


def without_epoch(blob: bytes) -> bytes:
    """``blob`` as a server before fencing wrote it: the same layout, no ``epoch`` key."""
    rest = blob[len(MAGIC) + 32:]
    (size,) = struct.unpack("<I", rest[:4])
    header = json.loads(rest[4:4 + size])
    del header["epoch"]
    packed = json.dumps(header, sort_keys=True).encode()
    rest = struct.pack("<I", len(packed)) + packed + rest[4 + size:]
    return MAGIC + hashlib.sha256(rest).digest() + rest


def as_before_fencing(store, sid: str) -> bytes:
    """Rewrite the session's stored snapshot as one from before fencing: epoch 0 in the
    blob and no ownership record in the store; the blob written."""
    old = without_epoch(store.get(sid))
    store.delete(sid, store.current(sid))  # no ownership record, as before fencing
    if isinstance(store, LocalDirStore):
        store.file(sid).write_bytes(old)
    else:
        store._redis.set(store.key(sid), old)
    return old


async def test_a_snapshot_from_before_fencing_still_resumes(model, scan, frames, snapshots):
    config = config_with(snapshots)
    store = open_store(snapshots)
    async with serving(model, config) as a:
        sid = await new_session(a.stub, scan)
        await stream(a.stub, sid, [request(f, sid) for f in frames[:2]])
        before = await get_map(a.stub, sid)
    old = as_before_fencing(store, sid)
    assert decode_snapshot(old, "old").epoch == 0 and store.current(sid) == 0
    async with serving(model, config) as b:
        with pytest.raises(grpc.aio.AioRpcError) as e:  # a refused resume claims nothing
            await b.stub.ResumeSession(pb.SessionRef(session_id="e" * 32))
        assert e.value.code() == grpc.StatusCode.NOT_FOUND and store.current("e" * 32) == 0
        resumed = await b.stub.ResumeSession(pb.SessionRef(session_id=sid))
        assert (resumed.last_frame_index, resumed.resumed) == (1, True)
        np.testing.assert_array_equal((await get_map(b.stub, sid))["xyz"], before["xyz"])
        results, error = await stream(b.stub, sid, [request(f, sid) for f in frames[2:4]])
        assert error is None and results[-1].snapshot_index == 3
    snap = decode_snapshot(store.get(sid), "new")
    assert (snap.last_index, snap.epoch, store.current(sid)) == (3, 1, 1)


async def test_two_detections_in_flight_together_count_the_lost_session_once(
        model, scan, frames, snapshots):
    """Both epoch reads are in flight before either answer is handled, as when the
    attached-stream check and a ListSessions find the same session claimed elsewhere."""
    config = config_with(replace(snapshots, fence_check_s=0))
    async with serving(model, config) as a, serving(model, config) as b:
        sid, on_a, _ = await a_then_b(a, b, scan, frames)
        session = a.server.servicer.sessions.get(sid)
        servicer = a.server.servicer
        kept = await asyncio.gather(
            servicer.check_many([session], "attached", background=True),
            servicer.check_many([session], "read"))
        assert kept == [[False], [False]]
        assert (fenced_count(a, "attached") or 0) + (fenced_count(a, "read") or 0) == 1
        assert (await on_a.status())[0] == grpc.StatusCode.FAILED_PRECONDITION
        assert a.server.servicer.sessions.sessions() == []


async def test_a_new_session_never_takes_the_id_of_a_snapshot_from_before_fencing(
        model, scan, frames, snapshots):
    """A snapshot written before fencing has no ownership record, but it is a session
    resumable from the store all the same: a CreateSession proposing its id used to be
    given that id (epoch 1), and its first snapshot overwrote the stored session."""
    config = config_with(snapshots)
    store = open_store(snapshots)
    async with serving(model, config) as a:
        sid = await new_session(a.stub, scan)
        await stream(a.stub, sid, [request(f, sid) for f in frames[:2]])
    old = as_before_fencing(store, sid)
    async with serving(model, config) as b:
        created = await b.stub.CreateSession(
            session_config(scan.intrinsics, points_per_frame=POINTS), metadata=((HEADER, sid),))
        new = created.session_id
        await stream(b.stub, new, [request(f, new) for f in frames[5:7]])
        assert new != sid
    assert store.get(sid) == old  # the old session is as it was stored
    async with serving(model, config) as c:
        resumed = await c.stub.ResumeSession(pb.SessionRef(session_id=sid))
        assert (resumed.last_frame_index, resumed.resumed) == (1, True)


async def test_a_kept_close_on_the_replica_that_lost_the_session_is_refused(
        model, scan, frames, snapshots):
    """keep_on_close, and nothing new on A since its last snapshot: the close writes
    nothing, so no write was there to be fenced, and A answered OK, "closed", for a
    session B serves."""
    config = config_with(replace(snapshots, keep_on_close=True, every_frames=1))
    async with serving(model, config) as a, serving(model, config) as b:
        sid = await new_session(a.stub, scan)
        await stream(a.stub, sid, [request(f, sid) for f in frames[:2]])
        await b.stub.ResumeSession(pb.SessionRef(session_id=sid))
        with pytest.raises(grpc.aio.AioRpcError) as e:
            await a.stub.CloseSession(pb.SessionRef(session_id=sid))
        assert e.value.code() == grpc.StatusCode.FAILED_PRECONDITION
        assert "now served by another replica" in e.value.details()
        info = await b.stub.GetSession(pb.SessionRef(session_id=sid))
        assert info.last_frame_index == 1


async def test_a_resume_that_finds_no_point_room_after_its_claim_fences_nobody(
        model, scan, frames, tmp_path):
    """The room a resume needs in limits.max_points_total used to be checked before the
    claim but not held: a CreateSession in between took it, the resume failed
    RESOURCE_EXHAUSTED at its adoption, after the claim, and the replica still serving
    the session was fenced out of it: the session was then served nowhere."""
    store = tmp_path / "store"
    shared = SnapshotConfig(store="dir", path=str(store), every_frames=1, fence_check_s=0)
    config = config_with(shared)
    tight = replace(config, limits=replace(config.limits, max_points_total=1500))
    async with serving(model, config) as a, serving(model, tight) as b:
        sid = await new_session(a.stub, scan, max_points=1000)
        on_a = OpenStream(a.stub, sid)
        assert (await on_a.frame(request(frames[0], sid))).snapshot_index == 0
        with store_lock_held(store, sid):  # B's claim waits for it
            resuming = asyncio.ensure_future(
                b.stub.ResumeSession(pb.SessionRef(session_id=sid)))
            await asyncio.sleep(0.5)
            try:  # the room is the resume's: refused, or the resume is refused before
                await b.stub.CreateSession(  # its claim
                    session_config(scan.intrinsics, points_per_frame=POINTS, max_points=1000))
            except grpc.aio.AioRpcError as e:
                assert e.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
        try:
            await resuming
        except grpc.aio.AioRpcError as e:  # refused: then before any claim
            assert e.code() == grpc.StatusCode.RESOURCE_EXHAUSTED
            assert LocalDirStore(store).current(sid) == 1
            assert (await on_a.frame(request(frames[1], sid))).snapshot_index == 1
        else:  # or the room was held for it, and the session taken by B
            info = await b.stub.GetSession(pb.SessionRef(session_id=sid))
            assert info.last_frame_index == 0
        await on_a.queue.put(None)

