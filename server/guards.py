"""Checks of untrusted image bytes before they are decoded.

A JPEG of a few hundred bytes can declare 30000 x 30000 pixels, and ``cv2.imdecode``
allocates the whole image (2.7 GB) before it finds the data truncated. PNG headers are
checked in :mod:`fapc.wire`; this reads a JPEG's frame header (SOFn) the same way, so a
frame whose declared size is not the session's is refused without decoding it.

:class:`WireGuard` answers a stream message that is not a protobuf message at all.
"""

from __future__ import annotations

import struct
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Any

import grpc
from google.protobuf.message import DecodeError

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


class _Undecodable:
    """Where a stream's first unparseable message was (set by :func:`_parsed`)."""

    def __init__(self) -> None:
        self.message = ""


async def _parsed(requests: AsyncIterator[Any], bad: _Undecodable, method: str
                  ) -> AsyncIterator[Any]:
    """The stream's requests up to the first one that cannot be parsed."""
    count = 0
    while True:
        try:
            request = await anext(requests)
        except StopAsyncIteration:
            return
        except DecodeError as e:
            bad.message = (f"{method.rsplit('/', 1)[-1]}: message {count} of the stream is not "
                           f"a valid protobuf message ({e})")
            return
        count += 1
        yield request


class WireGuard(grpc.aio.ServerInterceptor):
    """A stream message that cannot be parsed ends the call ``INVALID_ARGUMENT`` (after
    the frames before it are answered) instead of gRPC's ``UNKNOWN`` with a traceback."""

    async def intercept_service(
        self, continuation: Callable[[grpc.HandlerCallDetails], Awaitable[Any]],
        details: grpc.HandlerCallDetails,
    ) -> Any:
        handler = await continuation(details)
        if handler is None or handler.stream_stream is None:
            return handler
        inner = handler.stream_stream
        method = details.method

        async def stream_stream(requests: AsyncIterator[Any], context: grpc.aio.ServicerContext
                                ) -> AsyncIterator[Any]:
            bad = _Undecodable()
            async for response in inner(_parsed(requests, bad, method), context):
                yield response
            if bad.message:
                await context.abort(grpc.StatusCode.INVALID_ARGUMENT, bad.message)

        return grpc.stream_stream_rpc_method_handler(
            stream_stream, request_deserializer=handler.request_deserializer,
            response_serializer=handler.response_serializer)
