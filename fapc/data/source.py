"""What every dataset reader is: a lazy, indexable sequence of :class:`Frame`.

Readers decode one frame at a time (a scan is gigabytes), know their length, and
report frames whose pose the dataset marks invalid instead of dropping them: such
frames are yielded with ``pose=None`` and listed by ``invalid_pose_indices()``.
Any missing or corrupt file raises :class:`DatasetError`, naming the file and frame.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from fapc.data.frame import Frame, Intrinsics, validate_pose

logger = logging.getLogger(__name__)

FORMATS = ("scannet", "sens", "tum")


class DatasetError(ValueError):
    """A dataset file is missing or corrupt; the message names the file and the frame."""

    def __init__(self, message: str, *, path: str | Path | None = None, frame: int | None = None):
        self.path = None if path is None else Path(path)
        self.frame = frame
        where = [] if path is None else [str(path)]
        if frame is not None:
            where.append(f"frame {frame}")
        super().__init__(": ".join([*where, message]))


@runtime_checkable
class FrameSource(Protocol):
    """A sequence of RGB-D frames from one scan.

    Every reader of this package also says how its poses are to be read:
    ``camera_axes`` ("opencv") and ``world_up`` ((0, 0, 1)), the settings of
    ``SegmenterConfig`` of the same names (:func:`pose_conventions`).
    """

    name: str  # the scan's name (folder or file stem)
    intrinsics: Intrinsics  # the depth camera, at the frames' resolution
    has_labels: bool  # whether frames carry NYU40 label images

    def __len__(self) -> int: ...

    def __iter__(self) -> Iterator[Frame]: ...

    def __getitem__(self, i: int) -> Frame: ...

    def invalid_pose_indices(self) -> list[int]:
        """Positions (0..len-1) of frames yielded with ``pose=None``."""
        ...


def pose_conventions(source: Any) -> dict[str, Any]:
    """The ``camera_axes`` and ``world_up`` a source declares (SegmenterConfig and session
    settings), as keywords; {} for a source that declares neither (e.g. a list of frames:
    OpenCV axes and an estimated up then)."""
    return {k: getattr(source, k) for k in ("camera_axes", "world_up") if hasattr(source, k)}


def check_position(i: int, length: int, name: str) -> int:
    """A sequence position, negative counting from the end; ``IndexError`` if out of range."""
    if not isinstance(i, (int, np.integer)):
        raise TypeError(f"{name} frame index must be an int, got {type(i).__name__}")
    j = int(i) + length if i < 0 else int(i)
    if not 0 <= j < length:
        raise IndexError(f"{name}: frame index {i} out of range for {length} frames")
    return j


def usable_pose(pose: np.ndarray) -> np.ndarray | None:
    """(4, 4) float64 camera-to-world; ``None`` if non-finite (ScanNet's ``-inf``) or not rigid."""
    pose = np.asarray(pose, dtype=np.float64)
    try:
        validate_pose(pose)
    except ValueError:
        return None
    return pose


def warn_invalid_poses(name: str, invalid: list[int], total: int,
                       files: Sequence[str] | None = None) -> None:
    """Log, once per source, how many frames come without a valid pose, naming the first
    eight: by ``files`` (the pose file of each ``invalid`` frame, where the source has
    one per frame), else by position in the source."""
    if invalid:
        named = list(files) if files is not None else [str(i) for i in invalid]
        shown = ", ".join(named[:8]) + (", ..." if len(invalid) > 8 else "")
        logger.warning(
            "%s: %d of %d frames have no valid pose (yielded with pose=None): %s%s",
            name, len(invalid), total, "" if files is not None else "positions ", shown,
        )


def _is_scannet(path: Path) -> bool:
    return all((path / sub).is_dir() for sub in ("color", "depth", "pose"))


def _is_tum(path: Path) -> bool:
    return (path / "rgb.txt").is_file() and (path / "depth.txt").is_file()


def detect_format(path: str | Path) -> str:
    """``"scannet"``, ``"sens"`` or ``"tum"``; ``ValueError`` saying what ``path`` is otherwise."""
    path = Path(path)
    if not path.exists():
        raise ValueError(f"dataset path {path} does not exist")
    if path.is_file():
        if path.suffix.lower() == ".sens":
            return "sens"
        raise ValueError(f"dataset path {path} is a file but not a .sens file")
    if _is_scannet(path):
        return "scannet"
    if _is_tum(path):
        return "tum"
    children = sorted(p for p in path.iterdir() if p.is_dir())
    scenes = [p.name for p in children if _is_scannet(p) or _is_tum(p)]
    if scenes:
        raise ValueError(
            f"dataset path {path} is a folder of {len(scenes)} scans, not one source; "
            f"pass one of them, e.g. {path / scenes[0]}"
        )
    sens = sorted(path.glob("*.sens"))
    if sens:
        raise ValueError(f"dataset path {path} is a folder; pass the .sens file {sens[0]}")
    raise ValueError(
        f"dataset path {path}: no known layout (ScanNet export or scannet_frames_25k "
        "scene: color/ depth/ pose/; TUM RGB-D: rgb.txt depth.txt; or a .sens file)"
    )


def scan_paths(path: str | Path) -> list[Path]:
    """``[path]`` when it is one scan, else the scans directly inside it, sorted by name.

    For commands that accept either one scan or a folder of scans (``sceneXXXX_00/``...).
    ``ValueError`` when ``path`` is neither.
    """
    path = Path(path)
    try:
        detect_format(path)
        return [path]
    except ValueError:
        if not path.is_dir():
            raise
    found = [p for p in sorted(path.iterdir()) if _is_scannet(p) or _is_tum(p)]
    found += sorted(p for p in path.glob("*.sens") if p.is_file())
    if not found:
        raise ValueError(f"dataset path {path} holds no scans (ScanNet, TUM or .sens)")
    return found


def labels_reason(source: FrameSource) -> str:
    """Why ``source.has_labels`` is what it is: the reader's ``labels_reason`` if it has
    one (ScanNet exports: where the ids' meaning came from, or what to pass)."""
    reason = getattr(source, "labels_reason", None)
    if reason:
        return str(reason)
    return "NYU40 label images" if source.has_labels else "no label images"
