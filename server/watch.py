"""Observers of a session (``WatchSession``): each is a single-slot mailbox of the newest
frame update, filled by the session's actor and emptied by the observer's call.

The actor never waits for an observer: :meth:`Observer.offer` replaces an update not yet
sent (counting it missed) and returns at once, so a slow observer is sent only the newest
update and a vanished one (its call cancelled, :meth:`Session.unwatch`) costs nothing.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator, Sequence

from fapc.server.errors import ServiceError
from fapc.v1 import service_pb2 as pb

POINT_FIELDS = ("point_ids", "xyz", "labels", "confidence")  # FrameResult's per-point arrays


class Observer:
    """One WatchSession call: the newest :class:`pb.FrameUpdate` not yet sent, how many
    were replaced unsent since the last one sent, and the error that ends the call."""

    def __init__(self, color: bool) -> None:
        self.color = color  # WatchRequest.color: send the frames' colour images
        self._latest: pb.FrameUpdate | None = None
        self._missed = 0
        self._end: ServiceError | None = None
        self._changed = asyncio.Event()

    def offer(self, update: pb.FrameUpdate) -> None:
        """The actor's: ``update`` (shared by every observer, never changed) replaces an
        unsent one."""
        if self._latest is not None:
            self._missed += 1
        self._latest = update
        self._changed.set()

    def end(self, error: ServiceError) -> None:
        """No more updates: the call ends with ``error`` after the one not yet sent."""
        self._end = error
        self._changed.set()

    async def updates(self) -> AsyncIterator[pb.SessionUpdate]:
        """The updates as they come, each the newest when it is sent; raises the error
        that ended the call."""
        while True:
            if self._latest is not None:
                yield self._take()
            elif self._end is not None:
                raise self._end
            else:
                self._changed.clear()
                await self._changed.wait()

    def _take(self) -> pb.SessionUpdate:
        shared, self._latest = self._latest, None
        msg = pb.SessionUpdate()
        frame = msg.frame
        frame.result.CopyFrom(shared.result)
        if shared.HasField("pose"):
            frame.pose.CopyFrom(shared.pose)
        if self.color and shared.HasField("color"):
            frame.color.CopyFrom(shared.color)
        frame.missed, self._missed = self._missed, 0
        return msg


def publish(observers: Sequence[Observer], result: pb.FrameResult,
            request: pb.FrameRequest | None) -> None:
    """Offer every observer the update of a frame answered ``result`` (with the touched
    points), and for a PROCESSED frame (its pose valid) the pose and colour image of
    ``request`` as the client sent them."""
    update = pb.FrameUpdate()
    update.result.CopyFrom(result)
    if request is not None and result.status == pb.FRAME_STATUS_PROCESSED:
        update.pose.CopyFrom(request.pose)
        if any(o.color for o in observers):
            update.color.CopyFrom(request.color)
    for observer in observers:
        observer.offer(update)


def strip_points(result: pb.FrameResult) -> None:
    """``result`` without its per-point arrays (a session whose ResultOptions.points is
    false, stepped with them for its observers)."""
    for name in POINT_FIELDS:
        result.ClearField(name)
