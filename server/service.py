"""The ``fapc.v1.SegmentationService`` servicer (grpc.aio).

Frames of a stream flow reader -> backlog -> worker loop (both in
:mod:`fapc.server.stream`): the reader pulls requests and applies the backlog policy;
the worker loop (the handler's async generator) takes one item at a time and runs the
CPU-bound step on the shared thread pool under the session's lock, then yields its
result. Bad input is answered per ``SessionConfig.frame_errors`` (end the call with the
status, or a REJECTED result); either way the frame changes nothing in the map.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import AsyncIterator
from concurrent.futures import ThreadPoolExecutor

import grpc
import torch

import fapc
from fapc.data.labels import IGNORE
from fapc.model import FAPCNet
from fapc.server import codec
from fapc.server.auth import current_principal
from fapc.server.backlog import Backlog, Fail, make_backlog
from fapc.server.config import ServerConfig
from fapc.server.errors import ServiceError, SessionFenced
from fapc.server.fencing import Fence
from fapc.server.frames import FrameProcessor
from fapc.server.metrics import Metrics
from fapc.server.resume import Snapshotter, claim_new, resume_from_store
from fapc.server.sessions import Session, SessionManager, shown_id
from fapc.server.stream import read_requests, work
from fapc.v1 import service_pb2 as pb
from fapc.v1 import service_pb2_grpc as pb_grpc
from fapc.wire import SESSION_HEADER

log = logging.getLogger(__name__)

SERVICE_NAME = pb.DESCRIPTOR.services_by_name["SegmentationService"].full_name
CLIENT_CLOSE = "closed by the client"


def _header(context: grpc.aio.ServicerContext, key: str) -> str:
    return str(dict(context.invocation_metadata() or ()).get(key, ""))


class SegmentationServicer(pb_grpc.SegmentationServiceServicer):
    """Sessions of one server sharing ``model``; see the module docstring for the flow."""

    def __init__(self, config: ServerConfig):
        self.config = config
        self.workers, self.torch_threads = config.pool_sizes()
        self._threads_before = torch.get_num_threads()  # restored by shutdown (embedded use)
        torch.set_num_threads(self.torch_threads)  # process-wide: workers x threads <= cores
        self.pool = ThreadPoolExecutor(self.workers, thread_name_prefix="fapc-step")
        self._sessions: SessionManager | None = None  # set by load(): the model is ready
        self.metrics = Metrics(
            lambda: len(self._sessions or ()),
            lambda: self._sessions.total_points() if self._sessions else 0,
        )
        self.device = ""
        self.frames = FrameProcessor(self.pool, self.metrics, config.limits.max_message_bytes)
        self.draining = False
        self.started = time.monotonic()
        self._backlogs: dict[str, Backlog] = {}  # session id -> its attached stream's backlog
        self.snapshots = Snapshotter.from_config(config.snapshots, self.pool,
                                                 self.metrics)  # None: snapshots off
        self.fence = Fence(self.snapshots, self._backlogs, lambda: self.sessions, self.metrics)

    def load(self, model: FAPCNet, model_name: str) -> None:
        """Serve sessions with ``model`` (shared by all of them)."""
        self.device = str(model.device)
        self._sessions = SessionManager(self.config, model, model_name)
        if self.snapshots is not None:  # snapshots record the weights they were made with
            self.snapshots.model_digest = self._sessions.model_digest
            setup = self.snapshots.setup  # read by check() at start
            self._sessions.warn_if_snapshots_can_outgrow(setup.max_blob_bytes,
                                                         setup.max_blob_setting)
        self._sessions.warn_if_maps_can_outgrow_memory()

    @property
    def ready(self) -> bool:
        return self._sessions is not None

    @property
    def sessions(self) -> SessionManager:
        if self._sessions is None:
            raise ServiceError(grpc.StatusCode.UNAVAILABLE,
                               "the server is still starting (loading the model, warming up)")
        return self._sessions

    # ------------------------------------------------------------ helpers

    def _fail(self, method: str, code: grpc.StatusCode, message: str) -> None:
        self.metrics.errors.labels(method, code.name).inc()
        log.info("call failed", extra={"method": method, "code": code.name, "detail": message})

    async def _abort(self, context: grpc.aio.ServicerContext, method: str,
                     error: ServiceError) -> None:
        self._fail(method, error.code, error.message)
        await context.abort(error.code, error.message, trailing_metadata=error.trailers)

    def _limits(self) -> pb.ServerLimits:
        lim = self.config.limits
        return pb.ServerLimits(
            max_sessions=lim.max_sessions, max_message_bytes=lim.max_message_bytes,
            idle_timeout_s=lim.idle_timeout_s, max_points_per_session=lim.max_points_per_session,
            max_points_per_frame=lim.max_points_per_frame,
            max_queued_frames=lim.max_queued_frames, max_points_total=lim.max_points_total,
            max_frame_pixels=lim.max_frame_pixels,
        )

    def _lookup(self, session_id: str, *, touch: bool = True) -> Session:
        """The open session; ``touch`` counts the call as activity for the idle timeout
        (frames, streams and GetMap do; GetSession/CloseSession, mere monitoring, do not)."""
        principal = current_principal()  # None: auth off, every session reachable
        session = self.sessions.get(session_id, principal.name if principal else None)
        if touch:
            session.touch()
        return session

    # ------------------------------------------------------------ unary calls

    async def CreateSession(self, request: pb.SessionConfig,
                            context: grpc.aio.ServicerContext) -> pb.Session:
        draining = ServiceError(grpc.StatusCode.UNAVAILABLE,
                                "server is draining: create the session on another replica")
        try:
            if self.draining:
                raise draining
            principal = current_principal()
            session = self.sessions.create(
                request, proposed_id=_header(context, SESSION_HEADER),
                principal=principal.name if principal else "",
                principal_max_sessions=principal.max_sessions if principal else 0)
            await claim_new(self.snapshots, self.sessions, session)  # epoch 1 for a new id
            if self.draining:  # begun during the claim: the drain passed it by unclaimed
                await self._unmake(session)
                raise draining
        except ServiceError as e:
            await self._abort(context, "CreateSession", e)
        self.metrics.sessions_created.inc()
        return pb.Session(session_id=session.id, config=session.config, limits=self._limits(),
                          last_frame_index=-1)

    async def _unmake(self, session: Session) -> None:
        """Undo a CreateSession: its claim released, the session closed."""
        async with session.lock:
            with contextlib.suppress(SessionFenced):
                if self.snapshots is not None:
                    await self.snapshots.forget(session)
            self.sessions.close(session, "not created: the server is draining")

    async def GetSession(self, request: pb.SessionRef,
                         context: grpc.aio.ServicerContext) -> pb.SessionInfo:
        try:
            session = self._lookup(request.session_id, touch=False)
            await self.fence.check(session, "read")  # not a stale copy's counters
            return session.info()
        except ServiceError as e:
            await self._abort(context, "GetSession", e)

    async def CloseSession(self, request: pb.SessionRef,
                           context: grpc.aio.ServicerContext) -> pb.SessionInfo:
        """The session's final counters: ``info()`` keeps its map size at the close."""
        try:
            session = self._lookup(request.session_id, touch=False)
            await self.close_session(session, CLIENT_CLOSE)
        except ServiceError as e:
            await self._abort(context, "CloseSession", e)
        return session.info()

    async def close_session(self, session: Session, reason: str, if_idle: bool = False
                            ) -> bool:
        """Free the session after its frame in progress, and end its attached stream
        (:class:`SessionFenced`: dropped instead, another replica owns it). A final
        snapshot that must be kept (idle expiry, ``keep_on_close``) and cannot be written
        leaves the session open: ``ServiceError(UNAVAILABLE)``, nothing lost. ``if_idle``:
        False (left open) when the session was active since the reaper listed it."""
        client = reason == CLIENT_CLOSE
        async with session.lock:
            if if_idle and not self.sessions.is_idle(session):
                return False
            if not await self.fence.final(session, client):
                raise ServiceError(
                    grpc.StatusCode.UNAVAILABLE,
                    f"session {session.id}: its final snapshot could not be written to the "
                    f"snapshot store, so it stays open (nothing lost); "
                    + ("retry the close" if client else "the idle reaper retries"))
            self.sessions.close(session, reason)
        backlog = self._backlogs.get(session.id)
        if backlog is not None:  # its next frame would find the session closed anyway
            backlog.interrupt(Fail(grpc.StatusCode.NOT_FOUND, f"session {session.id} was {reason}"))
        self.metrics.sessions_closed.labels("client" if client else "idle").inc()
        return True

    async def ResumeSession(self, request: pb.SessionRef,
                            context: grpc.aio.ServicerContext) -> pb.Session:
        try:
            if self.draining:
                raise ServiceError(grpc.StatusCode.UNAVAILABLE,
                                   "server is draining: resume the session on another replica")
            session, resumed = await self._resume(request.session_id)
        except ServiceError as e:
            await self._abort(context, "ResumeSession", e)
        return pb.Session(session_id=session.id, config=session.config, limits=self._limits(),
                          last_frame_index=session.last_index, resumed=resumed)

    async def _resume(self, session_id: str) -> tuple[Session, bool]:
        """The session open here (its stream taken over) or restored from the store."""
        try:
            session = self._lookup(session_id)
            await self.fence.check(session, "resume")  # SessionFenced: claimed elsewhere since
        except ServiceError:  # not open here (or no longer ours): from the store
            return await self._resume_stored(session_id), True
        self._take_over(session)
        async with session.lock:  # the old stream's frame in progress is answered first
            # and fused: a cancelled stream lets the asyncio lock go while its worker thread
            # still steps the frame, and last_frame_index must count that frame
            await asyncio.to_thread(session.wait_for_step)
            if session.segmenter is not None:
                return session, False
        # closed while this call waited for its lock (idle expiry, a fenced write, a
        # close): what the store holds of it, as for any session no longer open here
        return await self._resume_stored(session_id), True

    async def _resume_stored(self, session_id: str) -> Session:
        principal = current_principal()  # a resumed session counts against its limit
        return await resume_from_store(self.snapshots, self.sessions, session_id,
                                       principal.name if principal else None,
                                       principal.max_sessions if principal else 0)

    def _take_over(self, session: Session) -> None:
        """End the attached stream after its frame in progress: a new stream (or a
        ResumeSession) of the same principal replaces it, e.g. after a silent disconnect."""
        backlog = self._backlogs.get(session.id)
        if session.stream is not None and backlog is not None:
            backlog.interrupt(Fail(grpc.StatusCode.ABORTED,
                                   f"session {session.id} was taken over by a newer stream"))

    async def ListSessions(self, request: pb.ListSessionsRequest,
                           context: grpc.aio.ServicerContext) -> pb.ListSessionsResponse:
        open_sessions = self._sessions.sessions() if self._sessions is not None else []
        principal = current_principal()  # auth on: only the caller's own sessions
        if principal is not None:
            open_sessions = [s for s in open_sessions if s.principal == principal.name]
        # one store read for all: a copy another replica claimed since is dropped here
        # instead of listed
        kept = await self.fence.check_many(open_sessions, "read")
        return pb.ListSessionsResponse(
            sessions=[s.info() for s, ours in zip(open_sessions, kept, strict=True) if ours])

    async def GetServerInfo(self, request: pb.GetServerInfoRequest,
                            context: grpc.aio.ServicerContext) -> pb.ServerInfo:
        manager = self._sessions  # None while the model loads (an empty one is falsy)
        open_sessions = manager.sessions() if manager is not None else []
        load = pb.ServerLoad(
            sessions=len(open_sessions),
            streaming_sessions=sum(s.stream is not None for s in open_sessions),
            queued_frames=sum(b.qsize() for b in list(self._backlogs.values())),
            busy_workers=self.frames.busy, frames_processed=self.frames.frames_processed,
            map_points=manager.total_points() if manager is not None else 0,
        )
        return pb.ServerInfo(
            version=fapc.__version__, model=manager.model_name if manager is not None else "",
            device=self.device,
            limits=self._limits(), load=load, workers=self.workers,
            torch_threads=self.torch_threads, uptime_s=time.monotonic() - self.started,
            serving=self.ready and not self.draining, classes=codec.label_classes(),
            no_label=IGNORE,
        )

    async def GetMap(self, request: pb.GetMapRequest,
                     context: grpc.aio.ServicerContext) -> AsyncIterator[pb.MapChunk]:
        try:
            session = self._lookup(request.session_id)
            await self.fence.check(session, "read")  # not a stale copy's map
            async with session.lock:
                if session.segmenter is None:
                    raise ServiceError(grpc.StatusCode.NOT_FOUND,
                                       f"session {session.id} was {session.closed_reason}")
                loop = asyncio.get_running_loop()
                points = await loop.run_in_executor(self.pool, session.map_snapshot)
        except ServiceError as e:
            await self._abort(context, "GetMap", e)
        per_chunk = codec.map_chunk_points(self.config.limits.max_message_bytes,
                                           request.max_points_per_chunk)
        for chunk in codec.map_chunks(points, per_chunk):
            yield chunk

    # ------------------------------------------------------------ the stream

    async def StreamFrames(self, request_iterator: AsyncIterator[pb.FrameRequest],
                           context: grpc.aio.ServicerContext) -> AsyncIterator[pb.FrameResult]:
        try:
            first = await anext(request_iterator, None)
            session = await self._attach(first, context)
        except ServiceError as e:
            await self._abort(context, "StreamFrames", e)
            return
        if session is None:  # no frame, or a first message WireGuard refuses: no stream
            return
        backlog = make_backlog(session.config.backlog, self.config.limits.max_queued_frames)
        self._backlogs[session.id] = backlog
        reader = asyncio.create_task(read_requests(first, request_iterator, session, backlog))
        log.info("stream attached", extra={"session": session.id, "peer": context.peer()})
        try:
            async for result in work(session, backlog, self.frames, self.fence,
                                     self.snapshots):
                yield result
        except ServiceError as e:
            await self._abort(context, "StreamFrames", e)
        finally:
            reader.cancel()
            self._detach(session, context)
            log.info("stream detached", extra={"session": session.id})

    async def _attach(self, first: pb.FrameRequest | None,
                      context: grpc.aio.ServicerContext) -> Session | None:
        """The session the stream's frames go to, its earlier stream taken over; None for a
        stream without a frame, which takes nothing over (``NOT_FOUND`` still for an
        unknown session it names)."""
        header = dict(context.invocation_metadata() or ()).get(SESSION_HEADER, "")
        sid = first.session_id if first is not None and first.session_id else header
        if header and first is not None and first.session_id and header != first.session_id:
            raise ServiceError(grpc.StatusCode.FAILED_PRECONDITION,
                               f"session_id: the first frame names {shown_id(first.session_id)} "
                               f"but {SESSION_HEADER} metadata names {shown_id(header)}")
        self._refuse_if_draining()
        if first is None:
            if sid:
                self._lookup(sid)
            return None
        session = self._lookup(sid)
        await self.fence.check(session, "stream")  # frames fused here would be lost
        self._refuse_if_draining()  # again: a drain begun meanwhile would miss this stream
        self._take_over(session)  # a second stream replaces the first (reconnect)
        session.stream = context
        return session

    def _refuse_if_draining(self) -> None:
        if self.draining:
            raise ServiceError(grpc.StatusCode.UNAVAILABLE,
                               "server is draining: reconnect and resume the session elsewhere")

    def _detach(self, session: Session, context: grpc.aio.ServicerContext) -> None:
        if session.stream is context:  # not a stream that was taken over
            session.stream = None
            self._backlogs.pop(session.id, None)
        session.touch()

    # ------------------------------------------------------------ life cycle

    @property
    def _idle_reason(self) -> str:
        """What later calls for an idle-expired session are told it "was" (the final
        snapshot its expiry wrote, with a store, lets the client continue it)."""
        kept = " (its snapshot is kept: ResumeSession continues it)" if self.snapshots else ""
        return f"closed after the idle timeout{kept}"

    async def expire_idle(self) -> int:
        """Free the sessions idle past the timeout (closed, or dropped when another replica
        owns them); returns how many."""
        freed = 0
        for session in self.sessions.idle():
            try:  # each after the previous one's final snapshot: it may be active again
                freed += await self.close_session(session, self._idle_reason, if_idle=True)
            except SessionFenced:  # dropped: another replica owns it
                freed += 1
            except ServiceError as e:  # its final snapshot failed: kept, retried later
                log.warning("idle session kept open", extra={"session": session.id,
                                                             "error": e.message})
            except Exception:  # a bug in one session must not keep the others open
                log.exception("idle session could not be closed",
                              extra={"session": session.id})
        return freed

    async def check_streams(self) -> int:
        """End the streams attached here whose sessions another replica claimed since, and
        drop those sessions (one store request for all); returns how many."""
        manager = self._sessions
        streaming = [s for s in manager.sessions() if s.stream is not None] \
            if manager is not None and self.snapshots is not None else []
        if not streaming:
            return 0
        kept = await self.fence.check_many(streaming, "attached", background=True)
        return kept.count(False)

    async def drain(self, deadline_s: float | None = None) -> None:
        """No new sessions; every stream ends after its frame in progress (UNAVAILABLE with
        ``x-fapc-resume: 1``); with a store, every open session is snapshotted first, all
        at once, for at most ``deadline_s`` (None: as long as it takes): a hung store must
        not hold the shutdown past its grace period. What is unfinished then is logged."""
        self.draining = True
        for backlog in list(self._backlogs.values()):
            backlog.interrupt(Fail(grpc.StatusCode.UNAVAILABLE,
                                   "server is draining: reconnect and resume the session",
                                   resume=True))
        sessions = self._sessions.sessions() if self._sessions is not None else []
        if self.snapshots is None or not sessions:
            return
        writes = {asyncio.create_task(self._drain_snapshot(s)): s for s in sessions}
        _, unfinished = await asyncio.wait(writes, timeout=deadline_s)
        for task in unfinished:
            task.cancel()
        if unfinished:
            log.warning("drain snapshots unfinished at the grace deadline", extra={
                "sessions": [writes[t].id for t in unfinished], "deadline_s": deadline_s})

    async def _drain_snapshot(self, session: Session) -> None:
        with contextlib.suppress(SessionFenced):  # dropped: another replica owns it
            await self.fence.snapshot(session, "drain")

    def shutdown(self) -> None:
        self.pool.shutdown(wait=False, cancel_futures=True)
        self.metrics.stop_http()
        torch.set_num_threads(self._threads_before)
