"""The asyncio client (grpc.aio): the same calls as :class:`Client`, as coroutines, and
the driver of its streams (what they decide: :mod:`fapc.client._stream`).

One difference from the sync driver: grpc.aio cancels the task that reads a call's
request iterator when the call ends, so frames are taken from the source by a task of the
stream (a producer that encodes them into a one-slot queue) and never inside a
cancellable request iterator: a cancellation can then not swallow a frame the source
already gave.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import itertools
from collections.abc import AsyncIterable, AsyncIterator, Awaitable, Callable, Iterable
from typing import Any

import grpc

from fapc.client import _calls as calls
from fapc.client import _codec as codec
from fapc.client._calls import SessionLike, session_id
from fapc.client._channel import Connection
from fapc.client._errors import ServerUnavailable, closed_by_client, from_rpc_error
from fapc.client._stream import CallState, ReconnectPolicy, ResumingHandle, StreamCore
from fapc.client._watch import FrameUpdate, WatchReader, watch_request
from fapc.client.replay import Encoding, Pacer, awith_camera, frames_async, open_frames
from fapc.data.frame import Frame, Intrinsics
from fapc.data.source import pose_conventions
from fapc.v1 import service_pb2 as pb

Frames = Iterable[Frame] | AsyncIterable[Frame]


class AsyncClient(Connection):
    """Asyncio client of a FAPC server: ``async with AsyncClient(target) as client: ...``.

    Arguments as :class:`fapc.client.Client`. Create it inside the event loop that uses it.
    """

    transport = grpc.aio

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def close(self) -> None:
        """Close the channel: calls in progress (streams too) and later ones raise
        :class:`Cancelled`."""
        self._closed = True
        await self._channel.close()

    async def _unary(self, call: calls.Unary) -> Any:
        """One call: deadline, metadata, retries on UNAVAILABLE, errors mapped."""
        for attempt in itertools.count():
            try:
                answer = self._start(call)
                return call.read([c async for c in answer] if call.chunks else await answer)
            except grpc.RpcError as e:
                wait = call.retry_wait(e, attempt, self.target)
            except asyncio.CancelledError as e:
                raise closed_by_client(call.what or self.target, e) from None
            await asyncio.sleep(wait)

    async def create_session(self, intrinsics: Intrinsics, **config: Any) -> codec.Session:
        """Open a session; ``config`` are :func:`fapc.client.session_config`'s keywords."""
        return await self._unary(calls.create_session(intrinsics, **config))

    async def get_session(self, session: SessionLike) -> codec.SessionInfo:
        return await self._unary(calls.get_session(session))

    async def close_session(self, session: SessionLike) -> codec.SessionInfo:
        return await self._unary(calls.close_session(session))

    async def resume_session(self, session: SessionLike) -> codec.Session:
        """As :meth:`Client.resume_session`."""
        return await self._unary(calls.resume_session(session))

    async def list_sessions(self) -> list[codec.SessionInfo]:
        return await self._unary(calls.list_sessions())

    async def server_info(self) -> codec.ServerInfo:
        return await self._unary(calls.server_info())

    async def get_map(self, session: SessionLike, *, max_points_per_chunk: int = 0
                      ) -> codec.MapData:
        """The session's whole labelled map (``.write_ply(path)`` writes it)."""
        return await self._unary(calls.get_map(session, self.max_message_bytes,
                                               max_points_per_chunk))

    async def watch(self, session: SessionLike, *, map: bool = True, color: bool = False,
                    max_points_per_chunk: int = 0, timeout: float | None = None
                    ) -> AsyncIterator[codec.MapData | FrameUpdate]:
        """As :meth:`Client.watch`: ``async for update in client.watch(session)``."""
        request = watch_request(session, self.max_message_bytes, map=map, color=color,
                                max_points_per_chunk=max_points_per_chunk)
        call = self._start_watch(request, timeout)
        reader = WatchReader()
        try:
            async for msg in call:
                if (update := reader.read(msg)) is not None:
                    yield update
        except grpc.RpcError as e:
            raise from_rpc_error(e) from None
        except asyncio.CancelledError as e:
            raise closed_by_client(f"session {request.session_id}", e) from None
        finally:
            call.cancel()

    def stream(self, session: SessionLike, frames: Frames, *, fps: float | None = None,
               encoding: str = "jpeg", depth_encoding: str = "png", depth_scale: float = 0.001,
               want_label_image: bool = False, timeout: float | None = None,
               reconnect: ReconnectPolicy | None = ReconnectPolicy(),  # noqa: B008 (frozen)
               ) -> AsyncIterator[codec.FrameResult]:
        """As :meth:`Client.stream`: ``async for result in client.stream(session, frames)``
        (with ``reconnect``, an :class:`AsyncResilientStream` with ``.recovery``). Leaving
        the loop early cancels the call once nothing refers to the iterator (the event
        loop closes it), at once with ``await results.aclose()``."""
        enc = Encoding(encoding, depth_encoding, depth_scale, want_label_image=want_label_image)
        core = StreamCore(session_id(session), enc, Pacer(fps), reconnect)
        start = functools.partial(self._start_stream, core.session_id, timeout)
        results = _Driver(start, self.resume_session, core, frames).run()
        return results if reconnect is None else AsyncResilientStream(core, results)

    async def replay(self, source: Any, *, session: SessionLike | None = None,
                     fps: float | None = None, encoding: str = "jpeg",
                     depth_encoding: str = "png",
                     reconnect: ReconnectPolicy | None = ReconnectPolicy(),  # noqa: B008
                     **config: Any) -> tuple[SessionLike, AsyncIterator[codec.FrameResult]]:
        """As :meth:`Client.replay`; returns ``(session, results)``:

        ``session, results = await client.replay(scan); async for r in results: ...``
        """
        frames = open_frames(source)
        if session is None:
            config = {**pose_conventions(frames), **config}  # a reader's axes and up
            frames, intrinsics = await awith_camera(frames)
            session = await self.create_session(intrinsics, **config)
        return session, self.stream(session, frames, fps=fps, encoding=encoding,
                                    depth_encoding=depth_encoding, reconnect=reconnect)


class AsyncResilientStream(ResumingHandle, AsyncIterator[codec.FrameResult]):
    """``async for result in stream``: one session's results across reconnects.

    Leaving the loop early cancels the call once nothing refers to the stream any more
    (the event loop then closes its generator), or at once with :meth:`aclose` or an
    ``async with`` block.
    """

    def __init__(self, core: StreamCore, results: AsyncIterator[codec.FrameResult]):
        # as ResilientStream: nothing the call runs on refers back to this handle, so
        # dropping it drops the last reference to the generator, which the event loop
        # then closes (its ``finally`` cancels the call)
        self._core, self._results = core, results

    def __aiter__(self) -> AsyncResilientStream:
        return self

    async def __anext__(self) -> codec.FrameResult:
        return await anext(self._results)

    async def __aenter__(self) -> AsyncResilientStream:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        """Cancel the call (nothing more is sent or yielded); harmless when it is over."""
        await self._results.aclose()  # type: ignore[attr-defined]


class _Driver:
    """The I/O of an asyncio stream: the producer, the calls, the sleeps, the resumes."""

    def __init__(self, start: Callable[[Any], Any],
                 resume: Callable[[str], Awaitable[codec.Session]], core: StreamCore,
                 frames: Frames):
        self._start, self._resume_session = start, resume  # a StreamFrames call, a resume
        self._core, self._frames = core, frames
        # the producer's requests, then None (the source's end) or the error it raised
        self._queue: asyncio.Queue[pb.FrameRequest | Exception | None] | None = None
        self._acked: asyncio.Event | None = None

    async def _produce(self) -> None:
        """Source -> encoded requests, one ahead of the sender."""
        assert self._queue is not None
        try:
            async for frame in frames_async(self._frames):
                await self._queue.put(await asyncio.to_thread(self._core.enc.request, frame))
            await self._queue.put(None)
        except Exception as e:
            await self._queue.put(e)

    async def run(self) -> AsyncIterator[codec.FrameResult]:
        """The results; closing this generator cancels the call in progress."""
        after = -1
        self._queue, self._acked = asyncio.Queue(maxsize=1), asyncio.Event()  # in the loop
        producer = asyncio.create_task(self._produce())
        try:
            while True:
                call = self._core.open(after)
                rpc = self._start(self._requests(call))
                error = None
                try:
                    async for msg in rpc:
                        self._acked.set()
                        if (result := self._core.result(call, msg)) is not None:
                            yield result
                except grpc.RpcError as e:
                    error = e
                except asyncio.CancelledError as e:
                    raise closed_by_client(f"session {self._core.session_id}", e) from None
                finally:
                    call.close()
                    rpc.cancel()
                if (unavailable := self._core.ended(call, error)) is None:
                    return
                after = await self._resume(unavailable)
        finally:
            producer.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await producer

    async def _requests(self, call: CallState) -> AsyncIterator[pb.FrameRequest]:
        """Held frames after the call's cursor (a resume), then new ones, paced."""
        fresh = None  # the last frame taken from the source for this call
        while not call.stopped:
            request = call.held()
            if request is None:
                if (fresh := await self._take(call)) is None:
                    return
                # grpc.aio leaves an ended call's sender waiting in the queue (it cancels
                # it only for a local cancel): the frame it took meanwhile is held, after
                # this call's cursor and before ``fresh``; it goes first, ``fresh`` next turn
                held = call.held()
                request = fresh if held is None else held
            if (wait := call.pace(request, request is not fresh)) > 0:
                await asyncio.sleep(wait)
            yield call.send(request)

    async def _take(self, call: CallState) -> pb.FrameRequest | None:
        """The next new request, held in the window; None at the source's end, or when
        the call ended while waiting for acknowledgements."""
        assert self._queue is not None and self._acked is not None
        while not self._core.window.has_room():  # wait for acknowledgements, not the source
            if call.stopped:
                return None
            self._acked.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._acked.wait(), 0.1)
        item = None if self._core.exhausted else await self._queue.get()  # loses nothing
        if item is None or isinstance(item, Exception):
            self._core.end_of_source(call, item)
            return None
        self._core.window.put(item)  # no await in between: held before anything else runs
        return item

    async def _resume(self, error: ServerUnavailable) -> int:
        """ResumeSession with backoff: the index to re-send after."""
        for wait in self._core.resume_waits(error):
            await asyncio.sleep(wait)
            try:
                return self._core.resumed(await self._resume_session(self._core.session_id))
            except ServerUnavailable as e:
                self._core.last_error = e
        raise self._core.not_resumed()
