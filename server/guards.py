"""The service's interceptors: a request checked before its handler sees it.

:class:`RequestGate` wraps each ``fapc.v1.SegmentationService`` handler (health and
reflection are not wrapped): a unary request that fails the gate ends the call; a stream's
requests reach the handler up to the first that fails, and the call ends after the answers
to those before it. :class:`WireGuard` refuses a request that is not a protobuf message;
:class:`fapc.server.auth.AuthInterceptor` authenticates and applies per-principal limits.
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any

import grpc
from google.protobuf.message import DecodeError

log = logging.getLogger(__name__)

PROTECTED_SERVICE = "/fapc.v1.SegmentationService/"


class RequestGate(grpc.aio.ServerInterceptor):
    """A check of every request of the service's calls; subclasses say what it is."""

    code = grpc.StatusCode.INVALID_ARGUMENT  # the status of a refused request

    async def begin(self, context: grpc.aio.ServicerContext, method: str) -> Any:
        """Per call, before its first request (may end the call); its answer is ``state``."""
        return None

    def refusal(self, state: Any, request: Any, method: str, number: int | None) -> str | None:
        """Why ``request`` is refused (None: it passes); ``number``: its place in a stream,
        None for a unary call's request."""
        return None

    def deserializer(self, parse: Callable[[bytes], Any]) -> Callable[[bytes], Any]:
        return parse

    async def intercept_service(
        self, continuation: Callable[[grpc.HandlerCallDetails], Awaitable[Any]],
        details: grpc.HandlerCallDetails,
    ) -> Any:
        handler = await continuation(details)
        if handler is None or not details.method.startswith(PROTECTED_SERVICE):
            return handler
        return self._wrap(handler, details.method)

    async def _check(self, request: Any, context: grpc.aio.ServicerContext, method: str) -> None:
        why = self.refusal(await self.begin(context, method), request, method, None)
        if why is not None:
            await context.abort(self.code, why)

    async def _passed(self, requests: AsyncIterator[Any], state: Any, method: str,
                      refused: list[str]) -> AsyncIterator[Any]:
        """The stream's requests up to the first refused one (its refusal kept in ``refused``)."""
        number = 0
        async for request in requests:
            why = self.refusal(state, request, method, number)
            if why is not None:
                refused.append(why)
                return
            number += 1
            yield request

    def _wrap(self, handler: grpc.RpcMethodHandler, method: str) -> grpc.RpcMethodHandler:
        codec = {"request_deserializer": self.deserializer(handler.request_deserializer),
                 "response_serializer": handler.response_serializer}
        if handler.unary_unary is not None:
            inner_uu = handler.unary_unary

            async def unary_unary(request: Any, context: grpc.aio.ServicerContext) -> Any:
                await self._check(request, context, method)
                return await inner_uu(request, context)

            return grpc.unary_unary_rpc_method_handler(unary_unary, **codec)
        if handler.unary_stream is not None:
            inner_us = handler.unary_stream

            async def unary_stream(request: Any, context: grpc.aio.ServicerContext
                                   ) -> AsyncIterator[Any]:
                await self._check(request, context, method)
                async for response in inner_us(request, context):
                    yield response

            return grpc.unary_stream_rpc_method_handler(unary_stream, **codec)
        if handler.stream_stream is None:
            raise ValueError(f"{method}: stream-unary calls are not part of the service")
        inner_ss = handler.stream_stream

        async def stream_stream(requests: AsyncIterator[Any], context: grpc.aio.ServicerContext
                                ) -> AsyncIterator[Any]:
            state = await self.begin(context, method)
            refused: list[str] = []
            async for response in inner_ss(self._passed(requests, state, method, refused),
                                           context):
                yield response
            if refused:
                log.info("stream request refused", extra={"method": method,
                                                          "detail": refused[0]})
                await context.abort(self.code, refused[0])

        return grpc.stream_stream_rpc_method_handler(stream_stream, **codec)


class Unparsed:
    """A request whose bytes are not a message of its type (:meth:`WireGuard.deserializer`)."""

    def __init__(self, size: int, error: str):
        self.size, self.error = size, error

    def ByteSize(self) -> int:  # read by the per-principal size limit, as a message's
        return self.size


class WireGuard(RequestGate):
    """A request of the service that cannot be parsed ends the call ``INVALID_ARGUMENT``
    (a stream's after the frames before it are answered) instead of gRPC's ``UNKNOWN``
    with a traceback. Listed after the authentication interceptor, which wraps it, so a
    call without credentials is ``UNAUTHENTICATED`` whatever its bytes."""

    def deserializer(self, parse: Callable[[bytes], Any]) -> Callable[[bytes], Any]:
        """``parse`` answering :class:`Unparsed` where it would raise ``DecodeError``,
        which gRPC turns into ``UNKNOWN`` before any interceptor sees the call."""
        def lenient(data: bytes) -> Any:
            try:
                return parse(data)
            except DecodeError as e:
                return Unparsed(len(data), str(e))
        return lenient

    def refusal(self, state: Any, request: Any, method: str, number: int | None) -> str | None:
        if not isinstance(request, Unparsed):
            return None
        what = "the request" if number is None else f"message {number} of the stream"
        return f"{method.rsplit('/', 1)[-1]}: {what} is not a valid protobuf message " \
               f"({request.error})"
