"""The asyncio client (grpc.aio): the same calls as :class:`Client`, as coroutines."""

from __future__ import annotations

import asyncio
import logging
from collections.abc import AsyncIterable, AsyncIterator, Callable, Iterable
from typing import Any

import grpc

from fapc.client import _codec as codec
from fapc.client._aresume import AsyncResilientStream
from fapc.client._auth import proposed_session_id
from fapc.client._channel import SESSION_HEADER, Connection
from fapc.client._client import (
    MAP_TIMEOUT_S,
    RETRY_ATTEMPTS,
    RETRY_BACKOFF_S,
    SessionLike,
    map_chunk_points,
    session_id,
)
from fapc.client._errors import ServerUnavailable, closed_by_client, from_rpc_error
from fapc.client._resume import ReconnectPolicy
from fapc.client._watch import FrameUpdate, WatchReader, watch_request
from fapc.client.replay import (
    Encoding,
    Pacer,
    SendClock,
    SourceFailure,
    arequests,
    awith_camera,
    open_frames,
)
from fapc.data.frame import Frame, Intrinsics
from fapc.data.source import pose_conventions
from fapc.v1 import service_pb2 as pb

logger = logging.getLogger(__name__)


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

    async def _call(
        self, method: Callable[..., Any], request: Any, *, idempotent: bool, sid: str = ""
    ) -> Any:
        """One unary call: deadline, metadata, retries on UNAVAILABLE, errors mapped."""
        metadata = self._metadata_for(sid)
        attempts = RETRY_ATTEMPTS if idempotent else 1
        for attempt in range(attempts):
            try:
                return await method(request, timeout=self.timeout, metadata=metadata)
            except grpc.RpcError as e:
                error = from_rpc_error(e)
            except asyncio.CancelledError:
                if (closed := closed_by_client(self.target)) is None:
                    raise
                raise closed from None
            if not isinstance(error, ServerUnavailable) or attempt + 1 == attempts:
                raise error from None
            wait = RETRY_BACKOFF_S * 2**attempt
            logger.debug("%s unavailable, retry in %.1f s: %s", self.target, wait, error.details)
            await asyncio.sleep(wait)
        raise AssertionError("unreachable")

    async def create_session(self, intrinsics: Intrinsics, **config: Any) -> codec.Session:
        """Open a session; ``config`` are :func:`fapc.client.session_config`'s keywords."""
        request = codec.session_config(intrinsics, **config)
        proposed = proposed_session_id()  # routes the creating call as the later ones
        msg = await self._call(self._stub.CreateSession, request, idempotent=False,
                               sid=proposed)
        if msg.session_id != proposed:
            logger.warning("server did not adopt the proposed session id; behind a proxy "
                           "hashing %s later calls may land on another replica", SESSION_HEADER)
        return codec.session(msg)

    async def get_session(self, session: SessionLike) -> codec.SessionInfo:
        sid = session_id(session)
        msg = await self._call(self._stub.GetSession, pb.SessionRef(session_id=sid),
                               idempotent=True, sid=sid)
        return codec.session_info(msg)

    async def close_session(self, session: SessionLike) -> codec.SessionInfo:
        sid = session_id(session)
        msg = await self._call(self._stub.CloseSession, pb.SessionRef(session_id=sid),
                               idempotent=False, sid=sid)
        return codec.session_info(msg)

    async def resume_session(self, session: SessionLike) -> codec.Session:
        """As :meth:`Client.resume_session`."""
        sid = session_id(session)
        msg = await self._call(self._stub.ResumeSession, pb.SessionRef(session_id=sid),
                               idempotent=False, sid=sid)
        return codec.session(msg)

    async def list_sessions(self) -> list[codec.SessionInfo]:
        msg = await self._call(self._stub.ListSessions, pb.ListSessionsRequest(), idempotent=True)
        return [codec.session_info(s) for s in msg.sessions]

    async def server_info(self) -> codec.ServerInfo:
        msg = await self._call(self._stub.GetServerInfo, pb.GetServerInfoRequest(),
                               idempotent=True)
        return codec.server_info(msg)

    async def get_map(self, session: SessionLike, *, max_points_per_chunk: int = 0
                      ) -> codec.MapData:
        """The session's whole labelled map (``.write_ply(path)`` writes it)."""
        sid = session_id(session)
        per_chunk = map_chunk_points(self.max_message_bytes, max_points_per_chunk)
        request = pb.GetMapRequest(session_id=sid, max_points_per_chunk=per_chunk)
        metadata = self._metadata_for(sid)
        try:
            call = self._stub.GetMap(request, timeout=MAP_TIMEOUT_S, metadata=metadata)
            chunks = [chunk async for chunk in call]
        except grpc.RpcError as e:
            raise from_rpc_error(e) from None
        except asyncio.CancelledError:
            if (closed := closed_by_client(f"session {sid}")) is None:
                raise
            raise closed from None
        return codec.map_data(chunks)

    async def watch(self, session: SessionLike, *, map: bool = True, color: bool = False,
                    max_points_per_chunk: int = 0, timeout: float | None = None
                    ) -> AsyncIterator[codec.MapData | FrameUpdate]:
        """As :meth:`Client.watch`: ``async for update in client.watch(session)``."""
        sid = session_id(session)
        request = watch_request(sid, map=map, color=color, max_points_per_chunk=map_chunk_points(
            self.max_message_bytes, max_points_per_chunk))
        call = self._stub.WatchSession(request, timeout=timeout, metadata=self._metadata_for(sid))
        reader = WatchReader()
        try:
            async for msg in call:
                if (update := reader.read(msg)) is not None:
                    yield update
        except grpc.RpcError as e:
            raise from_rpc_error(e) from None
        except asyncio.CancelledError:
            if (closed := closed_by_client(f"session {sid}")) is None:
                raise
            raise closed from None
        finally:
            call.cancel()

    def stream(
        self,
        session: SessionLike,
        frames: Iterable[Frame] | AsyncIterable[Frame],
        *,
        fps: float | None = None,
        encoding: str = "jpeg",
        depth_encoding: str = "png",
        depth_scale: float = 0.001,
        want_label_image: bool = False,
        timeout: float | None = None,
        reconnect: ReconnectPolicy | None = ReconnectPolicy(),  # noqa: B008 (frozen)
    ) -> AsyncIterator[codec.FrameResult]:
        """As :meth:`Client.stream`: ``async for result in client.stream(session, frames)``
        (with ``reconnect``, an :class:`AsyncResilientStream` with ``.recovery``). Leaving
        the loop early cancels the call once nothing refers to the iterator (the event
        loop closes it), at once with ``await results.aclose()``."""
        sid = session_id(session)
        enc = Encoding(encoding, depth_encoding, depth_scale, want_label_image=want_label_image)
        if reconnect is not None:
            return AsyncResilientStream(self, sid, frames, enc, Pacer(fps), timeout, reconnect)
        return self._stream(sid, frames, enc, Pacer(fps), timeout)

    async def _stream(self, sid: str, frames: Iterable[Frame] | AsyncIterable[Frame],
                      enc: Encoding, pacer: Pacer, timeout: float | None
                      ) -> AsyncIterator[codec.FrameResult]:
        clock, failure = SendClock(), SourceFailure()
        metadata = self._metadata_for(sid)
        call = self._stub.StreamFrames(
            arequests(frames, sid, enc, pacer, clock, failure), timeout=timeout, metadata=metadata
        )
        try:
            async for msg in call:
                yield codec.frame_result(msg, *clock.timing(msg.index))
        except grpc.RpcError as e:
            raise from_rpc_error(e) from None
        except asyncio.CancelledError:
            if (closed := closed_by_client(f"session {sid}")) is None:
                raise
            raise closed from None
        finally:
            call.cancel()
        failure.reraise()  # the frame source failed: after the results of the frames before

    async def replay(
        self,
        source: Any,
        *,
        session: SessionLike | None = None,
        fps: float | None = None,
        encoding: str = "jpeg",
        depth_encoding: str = "png",
        reconnect: ReconnectPolicy | None = ReconnectPolicy(),  # noqa: B008 (frozen)
        **config: Any,
    ) -> tuple[SessionLike, AsyncIterator[codec.FrameResult]]:
        """As :meth:`Client.replay`; returns ``(session, results)``:

        ``session, results = await client.replay(scan); async for r in results: ...``
        """
        frames = open_frames(source)
        if session is None:
            config = {**pose_conventions(frames), **config}  # a reader's axes and up
            frames, intrinsics = await awith_camera(frames)
            session = await self.create_session(intrinsics, **config)
        results = self.stream(session, frames, fps=fps, encoding=encoding,
                              depth_encoding=depth_encoding, reconnect=reconnect)
        return session, results
