"""What a load test run is: its settings (:class:`LoadConfig`) and the frames every
session streams (read or rendered once, renumbered 0..M-1, resized)."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Annotated, Literal

from fapc.client._codec import ColorEncoding, DepthEncoding
from fapc.client.replay import open_scan
from fapc.config import Between, Count, Positive, PositiveInt, check, choices, sized
from fapc.data.frame import Frame, resize_frame

Policy = Literal["all", "latest"]
POLICIES = choices(Policy)
UINT32_MAX = 2**32 - 1
Uint32 = Annotated[int, Between(0, UINT32_MAX)]  # SessionConfig.points_per_frame's type
DEFAULT_TIMEOUT_S = 60.0  # --timeout: a stalled server ends a session's stream after this
DEFAULT_IN_FLIGHT = 2  # unpaced runs: a closed loop, as a live client keeps it


@dataclass(frozen=True)
class LoadConfig:
    """One load test run."""

    sessions: PositiveInt = 1  # concurrent sessions, each on its own channel
    frames: PositiveInt = 50  # frames streamed per session, warm-up included
    warmup: Count = 5  # first results of each session left out of the figures (< frames)
    fps: Positive | None = None  # target frames per second per session (open loop: latency
    #                              from each frame's scheduled send time); None = at once
    policy: Policy = "all"  # the sessions' backlog policy: "all" or "latest"
    encoding: ColorEncoding = "jpeg"  # colour on the wire: jpeg, png, raw
    depth_encoding: DepthEncoding = "png"  # depth on the wire: png (16-bit), raw
    in_flight: Count | None = None  # frames sent but unanswered at most per session; 0 = no
    #   client limit (gRPC flow control and the server's queue only); None = the default:
    #   DEFAULT_IN_FLIGHT unpaced (a closed loop), 0 with fps (an open loop: the server
    #   gets the offered rate, its backlog policy decides what waits)
    points_per_frame: Uint32 = 0  # SessionConfig.points_per_frame; 0 = the server's default
    timeout: Positive = DEFAULT_TIMEOUT_S  # seconds a session waits at most for its next
    #                                       result (and each unary call); then DEADLINE_EXCEEDED
    data: str | None = None  # a ScanNet export, .sens file or TUM folder; None = synthetic
    seed: int = 0  # synthetic scan seed
    width: Count = 0  # frames resized to width x height (synthetic: rendered); 0 = native
    height: Count = 0
    progress: bool = True  # live progress bar on stderr

    def __post_init__(self) -> None:
        if self.in_flight is None:
            object.__setattr__(self, "in_flight", DEFAULT_IN_FLIGHT if self.fps is None else 0)
        check(self)
        if self.warmup >= self.frames:
            raise ValueError(f"warmup must be in 0..frames-1, got {self.warmup}")
        if self.fps is not None and self.timeout * self.fps <= 1:
            raise ValueError(f"timeout must be longer than a frame interval (1/fps = "
                             f"{1 / self.fps:g} s), got {self.timeout}")
        sized(self, "")


# ---------------------------------------------------------------- frames

def load_frames(config: LoadConfig) -> list[Frame]:
    """``config.frames`` frames numbered 0..M-1 (the source replayed if it is shorter)."""
    width, height = (config.width, config.height) if config.width else (320, 240)
    source = open_scan(config.data, config.seed, config.frames, width, height)
    if len(source) == 0:
        raise ValueError(f"{config.data or 'synthetic scan'} has no frames")
    base = [source[i] for i in range(min(len(source), config.frames))]
    if config.width:
        base = [resize_frame(f, config.width, config.height) for f in base]
    period = base[-1].timestamp - base[0].timestamp + 1.0 / 30.0
    frames = []
    for i in range(config.frames):
        f = base[i % len(base)]
        t = f.timestamp + (i // len(base)) * period
        frames.append(replace(f, index=i, timestamp=t))
    return frames
