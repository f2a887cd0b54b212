"""The unary calls of both clients, without their I/O: what each sends, how its answer
is read, whether a retry is safe. :class:`~fapc.client.Client` and
:class:`~fapc.client.AsyncClient` only make the call and sleep between tries."""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import grpc

from fapc.client import _codec as codec
from fapc.client._auth import proposed_session_id
from fapc.client._errors import ServerUnavailable, from_rpc_error
from fapc.data.frame import Intrinsics
from fapc.v1 import service_pb2 as pb
from fapc.wire import SESSION_HEADER

logger = logging.getLogger(__name__)

MAP_TIMEOUT_S = 600.0  # deadline of GetMap (a big map is many chunks)
RETRY_ATTEMPTS = 3  # tries of an idempotent call that met UNAVAILABLE
RETRY_BACKOFF_S = 0.2  # first wait between tries, doubled each time
MAP_POINT_BYTES = 32  # upper bound of one map point in a MapChunk (24 bytes of arrays)

SessionLike = str | codec.Session  # a session id or the Session create_session returned


def session_id(session: SessionLike) -> str:
    return session.id if isinstance(session, codec.Session) else str(session)


def map_chunk_points(max_message_bytes: int, requested: int) -> int:
    """Points per GetMap chunk that this channel can receive (``requested`` 0 = as many)."""
    fit = max(1, (max_message_bytes - 64 * 1024) // MAP_POINT_BYTES)
    return min(fit, requested) if requested > 0 else fit


@dataclass(frozen=True)
class Unary:
    """One call: the stub's method, its request and how its answer is read."""

    method: str  # SegmentationServiceStub attribute
    request: Any
    read: Callable[[Any], Any]  # the answer (GetMap: its list of chunks) -> the caller's
    sid: str = ""  # the session the call is about (its routing header)
    idempotent: bool = False  # retried when UNAVAILABLE
    timeout: float | None = None  # None: the client's
    chunks: bool = False  # a server stream, read whole (GetMap)

    @property
    def what(self) -> str:
        """How errors name the call's subject (empty: the client's target)."""
        return f"session {self.sid}" if self.sid else ""

    def retry_wait(self, error: grpc.RpcError, attempt: int, target: str) -> float:
        """Seconds to wait before the next try; the library's error when there is none."""
        mapped = from_rpc_error(error)
        if (not self.idempotent or not isinstance(mapped, ServerUnavailable)
                or attempt + 1 >= RETRY_ATTEMPTS):
            raise mapped from None
        wait = RETRY_BACKOFF_S * 2**attempt
        logger.debug("%s unavailable, retry in %.1f s: %s", target, wait, mapped.details)
        return wait


def create_session(intrinsics: Intrinsics, **config: Any) -> Unary:
    proposed = proposed_session_id()  # routes the creating call as the later ones

    def read(msg: pb.Session) -> codec.Session:
        if msg.session_id != proposed:
            logger.warning("server did not adopt the proposed session id; behind a proxy "
                           "hashing %s later calls may land on another replica", SESSION_HEADER)
        return codec.session(msg)

    return Unary("CreateSession", codec.session_config(intrinsics, **config), read, proposed)


def get_session(session: SessionLike) -> Unary:
    sid = session_id(session)
    return Unary("GetSession", pb.SessionRef(session_id=sid), codec.session_info, sid, True)


def close_session(session: SessionLike) -> Unary:
    sid = session_id(session)
    return Unary("CloseSession", pb.SessionRef(session_id=sid), codec.session_info, sid)


def resume_session(session: SessionLike) -> Unary:
    sid = session_id(session)
    return Unary("ResumeSession", pb.SessionRef(session_id=sid), codec.session, sid)


def list_sessions() -> Unary:
    return Unary("ListSessions", pb.ListSessionsRequest(),
                 lambda msg: [codec.session_info(s) for s in msg.sessions], idempotent=True)


def server_info() -> Unary:
    return Unary("GetServerInfo", pb.GetServerInfoRequest(), codec.server_info,
                 idempotent=True)


def get_map(session: SessionLike, max_message_bytes: int, max_points_per_chunk: int) -> Unary:
    """GetMap with chunks no larger than ``max_message_bytes`` (the client's limit)."""
    sid = session_id(session)
    per_chunk = map_chunk_points(max_message_bytes, max_points_per_chunk)
    request = pb.GetMapRequest(session_id=sid, max_points_per_chunk=per_chunk)
    return Unary("GetMap", request, codec.map_data, sid, timeout=MAP_TIMEOUT_S, chunks=True)
