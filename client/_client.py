"""The synchronous client: a context manager that owns its gRPC channel."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Generator, Iterable, Iterator
from typing import Any

import grpc

from fapc.client import _codec as codec
from fapc.client._auth import proposed_session_id
from fapc.client._channel import (
    SESSION_HEADER,
    Connection,
    channel_options,  # noqa: F401 (fapc.client exports it)
)
from fapc.client._errors import ServerUnavailable, from_rpc_error
from fapc.client._resume import ReconnectPolicy, Recovery, ResilientStream
from fapc.client._watch import FrameUpdate, WatchReader, watch_request
from fapc.client.replay import (
    Encoding,
    Pacer,
    SendClock,
    SourceFailure,
    open_frames,
    requests,
    with_camera,
)
from fapc.data.frame import Frame, Intrinsics
from fapc.data.source import pose_conventions
from fapc.v1 import service_pb2 as pb

logger = logging.getLogger(__name__)

MAP_TIMEOUT_S = 600.0  # deadline of GetMap (a big map is many chunks)
RETRY_ATTEMPTS = 3  # tries of an idempotent call that met UNAVAILABLE
RETRY_BACKOFF_S = 0.2  # first wait between tries, doubled each time
MAP_POINT_BYTES = 32  # upper bound of one map point in a MapChunk (24 bytes of arrays)


def map_chunk_points(max_message_bytes: int, requested: int) -> int:
    """Points per GetMap chunk that this channel can receive (``requested`` 0 = as many)."""
    fit = max(1, (max_message_bytes - 64 * 1024) // MAP_POINT_BYTES)
    return min(fit, requested) if requested > 0 else fit

SessionLike = str | codec.Session  # a session id or the Session create_session returned
Results = Generator[codec.FrameResult, None, None] | ResilientStream  # what stream() returns


def session_id(session: SessionLike) -> str:
    return session.id if isinstance(session, codec.Session) else str(session)


class Replay(Iterator[codec.FrameResult]):
    """An iterator of results that also knows its session (for get_map afterwards).

    ``session`` is the :class:`Session` (``None`` when replay was given a bare id);
    ``session_id`` is always set.
    """

    def __init__(self, session: SessionLike, results: Results):
        self.session = session if isinstance(session, codec.Session) else None
        self.session_id = session_id(session)
        self._results = results

    def __next__(self) -> codec.FrameResult:
        return next(self._results)

    def __enter__(self) -> Replay:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Cancel the stream's call now (leaving a loop early does when this is freed)."""
        self._results.close()

    @property
    def recovery(self) -> Recovery | None:
        """Reconnects, frames re-sent, lost and left unanswered so far (None: reconnect
        was off)."""
        return getattr(self._results, "recovery", None)


class Client(Connection):
    """Synchronous client of a FAPC server.

    ``with Client("localhost:50051") as client: ...``; every method raises the
    library's :class:`FapcError` subclasses, never ``grpc.RpcError``.

    Args:
        target: ``host:port``.
        timeout: deadline of unary calls, seconds.
        max_message_bytes: send/receive limit of the channel.
        credentials: TLS channel credentials; ``None`` = plaintext (or the PEM arguments).
        metadata: extra metadata on every call.
        token: bearer token, sent as ``authorization: Bearer <token>`` on every call.
        root_certificates: PEM (bytes or a path) of the CA that signed the server's
            certificate; ``None`` with a client certificate = the system's roots.
        certificate_chain, private_key: PEM of a client certificate (mTLS).
        server_name: the name TLS checks the server's certificate for (and the calls'
            ``:authority``) instead of ``target``'s host: dialling an address the
            certificate does not name. TLS only.
    """

    transport = grpc

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Close the channel (open streams are cancelled; later calls raise
        :class:`Cancelled`)."""
        self._closed = True
        self._channel.close()

    def _call(
        self, method: Callable[..., Any], request: Any, *, idempotent: bool, sid: str = ""
    ) -> Any:
        """One unary call: deadline, metadata, retries on UNAVAILABLE, errors mapped."""
        metadata = self._metadata_for(sid)
        attempts = RETRY_ATTEMPTS if idempotent else 1
        for attempt in range(attempts):
            try:
                return method(request, timeout=self.timeout, metadata=metadata)
            except grpc.RpcError as e:
                error = from_rpc_error(e)
            if not isinstance(error, ServerUnavailable) or attempt + 1 == attempts:
                raise error from None
            wait = RETRY_BACKOFF_S * 2**attempt
            logger.debug("%s unavailable, retry in %.1f s: %s", self.target, wait, error.details)
            time.sleep(wait)
        raise AssertionError("unreachable")

    # ------------------------------------------------------------ sessions

    def create_session(self, intrinsics: Intrinsics, **config: Any) -> codec.Session:
        """Open a session; ``config`` are :func:`fapc.client.session_config`'s keywords."""
        request = codec.session_config(intrinsics, **config)
        proposed = proposed_session_id()  # routes the creating call as the later ones
        msg = self._call(self._stub.CreateSession, request, idempotent=False, sid=proposed)
        if msg.session_id != proposed:
            logger.warning("server did not adopt the proposed session id; behind a proxy "
                           "hashing %s later calls may land on another replica", SESSION_HEADER)
        return codec.session(msg)

    def get_session(self, session: SessionLike) -> codec.SessionInfo:
        sid = session_id(session)
        msg = self._call(self._stub.GetSession, pb.SessionRef(session_id=sid), idempotent=True,
                         sid=sid)
        return codec.session_info(msg)

    def close_session(self, session: SessionLike) -> codec.SessionInfo:
        """Close a session and release its memory on the server; its final counters."""
        sid = session_id(session)
        msg = self._call(self._stub.CloseSession, pb.SessionRef(session_id=sid),
                         idempotent=False, sid=sid)
        return codec.session_info(msg)

    def resume_session(self, session: SessionLike) -> codec.Session:
        """Continue a session on whichever server answers (see docs/sessions.md): its
        ``last_frame_index`` says which frames to re-send. ``SessionNotFound`` when no
        server has it open and the store has no snapshot of it."""
        sid = session_id(session)
        msg = self._call(self._stub.ResumeSession, pb.SessionRef(session_id=sid),
                         idempotent=False, sid=sid)
        return codec.session(msg)

    def list_sessions(self) -> list[codec.SessionInfo]:
        msg = self._call(self._stub.ListSessions, pb.ListSessionsRequest(), idempotent=True)
        return [codec.session_info(s) for s in msg.sessions]

    def server_info(self) -> codec.ServerInfo:
        msg = self._call(self._stub.GetServerInfo, pb.GetServerInfoRequest(), idempotent=True)
        return codec.server_info(msg)

    def get_map(self, session: SessionLike, *, max_points_per_chunk: int = 0) -> codec.MapData:
        """The session's whole labelled map (``.write_ply(path)`` writes it); chunks are
        asked no larger than this client's receive limit."""
        sid = session_id(session)
        per_chunk = map_chunk_points(self.max_message_bytes, max_points_per_chunk)
        request = pb.GetMapRequest(session_id=sid, max_points_per_chunk=per_chunk)
        metadata = self._metadata_for(sid)
        try:
            chunks = list(self._stub.GetMap(request, timeout=MAP_TIMEOUT_S, metadata=metadata))
        except grpc.RpcError as e:
            raise from_rpc_error(e) from None
        return codec.map_data(chunks)

    def watch(self, session: SessionLike, *, map: bool = True, color: bool = False,
              max_points_per_chunk: int = 0, timeout: float | None = None
              ) -> Iterator[codec.MapData | FrameUpdate]:
        """Follow a session another call streams: the map so far (one :class:`MapData`,
        unless ``map`` is false), then one :class:`FrameUpdate` per frame it answers
        (its colour image too with ``color``), until the session closes
        (:class:`SessionNotFound`) or the server drains (:class:`ServerUnavailable`).
        Leaving the loop cancels the call; nothing waits for a slow reader."""
        sid = session_id(session)
        request = watch_request(sid, map=map, color=color, max_points_per_chunk=map_chunk_points(
            self.max_message_bytes, max_points_per_chunk))
        call = self._stub.WatchSession(request, timeout=timeout, metadata=self._metadata_for(sid))
        reader = WatchReader()
        try:
            for msg in call:
                if (update := reader.read(msg)) is not None:
                    yield update
        except grpc.RpcError as e:
            raise from_rpc_error(e) from None
        finally:
            call.cancel()

    # ------------------------------------------------------------ frames

    def stream(
        self,
        session: SessionLike,
        frames: Iterable[Frame],
        *,
        fps: float | None = None,
        encoding: str = "jpeg",
        depth_encoding: str = "png",
        depth_scale: float = 0.001,
        want_label_image: bool = False,
        timeout: float | None = None,
        reconnect: ReconnectPolicy | None = ReconnectPolicy(),  # noqa: B008 (frozen)
    ) -> Results:
        """Stream frames; yields one result per frame, in order.

        Frames are encoded (colour ``jpeg``/``png``/``raw``, depth ``png``/``raw``) and
        sent at ``fps`` (``None`` = as fast as the server takes them). A bad frame raises
        its :class:`FapcError` here after the results before it (unless the session was
        created with ``frame_errors="report"``). Leaving the loop early cancels the call
        once nothing refers to the returned iterator (a ``for`` over ``client.stream(...)``
        held the only reference), at once with its ``close()``. Bad arguments raise
        ``ValueError`` here, before anything is sent.

        With ``reconnect`` (the default) a stream ended by a draining or lost server
        resumes the session through this client's target and re-sends what the resumed
        state lacks (:class:`~fapc.client._resume.ResilientStream`; its ``.recovery``
        counts reconnects, frames lost from the state and frames the state has whose
        results never came: their index is not yielded); ``reconnect=None`` is one
        call, and ``ServerUnavailable`` is raised.
        """
        sid = session_id(session)
        enc = Encoding(encoding, depth_encoding, depth_scale, want_label_image=want_label_image)
        if reconnect is not None:
            return ResilientStream(self, sid, frames, enc, Pacer(fps), timeout, reconnect)
        return self._stream(sid, frames, enc, Pacer(fps), timeout)

    def _stream(self, sid: str, frames: Iterable[Frame], enc: Encoding, pacer: Pacer,
                timeout: float | None) -> Generator[codec.FrameResult, None, None]:
        clock, failure = SendClock(), SourceFailure()
        metadata = self._metadata_for(sid)
        call = self._stub.StreamFrames(
            requests(frames, sid, enc, pacer, clock, failure), timeout=timeout, metadata=metadata
        )
        try:
            for msg in call:
                yield codec.frame_result(msg, *clock.timing(msg.index))
        except grpc.RpcError as e:
            raise from_rpc_error(e) from None
        finally:
            call.cancel()
        failure.reraise()  # the frame source failed: after the results of the frames before

    def replay(
        self,
        source: Any,
        *,
        session: SessionLike | None = None,
        fps: float | None = None,
        encoding: str = "jpeg",
        depth_encoding: str = "png",
        reconnect: ReconnectPolicy | None = ReconnectPolicy(),  # noqa: B008 (frozen)
        **config: Any,
    ) -> Replay:
        """Replay a frame source (a dataset path, a reader, a SyntheticScan, frames).

        Without ``session`` one is created from the source's camera with ``config``
        (:func:`session_config` keywords; a dataset reader's ``camera_axes`` and
        ``world_up`` unless ``config`` says otherwise); ``.session`` of the returned
        iterator has it.
        """
        frames = open_frames(source)
        if session is None:
            config = {**pose_conventions(frames), **config}  # a reader's axes and up
            frames, intrinsics = with_camera(frames)
            session = self.create_session(intrinsics, **config)
        results = self.stream(session, frames, fps=fps, encoding=encoding,
                              depth_encoding=depth_encoding, reconnect=reconnect)
        return Replay(session, results)
