"""Furniture as parts in a local frame, and placing it in a room.

An item's local frame has its origin on the floor at the centre of its footprint, x along
its width, y towards its front (into the room for items against a wall), z up.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fapc.data.labels import NYU40
from fapc.data.synthetic.primitives import BOX, CYLINDER, Material, Primitive, yaw_matrix


@dataclass(frozen=True)
class Part:
    """One primitive of an item, in the item's local frame."""

    kind: int  # BOX or CYLINDER
    center: tuple[float, float, float]  # local frame, metres
    half: tuple[float, float, float]  # half extents (cylinder: r, r, half-height), metres
    label: int  # NYU40 id
    material: Material
    group: int = 0  # parts of one group form one instance
    rotation: np.ndarray | None = None  # (3, 3) local rotation of the part, None = identity


@dataclass
class Item:
    """A piece of furniture (or a fixture) before placement."""

    name: str  # e.g. "chair"
    half_x: float  # footprint half width, metres
    half_y: float  # footprint half depth, metres
    height: float  # top of the item above its base, metres
    parts: list[Part] = field(default_factory=list)
    # free horizontal surfaces small objects may stand on: (x0, x1, y0, y1, z), local, m
    tops: list[tuple[float, float, float, float, float]] = field(default_factory=list)

    def box(
        self, center: tuple[float, float, float], half: tuple[float, float, float], label: str,
        material: Material, group: int = 0, rotation: np.ndarray | None = None,
    ) -> None:
        """Add a box part (``label`` is an NYU40 class name)."""
        self.parts.append(Part(BOX, center, half, NYU40[label], material, group, rotation))

    def cylinder(
        self, center: tuple[float, float, float], radius: float, half_height: float,
        label: str, material: Material, group: int = 0,
    ) -> None:
        """Add a z-axis cylinder part."""
        half = (radius, radius, half_height)
        self.parts.append(Part(CYLINDER, center, half, NYU40[label], material, group))

    def block(
        self, x: tuple[float, float], y: tuple[float, float], z: tuple[float, float],
        label: str, material: Material, group: int = 0,
    ) -> None:
        """Add an axis-aligned box given by its (min, max) ranges on each local axis."""
        centre = ((x[0] + x[1]) / 2, (y[0] + y[1]) / 2, (z[0] + z[1]) / 2)
        half = ((x[1] - x[0]) / 2, (y[1] - y[0]) / 2, (z[1] - z[0]) / 2)
        self.box(centre, half, label, material, group)


@dataclass(frozen=True)
class Placement:
    """Where an item stands: position of its local origin and yaw about world z."""

    x: float  # metres
    y: float  # metres
    yaw: float  # radians; local +y points along (-sin yaw, cos yaw)
    z: float = 0.0  # height of the local origin, metres


def place(item: Item, where: Placement, first_instance: int) -> list[Primitive]:
    """World primitives of ``item``; each part group gets its own instance id, counted
    from ``first_instance``."""
    rot = yaw_matrix(where.yaw)
    origin = np.array([where.x, where.y, where.z])
    groups = sorted({p.group for p in item.parts})
    out = []
    for part in item.parts:
        local_rot = np.eye(3) if part.rotation is None else part.rotation
        out.append(
            Primitive(
                kind=part.kind,
                center=rot @ np.asarray(part.center, dtype=np.float64) + origin,
                rotation=rot @ local_rot,
                half=np.asarray(part.half, dtype=np.float64),
                label=part.label,
                instance=first_instance + groups.index(part.group),
                material=part.material,
            )
        )
    return out


def footprint(item: Item, where: Placement, margin: float = 0.0) -> np.ndarray:
    """World axis-aligned rectangle around the item: (4,) xmin, ymin, xmax, ymax."""
    hx, hy = item.half_x + margin, item.half_y + margin
    c, s = abs(np.cos(where.yaw)), abs(np.sin(where.yaw))
    ex, ey = c * hx + s * hy, s * hx + c * hy
    return np.array([where.x - ex, where.y - ey, where.x + ex, where.y + ey])


def overlaps(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two (4,) rectangles xmin, ymin, xmax, ymax overlap."""
    return bool(a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3])
