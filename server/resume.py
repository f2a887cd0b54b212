"""Taking and restoring session snapshots: when, into which store, and back.

:class:`Snapshotter` says when a session is due and writes the blobs its actor takes
between two frames; :func:`resume_from_store` restores one as a :class:`Session`. A session
created or resumed here claims the next ownership epoch (:func:`claim_new`), and
:func:`stale_many` finds sessions another replica claimed since (docs/sessions.md).
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor

import grpc

from fapc.model import FAPCNet
from fapc.pipeline import OnlineSegmenter
from fapc.server.config import SnapshotConfig
from fapc.server.errors import (
    ServiceError,
    SessionFenced,
    SnapshotCorrupt,
    SnapshotFenced,
    SnapshotRefused,
    SnapshotStoreError,
)
from fapc.server.metrics import Metrics
from fapc.server.session import Session, progress
from fapc.server.session_config import check_resumed_limits
from fapc.server.sessions import SessionManager, shown_id
from fapc.server.snapshot_redis import RedisStore
from fapc.server.snapshots import (
    HEAD_BYTES,
    LocalDirStore,
    SessionSnapshot,
    SnapshotStore,
    StoreSetup,
    check_id,
    decode_snapshot,
    encode_snapshot,
    header_owner,
)
from fapc.v1 import service_pb2 as pb
from fapc.wire import WireError, intrinsics_from_pb

log = logging.getLogger(__name__)


class Snapshotter:
    """Writes and reads one server's session snapshots (``config``: when; ``store``: where),
    every I/O on ``pool`` (the server's worker threads), off the event loop."""

    def __init__(self, config: SnapshotConfig, store: SnapshotStore, pool: ThreadPoolExecutor,
                 metrics: Metrics | None = None):
        self.config = config
        self.store = store
        self.pool = pool
        self.metrics = metrics
        self.failed = 0  # snapshot writes that failed (logged; the session goes on)
        self.model_digest = ""  # weights_digest of the served model, set once it is loaded
        self.setup = StoreSetup()  # what the store's configuration says, read by check()

    @classmethod
    def from_config(cls, config: SnapshotConfig, pool: ThreadPoolExecutor,
                    metrics: Metrics | None = None) -> Snapshotter | None:
        """The configured store's; ``None`` when snapshots are off."""
        if config.store == "dir":
            return cls(config, LocalDirStore(config.path), pool, metrics)
        if config.store == "redis":
            store = RedisStore(config.redis_url, prefix=config.redis_prefix, ttl_s=config.ttl_s)
            return cls(config, store, pool, metrics)
        return None

    def _count(self, why: str, result: str, seconds: float | None = None) -> None:
        if self.metrics is not None:
            self.metrics.snapshots.labels(why, result).inc()
            if seconds is not None:
                self.metrics.snapshot_seconds.observe(seconds)

    def check(self) -> None:
        """Raise :class:`SnapshotStoreError` unless the store is reachable and writable (at
        start); log a warning for each way its setup can lose sessions."""
        self.store.ping()
        self.setup = self.store.setup()
        for problem in self.setup.problems:
            log.warning("snapshot store can lose sessions: %s", problem,
                        extra={"store": self.store.describe()})

    def due(self, session: Session, now: float | None = None) -> bool:
        """Whether the periodic policy asks for a snapshot of ``session`` now: after its
        first frame (so that it is resumable from its first result on), then after each
        ``every_frames``-th frame of its life, or ``every_s`` seconds after the last."""
        if session.snapshot_mark == progress(session):
            return False
        cfg, now = self.config, time.monotonic() if now is None else now
        done = sum(session.snapshot_mark[:3]) if session.snapshot_mark is not None else 0
        total = sum(progress(session)[:3])  # frames fused, dropped or skipped
        first = session.snapshot_mark is None and total > 0
        by_count = cfg.every_frames > 0 and (
            first or total // cfg.every_frames > done // cfg.every_frames)
        by_time = cfg.every_s > 0 and (first or now - session.snapshot_at >= cfg.every_s)
        return by_count or by_time

    async def _run(self, fn, *args):
        return await asyncio.get_running_loop().run_in_executor(self.pool, fn, *args)

    async def claim(self, session_id: str, unused: bool = False) -> int | bool:
        """The session's next ownership epoch; ``unused``: epoch 1 of an id the store has
        never seen, False when it has. ``ServiceError(UNAVAILABLE)``: no store."""
        try:
            claim = self.store.claim_unused if unused else self.store.claim
            return await self._run(claim, session_id)
        except SnapshotStoreError as e:
            raise ServiceError(grpc.StatusCode.UNAVAILABLE, str(e)) from None

    async def owner_epochs(self, session_ids: Sequence[str],
                           background: bool = False) -> list[int | None]:
        """The store's epochs of the sessions now, in one store request (None: that
        session's record is damaged; raises :class:`SnapshotStoreError`). ``background``:
        on the loop's default threads, so a slow store never holds a frame worker."""
        if background:
            return await asyncio.to_thread(self.store.currents, list(session_ids))
        return await self._run(self.store.currents, list(session_ids))

    async def write(self, snap: SessionSnapshot, why: str) -> bool:
        """Write ``snap`` under its epoch: True when written, False when it failed (logged;
        the session goes on); :class:`SnapshotFenced` when another replica owns it."""
        t0 = time.perf_counter()
        data = await self._run(encode_snapshot, snap)  # a SHA-256 over the whole map
        try:
            await self._run(self.store.put, snap.session_id, data, snap.epoch)
        except SnapshotFenced:
            self._count(why, "fenced")
            raise
        except (SnapshotStoreError, ValueError) as e:
            self.failed += 1
            self._count(why, "failed")
            log.error("snapshot failed", extra={"session": snap.session_id, "why": why,
                                                "error": str(e)})
            return False
        self._count(why, "written", time.perf_counter() - t0)
        log.info("snapshot written", extra={
            "session": snap.session_id, "why": why, "last_index": snap.last_index,
            "epoch": snap.epoch, "bytes": len(data),
            "ms": round((time.perf_counter() - t0) * 1000.0, 2),
            "store": self.store.describe()})
        return True

    async def load(self, session_id: str) -> SessionSnapshot | None:
        """The session's latest snapshot; ``None`` when the store has none. Raises
        :class:`SnapshotRefused` (corrupt, another version or session) or
        :class:`SnapshotStoreError`."""
        data = await self._run(self.store.get, session_id)
        if data is None:
            return None
        where = f"snapshot of session {session_id} in {self.store.describe()}"
        snap = await self._run(decode_snapshot, data, where)  # a SHA-256 over the whole map
        if snap.session_id != session_id:  # a blob copied or restored under a wrong name
            raise SnapshotCorrupt(f"{where}: holds session {snap.session_id!r}, not "
                                  f"{session_id!r}: filed under another session's id",
                                  principal=snap.principal)
        return snap

    async def forget(self, session_id: str, epoch: int) -> None:
        """Delete a closed session's snapshot and epoch (a failure is logged);
        :class:`SnapshotFenced` when another replica owns it now."""
        try:
            await self._run(self.store.delete, session_id, epoch)
        except SnapshotFenced:
            raise
        except (SnapshotStoreError, ValueError) as e:
            log.error("snapshot delete failed", extra={"session": session_id, "error": str(e)})


async def claim_new(snapshots: Snapshotter | None, manager: SessionManager,
                    session: Session) -> None:
    """CreateSession: claim the new session's first epoch (``UNAVAILABLE`` without the
    store). A proposed id the store knows already is another session's (claiming it would
    fence that one out): this one gets a random id."""
    if snapshots is None:
        return
    try:
        if await snapshots.claim(session.id, unused=True):
            session.epoch = 1
        else:  # a random id instead: 128 random bits are no other session's
            manager.renew_id(session, "the proposed id is in use in the snapshot store")
            session.epoch = await snapshots.claim(session.id)
    except ServiceError:
        await session.close("not created: the snapshot store is unreachable")
        raise


async def stale_many(snapshots: Snapshotter | None, sessions: Sequence[Session], why: str,
                     background: bool = False) -> list[SessionFenced | None]:
    """For calls on sessions open here (``why``: the caller's): the error to drop each with
    when another replica claimed it since, else None (also when the store cannot tell).
    One store request for all; ``background``: see :meth:`Snapshotter.owner_epochs`."""
    claimed = [s for s in sessions if s.epoch != 0] if snapshots is not None else []
    current: dict[str, int | None] = {}
    try:
        if claimed:
            epochs = await snapshots.owner_epochs([s.id for s in claimed], background)
            current = dict(zip((s.id for s in claimed), epochs, strict=True))
    except (SnapshotStoreError, ValueError) as e:
        log.warning("epoch check failed", extra={
            "session": claimed[0].id if len(claimed) == 1 else f"{len(claimed)} sessions",
            "error": str(e)})
    for session_id in (sid for sid, epoch in current.items() if epoch is None):
        log.warning("epoch check failed", extra={
            "session": session_id, "error": "the stored ownership record is not an epoch "
            f"({snapshots.store.describe()})"})
    out = []
    for session in sessions:
        epoch = current.get(session.id)
        stale = epoch is not None and epoch != session.epoch  # claimed by another since
        out.append(session.fenced or (SessionFenced(session.id, session.epoch, epoch)
                                      if stale else None))
    return out


async def _owned_snapshot(snapshots: Snapshotter, session_id: str, principal: str | None,
                          missing: ServiceError) -> SessionSnapshot:
    """The session's latest snapshot, if ``principal`` (None: auth off) owns it. With a
    principal, the blob's first bytes are read alone first: another's id is answered after
    the same one store read as an unknown id, not after reading and verifying its map."""
    try:
        if principal is not None:
            head = await snapshots._run(snapshots.store.get, session_id, HEAD_BYTES)
            if head is None or header_owner(head) not in (principal, None):
                raise missing
        snap = await snapshots.load(session_id)
    except SnapshotRefused as e:
        if principal is not None and e.principal is not None and e.principal != principal:
            raise missing from None  # another's: told nothing of it, as of no snapshot
        code = (grpc.StatusCode.DATA_LOSS if isinstance(e, SnapshotCorrupt)
                else grpc.StatusCode.FAILED_PRECONDITION)
        raise ServiceError(code, str(e)) from None
    except SnapshotStoreError as e:
        raise ServiceError(grpc.StatusCode.UNAVAILABLE, str(e)) from None
    if snap is None or (principal is not None and snap.principal != principal):
        raise missing
    return snap


async def resume_from_store(snapshots: Snapshotter | None, manager: SessionManager,
                            session_id: str, principal: str | None,
                            principal_limit: int = 0) -> Session:
    """ResumeSession for a session not open here: its latest snapshot, restored and opened.

    ``principal`` (None: auth off) must own it: another's is answered as a missing one.
    Its room (``max_sessions``, ``principal_limit``, 0: none) is held from the first check
    on; it is checked and restored before the claim (a refused resume fences nobody), and
    read again after it (docs/sessions.md). :class:`ServiceError`: NOT_FOUND, DATA_LOSS,
    UNAVAILABLE, FAILED_PRECONDITION, RESOURCE_EXHAUSTED.
    """
    if snapshots is None:
        raise ServiceError(grpc.StatusCode.NOT_FOUND,
                           f"session {shown_id(session_id)} is not open on this server, which "
                           f"keeps no snapshots (snapshots.store is off)")
    missing = ServiceError(grpc.StatusCode.NOT_FOUND,
                           f"session {shown_id(session_id)}: no snapshot to resume (unknown id, "
                           f"closed, or not snapshotted yet)")
    try:
        check_id(session_id)
    except ValueError:
        raise missing from None
    with manager.resuming(session_id, principal or "", principal_limit):
        return await _resume_held(snapshots, manager, session_id, principal, missing)


async def _resume_held(snapshots: Snapshotter, manager: SessionManager, session_id: str,
                       principal: str | None, missing: ServiceError) -> Session:
    """:func:`resume_from_store` once the session's room is held."""
    snap = await _owned_snapshot(snapshots, session_id, principal, missing)
    check_model(snap, manager.model_name, manager.model_digest)
    config = pb.SessionConfig.FromString(snap.config)
    check_resumed_limits(config, manager.config)  # a session CreateSession here would refuse
    # its map points' room, before fencing anyone, and held: a session created meanwhile
    # must not take it between the claim and the adoption
    with manager.holding_points(int(config.max_points), session_id) as held:
        session = await _restored(snapshots, manager, snap)  # a state it cannot read: before
        epoch = await snapshots.claim(session_id)  # from here on the previous owner is fenced
        last = await _owned_snapshot(snapshots, session_id, principal, missing)  # last write
        if last != snap:  # it wrote again between the first read and the claim
            session = await _restored(snapshots, manager, last)
        session.epoch = epoch
        adopted = manager.adopt(session, held)
    if adopted is session and snapshots.metrics is not None:
        snapshots.metrics.sessions_resumed.inc()
    return adopted


async def _restored(snapshots: Snapshotter, manager: SessionManager,
                    snap: SessionSnapshot) -> Session:
    """:func:`restored_session` with this server's model, on a worker thread."""
    return await snapshots._run(restored_session, snap, manager.model, manager.model_name,
                                manager.model_digest)


def check_model(snap: SessionSnapshot, model_name: str, model_digest: str = "") -> None:
    """FAILED_PRECONDITION when the snapshot was made with another model than this one:
    another name, or other weights (``model_digest``; not checked where either side has
    none: a snapshot written before digests)."""
    model = pb.SessionConfig.FromString(snap.config).model
    if model != model_name:
        raise ServiceError(grpc.StatusCode.FAILED_PRECONDITION,
                           f"session {snap.session_id}: its snapshot was made with model "
                           f"{model!r}; this server runs {model_name!r}")
    if snap.model_digest and model_digest and snap.model_digest != model_digest:
        raise ServiceError(grpc.StatusCode.FAILED_PRECONDITION,
                           f"session {snap.session_id}: its snapshot was made with other "
                           f"weights of model {model!r} (sha256 {snap.model_digest[:12]}..., "
                           f"this server's {model_digest[:12]}...): the map's stored "
                           f"features need the writer's weights; resume it on a replica "
                           f"that runs them")


def restored_session(snap: SessionSnapshot, model: FAPCNet, model_name: str,
                     model_digest: str = "") -> Session:
    """Worker thread: the :class:`Session` a snapshot describes, its segmenter restored;
    ``ServiceError(FAILED_PRECONDITION)`` when this server cannot continue it."""
    check_model(snap, model_name, model_digest)
    cfg = pb.SessionConfig.FromString(snap.config)
    try:
        k = intrinsics_from_pb(cfg.intrinsics, "intrinsics")
        seg = OnlineSegmenter.from_state_bytes(snap.state, model=model)
    except (WireError, ValueError) as e:
        raise ServiceError(grpc.StatusCode.FAILED_PRECONDITION,
                           f"session {snap.session_id}: its snapshot cannot be restored "
                           f"here: {e}") from None
    session = Session(
        id=snap.session_id, config=cfg, intrinsics=k, segmenter=seg,
        created_unix=snap.created_unix, frames_processed=snap.frames_processed,
        frames_dropped=snap.frames_dropped, frames_rejected=snap.frames_rejected,
        frames_skipped=snap.frames_skipped, last_index=snap.last_index,
        principal=snap.principal)
    session.snapshot_index = snap.last_index
    session.snapshot_mark = progress(session)
    return session
