"""The demo's picture: a labelled point map seen from above, beside its ground truth."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from fapc.client._codec import MapData
from fapc.data.frame import Frame
from fapc.data.labels import CLASS_NAMES, IGNORE, NUM_CLASSES, nyu40_to_class


def top_view(xyz: np.ndarray, rgb: np.ndarray, bounds: np.ndarray, cell: float
             ) -> np.ndarray:
    """The highest point per ``cell`` x ``cell`` square of the x-y plane, as an image.

    Args:
        xyz: (N, 3) float32 world points, metres (z up).
        rgb: (N, 3) uint8 colour of each point.
        bounds: (2, 2) float64 [[x0, y0], [x1, y1]] the area shown, metres.
    Returns:
        (H, W, 3) uint8, white where no point lies; +y up in the image.
    """
    size = np.maximum(np.ceil((bounds[1] - bounds[0]) / cell).astype(np.int64), 1)
    image = np.full((size[1], size[0], 3), 255, np.uint8)
    if len(xyz) == 0:
        return image
    ij = np.floor((xyz[:, :2] - bounds[0]) / cell).astype(np.int64)
    inside = np.all((ij >= 0) & (ij < size), axis=1)
    ij, z, rgb = ij[inside], xyz[inside, 2], rgb[inside]
    flat = (size[1] - 1 - ij[:, 1]) * size[0] + ij[:, 0]  # (n,) row-major, +y up
    order = np.lexsort((-z, flat))  # by cell, highest first
    first = order[np.unique(flat[order], return_index=True)[1]]
    image.reshape(-1, 3)[flat[first]] = rgb[first]
    return image


def cut_mask(xyz: np.ndarray, cut_height: float) -> np.ndarray:
    """(N,) bool: points no higher than ``cut_height`` above the floor (1st percentile z)."""
    if len(xyz) == 0 or cut_height <= 0:
        return np.ones(len(xyz), bool)
    floor = np.percentile(xyz[:, 2], 1)
    return xyz[:, 2] <= floor + cut_height


class GroundTruth(NamedTuple):
    """Ground-truth classes of points, for the top view and the 3D score."""

    xyz: np.ndarray  # (M, 3) float32 world points, metres
    classes: np.ndarray  # (M,) uint8 class index 0..19 or IGNORE
    of_map_points: bool  # True: row i labels the map's point i (a synthetic scene)


def ground_truth_points(source: Any, frames: Sequence[Frame], map_xyz: np.ndarray
                        ) -> GroundTruth | None:
    """The scan's ground truth as labelled points, or None for a scan without labels.

    A synthetic scene labels the map's own points (nearest surface); other labelled
    sources contribute their frames' label images back-projected with depth and pose
    (up to 4000 pixels a frame).
    """
    scene = getattr(source, "scene", None)
    if scene is not None and hasattr(scene, "labels_at"):
        classes = nyu40_to_class(scene.labels_at(map_xyz)).astype(np.uint8)
        return GroundTruth(map_xyz, classes, True)
    from fapc.geometry import backproject, valid_pixels

    points, classes = [], []
    rng = np.random.default_rng(0)
    for f in frames:
        if f.label is None or f.pose is None:
            continue
        flat = valid_pixels(f.depth, 0.1, 10.0)
        flat = rng.choice(flat, min(len(flat), 4000), replace=False) if len(flat) else flat
        pix = backproject(f.depth, f.intrinsics, f.pose, flat_index=flat)
        points.append(pix.points)
        classes.append(nyu40_to_class(f.label[pix.rows, pix.cols]).astype(np.uint8))
    if not points:
        return None
    return GroundTruth(np.concatenate(points), np.concatenate(classes), False)


def _panels(map_data: MapData, truth: GroundTruth | None, cut_height: float
            ) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(title, xyz (n, 3), rgb (n, 3) uint8) of the two pictures."""
    from fapc.data.labels import colorize

    keep = cut_mask(map_data.xyz, cut_height)
    xyz = map_data.xyz[keep]
    panels = [("prediction (map labels)", xyz, colorize(map_data.labels[keep]))]
    if truth is None:
        panels.append(("colour (the scan has no labels)", xyz, map_data.color[keep]))
        return panels
    t_keep = cut_mask(truth.xyz, cut_height) & (truth.classes != IGNORE)
    panels.append(("ground truth", truth.xyz[t_keep], colorize(truth.classes[t_keep])))
    return panels


def _legend(fig: Any, classes: set[int]) -> None:
    """Class colour patches under the pictures."""
    from matplotlib.patches import Patch

    from fapc.data.labels import colorize

    shown = sorted(c for c in classes if c < NUM_CLASSES)
    handles = [Patch(color=colorize(np.array([c]))[0] / 255.0, label=CLASS_NAMES[c])
               for c in shown]
    if handles:
        fig.legend(handles=handles, loc="outside lower center", ncol=min(len(handles), 7),
                   fontsize=8)


def write_picture(path: Path, map_data: MapData, truth: GroundTruth | None,
                  cut_height: float, title: str) -> Path:
    """PNG: :func:`picture`, ``title`` also in its metadata ("Title")."""
    import matplotlib.pyplot as plt

    fig = picture(map_data, truth, cut_height, title)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100, metadata={"Title": title})
    plt.close(fig)
    return path


def picture(map_data: MapData, truth: GroundTruth | None, cut_height: float, title: str
            ) -> Any:
    """The figure: the map from above coloured by label, beside the ground truth (or the
    colour), under ``title`` (any lines); the caller closes it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = _panels(map_data, truth, cut_height)
    every = np.concatenate([p[1][:, :2] for p in panels if len(p[1])] or [np.zeros((1, 2))])
    bounds = np.stack([every.min(axis=0) - 0.05, every.max(axis=0) + 0.05])
    cell = max(float((bounds[1] - bounds[0]).max()) / 220.0, 0.02)
    fig, axes = plt.subplots(1, 2, figsize=(12, 6.6), layout="constrained")
    extent = (bounds[0, 0], bounds[1, 0], bounds[0, 1], bounds[1, 1])
    for ax, (name, pts, rgb) in zip(axes, panels, strict=True):
        ax.imshow(top_view(pts, rgb, bounds, cell), extent=extent, interpolation="nearest")
        ax.set_title(name)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
    classes = set(np.unique(map_data.labels).tolist())
    if truth is not None:
        classes |= set(np.unique(truth.classes).tolist())
    _legend(fig, classes)
    fig.suptitle(title)
    return fig
