"""The two halves of one ``StreamFrames`` call: the reader and the worker loop.

:func:`read_requests` pulls the client's requests into the stream's backlog (which
applies the backlog policy); :func:`work` takes one item at a time from it, runs the
frame on the shared thread pool (:class:`~fapc.server.frames.FrameProcessor`) and gives
the results back in order. The servicer (:mod:`fapc.server.service`) attaches the stream
to its session, runs both, and ends the call.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import AsyncIterator

import grpc

from fapc.server.backlog import Backlog, Dropped, End, Fail, Pending, Refused
from fapc.server.errors import ServiceError
from fapc.server.fencing import Fence
from fapc.server.frames import FrameProcessor
from fapc.server.resume import Snapshotter
from fapc.server.sessions import Session, shown_id
from fapc.v1 import service_pb2 as pb
from fapc.wire import MAX_FRAME_INDEX

log = logging.getLogger(__name__)

RESUME_TRAILER = (("x-fapc-resume", "1"),)  # a drained stream: resume the session elsewhere


async def read_requests(first: pb.FrameRequest, requests: AsyncIterator[pb.FrameRequest],
                        session: Session, backlog: Backlog) -> None:
    """Requests -> backlog, then End (or Fail on a stream-level error). A frame whose index
    is out of range is refused here, so no state ever records it. Whether an index comes
    after the session's last frame is checked when its turn comes: a frame rejected
    meanwhile does not consume its index, so its corrected re-send is taken."""
    try:
        request: pb.FrameRequest | None = first
        while request is not None:
            if request.session_id and request.session_id != session.id:
                await backlog.put(Fail(grpc.StatusCode.FAILED_PRECONDITION,
                                       f"session_id: changed mid-stream to "
                                       f"{shown_id(request.session_id)}; one stream, one "
                                       "session"))
                return
            session.touch()
            if request.index > MAX_FRAME_INDEX:  # before a skip, drop or step records it
                await backlog.put(Refused(request, f"index: frame {request.index} is over "
                                          f"{MAX_FRAME_INDEX} (2^31 - 1), the largest index",
                                          grpc.StatusCode.INVALID_ARGUMENT))
            else:
                await backlog.put(Pending(request))
            request = await anext(requests, None)
        await backlog.put(End())
    except asyncio.CancelledError:
        raise
    except Exception as e:  # the transport failed (client gone, message too large)
        log.info("stream reader ended", extra={"session": session.id, "error": repr(e)})
        await backlog.put(Fail(grpc.StatusCode.CANCELLED, f"reading the stream failed: {e}"))


async def work(session: Session, backlog: Backlog, frames: FrameProcessor, fence: Fence,
               snapshots: Snapshotter | None) -> AsyncIterator[pb.FrameResult]:
    """Backlog items -> results, in order; raises ServiceError to end the call.
    ``snapshots`` (None: off) takes the periodic snapshots between frames."""
    while True:
        item = await backlog.get()
        if backlog.stop is not None:
            item = backlog.stop
        if isinstance(item, End):
            return
        if isinstance(item, Fail):
            if item.resume:  # drain: durable before the client resumes elsewhere
                await fence.snapshot(session, "drain")
            raise ServiceError(item.code, item.message, RESUME_TRAILER if item.resume else ())
        if isinstance(item, Dropped):  # raises ServiceError when out of order (unless
            yield _stamp(session, frames.dropped(session, item))  # frame_errors=report)
            continue
        if isinstance(item, Refused):  # raises ServiceError unless frame_errors=report
            yield _stamp(session, frames.refused(session, item))
            continue
        result = await frames.frame(session, item)
        if result is not None:
            if snapshots is not None and snapshots.due(session):
                await fence.snapshot(session, "periodic")
            yield _stamp(session, result)


def _stamp(session: Session, result: pb.FrameResult) -> pb.FrameResult:
    """``result`` with the index of the session's latest snapshot, when it has one."""
    if session.snapshot_index is not None:
        result.snapshot_index = session.snapshot_index
    return result
