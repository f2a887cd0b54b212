"""Snapshots a replica must refuse, and how: another format version, another model's
weights, a map state this release cannot read, a blob filed under another session's id,
temporary files a killed writer left behind. Real grpc.aio servers on free ports sharing
one folder store; a refused ResumeSession must claim nothing, so the replica still
serving the session keeps it."""

from __future__ import annotations

import io
import json
import os
import shutil
import struct
import subprocess
import sys
import time
from dataclasses import replace

import grpc
import numpy as np
import pytest
from _servers import get_map, new_session, request, serving, snap_config, stream

import fapc.server.snapshots as snapshots_module
from fapc.data.synthetic import SyntheticScan
from fapc.pipeline import OnlineSegmenter, SegmenterConfig
from fapc.server.app import load_model
from fapc.server.config import ModelSettings
from fapc.server.errors import SnapshotCorrupt, SnapshotIncompatible
from fapc.server.snapshots import LocalDirStore, SessionSnapshot, decode_snapshot, encode_snapshot
from fapc.v1 import service_pb2 as pb


@pytest.fixture(scope="module")
def scan():
    return SyntheticScan(4, num_frames=6, width=80, height=60)


@pytest.fixture(scope="module")
def frames(scan):
    return list(scan)


async def refused(stub, sid: str) -> grpc.aio.AioRpcError:
    with pytest.raises(grpc.aio.AioRpcError) as e:
        await stub.ResumeSession(pb.SessionRef(session_id=sid))
    return e.value


def rewrite(store: LocalDirStore, sid: str, change) -> None:
    """Replace the stored snapshot by ``change(snapshot)``, checksummed anew (what another
    release would have written)."""
    snap = decode_snapshot(store.get(sid), "test")
    store.file(sid).write_bytes(encode_snapshot(change(snap)))


# ------------------------------------------------------------------ the session blob


@pytest.mark.parametrize("header", [b"[]", b"3", b'"text"', b"null"])
def test_a_header_that_is_not_an_object_is_corrupt(header):
    """Valid JSON of another kind raised AttributeError, past every handler."""
    import hashlib

    rest = struct.pack("<I", len(header)) + header + b"state"
    blob = snapshots_module.MAGIC + hashlib.sha256(rest).digest() + rest
    with pytest.raises(SnapshotCorrupt, match="header is unreadable: a JSON"):
        decode_snapshot(blob, "snapshot of session abc")


@pytest.mark.parametrize("version", [0, 2])
def test_another_format_version_is_incompatible_not_corrupt(monkeypatch, version):
    snap = SessionSnapshot(session_id="abc", principal="", config=b"", created_unix=0.0,
                           frames_processed=1, frames_dropped=0, frames_rejected=0,
                           frames_skipped=0, last_index=0, taken_unix=0.0, state=b"s")
    monkeypatch.setattr(snapshots_module, "VERSION", version)
    blob = encode_snapshot(snap)
    monkeypatch.undo()
    with pytest.raises(SnapshotIncompatible, match=f"format version {version}.*reads "
                       f"version {snapshots_module.VERSION}") as e:
        decode_snapshot(blob, "snapshot of session abc")
    assert not isinstance(e.value, SnapshotCorrupt)  # intact: a server of that version can


async def test_a_snapshot_of_another_version_is_failed_precondition_and_claims_nothing(
        model, scan, frames, tmp_path, monkeypatch):
    config = snap_config(tmp_path, every_frames=1)
    store = LocalDirStore(tmp_path / "snaps")
    async with serving(model, config) as a:
        sid = await new_session(a.stub, scan)
        monkeypatch.setattr(snapshots_module, "VERSION", 2)  # a newer release writes
        await stream(a.stub, sid, [request(f, sid) for f in frames[:2]])
        monkeypatch.undo()
        async with serving(model, config) as b:
            e = await refused(b.stub, sid)
            assert e.code() == grpc.StatusCode.FAILED_PRECONDITION, e.details()
            assert "format version 2" in e.details() and sid in e.details()
        assert store.current(sid) == 1
        assert (await a.stub.GetSession(pb.SessionRef(session_id=sid))).frames_processed == 2


async def test_a_snapshot_filed_under_another_sessions_id_is_refused(model, scan, frames,
                                                                     tmp_path):
    """A blob copied or restored under the wrong name used to resume as the other
    session (its id, its map) with the requested id's epoch."""
    config = snap_config(tmp_path, every_frames=1)
    store = LocalDirStore(tmp_path / "snaps")
    async with serving(model, config) as s:
        one, other = await new_session(s.stub, scan), await new_session(s.stub, scan)
        await stream(s.stub, one, [request(frames[0], one)])
        await stream(s.stub, other, [request(f, other) for f in frames[:3]])
    shutil.copy(store.file(other), store.file(one))
    async with serving(model, config) as s:
        e = await refused(s.stub, one)
        assert e.code() == grpc.StatusCode.DATA_LOSS, e.details()
        assert f"holds session {other!r}, not {one!r}" in e.details()
        assert s.server.servicer.sessions.sessions() == []
        assert (store.current(one), store.current(other)) == (1, 1)  # nobody claimed


# ------------------------------------------------------------------ the model


async def test_other_weights_under_the_same_model_name_are_refused(model, scan, frames,
                                                                   tmp_path):
    """Replicas that name their model alike (the weights file's stem, "untrained") but
    load other weights: the map's stored features came from the first network."""
    config = snap_config(tmp_path, every_frames=1)
    other = load_model(ModelSettings(weights="untrained", seed=1))[0]
    store = LocalDirStore(tmp_path / "snaps")
    async with serving(model, config) as a:
        sid = await new_session(a.stub, scan)
        await stream(a.stub, sid, [request(f, sid) for f in frames[:2]])
        async with serving(other, config) as b:
            e = await refused(b.stub, sid)
            assert e.code() == grpc.StatusCode.FAILED_PRECONDITION, e.details()
            assert "other weights" in e.details() and sid in e.details()
        assert store.current(sid) == 1  # a still serves it
        assert (await a.stub.GetSession(pb.SessionRef(session_id=sid))).frames_processed == 2
    async with serving(model, config) as c:  # the same weights resume it
        assert (await c.stub.ResumeSession(pb.SessionRef(session_id=sid))).resumed


async def test_a_snapshot_without_a_weights_digest_still_resumes(model, scan, frames,
                                                                 tmp_path):
    """Written before the digest existed: the name check alone, as then."""
    config = snap_config(tmp_path, every_frames=1)
    store = LocalDirStore(tmp_path / "snaps")
    async with serving(model, config) as s:
        sid = await new_session(s.stub, scan)
        await stream(s.stub, sid, [request(f, sid) for f in frames[:2]])
        before = await get_map(s.stub, sid)
    rewrite(store, sid, lambda snap: replace(snap, model_digest=""))
    async with serving(model, config) as s:
        assert (await s.stub.ResumeSession(pb.SessionRef(session_id=sid))).resumed
        np.testing.assert_array_equal((await get_map(s.stub, sid))["labels"], before["labels"])


# ------------------------------------------------------------------ the map state


def _split(state: bytes) -> tuple[dict, bytes]:
    """The segmenter state's JSON header and the GLTree bytes after it."""
    (size,) = struct.unpack("<I", state[8:12])
    return json.loads(state[12:12 + size]), state[12 + size:]


def _join(state: bytes, header: dict, tree: bytes) -> bytes:
    blob = json.dumps(header).encode()
    return state[:8] + struct.pack("<I", len(blob)) + blob + tree


def _tree_arrays(tree: bytes, change) -> bytes:
    with np.load(io.BytesIO(tree[8:])) as z:
        arrays = change({k: z[k] for k in z.files})
    buf = io.BytesIO()
    buf.write(tree[:8])
    np.savez(buf, **arrays)
    return buf.getvalue()


def _tree_config(arrays: dict) -> dict:
    config = json.loads(arrays["config"].tobytes())
    config["culling"] = True  # a field a newer release added
    arrays["config"] = np.frombuffer(json.dumps(config).encode(), np.uint8)
    return arrays


def _segmenter(header: dict) -> dict:
    header["config"]["culling"] = True
    return header


STATES = {  # what a release other than this one could have written, and what is named
    "segmenter setting": (lambda h, t: (_segmenter(h), t), "culling"),
    "state version": (lambda h, t: ({**h, "version": 3}, t), "state version 3"),
    "state header field": (lambda h, t: ({k: v for k, v in h.items() if k != "frames_seen"},
                                         t), "frames_seen"),
    "tree column": (lambda h, t: (h, _tree_arrays(
        t, lambda a: {k: v for k, v in a.items() if k != "point/observations"})),
        "point/observations"),
    "tree config": (lambda h, t: (h, _tree_arrays(t, _tree_config)), "culling"),
}


def other_release(state: bytes, what: str) -> bytes:
    header, tree = _split(state)
    return _join(state, *STATES[what][0](header, tree))


@pytest.mark.parametrize("what", sorted(STATES))
def test_a_state_this_release_cannot_read_is_a_value_error_naming_it(model, scan, frames,
                                                                      what):
    seg = OnlineSegmenter(SegmenterConfig(points_per_frame=256, intrinsics=scan.intrinsics),
                          model=model)
    seg.step(frames[0])
    with pytest.raises(ValueError, match=STATES[what][1]):
        OnlineSegmenter.from_state_bytes(other_release(seg.state_bytes(), what), model=model)


@pytest.mark.parametrize("what", sorted(STATES))
async def test_a_resume_refused_for_its_state_fences_nobody(model, scan, frames, tmp_path,
                                                            what):
    """The state was checked only after the claim: the refused resume (a crash, UNKNOWN,
    for a tree of another layout) took the session from the replica still serving it."""
    config = snap_config(tmp_path, every_frames=1)
    store = LocalDirStore(tmp_path / "snaps")
    async with serving(model, config) as a, serving(model, config) as b:
        sid = await new_session(a.stub, scan)
        await stream(a.stub, sid, [request(f, sid) for f in frames[:2]])
        rewrite(store, sid, lambda snap: replace(snap, state=other_release(snap.state, what)))
        e = await refused(b.stub, sid)
        assert e.code() == grpc.StatusCode.FAILED_PRECONDITION, e.details()
        assert STATES[what][1] in e.details()
        assert store.current(sid) == 1 and b.server.servicer.sessions.sessions() == []
        assert (await a.stub.GetSession(pb.SessionRef(session_id=sid))).frames_processed == 2
        results, error = await stream(a.stub, sid, [request(frames[2], sid)])
        assert error is None and results[0].snapshot_index == 2  # a's writes still land



def _before_frame_counts(arrays: dict) -> dict:
    """The tree as releases before ``frames_observed`` wrote it: no ``frames`` slot, the
    confidences stored as float16."""
    meta = [m for m in json.loads(arrays["slots"].tobytes()) if m["name"] != "frames"]
    for m in meta:
        if m["name"] == "conf":
            m["dtype"] = "<f2"
    arrays = {k: v for k, v in arrays.items() if k != "slot/frames"}
    arrays["slot/conf"] = arrays["slot/conf"].astype(np.float16)
    arrays["slots"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    return arrays


async def test_a_snapshot_from_before_frame_counts_resumes_with_them_derived(model, scan,
                                                                             frames, tmp_path):
    """Its points count at most min(observations, frames fused) frames (an upper bound);
    later frames count one each, and results and map still agree on the (float16)
    confidences it stores."""
    config = snap_config(tmp_path, every_frames=1)
    store = LocalDirStore(tmp_path / "snaps")
    async with serving(model, config) as s:
        sid = await new_session(s.stub, scan)
        await stream(s.stub, sid, [request(f, sid) for f in frames[:3]])
        before = await get_map(s.stub, sid)
    rewrite(store, sid, lambda snap: replace(snap, state=_join(
        snap.state, _split(snap.state)[0],
        _tree_arrays(_split(snap.state)[1], _before_frame_counts))))
    async with serving(model, config) as s:
        assert (await s.stub.ResumeSession(pb.SessionRef(session_id=sid))).resumed
        resumed = await get_map(s.stub, sid)
        np.testing.assert_array_equal(resumed["frames_observed"],
                                      np.minimum(before["observations"], 3))
        assert (resumed["frames_observed"] >= before["frames_observed"]).all()
        results, error = await stream(s.stub, sid, [request(frames[3], sid)])
        after = await get_map(s.stub, sid)
    assert error is None
    ids = np.frombuffer(results[0].point_ids.data, "<i8")
    np.testing.assert_array_equal(after["confidence"][ids],
                                  np.frombuffer(results[0].confidence.data, "<f4"))
    old = ids[ids < len(before["labels"])]
    np.testing.assert_array_equal(after["frames_observed"][old],
                                  resumed["frames_observed"][old] + 1)

# ------------------------------------------------------------------ limits


@pytest.mark.parametrize("limit, value, named", [
    ("max_points_per_frame", 64, "points_per_frame 128 > limits.max_points_per_frame 64"),
    ("max_points_per_session", 1000, "max_points 5000 > limits.max_points_per_session 1000"),
    ("max_message_bytes", 2000, "> limits.max_message_bytes 2000"),
])
async def test_a_session_over_this_replicas_limits_is_not_resumed(model, scan, frames,
                                                                  tmp_path, limit, value, named):
    """A resumed session kept its writer's points per frame, map budget and result size,
    though this replica's CreateSession would have refused them (limits rolled out to
    some replicas only)."""
    config = snap_config(tmp_path, every_frames=1)
    lower = replace(config, limits=replace(config.limits, **{limit: value}),
                    segmenter=replace(config.segmenter, points_per_frame=64))
    store = LocalDirStore(tmp_path / "snaps")
    async with serving(model, config) as a, serving(model, lower) as b:
        sid = await new_session(a.stub, scan, points_per_frame=128, max_points=5000)
        await stream(a.stub, sid, [request(f, sid) for f in frames[:2]])
        e = await refused(b.stub, sid)
        assert e.code() == grpc.StatusCode.FAILED_PRECONDITION, e.details()
        assert named in e.details() and "resume it on a replica" in e.details()
        assert store.current(sid) == 1 and b.server.servicer.sessions.sessions() == []
        async with serving(model, config) as c:  # a replica with the writer's limits can
            assert (await c.stub.ResumeSession(pb.SessionRef(session_id=sid))).resumed


# ------------------------------------------------------------------ a killed writer

_STAGE_AND_WAIT = """
import sys, time
from fapc.server.snapshots import LocalDirStore
LocalDirStore(sys.argv[1])._stage("k" * 32, b"x" * (1 << 20))
print("staged", flush=True)
time.sleep(60)
"""


def test_temporary_files_a_killed_writer_left_are_removed_when_the_store_opens(tmp_path):
    """SIGKILL between staging and rename leaves the temporary file; each crash added
    one (a whole snapshot's size) and nothing ever removed them."""
    proc = subprocess.Popen([sys.executable, "-c", _STAGE_AND_WAIT, str(tmp_path)],
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "staged"
    finally:
        proc.kill()
        proc.wait(30)
    (left,) = tmp_path.glob(".*.tmp")
    old = time.time() - 2 * snapshots_module.STALE_TMP_S
    os.utime(left, (old, old))
    LocalDirStore(tmp_path)._stage("w" * 32, b"another replica is writing this one")
    keep = tmp_path / "notes.tmp"  # not a name the store makes
    keep.write_text("an operator's file")
    os.utime(keep, (old, old))
    LocalDirStore(tmp_path)
    names = sorted(p.name for p in tmp_path.iterdir())
    assert left.name not in names and "notes.tmp" in names
    assert sum(n.startswith(".w") for n in names) == 1  # recent: maybe mid-write, kept
