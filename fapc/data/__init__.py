"""Frames, dataset readers, label maps and the synthetic scan generator."""

from fapc.data.frame import Frame, Intrinsics, validate_frame, validate_pose
from fapc.data.labels import CLASS_NAMES, IGNORE, NUM_CLASSES, PALETTE, colorize, nyu40_to_class

__all__ = [
    "CLASS_NAMES",
    "IGNORE",
    "NUM_CLASSES",
    "PALETTE",
    "Frame",
    "Intrinsics",
    "colorize",
    "nyu40_to_class",
    "validate_frame",
    "validate_pose",
]

# Dataset readers (append-only below this line).
from fapc.data.readers import open_source
from fapc.data.source import (
    DatasetError,
    FrameSource,
    detect_format,
    labels_reason,
    pose_conventions,
    scan_paths,
)

__all__ += ["DatasetError", "FrameSource", "detect_format", "labels_reason", "open_source",
            "pose_conventions", "scan_paths"]
