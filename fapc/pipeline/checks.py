"""Frame checks made before anything in the map changes."""

from __future__ import annotations

import math

from fapc.data.frame import Frame, Intrinsics
from fapc.geometry import valid_pixels
from fapc.pipeline.types import FrameError, SegmenterConfig

INTRINSICS_RTOL = 1e-3  # a frame's fx, fy, cx, cy may differ this much from the session's


def check_frame(frame: Frame, session: Intrinsics | None, config: SegmenterConfig) -> None:
    """Raise :class:`FrameError` naming the problem when the frame cannot be fused.

    Checks: a Frame; shapes and dtypes (``Frame.validate``); a finite rigid pose;
    the resolution and camera of the session (once it has one); some valid depth.
    """
    if not isinstance(frame, Frame):
        raise FrameError(f"frame must be a fapc.data.Frame, got {type(frame).__name__}")
    try:
        frame.validate()
    except ValueError as exc:
        raise FrameError(f"frame {frame.index}: {exc}") from None
    if not -(2**31) <= int(frame.index) < 2**31:
        raise FrameError(f"frame index {frame.index} does not fit int32")
    if not frame.has_valid_pose:
        raise FrameError(f"frame {frame.index}: pose is missing or invalid (no camera pose)")
    if session is not None:
        _check_intrinsics(frame, session)
    if valid_pixels(frame.depth, config.min_depth, config.max_depth).size == 0:
        raise FrameError(
            f"frame {frame.index}: depth has no valid reading in "
            f"({config.min_depth}, {config.max_depth}) m"
        )


def _check_intrinsics(frame: Frame, session: Intrinsics) -> None:
    if (frame.width, frame.height) != (session.width, session.height):
        raise FrameError(
            f"frame {frame.index}: resolution {frame.width}x{frame.height} does not match "
            f"the session's intrinsics {session.width}x{session.height}"
        )
    for name in ("fx", "fy", "cx", "cy"):
        got, want = getattr(frame.intrinsics, name), getattr(session, name)
        if not math.isclose(got, want, rel_tol=INTRINSICS_RTOL, abs_tol=1e-3):
            raise FrameError(
                f"frame {frame.index}: intrinsics.{name} = {got} differs from the session's "
                f"{want}"
            )

