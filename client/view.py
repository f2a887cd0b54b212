"""A session as it grows, in Rerun: the labelled map, its confidence, the camera, the frames.

:class:`RerunView` logs what an observer of a session receives (``Client.watch``: the map
so far, then each frame's changes) or what a streaming client gets back (``fapc demo
--rerun``) to a Rerun recording: the point cloud coloured by class (the class names as
annotation context), the same cloud coloured by confidence in a second 3D view, the camera's
trajectory and frustum, the colour frame and the label image side by side, and FPS,
latency and missed updates as time series, on the timeline ``frame`` (the frame index) and
``time`` (the frames' timestamps). Entity paths:

======================  ===================================================
``world``               the client's world frame (annotation context: classes)
``world/map``           Points3D: every map point, ``class_ids`` = labels
``world/confidence``    Points3D: the same points, coloured by confidence
``world/trajectory``    LineStrips3D: the camera positions so far
``world/camera``        Transform3D + Pinhole (OpenCV camera axes)
``world/camera/image``  Image: the frame's colour image, when received
``world/camera/labels`` SegmentationImage: the frame's label image, when received
``stats/fps``           Scalars: frames answered per second (over the last 10)
``stats/latency_ms``    Scalars: the server's time for the frame
``stats/missed``        Scalars: updates this observer missed so far
======================  ===================================================

Rerun is an optional dependency (``pip install fapc[view]``); it is imported here only.
"""

from __future__ import annotations

import collections
import time
from typing import Any

import numpy as np

from fapc.data.frame import Intrinsics
from fapc.data.labels import CLASS_NAMES, IGNORE, PALETTE
from fapc.geometry.frames import opencv_pose

ENTITIES = ("world/map", "world/confidence", "world/trajectory", "world/camera",
            "world/camera/image", "world/camera/labels", "stats/fps", "stats/latency_ms",
            "stats/missed")
_LOW, _HIGH = np.array([214, 39, 40], np.float32), np.array([44, 160, 44], np.float32)


def rerun_module() -> Any:
    """``rerun``, or ImportError saying how to install it."""
    try:
        import rerun
    except ImportError:
        raise ImportError("Rerun is not installed: pip install 'fapc[view]' "
                          "(the rerun-sdk package)") from None
    return rerun


def confidence_colors(confidence: np.ndarray) -> np.ndarray:
    """(N, 3) uint8: red at confidence 0.5 or below, green at 1 (linear between)."""
    t = np.clip((np.asarray(confidence, np.float32) - 0.5) * 2.0, 0.0, 1.0)[:, None]
    return (_LOW + t * (_HIGH - _LOW)).astype(np.uint8)


class _Map:
    """The observer's copy of the map: rows by point id, grown as ids arrive."""

    def __init__(self) -> None:
        self.xyz = np.zeros((0, 3), np.float32)
        self.labels = np.zeros(0, np.uint8)
        self.confidence = np.zeros(0, np.float32)

    def set(self, ids: np.ndarray, xyz: np.ndarray, labels: np.ndarray,
            confidence: np.ndarray) -> None:
        """Rows ``ids`` (N,) take the values; rows never seen stay unlabelled."""
        if ids.size == 0:
            return
        n = int(ids.max()) + 1
        if n > len(self.labels):
            grow = n - len(self.labels)
            self.xyz = np.concatenate([self.xyz, np.zeros((grow, 3), np.float32)])
            self.labels = np.concatenate([self.labels, np.full(grow, IGNORE, np.uint8)])
            self.confidence = np.concatenate([self.confidence, np.zeros(grow, np.float32)])
        self.xyz[ids], self.labels[ids], self.confidence[ids] = xyz, labels, confidence


class RerunView:
    """Logs one session to a Rerun recording (``rerun.RecordingStream``).

    Args:
        recording: where to log (a file sink, a viewer, the web viewer).
        intrinsics: the session's camera (for the frustum).
        camera_axes: the poses' camera axes ("opencv" or "opengl"), as the session's.
        world_up: the session's world up, to orient the 3D views (None: +z).
        map_every: log the whole map every this many frames (the last frame's points
            always); 1 = every frame.
    """

    def __init__(self, recording: Any, intrinsics: Intrinsics, camera_axes: str = "opencv",
                 world_up: tuple[float, float, float] | None = None, map_every: int = 1):
        if map_every < 1:
            raise ValueError(f"map_every must be >= 1, got {map_every}")
        self.rr = rerun_module()
        self.rec, self.intrinsics, self.camera_axes = recording, intrinsics, camera_axes
        self.map_every, self.map = map_every, _Map()
        self.trajectory: list[np.ndarray] = []
        self.arrivals: collections.deque[float] = collections.deque(maxlen=10)
        self.frames = 0
        self._static(world_up)

    def _static(self, world_up) -> None:
        rr = self.rr
        classes = [rr.ClassDescription(info=rr.AnnotationInfo(
            id=i, label=name, color=tuple(int(c) for c in PALETTE[i])))
            for i, name in enumerate(CLASS_NAMES)]
        self.rec.log("world", rr.AnnotationContext(classes), static=True)
        up = np.asarray(world_up if world_up is not None else (0, 0, 1), np.float64)
        axis = int(np.argmax(np.abs(up)))
        name = f"RIGHT_HAND_{'XYZ'[axis]}_{'UP' if up[axis] >= 0 else 'DOWN'}"
        self.rec.log("world", getattr(rr.ViewCoordinates, name), static=True)
        k = self.intrinsics
        self.rec.log("world/camera", rr.Pinhole(
            focal_length=[k.fx, k.fy], principal_point=[k.cx, k.cy],
            resolution=[k.width, k.height], camera_xyz=rr.ViewCoordinates.RDF), static=True)
        self.rec.send_blueprint(self.blueprint())

    def blueprint(self) -> Any:
        """Two 3D views (labels, confidence) above the colour and label images and the
        time series."""
        import rerun.blueprint as rrb

        return rrb.Blueprint(rrb.Vertical(
            rrb.Horizontal(
                rrb.Spatial3DView(name="labels", origin="world",
                                  contents=["world/map", "world/trajectory", "world/camera/**"]),
                rrb.Spatial3DView(name="confidence", origin="world",
                                  contents=["world/confidence", "world/trajectory",
                                            "world/camera"])),
            rrb.Horizontal(
                rrb.Spatial2DView(name="colour", origin="world/camera",
                                  contents=["world/camera/image"]),
                rrb.Spatial2DView(name="label image", origin="world/camera",
                                  contents=["world/camera/labels"]),
                rrb.Vertical(  # ~200 ms against ~10 FPS: one axis would flatten the FPS
                    rrb.TimeSeriesView(name="server ms", contents=["stats/latency_ms"]),
                    rrb.TimeSeriesView(name="FPS, missed",
                                       contents=["stats/fps", "stats/missed"]))),
            row_shares=[3, 2]), collapse_panels=True)

    # ---- what arrives --------------------------------------------------------------------
    def log_map(self, map_data: Any) -> None:
        """The map so far (``MapData``): every point, before the first frame's changes."""
        self.map.set(map_data.point_ids, map_data.xyz, map_data.labels, map_data.confidence)
        self._log_cloud()

    def log_frame(self, result: Any, pose: np.ndarray | None, color: np.ndarray | None = None,
                  missed: int = 0) -> None:
        """One frame's changes: ``result`` (``FrameResult``), its camera-to-world ``pose``
        (4, 4) in the session's camera axes, its colour image (H, W, 3) uint8 RGB or None,
        and the updates missed so far."""
        rr = self.rr
        self.rec.set_time("frame", sequence=int(result.frame_index))
        self.rec.set_time("time", duration=float(result.timestamp))
        self.arrivals.append(time.monotonic())
        self.frames += 1
        self.map.set(result.point_ids, result.xyz, result.labels, result.confidence)
        if self.frames % self.map_every == 0:
            self._log_cloud()
        if pose is not None:
            cv = opencv_pose(pose, self.camera_axes)
            self.rec.log("world/camera", rr.Transform3D(translation=cv[:3, 3],
                                                        mat3x3=cv[:3, :3]))
            self.trajectory.append(cv[:3, 3].astype(np.float32))
            self.rec.log("world/trajectory", rr.LineStrips3D([np.stack(self.trajectory)]))
        if color is not None:
            self.rec.log("world/camera/image", rr.Image(color))
        if result.label_image is not None:
            self.rec.log("world/camera/labels", rr.SegmentationImage(result.label_image))
        self._log_stats(result, missed)

    def _log_cloud(self) -> None:
        rr, m = self.rr, self.map
        seen = m.labels != IGNORE
        self.rec.log("world/map", rr.Points3D(m.xyz[seen], class_ids=m.labels[seen],
                                              radii=0.01))
        self.rec.log("world/confidence", rr.Points3D(
            m.xyz[seen], colors=confidence_colors(m.confidence[seen]), radii=0.01))

    def _log_stats(self, result: Any, missed: int) -> None:
        rr = self.rr
        if len(self.arrivals) >= 2:
            span = self.arrivals[-1] - self.arrivals[0]
            if span > 0:
                self.rec.log("stats/fps", rr.Scalars((len(self.arrivals) - 1) / span))
        server = result.timings_ms.get("server_total")
        if server is not None:
            self.rec.log("stats/latency_ms", rr.Scalars(float(server)))
        self.rec.log("stats/missed", rr.Scalars(float(missed)))
