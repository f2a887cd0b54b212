"""The frame record every reader yields and every stage of the method consumes."""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole camera intrinsics in pixels, for an image of ``width`` x ``height``."""

    fx: float  # focal length along x, pixels
    fy: float  # focal length along y, pixels
    cx: float  # principal point x, pixels (0 = centre of the left pixel column)
    cy: float  # principal point y, pixels
    width: int  # image width, pixels
    height: int  # image height, pixels

    def __post_init__(self) -> None:
        values = {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy}
        for name, value in values.items():
            if not np.isfinite(value):
                raise ValueError(f"intrinsics.{name} must be finite, got {value}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"intrinsics focal lengths must be positive, got {self.fx}, {self.fy}")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"intrinsics size must be positive, got {self.width}x{self.height}")

    @property
    def matrix(self) -> np.ndarray:
        """K: (3, 3) float64."""
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64
        )

    def scaled(self, width: int, height: int) -> Intrinsics:
        """The same camera seen at another resolution (pixel-centre convention)."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
            width=int(width),
            height=int(height),
        )

    @classmethod
    def from_matrix(cls, k: np.ndarray, width: int, height: int) -> Intrinsics:
        """From a (3, 3) or (4, 4) camera matrix."""
        k = np.asarray(k, dtype=np.float64)
        return cls(float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]), width, height)


@dataclass(frozen=True, eq=False)
class Frame:
    """One RGB-D frame with its camera pose.

    Attributes:
        color: (H, W, 3) uint8, RGB.
        depth: (H, W) float32, metres along the optical axis, 0 = no reading.
        intrinsics: the depth camera's, at (W, H); colour is registered to it.
        pose: (4, 4) float64 camera-to-world, or ``None`` when the dataset marks it
            invalid (ScanNet's ``-inf`` poses, TUM frames without ground truth).
        timestamp: seconds.
        index: frame index within its sequence.
        label: (H, W) uint16 NYU40 ids (0 = unlabelled), or ``None``.
        instance: (H, W) uint16 instance ids (0 = none), or ``None``.
    """

    color: np.ndarray
    depth: np.ndarray
    intrinsics: Intrinsics
    pose: np.ndarray | None
    timestamp: float = 0.0
    index: int = 0
    label: np.ndarray | None = None
    instance: np.ndarray | None = None

    @property
    def height(self) -> int:
        return int(self.depth.shape[0])

    @property
    def width(self) -> int:
        return int(self.depth.shape[1])

    @property
    def has_valid_pose(self) -> bool:
        return self.pose is not None and bool(np.all(np.isfinite(self.pose)))

    def with_pose(self, pose: np.ndarray | None) -> Frame:
        return replace(self, pose=pose)

    def validate(self) -> None:
        """Raise ``ValueError`` naming the field when the frame is malformed."""
        validate_frame(self)


def resize_frame(frame: Frame, width: int, height: int) -> Frame:
    """The frame at ``width`` x ``height`` (intrinsics scaled): colour area-averaged, depth,
    labels and instances nearest (no blended depths or ids); the frame itself at its size."""
    if (frame.intrinsics.width, frame.intrinsics.height) == (width, height):
        return frame
    size = (width, height)

    def nearest(img: np.ndarray | None) -> np.ndarray | None:
        return None if img is None else cv2.resize(img, size, interpolation=cv2.INTER_NEAREST)

    return replace(frame, color=cv2.resize(frame.color, size, interpolation=cv2.INTER_AREA),
                   depth=nearest(frame.depth), label=nearest(frame.label),
                   instance=nearest(frame.instance), intrinsics=frame.intrinsics.scaled(width,
                                                                                        height))


def validate_frame(frame: Frame, *, rigid_tol: float = 1e-3) -> None:
    """Check shapes, dtypes and values of a frame; raise ``ValueError`` naming the field."""
    depth, color = frame.depth, frame.color
    if not isinstance(depth, np.ndarray) or depth.ndim != 2:
        shape = getattr(depth, "shape", None)
        raise ValueError(f"depth must be an (H, W) array, got shape {shape}")
    if depth.dtype != np.float32:
        raise ValueError(f"depth must be float32 metres, got {depth.dtype}")
    h, w = depth.shape
    if h == 0 or w == 0:
        raise ValueError("depth is empty (0 pixels)")
    if not isinstance(color, np.ndarray) or color.shape != (h, w, 3) or color.dtype != np.uint8:
        raise ValueError(
            f"color must be ({h}, {w}, 3) uint8 to match depth, got "
            f"{getattr(color, 'shape', None)} {getattr(color, 'dtype', None)}"
        )
    if (frame.intrinsics.width, frame.intrinsics.height) != (w, h):
        raise ValueError(
            f"intrinsics are for {frame.intrinsics.width}x{frame.intrinsics.height} "
            f"but the frame is {w}x{h}"
        )
    if not np.all(np.isfinite(depth)) or np.any(depth < 0):
        raise ValueError("depth must be finite and >= 0 (0 = no reading)")
    for name in ("label", "instance"):
        image = getattr(frame, name)
        if image is not None and image.shape != (h, w):
            raise ValueError(f"{name} must be ({h}, {w}), got {image.shape}")
    if frame.pose is not None:
        validate_pose(frame.pose, rigid_tol=rigid_tol)


def validate_pose(pose: np.ndarray, *, rigid_tol: float = 1e-3) -> None:
    """A camera-to-world pose must be a finite rigid (4, 4) transform."""
    pose = np.asarray(pose)
    if pose.shape != (4, 4):
        raise ValueError(f"pose must be (4, 4), got {pose.shape}")
    if not np.all(np.isfinite(pose)):
        raise ValueError("pose has NaN or infinite entries")
    rot = pose[:3, :3].astype(np.float64)
    if not np.allclose(pose[3], [0.0, 0.0, 0.0, 1.0], atol=rigid_tol):
        raise ValueError(f"pose last row must be [0, 0, 0, 1], got {pose[3].tolist()}")
    err = np.abs(rot.T @ rot - np.eye(3)).max()
    if err > rigid_tol or np.linalg.det(rot) < 0:
        det = np.linalg.det(rot)
        raise ValueError(f"pose rotation is not rigid (|R^T R - I| = {err:.3g}, det = {det:.3g})")
