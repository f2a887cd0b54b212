"""Per-stream frame backlogs between the request reader and the session's worker.

``all``: a bounded queue; when it is full the reader awaits, stops pulling requests,
and gRPC flow control holds the client back (memory never grows).
``latest``: frames not yet started are replaced by the newest one; each replaced frame
leaves a small :class:`Dropped` marker so its result (DROPPED) keeps frame order.
Control items (:class:`End`, :class:`Fail`) from the reader are queued like frames, so
they take effect after the frames before them; :meth:`interrupt` (drain, expiry) instead
sets ``stop``, which the worker loop checks before each item, so queued frames are not
started.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import time
from dataclasses import dataclass, field

import grpc

from fapc.v1 import service_pb2 as pb


@dataclass
class Pending:
    """A received frame waiting for the session's worker."""

    request: pb.FrameRequest
    received: float = field(default_factory=time.perf_counter)  # for the queue timing


@dataclass(frozen=True)
class Dropped:
    """A frame replaced by a newer one before it started (backlog ``latest``)."""

    index: int
    timestamp: float


@dataclass(frozen=True)
class Refused:
    """A frame refused on arrival (its index is out of range): REJECTED under
    ``frame_errors=report``, else the end of the call, in frame order."""

    request: pb.FrameRequest
    message: str
    code: grpc.StatusCode = grpc.StatusCode.FAILED_PRECONDITION


@dataclass(frozen=True)
class End:
    """The client half-closed the stream: no more frames."""


@dataclass(frozen=True)
class Fail:
    """End the stream with this status after the items before it."""

    code: grpc.StatusCode
    message: str
    resume: bool = False  # drain: snapshot the session first, tell the client to resume


Item = Pending | Dropped | Refused | End | Fail


class AllBacklog:
    """Every frame, in order, at most ``size`` waiting."""

    def __init__(self, size: int):
        self._queue: asyncio.Queue[Item] = asyncio.Queue(maxsize=size)
        self.stop: Fail | None = None  # set by interrupt: end before the next item

    async def put(self, item: Item) -> None:
        await self._queue.put(item)

    def interrupt(self, stop: Fail) -> None:
        """End the stream after the frame in progress; never blocks."""
        self.stop = stop
        # wakes a worker waiting in get(); when full, the worker is not waiting and sees
        # ``stop`` before its next item
        with contextlib.suppress(asyncio.QueueFull):
            self._queue.put_nowait(stop)

    async def get(self) -> Item:
        return await self._queue.get()

    def qsize(self) -> int:
        return self._queue.qsize()


class LatestBacklog:
    """Only the newest not-yet-started frame is kept; replaced ones become :class:`Dropped`."""

    def __init__(self) -> None:
        self._items: collections.deque[Item] = collections.deque()
        self._ready = asyncio.Event()
        self.dropped = 0  # frames replaced so far on this stream
        self.stop: Fail | None = None  # set by interrupt: end before the next item

    async def put(self, item: Item) -> None:
        if isinstance(item, Pending):
            for i in range(len(self._items) - 1, -1, -1):
                old = self._items[i]
                if isinstance(old, Pending):
                    self._items[i] = Dropped(int(old.request.index), old.request.timestamp)
                    self.dropped += 1
                    break
        self._items.append(item)
        self._ready.set()

    def interrupt(self, stop: Fail) -> None:
        """End the stream after the frame in progress."""
        self.stop = stop
        self._items.append(stop)
        self._ready.set()

    async def get(self) -> Item:
        while not self._items:
            self._ready.clear()
            await self._ready.wait()
        return self._items.popleft()

    def qsize(self) -> int:
        return sum(isinstance(i, Pending) for i in self._items)


Backlog = AllBacklog | LatestBacklog


def make_backlog(policy: int, size: int) -> Backlog:
    return LatestBacklog() if policy == pb.BACKLOG_POLICY_LATEST else AllBacklog(size)
