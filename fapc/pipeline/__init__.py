"""One scan's online state and its per-frame step (the contract in docs/model.md).

    from fapc.pipeline import OnlineSegmenter, SegmenterConfig
    seg = OnlineSegmenter(SegmenterConfig(points_per_frame=4096), model=model)
    out = seg.step(frame, label_image=True)

The settings and records (:mod:`fapc.pipeline.types`) import without torch, so reading a
config does not load it; the segmenter and the label renderer are imported on first use.
"""

from __future__ import annotations

from typing import Any

from fapc.pipeline.types import (
    TIMING_KEYS,
    FrameError,
    FrameOutput,
    MapPoints,
    SegmenterConfig,
)

__all__ = [
    "TIMING_KEYS",
    "FrameError",
    "FrameOutput",
    "MapPoints",
    "OnlineSegmenter",
    "SegmenterConfig",
    "TrainStep",
    "render_labels",
    "zbuffer",
]


def __getattr__(name: str) -> Any:
    if name in ("OnlineSegmenter", "TrainStep"):
        from fapc.pipeline import segmenter

        return getattr(segmenter, name)
    if name in ("render_labels", "zbuffer"):
        from fapc.pipeline import render

        return getattr(render, name)
    raise AttributeError(f"module 'fapc.pipeline' has no attribute {name!r}")
