"""Surface normals of a depth image, in the camera frame."""

from __future__ import annotations

from typing import NamedTuple

import cv2
import numpy as np

from fapc.data.frame import Intrinsics

SMOOTH_PX = 5  # box filter on the back-projected points before differencing (noise)


class CameraSurface(NamedTuple):
    """A depth image lifted to 3D, with a normal per pixel (camera frame, OpenCV axes)."""

    points: np.ndarray  # (H, W, 3) float32 metres, unsmoothed (0 where no reading)
    normals: np.ndarray  # (H, W, 3) float32 unit, towards the camera (arbitrary where none)
    valid: np.ndarray  # (H, W) float32 1 where the pixel has a reading, else 0


def camera_surface(depth: np.ndarray, intrinsics: Intrinsics,
                   smooth_px: int = SMOOTH_PX) -> CameraSurface:
    """Back-project every pixel and estimate its normal from the smoothed neighbours.

    Args:
        depth: (H, W) float32 metres, 0 = none; ``intrinsics`` at (W, H).
        smooth_px: box filter size over the back-projected points before differencing.
    """
    h, w = depth.shape
    valid = (depth > 0).astype(np.float32)
    rows, cols = np.mgrid[0:h, 0:w].astype(np.float32)
    x = (cols - intrinsics.cx) / intrinsics.fx * depth
    y = (rows - intrinsics.cy) / intrinsics.fy * depth
    cam = np.stack([x, y, depth.astype(np.float32)], axis=-1)  # (H, W, 3)
    k = (smooth_px, smooth_px)
    weight = np.maximum(cv2.blur(valid, k), 1e-6)
    smooth = cv2.blur(cam * valid[..., None], k) / weight[..., None]  # (H, W, 3)
    du = np.gradient(smooth, axis=1)
    dv = np.gradient(smooth, axis=0)
    normal = np.cross(du, dv)  # (H, W, 3), camera frame
    normal /= np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-9)
    facing = np.sum(normal * smooth, axis=-1, keepdims=True) > 0
    normal = np.where(facing, -normal, normal)  # towards the camera
    return CameraSurface(cam, normal, valid)
