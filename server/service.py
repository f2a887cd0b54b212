"""The ``fapc.v1.SegmentationService`` servicer (grpc.aio): calls to and from the sessions.

A call finds its :class:`~fapc.server.session.Session` in the registry and hands it what
it asks for; the session's actor does it. ``StreamFrames`` attaches a stream to the
session, puts the client's requests in its mailbox (the backlog policy applies there) and
yields the results the actor answers, in order. Bad input is answered per
``SessionConfig.frame_errors`` (end the call with the status, or a REJECTED result); either
way the frame changes nothing in the map.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import AsyncIterator, Sequence
from concurrent.futures import ThreadPoolExecutor

import grpc
import torch

import fapc
from fapc.data.labels import IGNORE
from fapc.model import FAPCNet
from fapc.server import codec
from fapc.server.auth import current_principal
from fapc.server.config import ServerConfig
from fapc.server.errors import ServiceError, SessionFenced
from fapc.server.metrics import Metrics
from fapc.server.resume import Snapshotter, claim_new, resume_from_store, stale_many
from fapc.server.session import Runtime, Session, Stream
from fapc.server.sessions import SessionManager, shown_id
from fapc.server.watch import Observer
from fapc.v1 import service_pb2 as pb
from fapc.v1 import service_pb2_grpc as pb_grpc
from fapc.wire import SESSION_HEADER

log = logging.getLogger(__name__)

SERVICE_NAME = pb.DESCRIPTOR.services_by_name["SegmentationService"].full_name
CLIENT_CLOSE = "closed by the client"


def _header(context: grpc.aio.ServicerContext, key: str) -> str:
    return str(dict(context.invocation_metadata() or ()).get(key, ""))


class SegmentationServicer(pb_grpc.SegmentationServiceServicer):
    """Sessions of one server sharing one model; see the module docstring."""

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
        self.draining = False
        self.started = time.monotonic()
        self.snapshots = Snapshotter.from_config(config.snapshots, self.pool,
                                                 self.metrics)  # None: snapshots off
        lim = config.limits
        self.runtime = Runtime(self.pool, self.metrics, lim.max_message_bytes,
                               lim.max_queued_frames, lim.idle_timeout_s, self.snapshots,
                               self.workers)

    def load(self, model: FAPCNet, model_name: str, point_row_bytes: int) -> None:
        """Serve sessions with ``model`` (shared by all of them); ``point_row_bytes``: what
        a map point takes at the least with it (the start-up warnings' unit)."""
        self.device = str(model.device)
        self._sessions = SessionManager(self.config, model, model_name, self.runtime,
                                        point_row_bytes)
        setup = None
        if self.snapshots is not None:  # snapshots record the weights they were made with
            self.snapshots.model_digest = self._sessions.model_digest
            setup = self.snapshots.setup  # read by check() at start
        self._sessions.warn_of_outgrowing(setup and setup.max_blob_bytes,
                                          setup.max_blob_setting if setup else "")

    @property
    def ready(self) -> bool:
        return self._sessions is not None

    @property
    def sessions(self) -> SessionManager:
        if self._sessions is None:
            raise ServiceError(grpc.StatusCode.UNAVAILABLE,
                               "the server is still starting (loading the model, warming up)")
        return self._sessions

    def _open_sessions(self) -> list[Session]:
        return self._sessions.sessions() if self._sessions is not None else []

    # ------------------------------------------------------------ helpers

    async def _abort(self, context: grpc.aio.ServicerContext, method: str,
                     error: ServiceError) -> None:
        self.metrics.errors.labels(method, error.code.name).inc()
        log.info("call failed", extra={"method": method, "code": error.code.name,
                                       "detail": error.message})
        await context.abort(error.code, error.message, trailing_metadata=error.trailers)

    def _limits(self) -> pb.ServerLimits:
        lim = self.config.limits
        return pb.ServerLimits(
            max_sessions=lim.max_sessions, max_message_bytes=lim.max_message_bytes,
            idle_timeout_s=lim.idle_timeout_s, max_points_per_session=lim.max_points_per_session,
            max_points_per_frame=lim.max_points_per_frame,
            max_queued_frames=lim.max_queued_frames, max_points_total=lim.max_points_total,
            max_frame_pixels=lim.max_frame_pixels,
            max_observers_per_session=lim.max_observers_per_session,
            max_observers=lim.max_observers,
        )

    def _lookup(self, session_id: str, *, touch: bool = True) -> Session:
        """The open session; ``touch`` counts the call as activity for the idle timeout
        (frames, streams and GetMap do; GetSession/CloseSession, mere monitoring, do not)."""
        principal = current_principal()  # None: auth off, every session reachable
        session = self.sessions.get(session_id, principal.name if principal else None)
        if touch:
            session.touch()
        return session

    def _refuse_if_draining(self, then: str) -> None:
        if self.draining:
            raise ServiceError(grpc.StatusCode.UNAVAILABLE, f"server is draining: {then}")

    async def check_many(self, sessions: Sequence[Session], why: str,
                         background: bool = False) -> list[bool]:
        """Whether each session open here is still this replica's (one store read; ``why``:
        resume, read, stream, attached, close). Those another replica claimed since are
        dropped here, their streams ended; ``background``: see ``Snapshotter.owner_epochs``."""
        return [error is None for error in await self._fenced(sessions, why, background)]

    async def _fenced(self, sessions: Sequence[Session], why: str,
                      background: bool = False) -> list[SessionFenced | None]:
        found = await stale_many(self.snapshots, sessions, why, background)
        for session, error in zip(sessions, found, strict=True):
            if error is not None:
                with contextlib.suppress(ServiceError):  # closed meanwhile: gone already
                    await session.drop(error, why)
        return found

    async def _check(self, session: Session, why: str) -> None:
        """Raise SessionFenced (the session dropped here) when another replica claimed it
        since, so no caller is answered from a stale copy (ResumeSession then restores the
        store's)."""
        error = (await self._fenced([session], why))[0]
        if error is not None:
            raise error

    # ------------------------------------------------------------ unary calls

    async def CreateSession(self, request: pb.SessionConfig,
                            context: grpc.aio.ServicerContext) -> pb.Session:
        then = "create the session on another replica"
        try:
            self._refuse_if_draining(then)
            principal = current_principal()
            session = self.sessions.create(
                request, proposed_id=_header(context, SESSION_HEADER),
                principal=principal.name if principal else "",
                principal_max_sessions=principal.max_sessions if principal else 0)
            await claim_new(self.snapshots, self.sessions, session)  # epoch 1 for a new id
            if self.draining:  # begun during the claim: the drain passed it by unclaimed
                with contextlib.suppress(SessionFenced):
                    await session.close("not created: the server is draining",
                                        "forget" if self.snapshots else "")
                self._refuse_if_draining(then)
        except ServiceError as e:
            await self._abort(context, "CreateSession", e)
        self.metrics.sessions_created.inc()
        return pb.Session(session_id=session.id, config=session.config, limits=self._limits(),
                          last_frame_index=-1)

    async def GetSession(self, request: pb.SessionRef,
                         context: grpc.aio.ServicerContext) -> pb.SessionInfo:
        try:
            session = self._lookup(request.session_id, touch=False)
            await self._check(session, "read")  # not a stale copy's counters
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
        """Free the session after its frame in progress, and end its attached stream.
        The client's close deletes its snapshot (unless ``keep_on_close``); idle expiry
        keeps a final one, so it can still be resumed. A final snapshot that cannot be
        written leaves the session open: ``ServiceError(UNAVAILABLE)``, nothing lost;
        :class:`SessionFenced`: dropped instead, another replica owns it. ``if_idle``:
        False (left open) when the session was active since the reaper listed it."""
        client = reason == CLIENT_CLOSE
        final = "idle"
        if client and self.snapshots is not None and self.snapshots.config.keep_on_close:
            await self._check(session, "close")  # nothing new writes nothing a fence refuses
            final = "close"
        elif client:
            final = "forget" if self.snapshots is not None else ""
        retry = "retry the close" if client else "the idle reaper retries"
        if not await session.close(reason, final, if_idle=if_idle, retry=retry):
            return False
        self.metrics.sessions_closed.labels("client" if client else "idle").inc()
        return True

    async def ResumeSession(self, request: pb.SessionRef,
                            context: grpc.aio.ServicerContext) -> pb.Session:
        try:
            self._refuse_if_draining("resume the session on another replica")
            session, resumed = await self._resume(request.session_id)
        except ServiceError as e:
            await self._abort(context, "ResumeSession", e)
        return pb.Session(session_id=session.id, config=session.config, limits=self._limits(),
                          last_frame_index=session.last_index, resumed=resumed)

    async def _resume(self, session_id: str) -> tuple[Session, bool]:
        """The session open here (its stream taken over after the frame in progress, which
        ``last_frame_index`` counts) or, when it is not (or no longer) open here, restored
        from the store."""
        try:
            session = self._lookup(session_id)
            await self._check(session, "resume")  # SessionFenced: claimed elsewhere since
            await session.take_over()
            return session, False
        except ServiceError:  # not open here, or closed meanwhile: what the store holds
            principal = current_principal()  # a resumed session counts against its limit
            return await resume_from_store(self.snapshots, self.sessions, session_id,
                                           principal.name if principal else None,
                                           principal.max_sessions if principal else 0), True

    async def ListSessions(self, request: pb.ListSessionsRequest,
                           context: grpc.aio.ServicerContext) -> pb.ListSessionsResponse:
        open_sessions = self._open_sessions()
        principal = current_principal()  # auth on: only the caller's own sessions
        if principal is not None:
            open_sessions = [s for s in open_sessions if s.principal == principal.name]
        # one store read for all: a copy another replica claimed since is dropped here
        kept = await self.check_many(open_sessions, "read")
        return pb.ListSessionsResponse(
            sessions=[s.info() for s, ours in zip(open_sessions, kept, strict=True) if ours])

    async def GetServerInfo(self, request: pb.GetServerInfoRequest,
                            context: grpc.aio.ServicerContext) -> pb.ServerInfo:
        manager = self._sessions  # None while the model loads (an empty one is falsy)
        open_sessions = self._open_sessions()
        load = pb.ServerLoad(
            sessions=len(open_sessions),
            streaming_sessions=sum(s.stream is not None for s in open_sessions),
            queued_frames=sum(s.queued() for s in open_sessions),
            busy_workers=self.runtime.busy, frames_processed=self.runtime.frames_processed,
            map_points=manager.total_points() if manager is not None else 0,
            observers=self.runtime.observers,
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
            await self._check(session, "read")  # not a stale copy's map
            points = await session.map_copy()
        except ServiceError as e:
            await self._abort(context, "GetMap", e)
        per_chunk = codec.map_chunk_points(self.config.limits.max_message_bytes,
                                           request.max_points_per_chunk)
        for chunk in codec.map_chunks(points, per_chunk):
            yield chunk

    async def WatchSession(self, request: pb.WatchRequest,
                           context: grpc.aio.ServicerContext) -> AsyncIterator[pb.SessionUpdate]:
        """The map so far, then the session's frame updates (server/watch.py)."""
        observer, session = Observer(request.color), None
        try:
            try:
                self._refuse_if_draining("watch the session on the replica that resumes it")
                session = self._lookup(request.session_id, touch=False)  # watching is not use
                await self._check(session, "read")  # not a stale copy's map
                lim = self.config.limits
                points = await session.watch(observer, lim.max_observers_per_session,
                                             lim.max_observers, request.map or
                                             not request.HasField("map"))
                if points is not None:
                    per_chunk = codec.map_chunk_points(lim.max_message_bytes,
                                                       request.max_points_per_chunk)
                    for chunk in codec.map_chunks(points, per_chunk):
                        yield pb.SessionUpdate(map=chunk)
                async for update in observer.updates():
                    yield update
            except ServiceError as e:
                await self._abort(context, "WatchSession", e)
        finally:
            if session is not None:
                session.unwatch(observer)

    # ------------------------------------------------------------ the stream

    async def StreamFrames(self, request_iterator: AsyncIterator[pb.FrameRequest],
                           context: grpc.aio.ServicerContext) -> AsyncIterator[pb.FrameResult]:
        try:
            first = await anext(request_iterator, None)
            session = await self._stream_session(first, context)
        except ServiceError as e:
            await self._abort(context, "StreamFrames", e)
            return
        if session is None:  # no frame, or a first message WireGuard refuses: no stream
            return
        stream = Stream()
        session.attach(stream)  # an earlier stream ends after its frame in progress
        reader = asyncio.create_task(self._read(first, request_iterator, session, stream))
        log.info("stream attached", extra={"session": session.id, "peer": context.peer()})
        try:
            async for result in stream.results():
                yield result
        except ServiceError as e:
            await self._abort(context, "StreamFrames", e)
        finally:
            reader.cancel()
            session.detach(stream)
            log.info("stream detached", extra={"session": session.id})

    async def _stream_session(self, first: pb.FrameRequest | None,
                              context: grpc.aio.ServicerContext) -> Session | None:
        """The session the stream's frames go to; None for a stream without a frame, which
        takes nothing over (``NOT_FOUND`` still for an unknown session it names)."""
        header = _header(context, SESSION_HEADER)
        sid = first.session_id if first is not None and first.session_id else header
        if header and first is not None and first.session_id and header != first.session_id:
            raise ServiceError(grpc.StatusCode.FAILED_PRECONDITION,
                               f"session_id: the first frame names {shown_id(first.session_id)} "
                               f"but {SESSION_HEADER} metadata names {shown_id(header)}")
        then = "reconnect and resume the session elsewhere"
        self._refuse_if_draining(then)
        if first is None:
            if sid:
                self._lookup(sid)
            return None
        session = self._lookup(sid)
        await self._check(session, "stream")  # frames fused here would be lost
        self._refuse_if_draining(then)  # again: a drain begun meanwhile would miss this stream
        return session

    async def _read(self, request: pb.FrameRequest | None,
                    requests: AsyncIterator[pb.FrameRequest], session: Session,
                    stream: Stream) -> None:
        """The stream's requests -> the session's mailbox, then the stream's end (a
        stream-level error ends it after the frames before)."""
        try:
            while request is not None:
                if request.session_id and request.session_id != session.id:
                    session.put_end(stream, ServiceError(
                        grpc.StatusCode.FAILED_PRECONDITION,
                        f"session_id: changed mid-stream to {shown_id(request.session_id)}; "
                        "one stream, one session"))
                    return
                session.touch()
                await session.put(stream, request)
                request = await anext(requests, None)
            session.put_end(stream)
        except asyncio.CancelledError:
            raise
        except Exception as e:  # the transport failed (client gone, message too large)
            log.info("stream reader ended", extra={"session": session.id, "error": repr(e)})
            session.put_end(stream, ServiceError(grpc.StatusCode.CANCELLED,
                                                 f"reading the stream failed: {e}"))

    # ------------------------------------------------------------ life cycle

    async def expire_idle(self) -> int:
        """Free the sessions idle past the timeout (closed, or dropped when another replica
        owns them); returns how many."""
        kept = " (its snapshot is kept: ResumeSession continues it)" if self.snapshots else ""
        freed = 0
        for session in self.sessions.idle():
            try:  # each after the previous one's final snapshot: it may be active again
                freed += await self.close_session(
                    session, f"closed after the idle timeout{kept}", if_idle=True)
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
        streaming = [s for s in self._open_sessions() if s.stream is not None] \
            if self.snapshots is not None else []
        if not streaming:
            return 0
        kept = await self.check_many(streaming, "attached", background=True)
        return kept.count(False)

    async def drain(self, deadline_s: float | None = None) -> None:
        """No new sessions; every stream ends after its frame in progress (UNAVAILABLE with
        ``x-fapc-resume: 1``); with a store, every open session is snapshotted first, all
        at once, for at most ``deadline_s`` (None: as long as it takes): a hung store must
        not hold the shutdown past its grace period. What is unfinished then is logged."""
        self.draining = True
        self._drains = drains = {asyncio.ensure_future(_drained(s)): s
                                 for s in self._open_sessions()}
        if self.snapshots is None or not drains:  # the streams end, nothing to wait for
            return
        _, unfinished = await asyncio.wait(drains, timeout=deadline_s)
        for task in unfinished:
            task.cancel()
        if unfinished:
            log.warning("drain snapshots unfinished at the grace deadline", extra={
                "sessions": [drains[t].id for t in unfinished], "deadline_s": deadline_s})

    def shutdown(self) -> None:
        if self._sessions is not None:
            self._sessions.stop()
        self.pool.shutdown(wait=False, cancel_futures=True)
        self.metrics.stop_http()
        torch.set_num_threads(self._threads_before)


async def _drained(session: Session) -> None:
    with contextlib.suppress(ServiceError):  # closed meanwhile: nothing to drain
        await session.drain()
