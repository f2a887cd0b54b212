"""HHA-style geometric input of the depth branch (Gupta et al., ECCV 2014).

Three channels per pixel instead of raw depth: disparity, height above the floor and the
cosine between the surface normal and the world's up axis. They make "floor", "table top"
and "wall" separable from the first layer, which raw depth (in the camera frame) does not.
The pose is in the scan's internal frame (``fapc.geometry.frames``): world +z is up, and
``floor`` is the floor's z there (given by the client or estimated online,
``fapc.pipeline.world``).
"""

from __future__ import annotations

import numpy as np

from fapc.data.frame import Intrinsics
from fapc.geometry.normals import camera_surface


def hha(depth: np.ndarray, intrinsics: Intrinsics, pose: np.ndarray | None,
        floor: float = 0.0) -> np.ndarray:
    """Disparity, height and normal-up cosine of every pixel.

    Args:
        depth: (H, W) float32 metres, 0 = none; ``intrinsics`` at (W, H).
        pose: (4, 4) camera-to-world with world +z up, or None (camera frame: up = -y of
            the camera, heights from the camera).
        floor: world z of the floor, metres; heights are measured from it.
    Returns:
        (3, H, W) float32: 1/depth (1/m, 0 where none), height above the floor (m, 0
        where none), normal . up in [-1, 1] (0 where none).
    """
    cam, normal, valid = camera_surface(depth, intrinsics)
    if pose is None:
        up_cam, height = np.array([0.0, -1.0, 0.0], np.float32), -cam[..., 1]
    else:
        rot = np.asarray(pose, np.float64)[:3, :3]
        up_cam = rot[2].astype(np.float32)  # world +z in camera coordinates
        height = cam @ up_cam + np.float32(pose[2, 3] - floor)
    cos_up = normal @ up_cam
    disparity = np.where(depth > 0, 1.0 / np.maximum(depth, 1e-3), 0.0)
    out = np.stack([disparity, height, cos_up]).astype(np.float32) * valid
    return out
