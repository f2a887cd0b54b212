"""Pixels with depth to 3D points, and 3D points to pixels."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from fapc.data.frame import Intrinsics


class PixelPoints(NamedTuple):
    """Back-projected pixels."""

    rows: np.ndarray  # (P,) int64 pixel row of each point
    cols: np.ndarray  # (P,) int64 pixel column of each point
    points: np.ndarray  # (P, 3) float32, world frame (camera frame without a pose), metres


def valid_pixels(depth: np.ndarray, min_depth: float = 0.1, max_depth: float = 10.0) -> np.ndarray:
    """Flat indices of pixels with a usable depth reading.

    Args:
        depth: (H, W) float32 metres, 0 = no reading.
    Returns:
        (V,) int64 flat pixel indices (row * W + col), ascending.
    """
    d = depth.reshape(-1)
    return np.flatnonzero((d > min_depth) & (d < max_depth))


def backproject(
    depth: np.ndarray,
    intrinsics: Intrinsics,
    pose: np.ndarray | None = None,
    flat_index: np.ndarray | None = None,
) -> PixelPoints:
    """Lift pixels to 3D.

    Args:
        depth: (H, W) float32 metres along the optical axis.
        intrinsics: the camera of ``depth``.
        pose: (4, 4) camera-to-world; ``None`` keeps camera coordinates.
        flat_index: (P,) int64 flat pixel indices to lift; ``None`` lifts every
            pixel with depth > 0.
    Returns:
        :class:`PixelPoints` with P points.
    """
    w = depth.shape[1]
    if flat_index is None:
        flat_index = np.flatnonzero(depth.reshape(-1) > 0)
    flat_index = np.asarray(flat_index, dtype=np.int64)
    rows, cols = np.divmod(flat_index, w)
    z = depth.reshape(-1)[flat_index].astype(np.float64)
    x = (cols - intrinsics.cx) / intrinsics.fx * z
    y = (rows - intrinsics.cy) / intrinsics.fy * z
    cam = np.stack([x, y, z], axis=1)  # (P, 3)
    if pose is not None:
        pose = np.asarray(pose, dtype=np.float64)
        cam = cam @ pose[:3, :3].T + pose[:3, 3]
    return PixelPoints(rows, cols, cam.astype(np.float32))


class Projection(NamedTuple):
    """World points seen from a camera."""

    rows: np.ndarray  # (P,) int64 pixel row (valid where ``visible``)
    cols: np.ndarray  # (P,) int64 pixel column
    depth: np.ndarray  # (P,) float32 metres along the optical axis
    visible: np.ndarray  # (P,) bool: in front of the camera and inside the image


def project(points: np.ndarray, intrinsics: Intrinsics, pose: np.ndarray) -> Projection:
    """Project world points into a camera.

    Args:
        points: (P, 3) float32/float64, world frame, metres.
        pose: (4, 4) camera-to-world.
    """
    pose = np.asarray(pose, dtype=np.float64)
    rot, t = pose[:3, :3], pose[:3, 3]
    cam = (np.asarray(points, dtype=np.float64) - t) @ rot  # (P, 3) camera frame
    z = cam[:, 2]
    safe = np.where(z > 1e-6, z, 1.0)
    u = np.rint(cam[:, 0] / safe * intrinsics.fx + intrinsics.cx).astype(np.int64)
    v = np.rint(cam[:, 1] / safe * intrinsics.fy + intrinsics.cy).astype(np.int64)
    visible = (z > 1e-6) & (u >= 0) & (u < intrinsics.width) & (v >= 0) & (v < intrinsics.height)
    return Projection(v, u, z.astype(np.float32), visible)
