"""Dense label images from the map: z-buffered projection of point labels.

Each map point is projected into the camera; per pixel the nearest point wins (the
z-buffer). Points are sparse compared with pixels, so every empty pixel then takes the
label of the nearest filled pixel when it lies inside that point's footprint
(``splat_size_m`` seen at its depth). With the frame's depth image, points that are
far from the observed surface (occluded) are dropped first and only pixels with a
depth reading are filled.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from fapc.data.frame import Intrinsics
from fapc.data.labels import IGNORE
from fapc.geometry import project


def zbuffer(
    rows: np.ndarray, cols: np.ndarray, z: np.ndarray, values: np.ndarray, height: int,
    width: int,
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-point-wins rasterisation.

    Args:
        rows, cols: (P,) int64 pixel of each point (inside the image).
        z: (P,) float32 depth of each point, metres.
        values: (P,) uint8 value written for each point.
    Returns:
        image (H, W) uint8 (IGNORE where empty) and zmap (H, W) float32 (inf where empty).
    """
    image = np.full(height * width, IGNORE, np.uint8)
    zmap = np.full(height * width, np.inf, np.float32)
    if rows.size:
        flat = rows * width + cols
        order = np.lexsort((z, flat))  # by pixel, then nearest first
        first = np.ones(order.size, bool)
        first[1:] = flat[order][1:] != flat[order][:-1]
        winners = order[first]
        image[flat[winners]] = values[winners]
        zmap[flat[winners]] = z[winners]
    return image.reshape(height, width), zmap.reshape(height, width)


def render_labels(
    xyz: np.ndarray,
    labels: np.ndarray,
    intrinsics: Intrinsics,
    pose: np.ndarray,
    depth: np.ndarray | None = None,
    splat_size_m: float = 0.04,
    occlusion_tolerance_m: float = 0.1,
) -> np.ndarray:
    """Project labelled map points into a camera.

    Args:
        xyz: (N, 3) float32 world metres.
        labels: (N,) uint8 class indices (IGNORE points are skipped).
        pose: (4, 4) camera-to-world.
        depth: (H, W) float32 metres of the frame, or None.
    Returns:
        (H, W) uint8 class per pixel, IGNORE (255) where nothing projects.
    """
    h, w = intrinsics.height, intrinsics.width
    keep = labels != IGNORE
    proj = project(xyz[keep], intrinsics, pose)
    vis = proj.visible
    rows, cols, z, lab = proj.rows[vis], proj.cols[vis], proj.depth[vis], labels[keep][vis]
    if depth is not None:
        d = depth[rows, cols]
        near = (d > 0) & (np.abs(z - d) < occlusion_tolerance_m)
        rows, cols, z, lab = rows[near], cols[near], z[near], lab[near]
    image, zmap = zbuffer(rows, cols, z, lab, h, w)
    empty = image == IGNORE
    if not empty.any() or empty.all():
        return image
    dist, (nr, nc) = ndimage.distance_transform_edt(empty, return_indices=True)
    footprint = intrinsics.fx * splat_size_m / zmap[nr, nc]  # pixels, of the nearest point
    fill = empty & (dist <= np.maximum(footprint, 1.0))
    if depth is not None:
        fill &= depth > 0
    image[fill] = image[nr[fill], nc[fill]]
    return image
