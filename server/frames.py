"""Stepping a session's frames on the worker pool: one FrameResult per frame.

The CPU-bound work — decoding the images, the pipeline's step, encoding the result —
runs in a worker thread under the session's asyncio lock (frame order, exclusion with
GetMap and close) and its thread lock (exclusion even when a cancelled stream let the
asyncio lock go early). A bad frame raises :class:`ServiceError` or, under
``frame_errors=report``, is answered REJECTED; either way the map is unchanged.
"""

from __future__ import annotations

import asyncio
import time
from concurrent.futures import ThreadPoolExecutor

import grpc

from fapc.pipeline import FrameError
from fapc.server import codec
from fapc.server.backlog import Dropped, Pending, Refused
from fapc.server.errors import ServiceError
from fapc.server.metrics import Metrics
from fapc.server.session_config import check_result_size
from fapc.server.sessions import Session
from fapc.v1 import service_pb2 as pb
from fapc.wire import WireError


class FrameProcessor:
    """Runs frames of any session on the shared pool; counts busy workers and frames."""

    def __init__(self, pool: ThreadPoolExecutor, metrics: Metrics, max_message_bytes: int):
        self.pool = pool
        self.metrics = metrics
        self.max_message_bytes = max_message_bytes  # what a result must fit in
        self.busy = 0  # workers stepping a frame now
        self.frames_processed = 0  # frames fused since the server started

    def dropped(self, session: Session, item: Dropped) -> pb.FrameResult:
        """DROPPED, or for an index not after the session's last frame the answer to a bad
        frame (REJECTED under ``frame_errors=report``, else ServiceError)."""
        request = pb.FrameRequest(index=item.index, timestamp=item.timestamp)
        try:
            _check_index(session, request)
        except ServiceError as e:
            return self._rejected(session, request, e)
        session.frames_dropped += 1
        session.last_index = item.index
        self.metrics.dropped.inc()
        self.metrics.frames.labels("dropped").inc()
        return codec.status_result(item.index, item.timestamp, pb.FRAME_STATUS_DROPPED,
                                   map_points=session.map_points,
                                   frames_dropped=session.frames_dropped)

    def refused(self, session: Session, item: Refused) -> pb.FrameResult:
        """A frame refused on arrival: REJECTED (``frame_errors=report``) or re-raised."""
        error = ServiceError(item.code, item.message)
        return self._rejected(session, item.request, error)

    async def frame(self, session: Session, item: Pending) -> pb.FrameResult | None:
        """Step one frame under the session's lock; bad frames per ``frame_errors``."""
        try:
            async with session.lock:
                if session.segmenter is None:
                    raise ServiceError(grpc.StatusCode.NOT_FOUND,
                                       f"session {session.id} was {session.closed_reason}")
                _check_index(session, item.request)
                queue_ms = (time.perf_counter() - item.received) * 1000.0
                self.busy += 1
                try:
                    loop = asyncio.get_running_loop()
                    result = await loop.run_in_executor(self.pool, self._step, session, item)
                finally:
                    self.busy -= 1
                    session.touch()  # a long step is activity, not idleness
        except ServiceError as e:
            return self._rejected(session, item.request, e)
        result.timings_ms["queue"] = queue_ms
        result.timings_ms["server_total"] = (time.perf_counter() - item.received) * 1000.0
        self.metrics.observe_timings(dict(result.timings_ms))
        self.metrics.frames.labels(pb.FrameStatus.Name(result.status)[13:].lower()).inc()
        return result

    def _rejected(self, session: Session, request: pb.FrameRequest, error: ServiceError
                  ) -> pb.FrameResult:
        """A bad frame: REJECTED result (frame_errors REPORT) or re-raise to end the call."""
        if error.code == grpc.StatusCode.NOT_FOUND:  # the session, not the frame
            raise error
        session.frames_rejected += 1
        self.metrics.frames.labels("rejected").inc()
        if session.config.frame_errors != pb.FRAME_ERROR_POLICY_REPORT:
            raise error
        self.metrics.errors.labels("StreamFrames", error.code.name).inc()
        return codec.status_result(
            request.index, request.timestamp, pb.FRAME_STATUS_REJECTED,
            map_points=session.map_points, frames_dropped=session.frames_dropped,
            code=error.code.value[0], message=error.message)

    def _step(self, session: Session, item: Pending) -> pb.FrameResult:
        """Worker thread: decode, fuse, encode the result.

        Runs under the session's asyncio lock and its thread lock: the latter keeps the
        step exclusive even when a cancelled stream released the former early.
        """
        with session.step_lock:
            return self._step_locked(session, item)

    def _step_locked(self, session: Session, item: Pending) -> pb.FrameResult:
        request = item.request
        if session.segmenter is None:
            raise ServiceError(grpc.StatusCode.NOT_FOUND,
                               f"session {session.id} was {session.closed_reason}")
        # again under the thread lock: a cancelled stream's frame may have been fused since
        # the check above, and a reconnected client re-sends it
        _check_index(session, request)
        t0 = time.perf_counter()
        try:
            decoded = codec.decode_frame(request, session.intrinsics, session.config.depth_scale)
        except WireError as e:
            raise ServiceError(grpc.StatusCode.INVALID_ARGUMENT,
                               f"frame {request.index}: {e}") from None
        decode_ms = (time.perf_counter() - t0) * 1000.0
        if decoded.pose_invalid:
            return self._skipped(session, request)
        want_image = request.want_label_image or session.config.results.label_image
        if want_image and not session.config.results.label_image:  # this frame's own ask
            try:
                check_result_size(session.config, session.intrinsics,
                                  self.max_message_bytes, True)
            except ServiceError as e:
                raise ServiceError(e.code, f"frame {request.index}: want_label_image: "
                                   f"{e.message}") from None
        try:
            out = session.segmenter.step(decoded.frame, label_image=want_image)
        except FrameError as e:
            raise ServiceError(grpc.StatusCode.INVALID_ARGUMENT, str(e)) from None
        session.frames_processed += 1
        session.last_index = int(request.index)
        self.frames_processed += 1
        t1 = time.perf_counter()
        msg = codec.frame_result(request, out, points=session.config.results.points,
                                 frames_dropped=session.frames_dropped)
        msg.timings_ms.update(out.timings_ms)
        msg.timings_ms["wire_decode"] = decode_ms
        msg.timings_ms["result_encode"] = (time.perf_counter() - t1) * 1000.0
        return msg

    def _skipped(self, session: Session, request: pb.FrameRequest) -> pb.FrameResult:
        session.frames_skipped += 1
        session.last_index = int(request.index)
        return codec.status_result(request.index, request.timestamp, pb.FRAME_STATUS_SKIPPED,
                                   map_points=session.map_points,
                                   frames_dropped=session.frames_dropped)


def _check_index(session: Session, request: pb.FrameRequest) -> None:
    """``FAILED_PRECONDITION`` for a frame not after the session's last one."""
    if request.index <= session.last_index:
        raise ServiceError(
            grpc.StatusCode.FAILED_PRECONDITION,
            f"index: frame {request.index} is not after the session's last "
            f"frame {session.last_index} (duplicate or out of order)")
