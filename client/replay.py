"""Turning a frame source into a paced stream of ``FrameRequest`` messages.

A source is anything of :mod:`fapc.data` (a ScanNet export, a ``.sens`` file, a TUM
folder — given as a path, opened with :func:`fapc.data.open_source` — a
:class:`~fapc.data.synthetic.SyntheticScan`) or any iterable of :class:`Frame`.
Both clients use these pieces (the streams themselves: :mod:`fapc.client._stream`).
"""

from __future__ import annotations

import asyncio
import dataclasses
import itertools
import math
import time
from collections.abc import AsyncIterable, AsyncIterator, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, NamedTuple

from fapc.client._codec import ColorEncoding, DepthEncoding, frame_request
from fapc.config import Between, Positive, check
from fapc.data.frame import Frame, Intrinsics
from fapc.v1 import service_pb2 as pb


def open_frames(source: Any) -> Iterable[Frame]:
    """A path -> its dataset reader; anything else is taken as an iterable of frames."""
    if isinstance(source, str | Path):
        from fapc.data import open_source

        return open_source(source)
    return source


def open_scan(data: str | None, seed: int, frames: int, width: int, height: int,
              label_map: str | None = None) -> Any:
    """The scan at ``data`` (:func:`fapc.data.open_source`), or a synthetic scan of
    ``frames`` frames rendered at ``width`` x ``height`` when ``data`` is None."""
    if data is not None:
        from fapc.data import open_source

        return open_source(data, label_map=label_map)
    from fapc.data.synthetic import SyntheticScan

    return SyntheticScan(seed=seed, num_frames=frames, width=width, height=height)


def source_intrinsics(source: Any) -> Intrinsics | None:
    """The source's camera when it declares one (every :class:`FrameSource` does)."""
    k = getattr(source, "intrinsics", None)
    return k if isinstance(k, Intrinsics) else None


def with_camera(frames: Iterable[Frame]) -> tuple[Iterable[Frame], Intrinsics]:
    """The frames and their camera: the source's own, else the first frame's (only that
    frame is read ahead: a live source streams as its frames come). ValueError for a
    source without frames."""
    k = source_intrinsics(frames)
    if k is not None:
        return frames, k
    it = iter(frames)
    first = next(it, None)
    if first is None:
        raise ValueError("source has no frames")
    return itertools.chain([first], it), first.intrinsics


async def awith_camera(frames: Iterable[Frame] | AsyncIterable[Frame]
                       ) -> tuple[Iterable[Frame] | AsyncIterable[Frame], Intrinsics]:
    """:func:`with_camera` for the asyncio client: ``frames`` may be an async iterable."""
    if not isinstance(frames, AsyncIterable) or source_intrinsics(frames) is not None:
        return with_camera(frames)
    it = aiter(frames)
    first = await anext(it, None)
    if first is None:
        raise ValueError("source has no frames")

    async def chained() -> AsyncIterator[Frame]:
        yield first
        async for frame in it:
            yield frame

    return chained(), first.intrinsics


@dataclass
class Pacer:
    """Spaces frames 1/fps apart on a fixed schedule: the i-th frame is due at
    start + i/fps, where start is when the first one was asked for (late frames do not
    shift the rest)."""

    fps: float | None  # target frames per second; None or <= 0 = as fast as possible
    _start: float | None = None
    _sent: int = 0

    def __post_init__(self) -> None:
        # nan and inf would pass for a rate and send unpaced, reporting no send lag
        if self.fps is not None and not math.isfinite(self.fps):
            raise ValueError(f"fps: must be a finite number of frames per second (or None "
                             f"for as fast as possible), got {self.fps}")

    def next_due(self) -> float | None:
        """The next frame's scheduled send time (``time.perf_counter`` seconds; the first
        frame is due at once); None when unpaced. Each call moves on by one frame."""
        if not self.fps or self.fps <= 0:
            return None
        now = time.perf_counter()
        if self._start is None:
            self._start = now
        due = self._start + self._sent / self.fps
        self._sent += 1
        return due


def until(due: float | None) -> float:
    """Seconds from now to ``due`` (``time.perf_counter`` seconds); 0 when past or None."""
    return 0.0 if due is None else max(0.0, due - time.perf_counter())


class SendTiming(NamedTuple):
    """How one frame's trip went, as the client measured it."""

    latency_ms: float | None  # frame handed to gRPC -> its result read
    send_lag_ms: float | None  # handed to gRPC this late after its scheduled send time
    #                            (paced streams); None when unpaced or re-sent


@dataclass
class SendClock:
    """When each frame index was handed to gRPC, and when it was due (paced streams)."""

    sent: dict[int, tuple[float, float | None]] = field(default_factory=dict)

    def mark(self, index: int, due: float | None = None) -> None:
        """``index`` is handed to gRPC now; ``due``: its scheduled send time, if paced."""
        self.sent[index] = (time.perf_counter(), due)

    def timing(self, index: int) -> SendTiming:
        """The frame's latency up to now and its send lag (None for an unknown index)."""
        sent, due = self.sent.pop(index, (None, None))
        if sent is None:
            return SendTiming(None, None)
        lag = None if due is None else max(0.0, sent - due) * 1000.0
        return SendTiming((time.perf_counter() - sent) * 1000.0, lag)


@dataclass(frozen=True)
class Encoding:
    """How frames go on the wire."""

    encoding: ColorEncoding = "jpeg"  # colour: jpeg, png or raw
    depth_encoding: DepthEncoding = "png"  # png (16-bit) or raw uint16
    depth_scale: Positive = 0.001  # metres per depth unit
    jpeg_quality: Annotated[int, Between(0, 100)] = 90
    want_label_image: bool = False  # ask for every frame's label image

    def __post_init__(self) -> None:
        # checked here, before the call starts: an error inside gRPC's request thread
        # would only surface as a cancelled call
        check(self)

    def request(self, frame: Frame) -> pb.FrameRequest:
        """``frame`` as a request (without the session id, which a call's first carries)."""
        return frame_request(frame, **dataclasses.asdict(self))


@dataclass
class SourceFailure:
    """Holds an exception the frame source (or encoding) raised inside gRPC's request
    iterator, where gRPC would only report a cancelled call; the stream half-closes
    instead, and the caller re-raises it after the results of the frames sent before."""

    error: Exception | None = None

    def reraise(self) -> None:
        if self.error is not None:
            raise self.error


_END = object()


async def frames_async(frames: Iterable[Frame] | AsyncIterable[Frame]) -> AsyncIterator[Frame]:
    """An async view of the frames; a sync source (a reader decoding files, a synthetic
    scan rendering) is advanced in a worker thread, one frame at a time."""
    if isinstance(frames, AsyncIterable):
        async for frame in frames:
            yield frame
        return
    it = iter(frames)
    while (frame := await asyncio.to_thread(next, it, _END)) is not _END:
        yield frame
