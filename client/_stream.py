"""What a ``StreamFrames`` stream decides, without its I/O: both clients drive it.

With a :class:`ReconnectPolicy` a stream outlives its calls: after ``UNAVAILABLE`` it
resumes the session and re-sends the frames after ``last_frame_index`` from its window;
results come in increasing frame index, each at most once, and :class:`Recovery` counts
what resumes cost (docs/sessions.md, "The client", has the rules). The drivers
(:class:`fapc.client.ResilientStream`, :class:`fapc.client.AsyncResilientStream`) only
move messages; every decision is a method of :class:`StreamCore` (the stream) or
:class:`CallState` (one of its calls).
"""

from __future__ import annotations

import collections
import logging
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import grpc

from fapc.client import _codec as codec
from fapc.client._errors import ServerUnavailable, from_rpc_error
from fapc.client.replay import Encoding, Pacer, SendClock, SourceFailure, until
from fapc.config import Count, NonNegative, PositiveInt, check
from fapc.v1 import service_pb2 as pb

logger = logging.getLogger(__name__)

ACKED_REMEMBERED = 100_000  # acknowledged indices kept to count losses (no snapshots: bound)


@dataclass(frozen=True)
class ReconnectPolicy:
    """How a stream reconnects (``attempts=0``: never; the first error is raised)."""

    attempts: Count = 8  # ResumeSession tries per interruption
    backoff_s: NonNegative = 0.2  # wait before the first try, doubled each try
    max_backoff_s: NonNegative = 5.0  # longest wait between tries
    window_frames: PositiveInt = 64  # frames held for re-sending (docs/sessions.md)

    def __post_init__(self) -> None:
        check(self)
        if self.max_backoff_s < self.backoff_s:
            raise ValueError(f"backoff_s must be in [0, max_backoff_s], got {self.backoff_s}")

    def wait_s(self, attempt: int) -> float:
        return min(self.max_backoff_s, self.backoff_s * 2**attempt)


@dataclass(frozen=True)
class Recovery:
    """What reconnecting cost a stream so far."""

    reconnects: int  # sessions resumed (after a drain, a lost connection or a crash)
    frames_resent: int  # frames sent again after a resume
    frames_lost: int  # acknowledged frames the resumed session lacks and no longer held
    lost_indices: tuple[int, ...]  # their indices
    resumed_at: tuple[int, ...]  # each resume's last_frame_index (what the state included)
    frames_unanswered: int = 0  # sent, in the resumed state, but their results never came
    unanswered_indices: tuple[int, ...] = ()  # their indices (the server keeps no results)


class FrameWindow:
    """Sent frames (encoded requests) that a resume may need again, in index order;
    ``capacity`` 0 holds none (a stream that never reconnects).

    Thread-safe: gRPC's request thread adds, the result loop acknowledges and trims.
    """

    def __init__(self, capacity: int):
        self.capacity = capacity
        self._items: collections.OrderedDict[int, pb.FrameRequest] = collections.OrderedDict()
        self._acked = -1  # highest acknowledged index
        self._cond = threading.Condition()

    def add(self, request: pb.FrameRequest, stop: Callable[[], bool]) -> None:
        """Hold ``request``; when full, let the oldest acknowledged frame go, or wait for an
        acknowledgement (until ``stop()``: the call ended, keep it anyway)."""
        with self._cond:
            while self.capacity and len(self._items) >= self.capacity and not stop():
                if next(iter(self._items)) <= self._acked:
                    self._items.popitem(last=False)
                else:
                    self._cond.wait(0.1)
            self.put(request)

    def put(self, request: pb.FrameRequest) -> None:
        """Hold ``request`` now, whatever the capacity (the async stream waits for
        :meth:`has_room` before taking the next frame instead)."""
        with self._cond:
            if self.capacity:
                self._items[int(request.index)] = request

    def has_room(self) -> bool:
        """Whether :meth:`add` would not wait (room, or an acknowledged frame to let go)."""
        with self._cond:
            return (not self.capacity or len(self._items) < self.capacity
                    or next(iter(self._items)) <= self._acked)

    def ack(self, index: int) -> None:
        with self._cond:
            self._acked = max(self._acked, index)
            self._cond.notify_all()

    def durable(self, index: int) -> None:
        """Frames up to ``index`` are in a snapshot: no resume needs them."""
        with self._cond:
            while self._items and next(iter(self._items)) <= index:
                self._items.popitem(last=False)
            self._cond.notify_all()

    def after(self, index: int) -> pb.FrameRequest | None:
        """The held frame with the smallest index above ``index``."""
        with self._cond:
            return next((r for i, r in self._items.items() if i > index), None)

    def indices(self) -> set[int]:
        with self._cond:
            return set(self._items)


class StreamCore:
    """One stream's state, whichever client drives it: the window, the acknowledged
    frames not yet in a snapshot, the source's end, what resumes cost.

    ``policy`` None: one call, nothing held, every result yielded, errors raised.
    """

    def __init__(self, sid: str, enc: Encoding, pacer: Pacer, policy: ReconnectPolicy | None):
        self.session_id, self.enc, self.pacer, self.policy = sid, enc, pacer, policy
        self.generation = 0  # one per StreamFrames call; an ended call's sender stops
        self.window = FrameWindow(policy.window_frames if policy else 0)
        self.exhausted = False  # the source ran out or failed: every later call ends so
        self.source_error: Exception | None = None  # what it (or encoding) raised
        self.last_error: ServerUnavailable | None = None  # of the latest resume try
        self._acked: collections.deque[int] = collections.deque(maxlen=ACKED_REMEMBERED)
        self._yielded = -1  # highest index yielded to the caller
        self._reconnects = self._resent = 0
        self._lost: list[int] = []
        self._unanswered: list[int] = []
        self._resumed_at: list[int] = []

    @property
    def recovery(self) -> Recovery:
        return Recovery(self._reconnects, self._resent, len(self._lost), tuple(self._lost),
                        tuple(self._resumed_at), len(self._unanswered),
                        tuple(self._unanswered))

    def open(self, after: int) -> CallState:
        """A new call, re-sending the held frames after ``after`` first."""
        self.generation += 1
        return CallState(self, self.generation, after)

    def result(self, call: CallState, msg: pb.FrameResult) -> codec.FrameResult | None:
        """The result to yield, or None for an index the caller was given already."""
        result = codec.frame_result(msg, *call.clock.timing(msg.index))
        if self.policy is None:
            return result
        self.window.ack(result.frame_index)
        self._acked.append(result.frame_index)
        if result.snapshot_index is not None:
            self.window.durable(result.snapshot_index)
            while self._acked and self._acked[0] <= result.snapshot_index:
                self._acked.popleft()
        if result.frame_index <= self._yielded:
            return None
        self._yielded = result.frame_index
        return result

    def ended(self, call: CallState, error: grpc.RpcError | None) -> ServerUnavailable | None:
        """After a call: None when the stream is over (the source's error, if it failed,
        raised here); the error to resume after; any other error raised."""
        if error is None:
            call.failure.reraise()
            return None
        mapped = from_rpc_error(error)
        if not isinstance(mapped, ServerUnavailable) or not self.policy or not self.policy.attempts:
            raise mapped from None
        return mapped

    def resume_waits(self, error: ServerUnavailable) -> Iterator[float]:
        """Seconds to wait before each ResumeSession try."""
        logger.warning("session %s: stream ended (%s); resuming", self.session_id, error.details)
        assert self.policy is not None
        self.last_error = error
        return (self.policy.wait_s(attempt) for attempt in range(self.policy.attempts))

    def resumed(self, session: codec.Session) -> int:
        """A resume answered: account for it; the index to re-send after."""
        self._reconnects += 1
        self._account(session.last_frame_index)
        return session.last_frame_index

    def not_resumed(self) -> ServerUnavailable:
        assert self.policy is not None and self.last_error is not None
        return ServerUnavailable(f"session {self.session_id}: not resumed after "
                                 f"{self.policy.attempts} tries: {self.last_error.details}",
                                 self.last_error.code)

    def end_of_source(self, call: CallState, error: Exception | None = None) -> None:
        """The source ran out (or failed with ``error``): this call and every later one
        end so (a resume after it must neither end as if it had run out nor ask a failed
        source for more frames)."""
        self.exhausted = True
        self.source_error = error or self.source_error
        call.failure.error = self.source_error

    def _account(self, server_last: int) -> None:
        """After a resume at ``server_last``: count the acknowledged frames after it that
        the window no longer holds (lost) and the unanswered ones it includes (their
        results will never come), forget what the resumed state includes."""
        self._resumed_at.append(server_last)
        held = self.window.indices()
        lost = [i for i in self._acked if i > server_last and i not in held]
        if lost:
            self._lost.extend(lost)
            logger.warning("session %s: %d acknowledged frame(s) lost in the resume at frame "
                           "%d (after its last snapshot, no longer held): %s", self.session_id,
                           len(lost), server_last, lost)
        # every unanswered frame is held (only acknowledged ones are let go)
        unanswered = sorted(i for i in held if self._yielded < i <= server_last)
        if unanswered:
            self._unanswered.extend(unanswered)
            logger.warning("session %s: %d frame(s) fused before the resume at frame %d but "
                           "never answered (the call ended first; the server keeps no "
                           "results): %s", self.session_id, len(unanswered), server_last,
                           unanswered)
        self._acked = collections.deque((i for i in self._acked if i <= server_last),
                                        maxlen=ACKED_REMEMBERED)
        self.window.durable(server_last)


class CallState:
    """One ``StreamFrames`` call of a stream: where its sender is, its send times, what
    its frame source raised."""

    def __init__(self, core: StreamCore, generation: int, after: int):
        self.core, self.generation, self.cursor = core, generation, after
        self.clock, self.failure = SendClock(), SourceFailure()
        self._first = True
        self._due: float | None = None

    @property
    def stopped(self) -> bool:
        """The call ended: its sender takes no more frames."""
        return self.core.generation != self.generation

    def close(self) -> None:
        """The call ended (or is about to be cancelled): its sender stops."""
        if not self.stopped:
            self.core.generation += 1

    def held(self) -> pb.FrameRequest | None:
        """The next held frame to (re-)send, after what this call sent."""
        return self.core.window.after(self.cursor)

    def pace(self, request: pb.FrameRequest, resent: bool) -> float:
        """Seconds to wait before sending ``request`` (a new frame keeps the schedule)."""
        self.cursor = int(request.index)
        if resent:
            self.core._resent += 1
            self._due = None
            return 0.0
        self._due = self.core.pacer.next_due()
        return until(self._due)

    def send(self, request: pb.FrameRequest) -> pb.FrameRequest:
        """``request`` as it goes out now: the first of each call carries the session id."""
        if self._first:
            request = pb.FrameRequest.FromString(request.SerializeToString())
            request.session_id = self.core.session_id
            self._first = False
        self.clock.mark(request.index, self._due)
        return request


class ResumingHandle:
    """What both resilient streams show of the stream they drive: its session and the
    :class:`Recovery` counters (``.session_id``, ``.recovery``)."""

    _core: StreamCore

    @property
    def session_id(self) -> str:
        return self._core.session_id

    @property
    def recovery(self) -> Recovery:
        return self._core.recovery
