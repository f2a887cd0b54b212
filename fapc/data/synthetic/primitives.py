"""Oriented boxes and cylinders: the building blocks of every synthetic scene.

A primitive is a solid in its own local frame, placed in the world by a rotation and a
centre: ``world = rotation @ local + center``. A box spans ``[-half, half]`` on each
local axis; a cylinder has its axis along local z, radius ``half[0]`` (``half[1]`` is the
same radius) and half-height ``half[2]``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

BOX = 0
CYLINDER = 1

PLAIN, STRIPES, CHECKER, NOISE = 0, 1, 2, 3  # procedural texture kinds


@dataclass(frozen=True)
class Material:
    """How a surface looks: a base colour and an optional procedural texture."""

    base: tuple[float, float, float]  # RGB albedo in 0..1
    alt: tuple[float, float, float] = (0.0, 0.0, 0.0)  # second colour of the texture, 0..1
    texture: int = PLAIN  # PLAIN, STRIPES, CHECKER or NOISE
    scale: float = 0.1  # texture period / cell size, metres
    axis: int = 0  # local axis the stripes run across (0, 1 or 2)


@dataclass(frozen=True)
class Primitive:
    """One solid of a scene, with the NYU40 label and instance it belongs to."""

    kind: int  # BOX or CYLINDER
    center: np.ndarray  # (3,) float64, world frame, metres
    rotation: np.ndarray  # (3, 3) float64, local-to-world
    half: np.ndarray  # (3,) float64 half extents (cylinder: radius, radius, half-height), m
    label: int  # NYU40 id
    instance: int  # instance id, >= 1
    material: Material = field(default_factory=lambda: Material((0.5, 0.5, 0.5)))


def yaw_matrix(yaw: float) -> np.ndarray:
    """(3, 3) float64 rotation about world z by ``yaw`` radians."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_x(angle: float) -> np.ndarray:
    """(3, 3) float64 rotation about the x axis by ``angle`` radians."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


class PrimitiveArrays(NamedTuple):
    """A scene's primitives packed into flat arrays (index = primitive id)."""

    kind: np.ndarray  # (N,) int8, BOX or CYLINDER
    center: np.ndarray  # (N, 3) float64, world, metres
    rotation: np.ndarray  # (N, 3, 3) float64, local-to-world
    half: np.ndarray  # (N, 3) float64, metres
    label: np.ndarray  # (N,) uint16 NYU40 ids
    instance: np.ndarray  # (N,) uint16 instance ids
    base: np.ndarray  # (N, 3) float64 albedo 0..1
    alt: np.ndarray  # (N, 3) float64 second texture colour 0..1
    texture: np.ndarray  # (N,) int8 texture kind
    scale: np.ndarray  # (N,) float64 texture scale, metres
    axis: np.ndarray  # (N,) int8 stripe axis


def pack(primitives: list[Primitive]) -> PrimitiveArrays:
    """Stack primitives into :class:`PrimitiveArrays`."""
    if not primitives:
        raise ValueError("primitives must not be empty")
    mats = [p.material for p in primitives]
    return PrimitiveArrays(
        kind=np.array([p.kind for p in primitives], dtype=np.int8),
        center=np.array([p.center for p in primitives], dtype=np.float64).reshape(-1, 3),
        rotation=np.array([p.rotation for p in primitives], dtype=np.float64).reshape(-1, 3, 3),
        half=np.array([p.half for p in primitives], dtype=np.float64).reshape(-1, 3),
        label=np.array([p.label for p in primitives], dtype=np.uint16),
        instance=np.array([p.instance for p in primitives], dtype=np.uint16),
        base=np.array([m.base for m in mats], dtype=np.float64),
        alt=np.array([m.alt for m in mats], dtype=np.float64),
        texture=np.array([m.texture for m in mats], dtype=np.int8),
        scale=np.array([m.scale for m in mats], dtype=np.float64),
        axis=np.array([m.axis for m in mats], dtype=np.int8),
    )


def box_corners(center: np.ndarray, rotation: np.ndarray, half: np.ndarray) -> np.ndarray:
    """The 8 corners of an oriented box: (8, 3) float64, world frame."""
    signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    return (signs * half) @ rotation.T + center


def signed_distance(arrays: PrimitiveArrays, points: np.ndarray) -> np.ndarray:
    """Signed distance from each point to each primitive (negative inside).

    Args:
        arrays: N primitives.
        points: (P, 3) float64, world frame, metres.
    Returns:
        (P, N) float64 metres.
    """
    rel = points[:, None, :] - arrays.center[None]  # (P, N, 3)
    local = np.einsum("pnk,nkj->pnj", rel, arrays.rotation)  # (P, N, 3) = R^T (p - c)
    half = arrays.half[None]  # (1, N, 3)
    q_box = np.abs(local) - half  # (P, N, 3)
    radial = np.sqrt(local[..., 0] ** 2 + local[..., 1] ** 2) - half[..., 0]
    q_cyl = np.stack([radial, np.abs(local[..., 2]) - half[..., 2]], axis=-1)  # (P, N, 2)
    is_cyl = (arrays.kind == CYLINDER)[None, :]
    d_box = _sdf_from_q(q_box)
    d_cyl = _sdf_from_q(q_cyl)
    return np.where(is_cyl, d_cyl, d_box)


def _sdf_from_q(q: np.ndarray) -> np.ndarray:
    """Distance of a box-like solid from its per-axis excess ``q`` (..., A) -> (...)."""
    outside = np.sqrt(np.sum(np.maximum(q, 0.0) ** 2, axis=-1))
    inside = np.minimum(q.max(axis=-1), 0.0)
    return outside + inside
