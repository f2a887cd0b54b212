"""The synchronous client: a context manager that owns its gRPC channel, and the driver
of its streams (what they decide: :mod:`fapc.client._stream`)."""

from __future__ import annotations

import functools
import itertools
import threading
import time
import weakref
from collections.abc import Callable, Iterable, Iterator
from typing import Any, Self

import grpc

from fapc.client import _calls as calls
from fapc.client import _codec as codec
from fapc.client._calls import SessionLike, session_id
from fapc.client._channel import Connection
from fapc.client._errors import ServerUnavailable, from_rpc_error
from fapc.client._stream import CallState, ReconnectPolicy, Recovery, ResumingHandle, StreamCore
from fapc.client._watch import FrameUpdate, WatchReader, watch_request
from fapc.client.replay import Encoding, Pacer, open_frames, with_camera
from fapc.data.frame import Frame, Intrinsics
from fapc.data.source import pose_conventions
from fapc.v1 import service_pb2 as pb

Results = Iterator[codec.FrameResult]  # what stream() returns (a ResilientStream with
#                                        reconnect)


class _Closable(Iterator[codec.FrameResult]):
    """Results that ``close()`` or the end of a ``with`` block ends."""

    _results: Results

    def __next__(self) -> codec.FrameResult:
        return next(self._results)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Cancel the stream's call now (leaving a loop early does when this is freed)."""
        self._results.close()  # type: ignore[attr-defined]


class Replay(_Closable):
    """An iterator of results that also knows its session (for get_map afterwards).

    ``session`` is the :class:`Session` (``None`` when replay was given a bare id);
    ``session_id`` is always set.
    """

    def __init__(self, session: SessionLike, results: Results):
        self.session = session if isinstance(session, codec.Session) else None
        self.session_id = session_id(session)
        self._results = results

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

    def _unary(self, call: calls.Unary) -> Any:
        """One call: deadline, metadata, retries on UNAVAILABLE, errors mapped."""
        for attempt in itertools.count():
            try:
                answer = self._start(call)
                return call.read(list(answer) if call.chunks else answer)
            except grpc.RpcError as e:
                wait = call.retry_wait(e, attempt, self.target)
            time.sleep(wait)

    # ------------------------------------------------------------ sessions

    def create_session(self, intrinsics: Intrinsics, **config: Any) -> codec.Session:
        """Open a session; ``config`` are :func:`fapc.client.session_config`'s keywords."""
        return self._unary(calls.create_session(intrinsics, **config))

    def get_session(self, session: SessionLike) -> codec.SessionInfo:
        return self._unary(calls.get_session(session))

    def close_session(self, session: SessionLike) -> codec.SessionInfo:
        """Close a session and release its memory on the server; its final counters."""
        return self._unary(calls.close_session(session))

    def resume_session(self, session: SessionLike) -> codec.Session:
        """Continue a session on whichever server answers (see docs/sessions.md): its
        ``last_frame_index`` says which frames to re-send. ``SessionNotFound`` when no
        server has it open and the store has no snapshot of it."""
        return self._unary(calls.resume_session(session))

    def list_sessions(self) -> list[codec.SessionInfo]:
        return self._unary(calls.list_sessions())

    def server_info(self) -> codec.ServerInfo:
        return self._unary(calls.server_info())

    def get_map(self, session: SessionLike, *, max_points_per_chunk: int = 0) -> codec.MapData:
        """The session's whole labelled map (``.write_ply(path)`` writes it); chunks are
        asked no larger than this client's receive limit."""
        return self._unary(calls.get_map(session, self.max_message_bytes, max_points_per_chunk))

    def watch(self, session: SessionLike, *, map: bool = True, color: bool = False,
              max_points_per_chunk: int = 0, timeout: float | None = None
              ) -> Iterator[codec.MapData | FrameUpdate]:
        """Follow a session another call streams: the map so far (one :class:`MapData`,
        unless ``map`` is false), then one :class:`FrameUpdate` per frame it answers
        (its colour image too with ``color``), until the session closes
        (:class:`SessionNotFound`) or the server drains (:class:`ServerUnavailable`).
        Leaving the loop cancels the call; nothing waits for a slow reader."""
        request = watch_request(session, self.max_message_bytes, map=map, color=color,
                                max_points_per_chunk=max_points_per_chunk)
        call = self._start_watch(request, timeout)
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

    def stream(self, session: SessionLike, frames: Iterable[Frame], *, fps: float | None = None,
               encoding: str = "jpeg", depth_encoding: str = "png", depth_scale: float = 0.001,
               want_label_image: bool = False, timeout: float | None = None,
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
        state lacks (:class:`ResilientStream`; its ``.recovery`` counts reconnects,
        frames lost from the state and frames the state has whose results never came:
        their index is not yielded); ``reconnect=None`` is one call, and
        ``ServerUnavailable`` is raised.
        """
        enc = Encoding(encoding, depth_encoding, depth_scale, want_label_image=want_label_image)
        core = StreamCore(session_id(session), enc, Pacer(fps), reconnect)
        start = functools.partial(self._start_stream, core.session_id, timeout)
        results = _Driver(start, self.resume_session, core, frames).run()
        return results if reconnect is None else ResilientStream(core, results)

    def replay(self, source: Any, *, session: SessionLike | None = None,
               fps: float | None = None, encoding: str = "jpeg", depth_encoding: str = "png",
               reconnect: ReconnectPolicy | None = ReconnectPolicy(),  # noqa: B008 (frozen)
               **config: Any) -> Replay:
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


class ResilientStream(ResumingHandle, _Closable):
    """One session's results, in order, across reconnects (the sync client); ``recovery``
    says what they cost. Raises the library's errors (never ``grpc.RpcError``).

    Leaving a ``for`` loop early cancels the call as soon as nothing refers to the stream
    any more (a loop over ``client.stream(...)`` held the only reference), or at once with
    :meth:`close` or a ``with`` block.
    """

    def __init__(self, core: StreamCore, results: Iterator[codec.FrameResult]):
        # Neither the driver, nor its generator ``results``, nor gRPC's request thread
        # (which holds the driver's request iterator) refers back to this handle, so it is
        # freed by reference counting when the caller lets go of it; the finaliser then
        # closes the generator, whose ``finally`` cancels the call.
        self._core, self._results = core, results
        self._close = weakref.finalize(self, results.close)  # type: ignore[attr-defined]

    def close(self) -> None:
        """Cancel the call (nothing more is sent or yielded); harmless when it is over."""
        self._close()


_END = object()


class _Driver:
    """The I/O of a sync stream: its calls, gRPC's request thread pulling frames from the
    source, the sleeps, the resumes."""

    def __init__(self, start: Callable[[Any], Any],
                 resume: Callable[[str], codec.Session], core: StreamCore,
                 frames: Iterable[Frame]):
        self._start, self._resume_session = start, resume  # a StreamFrames call, a resume
        self._core, self._source = core, iter(frames)
        self._lock = threading.Lock()  # pulling from the source and adding to the window

    def run(self) -> Iterator[codec.FrameResult]:
        """The results; closing this generator cancels the call in progress."""
        after = -1
        while True:
            call = self._core.open(after)
            rpc = self._start(self._requests(call))
            error = None
            try:
                for msg in rpc:
                    if (result := self._core.result(call, msg)) is not None:
                        yield result
            except grpc.RpcError as e:
                error = e
            finally:
                call.close()
                rpc.cancel()
            if (unavailable := self._core.ended(call, error)) is None:
                return
            after = self._resume(unavailable)

    def _requests(self, call: CallState) -> Iterator[pb.FrameRequest]:
        """Held frames after the call's cursor (a resume), then new ones, paced."""
        try:
            while not call.stopped:
                with self._lock:
                    request = call.held()
                    resent = request is not None
                    if request is None and (request := self._take(call)) is None:
                        return
                if (wait := call.pace(request, resent)) > 0:
                    time.sleep(wait)
                yield call.send(request)
        except Exception as e:
            self._core.end_of_source(call, e)

    def _take(self, call: CallState) -> pb.FrameRequest | None:
        """The source's next frame, encoded and held; None at its end."""
        frame = _END if self._core.exhausted else next(self._source, _END)
        if frame is _END:
            self._core.end_of_source(call)
            return None
        request = self._core.enc.request(frame)
        self._core.window.add(request, lambda: call.stopped)
        return request

    def _resume(self, error: ServerUnavailable) -> int:
        """ResumeSession with backoff: the index to re-send after."""
        for wait in self._core.resume_waits(error):
            time.sleep(wait)
            try:
                return self._core.resumed(self._resume_session(self._core.session_id))
            except ServerUnavailable as e:
                self._core.last_error = e
        raise self._core.not_resumed()
