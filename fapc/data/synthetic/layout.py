"""Placing items in a rectangular room without overlaps.

The room interior is ``[0, Lx] x [0, Ly] x [0, Lz]``. Walls are numbered 0..3: wall 0 is
y = 0, 1 is x = Lx, 2 is y = Ly, 3 is x = 0; an item against wall ``w`` has yaw
``w * pi / 2`` so that its front (+y) faces into the room. Every placed item (and every
reserved space, e.g. in front of a door) is an axis-aligned 3D box; a new item may not
overlap any of them.
"""

from __future__ import annotations

import numpy as np

from fapc.data.synthetic.parts import Item, Placement, footprint, place
from fapc.data.synthetic.primitives import Primitive

_ORIGINS = ((0, 0), (1, 0), (1, 1), (0, 1))  # wall start corner, in units of (Lx, Ly)
_TANGENTS = ((1, 0), (0, 1), (-1, 0), (0, -1))
_NORMALS = ((0, 1), (-1, 0), (0, -1), (1, 0))


class Layout:
    """The primitives of a room being furnished, and the space they take."""

    def __init__(self, rng: np.random.Generator, size: np.ndarray) -> None:
        self.rng = rng
        self.size = np.asarray(size, dtype=np.float64)  # (3,) interior Lx, Ly, Lz, metres
        self.primitives: list[Primitive] = []
        self.boxes: list[np.ndarray] = []  # (6,) xmin, ymin, zmin, xmax, ymax, zmax taken
        self.placed: list[tuple[Item, Placement]] = []  # every item try_at placed, in order
        self.next_instance = 1

    def wall_length(self, wall: int) -> float:
        return float(self.size[0] if wall % 2 == 0 else self.size[1])

    def on_wall(self, wall: int, s: float, offset: float, z: float = 0.0) -> Placement:
        """The placement ``s`` metres along ``wall`` and ``offset`` metres into the room."""
        ox, oy = _ORIGINS[wall]
        tx, ty = _TANGENTS[wall]
        nx, ny = _NORMALS[wall]
        x = ox * self.size[0] + s * tx + offset * nx
        y = oy * self.size[1] + s * ty + offset * ny
        return Placement(float(x), float(y), wall * np.pi / 2, z)

    def box_of(self, item: Item, where: Placement, margin: float = 0.0) -> np.ndarray:
        rect = footprint(item, where, margin)
        return np.array([rect[0], rect[1], where.z, rect[2], rect[3], where.z + item.height])

    def fits(self, box: np.ndarray, margin: float = 0.0) -> bool:
        """Whether a (6,) box lies inside the room and, grown by ``margin`` on the floor
        plane, overlaps nothing taken."""
        tol = 0.005
        if box[0] < -tol or box[1] < -tol or box[3] > self.size[0] + tol:
            return False
        if box[4] > self.size[1] + tol or box[5] > self.size[2]:
            return False
        grown = box + np.array([-margin, -margin, 0.0, margin, margin, 0.0])
        return not any(
            np.all(grown[:3] < other[3:]) and np.all(other[:3] < grown[3:])
            for other in self.boxes
        )

    def try_at(self, item: Item, where: Placement, margin: float = 0.03,
               space: Placement | None = None) -> bool:
        """Place ``item`` at ``where`` if it fits (with ``margin`` around its footprint).

        ``space`` is where the item's footprint box lies when that differs from
        ``where``: wall items stand on the wall line but take space only in front of it.
        """
        box = self.box_of(item, where if space is None else space)
        if not self.fits(box, margin):
            return False
        self.primitives.extend(self._instances(item, where))
        self.boxes.append(box)
        self.placed.append((item, where))
        return True

    def put(self, item: Item, where: Placement) -> None:
        """Add ``item`` at ``where`` without a check or a box (one standing on another's
        top, inside that one's box)."""
        self.primitives.extend(self._instances(item, where))

    def _instances(self, item: Item, where: Placement) -> list[Primitive]:
        prims = place(item, where, self.next_instance)
        if prims:
            self.next_instance = max(p.instance for p in prims) + 1
        return prims

    def reserve(self, box: np.ndarray) -> None:
        """Keep a (6,) box free (e.g. the swing of a door)."""
        self.boxes.append(np.asarray(box, dtype=np.float64))

    def against_wall(
        self, item: Item, walls: tuple[int, ...] = (0, 1, 2, 3), z: float = 0.0,
        gap: float = 0.02, corner: bool = False, tries: int = 40,
    ) -> Placement | None:
        """Put ``item`` with its back to one of ``walls`` at a random free position
        (``corner``: at one end of the wall); ``None`` if no position fits."""
        for _ in range(tries):
            wall = int(self.rng.choice(walls))
            length = self.wall_length(wall)
            if 2 * item.half_x > length:
                continue
            if corner:
                s = item.half_x if self.rng.random() < 0.5 else length - item.half_x
            else:
                s = self.rng.uniform(item.half_x, length - item.half_x)
            where = self.on_wall(wall, s, item.half_y + gap, z)
            if self.try_at(item, where, margin=0.0 if corner else 0.03):
                return where
        return None

    def free_standing(
        self, item: Item, aligned: bool = True, border: float = 0.5, tries: int = 40
    ) -> Placement | None:
        """Put ``item`` somewhere at least ``border`` metres from the walls, yaw aligned
        with the walls (plus jitter) or random."""
        lx, ly = self.size[0], self.size[1]
        for _ in range(tries):
            lo = border + max(item.half_x, item.half_y)
            if 2 * lo > min(lx, ly):
                return None
            x, y = self.rng.uniform(lo, lx - lo), self.rng.uniform(lo, ly - lo)
            if aligned:
                yaw = self.rng.integers(0, 4) * np.pi / 2 + self.rng.normal(0.0, 0.05)
            else:
                yaw = self.rng.uniform(0.0, 2 * np.pi)
            where = Placement(float(x), float(y), float(yaw))
            if self.try_at(item, where, margin=0.1):
                return where
        return None

    def in_front(self, where: Placement, distance: float, sideways: float = 0.0,
                 turn: float = 0.0) -> Placement:
        """A placement ``distance`` metres in front of ``where`` (and ``sideways`` to its
        +x), turned by ``turn`` radians."""
        c, s = np.cos(where.yaw), np.sin(where.yaw)
        x = where.x - s * distance + c * sideways
        y = where.y + c * distance + s * sideways
        return Placement(float(x), float(y), where.yaw + turn, where.z)
