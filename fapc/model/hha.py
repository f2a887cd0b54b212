"""HHA-style geometric input of the depth branch (Gupta et al., ECCV 2014).

Three channels per pixel instead of raw depth: disparity, height in the world frame and
the cosine between the surface normal and the world's up axis (+z, as in ScanNet and
the synthetic scans). They make "floor", "table top" and "wall" separable from the
first layer, which raw depth (in the camera frame) does not.
"""

from __future__ import annotations

import cv2
import numpy as np

from fapc.data.frame import Intrinsics

SMOOTH_PX = 5  # box filter on the back-projected points before differencing (noise)


def hha(depth: np.ndarray, intrinsics: Intrinsics, pose: np.ndarray | None) -> np.ndarray:
    """Disparity, height and normal-up cosine of every pixel.

    Args:
        depth: (H, W) float32 metres, 0 = none; ``intrinsics`` at (W, H).
        pose: (4, 4) camera-to-world, or None (camera frame: up = -y of the camera).
    Returns:
        (3, H, W) float32: 1/depth (1/m, 0 where none), world z (m, 0 where none),
        normal . up in [-1, 1] (0 where none).
    """
    h, w = depth.shape
    valid = (depth > 0).astype(np.float32)
    rows, cols = np.mgrid[0:h, 0:w].astype(np.float32)
    x = (cols - intrinsics.cx) / intrinsics.fx * depth
    y = (rows - intrinsics.cy) / intrinsics.fy * depth
    cam = np.stack([x, y, depth.astype(np.float32)], axis=-1)  # (H, W, 3)
    k = (SMOOTH_PX, SMOOTH_PX)
    weight = np.maximum(cv2.blur(valid, k), 1e-6)
    smooth = cv2.blur(cam * valid[..., None], k) / weight[..., None]  # (H, W, 3)
    du = np.gradient(smooth, axis=1)
    dv = np.gradient(smooth, axis=0)
    normal = np.cross(du, dv)  # (H, W, 3), camera frame
    normal /= np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-9)
    facing = np.sum(normal * smooth, axis=-1, keepdims=True) > 0
    normal = np.where(facing, -normal, normal)  # towards the camera
    if pose is None:
        up_cam, height = np.array([0.0, -1.0, 0.0], np.float32), -y
    else:
        rot = np.asarray(pose, np.float64)[:3, :3]
        up_cam = rot[2].astype(np.float32)  # world +z in camera coordinates
        height = cam @ up_cam + np.float32(pose[2, 3])
    cos_up = normal @ up_cam
    disparity = np.where(depth > 0, 1.0 / np.maximum(depth, 1e-3), 0.0)
    out = np.stack([disparity, height, cos_up]).astype(np.float32) * valid
    return out
