"""Checks of untrusted image bytes before they are decoded.

A JPEG of a few hundred bytes can declare 30000 x 30000 pixels, and ``cv2.imdecode``
allocates the whole image (2.7 GB) before it finds the data truncated. PNG headers are
checked in :mod:`fapc.wire`; this reads a JPEG's frame header (SOFn) the same way, so a
frame whose declared size is not the session's is refused without decoding it.

:class:`WireGuard` answers a request that is not a protobuf message at all.
"""

from __future__ import annotations

import struct
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any

import grpc
from google.protobuf.message import DecodeError

from fapc.server.auth import PROTECTED_SERVICE
from fapc.v1 import types_pb2 as tpb
from fapc.wire import WireError

_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
_STANDALONE = {0x01, *range(0xD0, 0xD8)}  # TEM, RSTn: markers without a length
_SOS, _EOI = 0xDA, 0xD9


def jpeg_size(data: bytes) -> tuple[int, int] | None:
    """(width, height) from a JPEG's frame header, without decoding; ``None`` when the
    bytes are not a JPEG or no frame header comes before the scan data."""
    if not data.startswith(b"\xff\xd8"):
        return None
    pos, end = 2, len(data)
    while pos + 4 <= end:
        if data[pos] != 0xFF:
            return None
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in _STANDALONE:
            pos += 2
            continue
        if marker in (_SOS, _EOI):
            return None
        (length,) = struct.unpack(">H", data[pos + 2:pos + 4])
        if length < 2:
            return None
        if marker in _SOF:
            if pos + 9 > end:
                return None
            height, width = struct.unpack(">HH", data[pos + 5:pos + 9])
            return width, height
        pos += 2 + length
    return None


def check_jpeg(msg: tpb.ColorImage, field: str, expect: tuple[int, int]) -> None:
    """``WireError`` unless a JPEG ``msg`` declares exactly ``expect`` (width, height)."""
    if msg.encoding != tpb.COLOR_ENCODING_JPEG or not msg.data:
        return
    size = jpeg_size(msg.data)
    if size is None:
        raise WireError(field, "corrupt JPEG (no frame header before the scan data)")
    if size != expect:
        raise WireError(field, f"resolution {size[0]}x{size[1]} does not match the "
                        f"session's {expect[0]}x{expect[1]}")


class Unparsed:
    """A request whose bytes are not a message of its type (:func:`_lenient`'s answer)."""

    def __init__(self, size: int, error: str):
        self.size, self.error = size, error

    def ByteSize(self) -> int:  # read by the per-principal size limit, as a message's
        return self.size


def _lenient(deserializer: Callable[[bytes], Any]) -> Callable[[bytes], Any]:
    """``deserializer`` answering :class:`Unparsed` where it would raise ``DecodeError``,
    which gRPC turns into ``UNKNOWN`` before any interceptor sees the call."""
    def parse(data: bytes) -> Any:
        try:
            return deserializer(data)
        except DecodeError as e:
            return Unparsed(len(data), str(e))
    return parse


def _refusal(method: str, what: str, request: Unparsed) -> str:
    return f"{method.rsplit('/', 1)[-1]}: {what} is not a valid protobuf message " \
           f"({request.error})"


async def _parsed(requests: AsyncIterator[Any], bad: list[str], method: str
                  ) -> AsyncIterator[Any]:
    """The stream's requests up to the first one that cannot be parsed (its refusal kept
    in ``bad``)."""
    count = 0
    async for request in requests:
        if isinstance(request, Unparsed):
            bad.append(_refusal(method, f"message {count} of the stream", request))
            return
        count += 1
        yield request


class WireGuard(grpc.aio.ServerInterceptor):
    """A request of the service that cannot be parsed ends the call ``INVALID_ARGUMENT``
    (a stream's after the frames before it are answered) instead of gRPC's ``UNKNOWN``
    with a traceback. Listed after the authentication interceptor, which wraps it, so a
    call without credentials is ``UNAUTHENTICATED`` whatever its bytes."""

    async def intercept_service(
        self, continuation: Callable[[grpc.HandlerCallDetails], Awaitable[Any]],
        details: grpc.HandlerCallDetails,
    ) -> Any:
        handler = await continuation(details)
        method = details.method
        if handler is None or not method.startswith(PROTECTED_SERVICE):
            return handler
        codec = {"request_deserializer": _lenient(handler.request_deserializer),
                 "response_serializer": handler.response_serializer}
        bad = grpc.StatusCode.INVALID_ARGUMENT
        if handler.unary_unary is not None:
            inner_uu = handler.unary_unary

            async def unary_unary(request: Any, context: grpc.aio.ServicerContext) -> Any:
                if isinstance(request, Unparsed):
                    await context.abort(bad, _refusal(method, "the request", request))
                return await inner_uu(request, context)

            return grpc.unary_unary_rpc_method_handler(unary_unary, **codec)
        if handler.unary_stream is not None:
            inner_us = handler.unary_stream

            async def unary_stream(request: Any, context: grpc.aio.ServicerContext
                                   ) -> AsyncIterator[Any]:
                if isinstance(request, Unparsed):
                    await context.abort(bad, _refusal(method, "the request", request))
                async for response in inner_us(request, context):
                    yield response

            return grpc.unary_stream_rpc_method_handler(unary_stream, **codec)
        inner = handler.stream_stream

        async def stream_stream(requests: AsyncIterator[Any], context: grpc.aio.ServicerContext
                                ) -> AsyncIterator[Any]:
            refused: list[str] = []
            async for response in inner(_parsed(requests, refused, method), context):
                yield response
            if refused:
                await context.abort(bad, refused[0])

        return grpc.stream_stream_rpc_method_handler(stream_stream, **codec)
