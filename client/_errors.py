"""The client library's exceptions: one type per gRPC status the service uses.

Every ``grpc.RpcError`` that reaches a caller of :mod:`fapc.client` is first turned into
one of these by :func:`from_rpc_error` (``raise ... from None``, so tracebacks show the
server's message, not grpc's internals).
"""

from __future__ import annotations

import asyncio

import grpc

_BY_VALUE = {code.value[0]: code for code in grpc.StatusCode}


class FapcError(Exception):
    """Any error the service answered; ``code`` is the gRPC status, ``details`` its message."""

    def __init__(self, details: str, code: grpc.StatusCode | None = None):
        self.code = code
        self.details = details
        name = code.name if code is not None else "ERROR"
        super().__init__(f"{name}: {details}")


class InvalidFrame(FapcError):
    """INVALID_ARGUMENT: a malformed frame or session config (the message names the field)."""


class SessionNotFound(FapcError):
    """NOT_FOUND: the session id is unknown, closed or expired (idle timeout)."""


class PreconditionFailed(FapcError):
    """FAILED_PRECONDITION: a duplicate or out-of-order frame index, a session id that
    changed mid-stream, or a snapshot this server cannot continue."""


class ServerBusy(FapcError):
    """RESOURCE_EXHAUSTED: a server limit was hit (sessions, message size)."""


class MessageTooLarge(ServerBusy):
    """RESOURCE_EXHAUSTED for a message over the size limit (a frame or a map chunk)."""


class ServerUnavailable(FapcError):
    """UNAVAILABLE: the server is down or draining; retry later or elsewhere."""


class SnapshotCorrupt(FapcError):
    """DATA_LOSS: the session's snapshot failed its checksum (or the store holds another
    session's under its id); it cannot be resumed."""


class DeadlineExceeded(FapcError):
    """DEADLINE_EXCEEDED: the call ran past its deadline."""


class Cancelled(FapcError):
    """CANCELLED: the call was cancelled (by this client or the server)."""


_TYPES: dict[grpc.StatusCode, type[FapcError]] = {
    grpc.StatusCode.INVALID_ARGUMENT: InvalidFrame,
    grpc.StatusCode.NOT_FOUND: SessionNotFound,
    grpc.StatusCode.FAILED_PRECONDITION: PreconditionFailed,
    grpc.StatusCode.RESOURCE_EXHAUSTED: ServerBusy,
    grpc.StatusCode.UNAVAILABLE: ServerUnavailable,
    grpc.StatusCode.DEADLINE_EXCEEDED: DeadlineExceeded,
    grpc.StatusCode.CANCELLED: Cancelled,
    grpc.StatusCode.DATA_LOSS: SnapshotCorrupt,
}


def error_for(code: grpc.StatusCode | int, details: str) -> FapcError:
    """The exception for a status code (enum or its integer value) and message."""
    if isinstance(code, int):
        code = _BY_VALUE.get(code, grpc.StatusCode.UNKNOWN)
    if code == grpc.StatusCode.RESOURCE_EXHAUSTED and "larger than max" in details:
        return MessageTooLarge(details, code)  # gRPC's own wording for the size limit
    return _TYPES.get(code, FapcError)(details, code)


def from_rpc_error(error: grpc.RpcError) -> FapcError:
    """A ``grpc.RpcError`` (sync or aio) -> the library's exception."""
    code = error.code() if hasattr(error, "code") else grpc.StatusCode.UNKNOWN
    details = error.details() if hasattr(error, "details") else str(error)
    return error_for(code, details or "")


def closed_by_client(what: str, error: asyncio.CancelledError) -> BaseException:
    """What a grpc.aio call that raised ``error`` (``asyncio.CancelledError``) raises: the
    library's :class:`Cancelled` when its client's ``close()`` cancelled it (the
    ``CancelledError`` would pass for a cancellation of the caller's task), ``error``
    itself when the running task is being cancelled (then it must go on)."""
    task = asyncio.current_task()
    if task is None or task.cancelling():
        return error
    return Cancelled(f"{what}: the client was closed while the call was in progress",
                     grpc.StatusCode.CANCELLED)
