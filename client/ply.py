"""Labelled point maps as binary little-endian PLY files (MeshLab, CloudCompare, Open3D)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

# (PLY property, numpy dtype) of each vertex, in file order
_FIELDS = (
    ("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
    ("red", "u1"), ("green", "u1"), ("blue", "u1"),
    ("label", "u1"), ("confidence", "<f4"),
)
_PLY_TYPES = {"<f4": "float", "u1": "uchar"}


def write_ply(
    path: str | Path,
    xyz: np.ndarray,
    color: np.ndarray,
    labels: np.ndarray,
    confidence: np.ndarray,
) -> Path:
    """Write points with colour, class label and confidence.

    Args:
        xyz: (N, 3) float32, world frame, metres.
        color: (N, 3) uint8 RGB.
        labels: (N,) uint8 class index 0..19 (255 = none).
        confidence: (N,) float32 in [0, 1].
    Returns:
        The path written.
    """
    n = len(xyz)
    for name, arr, shape in (("color", color, (n, 3)), ("labels", labels, (n,)),
                             ("confidence", confidence, (n,)), ("xyz", xyz, (n, 3))):
        if np.shape(arr) != shape:
            raise ValueError(f"{name} must have shape {shape}, got {np.shape(arr)}")
    rows = np.empty(n, dtype=np.dtype(list(_FIELDS)))
    for i, axis in enumerate("xyz"):
        rows[axis] = xyz[:, i]
    for i, channel in enumerate(("red", "green", "blue")):
        rows[channel] = color[:, i]
    rows["label"], rows["confidence"] = labels, confidence
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    header += [f"property {_PLY_TYPES[dt]} {name}" for name, dt in _FIELDS]
    header.append("end_header")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(rows.tobytes())
    return path


def read_ply(path: str | Path) -> np.ndarray:
    """Read a file :func:`write_ply` wrote -> structured array with fields x..confidence."""
    data = Path(path).read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise ValueError(f"{path}: not a PLY file")
    header = data[:end].decode("ascii").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise ValueError(f"{path}: only binary little-endian PLY is read")
    count = next(int(line.split()[2]) for line in header if line.startswith("element vertex"))
    names = [line.split()[2] for line in header if line.startswith("property")]
    if names != [name for name, _ in _FIELDS]:
        raise ValueError(f"{path}: unexpected vertex properties {names}")
    body = data[end + len(b"end_header\n"):]
    return np.frombuffer(body, dtype=np.dtype(list(_FIELDS)), count=count)
