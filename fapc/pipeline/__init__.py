"""One scan's online state and its per-frame step (the contract in docs/model.md).

    from fapc.pipeline import OnlineSegmenter, SegmenterConfig
    seg = OnlineSegmenter(SegmenterConfig(points_per_frame=4096), model=model)
    out = seg.step(frame, label_image=True)
"""

from fapc.pipeline.render import render_labels, zbuffer
from fapc.pipeline.segmenter import OnlineSegmenter, TrainStep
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
