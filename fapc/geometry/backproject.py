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


def rotate(points: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """(P, 3) float64 ``points @ rot.T``, one column at a time.

    A (P, 3) x (3, 3) product is too small to be worth BLAS: numpy's BLAS runs it on
    its own thread pool, whose threads spin against torch's (and other processes') on a
    busy CPU. Measured in a process that had run the segmenter, with two evaluations on
    the other cores: 18 ms per 320x240 back-projection against 1.3 ms this way.

    Args:
        points: (P, 3) float32/float64.
        rot: (3, 3) rotation (any matrix).
    """
    p = np.asarray(points, dtype=np.float64)
    r = np.asarray(rot, dtype=np.float64)
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    return np.stack([r[i, 0] * x + r[i, 1] * y + r[i, 2] * z for i in range(3)], axis=1)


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
        cam = rotate(cam, pose[:3, :3]) + pose[:3, 3]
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
    cam = rotate(np.asarray(points, dtype=np.float64) - t, rot.T)  # (P, 3) camera frame
    z = cam[:, 2]
    safe = np.where(z > 1e-6, z, 1.0)
    u = np.rint(cam[:, 0] / safe * intrinsics.fx + intrinsics.cx).astype(np.int64)
    v = np.rint(cam[:, 1] / safe * intrinsics.fy + intrinsics.cy).astype(np.int64)
    visible = (z > 1e-6) & (u >= 0) & (u < intrinsics.width) & (v >= 0) & (v < intrinsics.height)
    return Projection(v, u, z.astype(np.float32), visible)
