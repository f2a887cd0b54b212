"""Planes of a point map, for scoring labels from geometry alone (``fapc evaluate
--geometry``): the floor and a desk as horizontal planes, walls as large vertical ones.

Kept simple on purpose:

- **normals**: the smallest principal axis of each point's ``k`` nearest neighbours;
- **horizontal planes**: points whose normal is within ``max_tilt_deg`` of ``up``, as a
  histogram of their heights (``xyz . up``, ``bin_m`` bins, a 3-bin moving sum); every
  local maximum holding at least ``min_points`` is a plane at the mean height of the
  points in its 3 bins, its inliers every point within ``tol_m`` of it, whatever its normal (a floor
  seen far away and sparsely has noisy normals);
- **vertical planes**: RANSAC over the points whose normal is within ``max_tilt_deg`` of
  horizontal, on planes that contain ``up`` (two points fix one), taking the largest and
  repeating on what is left (each refitted by least squares to its inliers, which are
  then taken again); a plane is kept when its inliers span ``min_width_m``
  horizontally and ``min_height_m`` vertically (a wall, not a monitor or a cupboard door).

``up`` is an argument everywhere (unit, world frame): +z for ScanNet, the synthetic scans
and the TUM mocap frame, or whatever a segmenter estimates.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Plane(NamedTuple):
    """A plane n . x = offset and the map points on it."""

    normal: np.ndarray  # (3,) float64 unit, world frame
    offset: float  # metres
    inliers: np.ndarray  # (N,) bool over the map's points
    width_m: float  # extent of the inliers across ``up`` (5th..95th percentile), metres
    height_m: float  # extent along ``up``, metres


def _unit(up: np.ndarray) -> np.ndarray:
    up = np.asarray(up, np.float64).reshape(3)
    norm = np.linalg.norm(up)
    if not np.isfinite(norm) or norm == 0:
        raise ValueError(f"up must be a finite non-zero 3-vector, got {up}")
    return up / norm


def point_normals(xyz: np.ndarray, k: int = 12) -> np.ndarray:
    """Unit normals of the points by PCA of their ``k`` nearest neighbours (sign free).

    Args:
        xyz: (N, 3) float, metres.
    Returns:
        (N, 3) float64; rows of zeros where N < 3.
    """
    from scipy.spatial import cKDTree

    xyz = np.asarray(xyz, np.float64)
    if len(xyz) < 3:
        return np.zeros((len(xyz), 3))
    k = min(k, len(xyz))
    _, idx = cKDTree(xyz).query(xyz, k)
    nbr = xyz[idx] - xyz[idx].mean(axis=1, keepdims=True)  # (N, k, 3)
    cov = np.einsum("nki,nkj->nij", nbr, nbr)
    _, vecs = np.linalg.eigh(cov)  # ascending eigenvalues
    return vecs[:, :, 0]


def _extent(xyz: np.ndarray, up: np.ndarray, normal: np.ndarray) -> tuple[float, float]:
    if len(xyz) < 2:
        return 0.0, 0.0
    side = np.cross(up, normal)
    if np.linalg.norm(side) < 1e-6:  # a horizontal plane: any horizontal axis, the larger
        a = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
        a /= np.linalg.norm(a)
        b = np.cross(up, a)
        spans = [np.subtract(*np.percentile(xyz @ v, [95, 5])) for v in (a, b)]
        return float(max(spans)), 0.0
    side /= np.linalg.norm(side)
    w = np.subtract(*np.percentile(xyz @ side, [95, 5]))
    h = np.subtract(*np.percentile(xyz @ up, [95, 5]))
    return float(w), float(h)


def horizontal_planes(xyz: np.ndarray, normals: np.ndarray, up, bin_m: float = 0.02,
                      tol_m: float = 0.03, max_tilt_deg: float = 20.0,
                      min_points: int = 10) -> list[Plane]:
    """Horizontal planes, lowest first (the module docstring says how they are found).

    Args:
        xyz: (N, 3) float, world frame, metres; normals: (N, 3) from :func:`point_normals`.
        up: (3,) the world's up direction.
    """
    up = _unit(up)
    xyz = np.asarray(xyz, np.float64)
    flat = np.abs(normals @ up) >= np.cos(np.deg2rad(max_tilt_deg))
    height = xyz @ up
    if flat.sum() < min_points:
        return []
    lo = height[flat].min() - 2 * bin_m
    bins = np.floor((height[flat] - lo) / bin_m).astype(np.int64)
    hist = np.bincount(bins, minlength=bins.max() + 3).astype(np.float64)
    smooth = np.convolve(hist, np.ones(3), mode="same")
    planes = []
    for b in range(1, len(smooth) - 1):
        if smooth[b] < min_points or smooth[b] < smooth[b - 1] or smooth[b] <= smooth[b + 1]:
            continue
        window = (bins >= b - 1) & (bins <= b + 1)  # the points the smoothed bin counts
        level = float(height[flat][window].mean())
        inliers = np.abs(height - level) <= tol_m
        width, _ = _extent(xyz[inliers], up, up)
        planes.append(Plane(up.copy(), level, inliers, width, 0.0))
    return planes


def vertical_planes(xyz: np.ndarray, normals: np.ndarray, up, tol_m: float = 0.03,
                    max_tilt_deg: float = 20.0, min_points: int = 50,
                    min_width_m: float = 1.0, min_height_m: float = 0.5,
                    iterations: int = 400, max_planes: int = 6, seed: int = 0) -> list[Plane]:
    """Large vertical planes, largest first (RANSAC; the module docstring says how).

    Args:
        xyz: (N, 3) float, world frame, metres; normals: (N, 3) from :func:`point_normals`.
        up: (3,) the world's up direction.
    """
    up = _unit(up)
    xyz = np.asarray(xyz, np.float64)
    rng = np.random.default_rng(seed)
    upright = np.abs(normals @ up) <= np.sin(np.deg2rad(max_tilt_deg))
    left = upright.copy()
    planes: list[Plane] = []
    for _ in range(max_planes * 3):
        pool = np.flatnonzero(left)
        if len(pool) < max(min_points, 2) or len(planes) >= max_planes:
            break
        best, best_n, best_d = None, None, 0.0
        for _ in range(iterations):
            a, b = xyz[rng.choice(pool, 2, replace=False)]
            n = np.cross(b - a, up)
            if np.linalg.norm(n) < 1e-3:
                continue
            n /= np.linalg.norm(n)
            d = float(n @ a)
            on = left & (np.abs(xyz @ n - d) <= tol_m) & (np.abs(normals @ n) >=
                                                          np.cos(np.deg2rad(max_tilt_deg)))
            if best is None or on.sum() > best.sum():
                best, best_n, best_d = on, n, d
        if best is None or best.sum() < min_points:
            break
        best_n, best_d = _refit_upright(xyz[best], up)
        best = left & (np.abs(xyz @ best_n - best_d) <= tol_m) & (
            np.abs(normals @ best_n) >= np.cos(np.deg2rad(max_tilt_deg)))
        left &= ~best
        width, height = _extent(xyz[best], up, best_n)
        if width >= min_width_m and height >= min_height_m:
            planes.append(Plane(best_n, best_d, best, width, height))
    return sorted(planes, key=lambda p: -int(p.inliers.sum()))


def _refit_upright(xyz: np.ndarray, up: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares plane containing ``up`` through (M, 3) points: its unit normal (the
    horizontal direction of least spread) and offset."""
    flat = xyz - np.outer(xyz @ up, up)  # the points seen from above
    centre = flat.mean(axis=0)
    _, vecs = np.linalg.eigh(np.cov((flat - centre).T))
    horizontal = [v for v in vecs.T if abs(v @ up) < 0.5]  # the two axes across up
    n = min(horizontal, key=lambda v: np.var((flat - centre) @ v))
    n = n - (n @ up) * up
    n /= np.linalg.norm(n)
    return n, float(n @ xyz.mean(axis=0))


class Floor(NamedTuple):
    """The floor and the desk of a map, as :func:`floor_and_desk` finds them."""

    floor: Plane | None
    desk: Plane | None


def floor_and_desk(planes: list[Plane], camera_height: float,
                   desk_above_m: float = 0.3) -> Floor:
    """The floor: the lowest horizontal plane below the camera (the planes of
    :func:`horizontal_planes` hold ``min_points`` each). The desk: of the horizontal
    planes at least ``desk_above_m`` above the floor and below the camera, the one with
    the most points. A map whose floor is hardly seen (a camera looking down at a desk)
    then still tells its floor from its desk; with one plane only, it is the floor.

    Args:
        camera_height: metres along ``up``, e.g. the mean height of the camera centres.
    """
    below = sorted((p for p in planes if p.offset < camera_height), key=lambda p: p.offset)
    if not below:
        return Floor(None, None)
    floor = below[0]
    desks = [p for p in below[1:] if p.offset >= floor.offset + desk_above_m]
    desk = max(desks, key=lambda p: int(p.inliers.sum())) if desks else None
    return Floor(floor, desk)


__all__ = ["Floor", "Plane", "floor_and_desk", "horizontal_planes", "point_normals",
           "vertical_planes"]
