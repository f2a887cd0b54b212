"""Scoring pieces of ``fapc evaluate``: frames against label images, map points against
ground truth, and per-point observation counts.

Pure numpy on the data records (:class:`~fapc.data.Frame`, map ids and xyz); the
measuring loop lives in :mod:`fapc.eval.evaluate`, the metric definitions in :mod:`fapc.metrics`.
"""

from __future__ import annotations

from typing import NamedTuple

import cv2
import numpy as np

from fapc.data.frame import Frame
from fapc.data.labels import IGNORE, nyu40_to_class
from fapc.geometry.backproject import project
from fapc.metrics import Confusion, FusionCohort, confusion_matrix, fusion_cohort


def frame_confusion(frame: Frame, predicted: np.ndarray) -> Confusion:
    """Score a predicted class image against a frame's ground-truth label image.

    Args:
        frame: with ``label`` (H, W) uint16 NYU40 ids.
        predicted: (H, W) uint8 class indices, IGNORE (255) where nothing was predicted.
    """
    return confusion_matrix(_truth_classes(frame, predicted), predicted)


def _truth_classes(frame: Frame, predicted: np.ndarray) -> np.ndarray:
    """(H, W) uint8 ground-truth classes of ``frame``, once ``predicted`` fits it."""
    if frame.label is None:
        raise ValueError(f"frame {frame.index} has no label image to score against")
    if predicted.shape != frame.label.shape:
        raise ValueError(
            f"predicted label image is {predicted.shape}, frame {frame.index} is "
            f"{frame.label.shape}"
        )
    return nyu40_to_class(frame.label)


def boundary_mask(classes: np.ndarray, width_px: int) -> np.ndarray:
    """The band along ground-truth class boundaries (a trimap).

    Args:
        classes: (H, W) uint8 class indices, IGNORE = no ground truth.
        width_px: a pixel is in the band when another class lies within this many
            pixels (Chebyshev distance). Pixels without ground truth are never in it,
            and an edge between a class and IGNORE is not a boundary.
    Returns:
        (H, W) bool.
    """
    if width_px < 1:
        raise ValueError(f"width_px must be >= 1, got {width_px}")
    valid = classes != IGNORE
    code = np.where(valid, classes.astype(np.int16) + 1, 0).astype(np.uint8)  # 0 = none
    kernel = np.ones((2 * width_px + 1, 2 * width_px + 1), np.uint8)
    highest = cv2.dilate(code, kernel)  # the largest class code nearby (0 never wins)
    lowest = cv2.erode(np.where(valid, code, 255).astype(np.uint8), kernel)  # the smallest
    return valid & ((highest > code) | (lowest < code))


def boundary_confusion(frame: Frame, predicted: np.ndarray, width_px: int) -> Confusion:
    """:func:`frame_confusion` over the pixels of :func:`boundary_mask` only."""
    classes = _truth_classes(frame, predicted)
    band = boundary_mask(classes, width_px)
    return confusion_matrix(classes[band], predicted[band])


class Reach(NamedTuple):
    """How far a point convolution's neighbourhoods reach, metres."""

    mean_m: float  # mean distance from a point to its valid neighbours
    radius_m: float  # mean distance from a point to its farthest valid neighbour


def neighbourhood_extent(seg, sample: int = 2000, seed: int = 0) -> Reach | None:
    """How far the point convolution reaches on a segmenter's map.

    Over up to ``sample`` map points (a seeded draw, the same ids for every variant of a
    scan, whose maps share their geometry): :class:`Reach`, or None for a map without
    neighbours. Equal K is not equal reach: the octree's n-rings spread over every
    direction and reach farther than the K nearest points.
    """
    n = seg.num_points
    if n < 2:
        return None
    rng = np.random.default_rng(seed)
    ids = np.sort(rng.choice(n, min(sample, n), replace=False)).astype(np.int64)
    nb = seg.neighbourhood(ids)
    xyz = seg.tree.xyz
    dist = np.linalg.norm(xyz[nb.index] - xyz[ids][:, None, :], axis=2)  # (U, K + 1)
    valid = nb.valid.copy()
    valid[:, 0] = False  # the point itself
    has = valid.any(axis=1)
    if not has.any():
        return None
    radius = np.where(valid, dist, 0.0).max(axis=1)[has]  # (U',) farthest neighbour
    return Reach(float(dist[valid].mean()), float(radius.mean()))


def point_ground_truth(
    frame: Frame, xyz: np.ndarray, scene: object | None, depth_tolerance: float = 0.05
) -> np.ndarray:
    """Ground-truth classes of world points seen in ``frame``: the benchmark classes of
    :func:`point_nyu40`.

    Returns:
        (N,) uint8 class indices or IGNORE.
    """
    return nyu40_to_class(point_nyu40(frame, xyz, scene, depth_tolerance))


def point_nyu40(
    frame: Frame, xyz: np.ndarray, scene: object | None, depth_tolerance: float = 0.05
) -> np.ndarray:
    """Ground-truth NYU40 ids of world points seen in ``frame``.

    With a synthetic ``scene`` (``labels_at``) the exact surface label; otherwise the
    label pixel the point projects onto, when the frame's depth there agrees with the
    point's depth within ``depth_tolerance`` metres.

    Args:
        xyz: (N, 3) float32, world frame, metres.
    Returns:
        (N,) uint16 NYU40 ids, 0 = unknown.
    """
    if scene is not None:
        return scene.labels_at(np.asarray(xyz, np.float64)).astype(np.uint16)
    out = np.zeros(len(xyz), np.uint16)
    if frame.label is None or frame.pose is None or len(xyz) == 0:
        return out
    proj = project(xyz, frame.intrinsics, frame.pose)
    rows, cols = proj.rows[proj.visible], proj.cols[proj.visible]
    seen = np.abs(frame.depth[rows, cols] - proj.depth[proj.visible]) < depth_tolerance
    out[np.flatnonzero(proj.visible)[seen]] = frame.label[rows, cols][seen]
    return out


class FusionCounter:
    """How many frames have touched each map point id so far, and whether each point was
    labelled correctly at each of its first ``cohort_size`` observations."""

    def __init__(self, cohort_size: int = 4) -> None:
        self._counts = np.zeros(1024, np.int32)
        self._history = np.full((1024, cohort_size), -1, np.int8)  # -1 = unknown

    def observe(self, point_ids: np.ndarray) -> np.ndarray:
        """Count one observation of each id; (N,) int64 ids -> (N,) int32 counts after it."""
        ids = np.asarray(point_ids, np.int64)
        if ids.size and ids.min() < 0:
            raise ValueError("point_ids must be >= 0")
        if ids.size and ids.max() >= self._counts.size:
            size = max(2 * self._counts.size, int(ids.max()) + 1)
            self._counts = np.concatenate([self._counts, np.zeros(size - self._counts.size,
                                                                  np.int32)])
            grown = np.full((size - len(self._history), self._history.shape[1]), -1, np.int8)
            self._history = np.concatenate([self._history, grown])
        self._counts[np.unique(ids)] += 1
        return self._counts[ids]

    def record(self, point_ids: np.ndarray, counts: np.ndarray, gt: np.ndarray,
               pred: np.ndarray) -> None:
        """Note whether each point was right at this observation (``counts`` from
        :meth:`observe`; ``gt`` IGNORE leaves the entry unknown)."""
        early = (counts <= self._history.shape[1]) & (gt != IGNORE)
        ids, k = np.asarray(point_ids)[early], counts[early] - 1
        self._history[ids, k] = (gt[early] == pred[early]).astype(np.int8)

    def cohort(self) -> FusionCohort:
        """The points observed at least ``cohort_size`` times, at each observation."""
        return fusion_cohort(self._history)


class SceneTruth:
    """A synthetic scene's NYU40 ids and classes for map points, cached by point id for
    one scan.

    The variants of a scan build maps of the same geometry (features never move
    points), so one cache serves them all; an entry is recomputed whenever its point
    lies more than ``tolerance`` metres (any axis) from where it was labelled.
    """

    def __init__(self, scene: object, tolerance: float = 0.02) -> None:
        self.scene, self.tolerance = scene, tolerance
        self._xyz = np.full((0, 3), np.nan, np.float32)
        self._nyu40 = np.zeros(0, np.uint16)

    def labels(self, point_ids: np.ndarray, xyz: np.ndarray) -> np.ndarray:
        """(N,) int64 ids and their (N, 3) float32 world xyz -> (N,) uint8 classes."""
        return nyu40_to_class(self.nyu40(point_ids, xyz))

    def nyu40(self, point_ids: np.ndarray, xyz: np.ndarray) -> np.ndarray:
        """(N,) int64 ids and their (N, 3) float32 world xyz -> (N,) uint16 NYU40 ids."""
        ids = np.asarray(point_ids, np.int64)
        if ids.size and ids.max() >= len(self._nyu40):
            size = max(2 * len(self._nyu40), int(ids.max()) + 1)
            self._xyz = np.concatenate([self._xyz, np.full((size - len(self._xyz), 3), np.nan,
                                                           np.float32)])
            self._nyu40 = np.concatenate([self._nyu40, np.zeros(size - len(self._nyu40),
                                                                np.uint16)])
        moved = np.abs(self._xyz[ids] - xyz).max(axis=1) > self.tolerance
        stale = moved | np.isnan(self._xyz[ids, 0])
        if stale.any():
            self._nyu40[ids[stale]] = self.scene.labels_at(np.asarray(xyz[stale], np.float64))
            self._xyz[ids[stale]] = xyz[stale]
        return self._nyu40[ids]
