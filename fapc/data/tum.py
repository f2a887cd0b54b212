"""TUM RGB-D benchmark sequences: ``rgb.txt``, ``depth.txt``, ``groundtruth.txt``.

The camera is the one the sequence folder's name says (``rgbd_dataset_freiburg3_...``:
freiburg3), unless one is given; a name that says none gets freiburg1, with a warning.
Depth and colour images are paired one to one as the benchmark's ``associate.py`` pairs
them: of all pairs less than ``max_dt`` seconds apart, the closest first, each image in
at most one pair. A depth image left without a colour image is left out (and counted in
a log line). Each kept one takes the ground-truth pose nearest in time (the trajectory
is a continuous signal, so one pose may serve two frames); one with no pose less than
``max_dt`` away is yielded with ``pose=None`` and listed by ``invalid_pose_indices()``.
Depth PNGs hold 5000 units per metre; colour is registered to depth, so both share the
colour camera's intrinsics. Lens distortion is not undone (the benchmark's images are
not rectified either).
"""

from __future__ import annotations

import logging
import re
from collections.abc import Iterator
from pathlib import Path
from typing import NamedTuple

import numpy as np

from fapc.data import _imageio as io
from fapc.data.frame import Frame, Intrinsics
from fapc.data.source import DatasetError, check_position, warn_invalid_poses

logger = logging.getLogger(__name__)

CAMERAS = {  # the benchmark's calibrated colour cameras, 640x480
    "freiburg1": Intrinsics(517.3, 516.5, 318.6, 255.3, 640, 480),
    "freiburg2": Intrinsics(520.9, 521.0, 325.1, 249.7, 640, 480),
    "freiburg3": Intrinsics(535.4, 539.2, 320.1, 247.6, 640, 480),
}
_ALIASES = {"fr1": "freiburg1", "fr2": "freiburg2", "fr3": "freiburg3"}
DEFAULT_CAMERA = "freiburg1"  # for a folder whose name says no camera
# "freiburgN" or "frN" as a word of a folder name: rgbd_dataset_freiburg3_long_office
_CAMERA_IN_NAME = re.compile(r"(?:^|[_.-])(?:freiburg|fr)([123])(?=$|[_.-])", re.IGNORECASE)


class TimedFiles(NamedTuple):
    """A ``timestamp filename`` list."""

    times: np.ndarray  # (N,) float64 seconds, ascending
    files: list[Path]  # N paths


class Trajectory(NamedTuple):
    """A ground-truth trajectory."""

    times: np.ndarray  # (M,) float64 seconds, ascending
    poses: np.ndarray  # (M, 4, 4) float64 camera-to-world, metres


class Association(NamedTuple):
    """Which colour image and pose each kept depth image was paired with."""

    depth: np.ndarray  # (N,) int64 row in depth.txt
    rgb: np.ndarray  # (N,) int64 row in rgb.txt
    pose: np.ndarray  # (N,) int64 row in groundtruth.txt, -1 = none within max_dt
    dt_rgb: np.ndarray  # (N,) float64 |t_rgb - t_depth| seconds, < max_dt
    dt_pose: np.ndarray  # (N,) float64 |t_pose - t_depth| seconds, inf where pose is -1


def camera_intrinsics(camera: str | Intrinsics) -> Intrinsics:
    """Intrinsics by name (``freiburg1``/``fr1``, 2, 3) or as given."""
    if isinstance(camera, Intrinsics):
        return camera
    name = _ALIASES.get(str(camera).lower(), str(camera).lower())
    if name not in CAMERAS:
        raise ValueError(f"camera must be one of {sorted(CAMERAS)} or Intrinsics, got {camera!r}")
    return CAMERAS[name]


def camera_from_name(name: str) -> str | None:
    """The camera a sequence folder's name says (``rgbd_dataset_freiburg3_...`` ->
    ``"freiburg3"``), or None when it says none, or more than one."""
    found = {f"freiburg{n}" for n in _CAMERA_IN_NAME.findall(name)}
    return found.pop() if len(found) == 1 else None


def _camera_for(root: Path, camera: str | Intrinsics | None) -> Intrinsics:
    if camera is not None:
        return camera_intrinsics(camera)
    name = root.resolve().name
    found = camera_from_name(name)
    if found is None:
        logger.warning("%s: the folder name says no camera (rgbd_dataset_freiburgN_...); "
                       "using %s, pass camera (--camera) if it is another", root,
                       DEFAULT_CAMERA)
        return CAMERAS[DEFAULT_CAMERA]
    logger.info("%s: %s camera, from the folder name", root, found)
    return CAMERAS[found]


def _rows(path: Path, columns: int) -> list[tuple[int, list[str]]]:
    if not path.is_file():
        raise DatasetError("list file is missing", path=path)
    rows = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        fields = line.replace(",", " ").split()
        if not fields or fields[0].startswith("#"):
            continue
        if len(fields) < columns:
            raise DatasetError(f"line {number} has {len(fields)} fields, expected {columns}",
                               path=path)
        rows.append((number, fields))
    return rows


def _number(value: str, path: Path, line: int) -> float:
    try:
        return float(value)
    except ValueError:
        raise DatasetError(f"line {line}: {value!r} is not a number", path=path) from None


def read_file_list(path: Path) -> TimedFiles:
    """``timestamp filename`` lines (``#`` comments skipped), sorted by time."""
    rows = _rows(path, 2)
    times = np.array([_number(f[0], path, n) for n, f in rows], dtype=np.float64)
    files = [path.parent / f[1] for _, f in rows]
    order = np.argsort(times, kind="stable")
    return TimedFiles(times[order], [files[i] for i in order])


def quaternion_matrix(q: np.ndarray) -> np.ndarray:
    """Unit quaternions (M, 4) as (qx, qy, qz, qw) -> rotations (M, 3, 3) float64."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], axis=1)


def read_trajectory(path: Path) -> Trajectory:
    """``timestamp tx ty tz qx qy qz qw`` lines -> camera-to-world poses, sorted by time."""
    rows = _rows(path, 8)
    values = np.array([[_number(v, path, n) for v in f[:8]] for n, f in rows], dtype=np.float64)
    values = values.reshape(-1, 8)
    if np.any(np.linalg.norm(values[:, 4:8], axis=1) < 1e-6):
        raise DatasetError("a quaternion has zero length", path=path)
    values = values[np.argsort(values[:, 0], kind="stable")]
    poses = np.tile(np.eye(4), (len(values), 1, 1))
    poses[:, :3, :3] = quaternion_matrix(values[:, 4:8])
    poses[:, :3, 3] = values[:, 1:4]
    return Trajectory(values[:, 0], poses)


def nearest(sorted_times: np.ndarray, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index into ``sorted_times`` (M,) nearest each query (N,), and the gap (N,) seconds."""
    if len(sorted_times) == 0:
        return np.full(len(queries), -1, np.int64), np.full(len(queries), np.inf)
    last = len(sorted_times) - 1
    right = np.searchsorted(sorted_times, queries).clip(0, last)
    left = (right - 1).clip(0, last)
    gap_l = np.abs(queries - sorted_times[left])
    gap_r = np.abs(sorted_times[right] - queries)
    pick = np.where(gap_r < gap_l, right, left).astype(np.int64)
    return pick, np.minimum(gap_l, gap_r)


class Pairs(NamedTuple):
    """Rows of two time lists matched one to one."""

    first: np.ndarray  # (K,) int64 row in the first list, ascending
    second: np.ndarray  # (K,) int64 row in the second list


def _candidates(first: np.ndarray, second: np.ndarray,
                max_dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Every (i, j) with |first[i] - second[j]| < max_dt, as two (C,) int64 arrays.

    The window is searched twice as wide and then filtered with the exact test, so
    rounding in ``t +- max_dt`` cannot lose a pair; C is about the pairs within 2 max_dt.
    """
    lo = np.searchsorted(second, first - 2 * max_dt, side="left")
    hi = np.searchsorted(second, first + 2 * max_dt, side="right")
    counts = hi - lo
    i = np.repeat(np.arange(len(first)), counts)  # (C,)
    starts = np.repeat(np.cumsum(counts) - counts, counts)  # (C,) where i's run begins
    j = lo[i] + np.arange(len(i)) - starts  # (C,)
    close = np.abs(first[i] - second[j]) < max_dt
    return i[close], j[close]


def pair_one_to_one(first: np.ndarray, second: np.ndarray, max_dt: float) -> Pairs:
    """The TUM benchmark's ``associate.py`` matching of two sorted time lists.

    Of the pairs less than ``max_dt`` apart, the one with the smallest gap is taken first
    (ties: earlier ``first`` time, then earlier ``second`` time), then the next whose
    rows are both still free, and so on: each row is in at most one pair.

    Args:
        first, second: (N,), (M,) float64 seconds, ascending.
        max_dt: the largest gap allowed is just under this, seconds.
    """
    i, j = _candidates(first, second, max_dt)
    gap = np.abs(first[i] - second[j])
    order = np.lexsort((j, i, second[j], first[i], gap))
    free_i = np.ones(len(first), bool)
    free_j = np.ones(len(second), bool)
    taken = []
    # one pass over the candidates (a few per image at 30 Hz), not over all N x M pairs
    for k, a, b in zip(order.tolist(), i[order].tolist(), j[order].tolist(), strict=True):
        if free_i[a] and free_j[b]:
            free_i[a] = free_j[b] = False
            taken.append(k)
    kept = np.array(taken, dtype=np.int64)
    kept = kept[np.argsort(i[kept], kind="stable")]  # by first row
    return Pairs(i[kept].astype(np.int64), j[kept].astype(np.int64))


def associate(depth: TimedFiles, rgb: TimedFiles, poses: Trajectory, max_dt: float) -> Association:
    """Pair depth and colour images one to one (:func:`pair_one_to_one`, colour as the
    first list, as ``associate.py rgb.txt depth.txt``) and give each kept depth image the
    nearest pose less than ``max_dt`` away."""
    pairs = pair_one_to_one(rgb.times, depth.times, max_dt)
    order = np.argsort(pairs.second, kind="stable")
    keep, rgb_idx = pairs.second[order], pairs.first[order]  # by depth row
    pose_idx, dt_pose = nearest(poses.times, depth.times[keep])
    no_pose = ~(dt_pose < max_dt)
    return Association(
        depth=keep,
        rgb=rgb_idx,
        pose=np.where(no_pose, -1, pose_idx),
        dt_rgb=np.abs(rgb.times[rgb_idx] - depth.times[keep]),
        dt_pose=np.where(no_pose, np.inf, dt_pose),
    )


def _no_pairs(depth: TimedFiles, rgb: TimedFiles, max_dt: float) -> str:
    """Why a sequence has no frame to read."""
    empty = [name for name, files in (("depth.txt", depth), ("rgb.txt", rgb)) if not files.files]
    if empty:
        return f"{' and '.join(empty)} list{'s' if len(empty) == 1 else ''} no images"
    return (f"none of its {len(depth.files)} depth images has a colour image within "
            f"{max_dt:g} s (the timestamps of depth.txt and rgb.txt do not meet)")


class TumReader:
    """Frames of one TUM RGB-D sequence folder, decoded lazily.

    Args:
        root: the sequence folder (rgb.txt, depth.txt, optional groundtruth.txt).
        camera: ``"freiburg1"``/``"freiburg2"``/``"freiburg3"`` (or ``fr1``..) or Intrinsics;
            None: the one the folder's name says (:func:`camera_from_name`), else
            freiburg1 (logged as a warning).
        max_dt: a depth image and its colour image and pose are less than this apart, seconds.
        depth_factor: depth PNG units per metre.
    """

    # the poses' conventions (fapc.geometry.frames): OpenCV camera axes, world +z up
    camera_axes = "opencv"
    world_up = (0.0, 0.0, 1.0)

    def __init__(
        self,
        root: str | Path,
        *,
        camera: str | Intrinsics | None = None,
        max_dt: float = 0.02,
        depth_factor: float = 5000.0,
    ) -> None:
        if not max_dt > 0:
            raise ValueError(f"max_dt must be > 0 seconds, got {max_dt}")
        if not depth_factor > 0:
            raise ValueError(f"depth_factor must be positive, got {depth_factor}")
        self.root = Path(root)
        self.name = self.root.name
        self.intrinsics = _camera_for(self.root, camera)
        self.depth_factor = float(depth_factor)
        self.has_labels = False
        self.labels_reason = "TUM RGB-D sequences have no label images"
        self.depth_list = read_file_list(self.root / "depth.txt")
        self.rgb_list = read_file_list(self.root / "rgb.txt")
        gt = self.root / "groundtruth.txt"
        empty = Trajectory(np.zeros(0), np.zeros((0, 4, 4)))
        self.trajectory = read_trajectory(gt) if gt.is_file() else empty
        self.association = associate(self.depth_list, self.rgb_list, self.trajectory, max_dt)
        if len(self) == 0:  # as a ScanNet folder with no frames: not a scan to stream
            raise DatasetError(_no_pairs(self.depth_list, self.rgb_list, max_dt), path=self.root)
        dropped = len(self.depth_list.times) - len(self)
        if dropped:
            logger.info("%s: %d depth images are paired with no colour image (none less "
                        "than %.3f s away that no closer pair took); left out",
                        self.root, dropped, max_dt)
        self._invalid = np.flatnonzero(self.association.pose < 0).tolist()
        warn_invalid_poses(str(self.root), self._invalid, len(self))

    def invalid_pose_indices(self) -> list[int]:
        """Positions of frames with no ground-truth pose within ``max_dt``."""
        return list(self._invalid)

    def __len__(self) -> int:
        return len(self.association.depth)

    def __getitem__(self, i: int) -> Frame:
        j = check_position(i, len(self), self.name)
        a = self.association
        w, h = self.intrinsics.width, self.intrinsics.height
        depth_path = self.depth_list.files[a.depth[j]]
        raw = io.read_gray16(depth_path, j, "depth")
        if raw.shape != (h, w):
            raise DatasetError(f"depth is {raw.shape[1]}x{raw.shape[0]}, camera is {w}x{h}",
                               path=depth_path, frame=j)
        color = io.read_color(self.rgb_list.files[a.rgb[j]], j)
        pose = None if a.pose[j] < 0 else self.trajectory.poses[a.pose[j]].copy()
        return Frame(
            color=io.resize_color(color, w, h),
            depth=raw.astype(np.float32) / np.float32(self.depth_factor),
            intrinsics=self.intrinsics,
            pose=pose,
            timestamp=float(self.depth_list.times[a.depth[j]]),
            index=j,
        )

    def __iter__(self) -> Iterator[Frame]:
        for j in range(len(self)):
            yield self[j]
