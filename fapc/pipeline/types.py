"""Settings, results and errors of the online segmenter."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Literal, NamedTuple

import numpy as np

from fapc.config import Positive, PositiveInt, check, choices, load
from fapc.data.frame import Intrinsics
from fapc.geometry.frames import CameraAxes, unit_up

Neighbourhood = Literal["octree", "euclidean"]
FeatureDtype = Literal["float16", "float32"]
Device = Literal["auto", "cpu", "cuda"]
Render = Literal["surface", "splat"]  # label images: see fapc.pipeline.render
PixelSampling = Literal["bilinear", "depth"]  # 2D features at the sampled pixels
NEIGHBOURHOODS, FEATURE_DTYPES, DEVICES = choices(Neighbourhood), choices(FeatureDtype), \
    choices(Device)
RENDERS, PIXEL_SAMPLINGS = choices(Render), choices(PixelSampling)
TIMING_KEYS = (
    "decode", "world", "encoder2d", "sampling", "tree_update", "neighbours", "point_conv",
    "memory_update", "total",
)


class FrameError(ValueError):
    """A frame the segmenter cannot use; the map is left exactly as it was."""


@dataclass(frozen=True)
class SegmenterConfig:
    """One scan's online segmentation settings (the network's own are in ModelConfig)."""

    points_per_frame: PositiveInt = 4096  # valid-depth pixels sampled per frame (paper: 4096)
    min_depth: float = 0.1  # metres; readings at or below are ignored (0 <= min_depth)
    max_depth: float = 10.0  # metres; readings at or above are ignored (min_depth < max_depth)
    neighbourhood: Neighbourhood = "octree"  # "octree" (n-ring octants, paper) or "euclidean"
    fusion_2d3d: bool = True  # False: a point's 2D feature is only its latest observation
    fusion_f2f: bool = True  # False: no max with the stored lowest-uncertainty feature
    feature_dtype: FeatureDtype = "float16"  # storage of per-point features in the map
    device: Device = "auto"  # "auto" (CUDA when available), "cpu" or "cuda"
    seed: int = 0  # pixel sampling is a function of (seed, frame count)
    max_points: PositiveInt | None = None  # map point budget; new points beyond are dropped
    intrinsics: Intrinsics | None = None  # None: taken from the first frame, then enforced
    # global-local tree parameters (the paper's public code's values; docs/gltree.md)
    interval_half_size: Positive = 0.035  # metres
    fuse_threshold: Positive = 0.04  # metres, L1
    octant_threshold: Positive = 0.15  # metres
    # a sampled pixel's 2D feature: "depth" (bilinear weighted by depth agreement, so
    # pixels beside a depth edge keep their side's features) or "bilinear"
    pixel_sampling: PixelSampling = "depth"
    # label image: "surface" (with the frame's depth, each pixel lifted to 3D takes the
    # vote of its nearest map points) or "splat" (z-buffer and fill in the image; cheaper)
    render: Render = "surface"
    render_neighbours: PositiveInt = 8  # "surface": map points voting for a pixel
    render_radius_m: Positive = 0.08  # "surface": farthest voting point from the pixel's 3D point
    # label image ("splat"): a map point covers this many metres when splatted
    splat_size_m: Positive = 0.04
    # label image: a projected point further than this from the frame's depth is occluded
    occlusion_tolerance_m: Positive = 0.1
    # the client's pose conventions (fapc.geometry.frames, docs/frames.md): camera axes of
    # the camera-to-world poses, "opencv" (x right, y down, z forward) or "opengl" (x right,
    # y up, looking down -z: ARKit, ARCore, WebXR)
    camera_axes: CameraAxes = "opencv"
    # world up, a vector in world coordinates (normalised here): (0, 0, 1) for ScanNet,
    # TUM, ROS; (0, 1, 0) for ARKit, ARCore, WebXR; None: estimated from the frames
    world_up: tuple[float, float, float] | None = None
    # the floor's height along world_up, metres from the world origin; None: estimated
    floor_height: float | None = None
    # metres a camera is taken to be above the floor until a floor has been seen
    camera_height_prior: Positive = 1.5

    def __post_init__(self) -> None:
        if self.world_up is not None:  # normalised: frozen, so set through object
            object.__setattr__(self, "world_up", tuple(float(v) for v in unit_up(self.world_up)))
        check(self)
        if not 0 <= self.min_depth < self.max_depth:
            raise ValueError(f"min_depth and max_depth: need 0 <= min_depth < max_depth, "
                             f"got {self.min_depth:g} and {self.max_depth:g}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SegmenterConfig:
        """Inverse of :meth:`to_dict` (a snapshot's or a weights file's record)."""
        return load(cls, data, "segmenter.")


class FrameOutput(NamedTuple):
    """What one frame did to the map."""

    frame_index: int  # the frame's own index (Frame.index)
    point_ids: np.ndarray  # (N,) int64 map ids touched by the frame, ascending
    xyz: np.ndarray  # (N, 3) float32 metres, the client's world frame (map point positions)
    labels: np.ndarray  # (N,) uint8 class index 0..19
    confidence: np.ndarray  # (N,) float32 in [0, 1], softmax probability of the label,
    #   as the map stores it (MapPoints.confidence holds the same values)
    uncertainty: np.ndarray  # (N,) float32 the model's uncertainty (ModelConfig.uncertainty)
    timings_ms: dict[str, float]  # TIMING_KEYS -> ms, and "label_image" when one was made
    map_points: int  # map size after the frame
    label_image: np.ndarray | None  # (H, W) uint8 class per pixel (255 = none) or None
    # (N, classes) float32 the classifier's logits of the touched points, before any
    # temperature: only when step(..., logits=True) asked (calibration fits on them)
    logits: np.ndarray | None = None


class MapPoints(NamedTuple):
    """Every point of the map."""

    xyz: np.ndarray  # (N, 3) float32 metres, the client's world frame
    color: np.ndarray  # (N, 3) uint8 RGB of the latest observation
    labels: np.ndarray  # (N,) uint8 class index (255 = never classified)
    confidence: np.ndarray  # (N,) float32 of the latest FrameOutput.confidence
    observations: np.ndarray  # (N,) int32 times the point was fused from a frame pixel
    frames_observed: np.ndarray  # (N,) int32 frames that fused into the point, once each


def empty_points() -> MapPoints:
    return MapPoints(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8),
                     np.zeros(0, np.uint8), np.zeros(0, np.float32), np.zeros(0, np.int32),
                     np.zeros(0, np.int32))
