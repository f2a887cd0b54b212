"""A session: one scan's state on the server, and the asyncio task that owns it (its actor).

Everything that changes a session (a frame fused, skipped, dropped or rejected, a snapshot
written, a stream attached or ended, the close) is done by its actor, one thing at a time:
frames run strictly in order without locks, and a call that needs the session between two
frames (GetMap's copy, ResumeSession's take-over, an observer's attach, a close, the drain,
the drop of a session another replica claimed) is a job in its mailbox, run after the frame
in progress. Every answer of a frame is also offered to the session's observers
(:mod:`fapc.server.watch`), whom the actor never waits for.

The mailbox holds jobs first, then the attached stream's items in order, under the
session's backlog policy (``SessionConfig.backlog``):

- ``all``: at most ``limits.max_queued_frames`` frames wait; the stream's reader then
  awaits, stops pulling requests, and gRPC flow control holds the client back.
- ``latest``: a frame not yet started is replaced by the newer one and answered DROPPED in
  its turn; only its index and timestamp are kept (it is never decoded or copied).

A frame's step (decode, ``OnlineSegmenter.step``, encode) runs on the worker pool and is
awaited shielded. The actor starts a step only while its stream has fewer than
:data:`MAX_UNSENT` results waiting to be sent, so a client that does not read its results
holds the server back instead of filling its memory.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Protocol, TypeVar

import grpc

from fapc.data.frame import Intrinsics
from fapc.pipeline import MapPoints, OnlineSegmenter
from fapc.server import codec
from fapc.server.config import SnapshotConfig
from fapc.server.errors import ServiceError, SessionFenced, SnapshotFenced
from fapc.server.metrics import Metrics
from fapc.server.snapshots import SessionSnapshot
from fapc.server.watch import Observer, publish, strip_points
from fapc.v1 import service_pb2 as pb
from fapc.wire import MAX_FRAME_INDEX, world_to_pb

log = logging.getLogger(__name__)

T = TypeVar("T")
MAX_UNSENT = 2  # results of a stream waiting to be sent before the actor starts another step
RESUME_TRAILER = (("x-fapc-resume", "1"),)  # a drained stream: resume the session elsewhere


class Snapshots(Protocol):
    """What an actor asks of its server's snapshotter (:class:`fapc.server.resume.Snapshotter`)."""

    config: SnapshotConfig
    model_digest: str  # weights_digest of the served model: recorded in each snapshot

    def due(self, session: Session) -> bool: ...

    async def write(self, snap: SessionSnapshot, why: str) -> bool: ...

    async def forget(self, session_id: str, epoch: int) -> None: ...


@dataclass
class Runtime:
    """What the actors of one server share."""

    pool: ThreadPoolExecutor  # the worker threads every step runs on
    metrics: Metrics
    max_message_bytes: int  # what a result must fit in
    max_queued_frames: int  # backlog "all": frames waiting before flow control holds
    idle_timeout_s: float
    snapshots: Snapshots | None  # None: no snapshot store
    workers: int = 1  # steps at once (the pool's size)
    forget: Callable[[Session], None] = lambda session: None  # the registry's, at the close
    busy: int = 0  # workers stepping a frame now (ServerLoad.busy_workers)
    frames_processed: int = 0  # frames fused since the server started
    observers: int = 0  # WatchSession calls attached to the sessions (ServerLimits.max_observers)
    _waiting: collections.deque = field(default_factory=collections.deque, repr=False)

    def take_worker(self, session: Session) -> bool:
        """A worker for ``session``'s next step, in the order sessions asked for one: True
        (taken), or False (it waits in line, woken when a worker frees; its frame stays in
        its mailbox meanwhile, so ``latest`` steps the newest frame when its turn comes)."""
        if session not in self._waiting:
            self._waiting.append(session)
        if self.busy >= self.workers or self._waiting[0] is not session:
            return False
        self._waiting.popleft()
        self.busy += 1
        self._wake_next()
        return True

    def free_worker(self) -> None:
        self.busy -= 1
        self._wake_next()

    def leave(self, session: Session) -> None:
        """``session`` needs no worker now (a job, no frame, no room for its result)."""
        if session in self._waiting:
            self._waiting.remove(session)
            self._wake_next()

    def _wake_next(self) -> None:
        if self._waiting and self.busy < self.workers:
            self._waiting[0]._wake()


class Stream:
    """One StreamFrames call attached to a session: its results, in frame order."""

    def __init__(self) -> None:
        self._out: asyncio.Queue[pb.FrameResult | ServiceError | None] = asyncio.Queue()
        self.ended = False
        self.sent: Callable[[], None] = lambda: None  # attach sets it: wakes the actor

    def has_room(self) -> bool:
        return self._out.qsize() < MAX_UNSENT

    def answer(self, result: pb.FrameResult) -> None:
        if not self.ended:
            self._out.put_nowait(result)

    def end(self, error: ServiceError | None = None) -> None:
        """No more results: the call ends after those before (with ``error``, if any)."""
        if not self.ended:
            self.ended = True
            self._out.put_nowait(error)

    async def results(self) -> AsyncIterator[pb.FrameResult]:
        """The results in order; raises the :class:`ServiceError` that ended the stream."""
        while (item := await self._out.get()) is not None:
            self.sent()
            if isinstance(item, ServiceError):
                raise item
            yield item


@dataclass(eq=False)
class Incoming:
    """A frame of a stream waiting for its turn; ``request`` is None once a newer frame
    replaced it (backlog ``latest``): it is then answered DROPPED."""

    stream: Stream
    index: int
    timestamp: float
    request: pb.FrameRequest | None
    received: float = field(default_factory=time.perf_counter)  # for the queue timing
    refusal: ServiceError | None = None  # set when its turn comes: its index is refused


@dataclass(eq=False)
class StreamEnd:
    """A stream's last item: the client half-closed (``error`` None) or the stream failed."""

    stream: Stream
    error: ServiceError | None = None


def progress(session: Session) -> tuple[int, int, int, int, int]:
    """What a snapshot must cover anew: frames fused, dropped, skipped, last index, and
    frames rejected (a rejection changes the counters only, but a resumed session must
    report them as its writer did)."""
    return (session.frames_processed, session.frames_dropped, session.frames_skipped,
            session.last_index, session.frames_rejected)


@dataclass(eq=False)
class Session:
    """One scan's state on the server; its actor (started by its first job or frame) is
    the only code that changes it."""

    id: str
    config: pb.SessionConfig  # effective (defaults filled in)
    intrinsics: Intrinsics
    segmenter: OnlineSegmenter | None  # None once closed (memory released)
    created_unix: float = field(default_factory=time.time)
    last_active: float = field(default_factory=time.monotonic)  # for the idle timeout
    last_active_unix: float = field(default_factory=time.time)
    frames_processed: int = 0
    frames_dropped: int = 0
    frames_rejected: int = 0
    frames_skipped: int = 0
    last_index: int = -1  # highest index fused, skipped or dropped; next must exceed it
    principal: str = ""  # who created it (auth on); only they can reach it
    closed_reason: str = ""
    final: tuple[int, int] = (0, 0)  # map points and memory bytes at the close
    snapshot_index: int | None = None  # last index the latest snapshot covers (None: none)
    snapshot_mark: tuple[int, ...] | None = None  # progress() at it; None: never
    snapshot_at: float = field(default_factory=time.monotonic)  # when (every_s policy)
    epoch: int = 0  # ownership epoch claimed in the snapshot store (0: none, or no store)
    fenced: SessionFenced | None = None  # set when another replica was found to own it
    stream: Stream | None = None  # the attached stream (at most one)
    observers: list[Observer] = field(default_factory=list)  # its WatchSession calls
    runtime: Runtime | None = None  # set when the registry opens it
    busy: bool = False  # the actor is at work (a frame, a job): not idle
    _jobs: collections.deque = field(default_factory=collections.deque, repr=False)
    _items: collections.deque = field(default_factory=collections.deque, repr=False)
    _changed: asyncio.Event = field(default_factory=asyncio.Event, repr=False)  # actor waits
    _room: asyncio.Event = field(default_factory=asyncio.Event, repr=False)  # "all" reader waits
    _newest: Incoming | None = field(default=None, repr=False)  # "latest": replaceable
    _task: asyncio.Task | None = field(default=None, repr=False)

    # ------------------------------------------------------------ reading (any task)

    def touch(self) -> None:
        """Record activity (a frame, a stream, a map read) for the idle timeout."""
        self.last_active = time.monotonic()
        self.last_active_unix = time.time()

    def idle(self) -> bool:
        """No activity for longer than the idle timeout."""
        return time.monotonic() - self.last_active > self.runtime.idle_timeout_s

    @property
    def map_points(self) -> int:
        return self.segmenter.num_points if self.segmenter is not None else self.final[0]

    def memory_bytes(self) -> int:
        seg = self.segmenter
        return int(seg.bytes_per_point() * seg.num_points) if seg is not None else self.final[1]

    def queued(self) -> int:
        """Frames waiting for their turn that will be stepped (not those to be DROPPED)."""
        return sum(isinstance(i, Incoming) and i.request is not None for i in self._items)

    def waiting(self) -> int:
        """Frames waiting in the mailbox for their turn, those to be DROPPED included."""
        return sum(isinstance(i, Incoming) for i in self._items)

    def gone(self) -> ServiceError:
        return ServiceError(grpc.StatusCode.NOT_FOUND, f"session {self.id} was "
                            f"{self.closed_reason}")

    def _taken_over(self) -> ServiceError:
        return ServiceError(grpc.StatusCode.ABORTED,
                            f"session {self.id} was taken over by a newer stream")

    def info(self) -> pb.SessionInfo:
        info = pb.SessionInfo(
            session_id=self.id, name=self.config.name, config=self.config,
            created_unix=self.created_unix, last_active_unix=self.last_active_unix,
            frames_processed=self.frames_processed, frames_dropped=self.frames_dropped,
            frames_rejected=self.frames_rejected, frames_skipped=self.frames_skipped,
            map_points=self.map_points, last_frame_index=self.last_index,
            streaming=self.stream is not None, memory_bytes=self.memory_bytes(),
            observers=len(self.observers),
        )
        if self.snapshot_index is not None:
            info.snapshot_index = self.snapshot_index
        if self.segmenter is not None:
            info.world.CopyFrom(world_to_pb(self.segmenter.world_info))
        return info

    def state_snapshot(self, model_digest: str = "") -> SessionSnapshot:
        """The whole state, taken between two frames (the actor's worker thread, or a
        session no actor runs yet); ``model_digest``: the model's ``weights_digest``."""
        return SessionSnapshot(
            session_id=self.id, principal=self.principal,
            config=self.config.SerializeToString(deterministic=True),
            created_unix=self.created_unix, frames_processed=self.frames_processed,
            frames_dropped=self.frames_dropped, frames_rejected=self.frames_rejected,
            frames_skipped=self.frames_skipped, last_index=self.last_index,
            taken_unix=time.time(), state=self.segmenter.state_bytes(), epoch=self.epoch,
            model_digest=model_digest)

    # ------------------------------------------------------------ the mailbox

    async def ask(self, job: Callable[[], Awaitable[T]]) -> T:
        """``await job()`` in the actor, after the frame in progress; its answer or error.
        ``ServiceError(NOT_FOUND)`` when the session is closed, before or meanwhile."""
        return await self._post(job, reply=True)

    def _post(self, job: Callable[[], Awaitable[Any]], reply: bool) -> asyncio.Future | None:
        future = asyncio.get_running_loop().create_future() if reply else None
        if self.segmenter is None and future is not None:
            future.set_exception(self.gone())
        elif self.segmenter is not None:
            self._jobs.append((job, future))
            self._wake()
        return future

    def _wake(self) -> None:
        self._changed.set()
        if self._task is None:
            self._task = asyncio.get_running_loop().create_task(self._run())

    def attach(self, stream: Stream) -> None:
        """Make ``stream`` the session's: an earlier one ends ABORTED after its frame in
        progress (a reconnecting client need not wait for keepalive)."""
        stream.sent = self._wake

        async def attach() -> None:
            self._end_stream(self._taken_over())
            self.stream = stream
        self._post(attach, reply=False)

    def detach(self, stream: Stream) -> None:
        """``stream``'s call is over: its frames not started are not."""
        async def detach() -> None:
            if self.stream is stream:
                self.stream = None
            self.touch()
        self._post(detach, reply=False)

    async def put(self, stream: Stream, request: pb.FrameRequest) -> None:
        """A frame of ``stream`` for its turn, under the session's backlog policy."""
        item = Incoming(stream, int(request.index), request.timestamp, request)
        if self.config.backlog == pb.BACKLOG_POLICY_LATEST:
            if self._newest is not None and self._newest.stream is stream:
                self._newest.request = None  # answered DROPPED in its turn
            self._newest = item
        while self.queued() >= self.runtime.max_queued_frames and self.segmenter is not None:
            self._room.clear()
            await self._room.wait()
        self._enqueue(item)

    def put_end(self, stream: Stream, error: ServiceError | None = None) -> None:
        """``stream`` has no more frames: it ends after them (with ``error``, if any)."""
        self._enqueue(StreamEnd(stream, error))

    def _enqueue(self, item: Incoming | StreamEnd) -> None:
        if self.segmenter is None:
            item.stream.end(self.gone())
            return
        self._items.append(item)
        self._wake()

    # ------------------------------------------------------------ the actor

    async def _run(self) -> None:
        """Jobs first, then the attached stream's items in order, until the close."""
        try:
            while self.segmenter is not None:
                item = await self._next()
                self.busy = True
                try:
                    if isinstance(item, tuple):
                        await self._job(*item)
                    elif isinstance(item, StreamEnd):
                        item.stream.end(item.error)
                    else:
                        await self._frame(item)
                finally:
                    self.busy = False
        finally:
            self._refuse_the_rest()

    async def _next(self) -> tuple | Incoming | StreamEnd:
        """The next job, else the next item of the attached stream. A frame to step waits,
        in the mailbox, for room for its result and for a worker; items of an ended or
        replaced stream are discarded unstarted."""
        while True:
            if self._jobs:
                self.runtime.leave(self)  # a job needs no worker: others go first
                return self._jobs.popleft()
            while self._items and (self._items[0].stream is not self.stream
                                   or self.stream.ended):
                self._items.popleft()
                self._room.set()
            item = self._items[0] if self._items else None
            if isinstance(item, Incoming):
                item.refusal = self._refusal(item.index)
                steps = item.request is not None and item.refusal is None
                if not steps or (item.stream.has_room() and self.runtime.take_worker(self)):
                    return self._pop()
                if not item.stream.has_room():
                    self.runtime.leave(self)
            elif item is not None:
                return self._pop()
            else:
                self.runtime.leave(self)
            self._changed.clear()
            await self._changed.wait()

    def _pop(self) -> Incoming | StreamEnd:
        item = self._items.popleft()
        self._room.set()
        if item is self._newest:
            self._newest = None
        return item

    async def _job(self, job: Callable[[], Awaitable[Any]], future: asyncio.Future | None
                   ) -> None:
        try:
            answer = await job()
        except Exception as e:  # the asker's to handle
            if future is None:
                log.exception("session job failed", extra={"session": self.id})
            elif not future.done():
                future.set_exception(e)
        else:
            if future is not None and not future.done():
                future.set_result(answer)

    def _refuse_the_rest(self) -> None:
        """The actor is done (closed, or the server stops): what waits is answered."""
        error = self.gone() if self.segmenter is None else ServiceError(
            grpc.StatusCode.UNAVAILABLE, "the server is stopping")
        for _, future in self._jobs:
            if future is not None and not future.done():
                future.set_exception(error)
        for item in self._items:
            item.stream.end(error)
        self._end_observers(error)
        self._jobs.clear()
        self._items.clear()
        self._room.set()
        self.runtime.leave(self)

    def stop(self) -> None:
        """The server stops: end the actor (a step in progress is waited for)."""
        if self._task is not None:
            self._task.cancel()

    async def _on_pool(self, fn: Callable[..., T], *args: Any) -> T:
        """``fn(*args)`` on the worker pool, awaited shielded: an actor cancelled meanwhile
        (the server stops) returns only once it is over, so no step outlives its actor."""
        work = asyncio.get_running_loop().run_in_executor(self.runtime.pool, fn, *args)
        try:
            return await asyncio.shield(work)
        except asyncio.CancelledError:
            await asyncio.wait([work])
            raise

    # ------------------------------------------------------------ frames

    async def _frame(self, item: Incoming) -> None:
        if item.refusal is not None:
            self._reject(item, item.refusal)
        elif item.request is None:
            self._dropped(item)
        else:
            try:
                await self._step_frame(item)
            except SessionFenced:
                pass  # dropped after the frame was fused here: its stream ended with the error
            except ServiceError as e:
                self._reject(item, e)
            except Exception as e:  # a bug, not the frame: this stream ends, the session stays
                log.exception("frame failed", extra={"session": self.id, "index": item.index})
                item.stream.end(ServiceError(grpc.StatusCode.UNKNOWN,
                                             f"frame {item.index}: {type(e).__name__}: {e}"))

    def _refusal(self, index: int) -> ServiceError | None:
        """The one check of a frame's index, when its turn comes: at most MAX_FRAME_INDEX
        (the map records frames as int32), and after the last frame fused, skipped or
        dropped (a rejected frame consumes none, so its corrected re-send is taken)."""
        if index > MAX_FRAME_INDEX:
            return ServiceError(grpc.StatusCode.INVALID_ARGUMENT,
                                f"index: frame {index} is over {MAX_FRAME_INDEX} (2^31 - 1), "
                                "the largest index")
        if index <= self.last_index:
            return ServiceError(grpc.StatusCode.FAILED_PRECONDITION,
                                f"index: frame {index} is not after the session's last "
                                f"frame {self.last_index} (duplicate or out of order)")
        return None

    def _status(self, item: Incoming, status: int, error: ServiceError | None = None
                ) -> pb.FrameResult:
        return codec.status_result(item.index, item.timestamp, status,
                                   map_points=self.map_points,
                                   frames_dropped=self.frames_dropped,
                                   code=error.code.value[0] if error else 0,
                                   message=error.message if error else "")

    def _dropped(self, item: Incoming) -> None:
        self.frames_dropped += 1
        self.last_index = item.index
        metrics = self.runtime.metrics
        metrics.dropped.inc()
        metrics.frames.labels("dropped").inc()
        self._answer(item, self._status(item, pb.FRAME_STATUS_DROPPED))

    def _reject(self, item: Incoming, error: ServiceError) -> None:
        """A bad frame: REJECTED (``frame_errors=report``) or the end of its stream; the
        map is unchanged either way."""
        self.frames_rejected += 1
        metrics = self.runtime.metrics
        metrics.frames.labels("rejected").inc()
        if self.config.frame_errors != pb.FRAME_ERROR_POLICY_REPORT:
            item.stream.end(error)
            return
        metrics.errors.labels("StreamFrames", error.code.name).inc()
        self._answer(item, self._status(item, pb.FRAME_STATUS_REJECTED, error))

    async def _step_frame(self, item: Incoming) -> None:
        runtime = self.runtime
        queue_ms = (time.perf_counter() - item.received) * 1000.0
        points = self.config.results.points or bool(self.observers)  # observers get them
        try:  # with the worker _next took for it
            result = await self._on_pool(codec.step_frame, self.segmenter, item.request,
                                         self.config, self.intrinsics,
                                         runtime.max_message_bytes, self.frames_dropped,
                                         points)
        finally:
            runtime.free_worker()
            self.touch()  # a long step is activity, not idleness
        self.last_index = item.index
        if result is None:  # the client marked the pose invalid: nothing fused
            self.frames_skipped += 1
            runtime.metrics.frames.labels("skipped").inc()
            self._answer(item, self._status(item, pb.FRAME_STATUS_SKIPPED))
            return
        self.frames_processed += 1
        runtime.frames_processed += 1
        result.timings_ms["queue"] = queue_ms
        result.timings_ms["server_total"] = (time.perf_counter() - item.received) * 1000.0
        runtime.metrics.observe_timings(dict(result.timings_ms))
        runtime.metrics.frames.labels("processed").inc()
        await self._fused(item, result)

    async def _fused(self, item: Incoming, result: pb.FrameResult) -> None:
        """After a frame is fused: the one place every fused frame's result passes, with
        the map as the frame left it (the periodic snapshot). SessionFenced when its
        snapshot finds another replica owns the session."""
        snapshots = self.runtime.snapshots
        if snapshots is not None and snapshots.due(self):
            await self._snapshot("periodic")
        self._answer(item, result)

    def _answer(self, item: Incoming, result: pb.FrameResult) -> None:
        """Every answer of a frame: to its stream and, as a FrameUpdate, to the observers
        (never waiting for them)."""
        if self.snapshot_index is not None:
            result.snapshot_index = self.snapshot_index
        if self.observers:
            publish(self.observers, result, item.request)
        if not self.config.results.points:  # stepped with them for observers
            strip_points(result)
        item.stream.answer(result)

    # ------------------------------------------------------------ observers

    async def watch(self, observer: Observer, per_session: int, in_all: int,
                    with_map: bool) -> MapPoints | None:
        """Attach ``observer`` between two frames and return a copy of the map then
        (``with_map``), so its updates start with the next frame. RESOURCE_EXHAUSTED
        beyond ``per_session`` observers of this session or ``in_all`` of the server."""
        async def watch() -> MapPoints | None:
            runtime = self.runtime
            if len(self.observers) >= per_session:
                raise ServiceError(grpc.StatusCode.RESOURCE_EXHAUSTED,
                                   f"session {self.id} has {len(self.observers)} observers, "
                                   f"the server's max_observers_per_session {per_session}")
            if runtime.observers >= in_all:
                raise ServiceError(grpc.StatusCode.RESOURCE_EXHAUSTED,
                                   f"the server has {runtime.observers} observers, its "
                                   f"max_observers {in_all}")
            self.observers.append(observer)
            runtime.observers += 1
            return await self._on_pool(self.segmenter.map_points) if with_map else None
        return await self.ask(watch)

    def unwatch(self, observer: Observer) -> None:
        """``observer``'s call is over (or never began): it is sent nothing more."""
        if observer in self.observers:
            self.observers.remove(observer)
            self.runtime.observers -= 1

    def _end_observers(self, error: ServiceError) -> None:
        for observer in self.observers:
            observer.end(error)
        self.runtime.observers -= len(self.observers)
        self.observers.clear()

    # ------------------------------------------------------------ snapshots and the close

    async def _snapshot(self, why: str) -> bool:
        """Write the state now to the store, unless nothing changed since the last
        snapshot; True when the store holds it (a failed write is logged: False). A write
        this replica's claim no longer covers drops the session and raises SessionFenced."""
        snapshots = self.runtime.snapshots
        if snapshots is None or self.epoch == 0 or self.snapshot_mark == progress(self):
            return True  # epoch 0: CreateSession has not claimed it yet
        snap = await self._on_pool(self.state_snapshot, snapshots.model_digest)
        try:
            written = await snapshots.write(snap, why)
        except SnapshotFenced as e:
            raise self._drop(SessionFenced(self.id, e.epoch, e.current), why) from None
        if written:
            self.snapshot_index = snap.last_index
            self.snapshot_mark = progress(self)  # nothing changed while it was written
            self.snapshot_at = time.monotonic()
        return written

    def _drop(self, error: SessionFenced, why: str) -> SessionFenced:
        """Another replica owns the session: end its stream with ``error`` and close it
        here (counted and logged once); returns the error to raise."""
        if self.fenced is None:
            self.fenced = error
            self.runtime.metrics.snapshots_fenced.labels(why).inc()
            log.warning("snapshot fenced", extra={
                "session": self.id, "why": why, "epoch": error.epoch,
                "current_epoch": error.current,
                "detail": "another replica claimed the session: dropped here"})
        if self.segmenter is not None:
            self.runtime.metrics.sessions_closed.labels("moved").inc()
            self._close(error.reason, error)
        return self.fenced

    def _close(self, reason: str, error: ServiceError | None = None) -> None:
        """Release the segmenter (a step of it is over by now), end the attached stream
        (``error``, else NOT_FOUND saying why) and leave the registry: the actor stops."""
        self.closed_reason = reason
        self.final = (self.map_points, self.memory_bytes())
        self.segmenter = None
        self._end_stream(error or self.gone())
        self.runtime.leave(self)
        self.runtime.forget(self)

    def _end_stream(self, error: ServiceError) -> None:
        if self.stream is not None:
            self.stream.end(error)
            self.stream = None

    async def close(self, reason: str, final: str = "", *, if_idle: bool = False,
                    retry: str = "retry the close") -> bool:
        """Close after the frame in progress. ``final``: "forget" deletes the stored
        snapshot, "close" or "idle" writes a last one (what ``why`` it is counted as),
        "" touches no store. False when ``if_idle`` and the session was active since.
        UNAVAILABLE when the last snapshot could not be written (the session stays open,
        nothing lost; ``retry`` says what to do); SessionFenced when another replica owns
        it (dropped)."""
        async def close() -> bool:
            if if_idle and not self.idle():
                return False
            snapshots = self.runtime.snapshots
            if snapshots is not None and final == "forget":
                try:
                    await snapshots.forget(self.id, self.epoch)
                except SnapshotFenced as e:
                    raise self._drop(SessionFenced(self.id, e.epoch, e.current), "close") \
                        from None
            elif final and not await self._snapshot(final):
                raise ServiceError(
                    grpc.StatusCode.UNAVAILABLE,
                    f"session {self.id}: its final snapshot could not be written to the "
                    f"snapshot store, so it stays open (nothing lost); {retry}")
            self._close(reason)
            return True
        return await self.ask(close)

    async def take_over(self) -> int:
        """End the attached stream ABORTED after its frame in progress (a ResumeSession
        replaces it); the last frame index, that frame counted."""
        async def take_over() -> int:
            self._end_stream(self._taken_over())
            return self.last_index
        return await self.ask(take_over)

    async def map_copy(self) -> MapPoints:
        """A copy of every map point, taken between two frames."""
        return await self.ask(lambda: self._on_pool(self.segmenter.map_points))

    async def drain(self) -> None:
        """The server drains: snapshot (with a store), then end the attached stream
        UNAVAILABLE with ``x-fapc-resume: 1`` after its frame in progress."""
        async def drain() -> None:
            try:
                await self._snapshot("drain")
            except SessionFenced:
                return  # dropped: its stream ended with the error
            self._end_stream(ServiceError(
                grpc.StatusCode.UNAVAILABLE,
                "server is draining: reconnect and resume the session", RESUME_TRAILER))
            self._end_observers(ServiceError(
                grpc.StatusCode.UNAVAILABLE,
                "server is draining: watch the session again where it is resumed"))
        await self.ask(drain)

    async def drop(self, error: SessionFenced, why: str) -> None:
        """Another replica claimed the session (found by an epoch check): drop it here."""
        async def drop() -> None:
            self._drop(error, why)
        await self.ask(drop)
