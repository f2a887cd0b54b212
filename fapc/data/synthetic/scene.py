"""A synthetic scene: a furnished room, its lighting, and ground-truth queries."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from fapc.data.frame import Intrinsics
from fapc.data.synthetic.primitives import (
    Primitive,
    PrimitiveArrays,
    box_corners,
    pack,
    signed_distance,
)
from fapc.data.synthetic.render import RenderResult, render
from fapc.data.synthetic.rooms import ROOM_TYPES, build_room


class SurfaceQuery(NamedTuple):
    """The nearest primitive surface to each query point."""

    label: np.ndarray  # (P,) uint16 NYU40 id
    instance: np.ndarray  # (P,) uint16 instance id
    primitive: np.ndarray  # (P,) int64 primitive index
    distance: np.ndarray  # (P,) float64 metres to that surface (unsigned)


@dataclass(frozen=True, eq=False)
class Scene:
    """A room of oriented primitives, with a light.

    Attributes:
        room_type: one of :data:`~fapc.data.synthetic.rooms.ROOM_TYPES`.
        size: (3,) float64 interior size (the interior spans [0, size], floor at z = 0).
        primitives: every solid of the room (walls, floor, furniture, ...).
        light: (3,) float64 unit direction towards the main light, world frame.
        ambient: share of light that reaches every surface, 0..1.
    """

    room_type: str
    size: np.ndarray
    primitives: tuple[Primitive, ...]
    light: np.ndarray
    ambient: float
    arrays: PrimitiveArrays = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "arrays", pack(list(self.primitives)))

    @property
    def bounds(self) -> np.ndarray:
        """(2, 3) float64 min and max corner of all primitives, world frame, metres."""
        a = self.arrays
        corners = np.concatenate(
            [box_corners(c, r, h) for c, r, h in zip(a.center, a.rotation, a.half, strict=True)]
        )
        return np.stack([corners.min(axis=0), corners.max(axis=0)])

    def nearest_surface(self, points: np.ndarray, chunk: int = 4096) -> SurfaceQuery:
        """Nearest primitive surface to each point (brute force over all primitives).

        Args:
            points: (P, 3) float, world frame, metres.
        """
        points = np.asarray(points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"points must be (P, 3), got {points.shape}")
        prim = np.zeros(len(points), dtype=np.int64)
        dist = np.zeros(len(points))
        for start in range(0, len(points), chunk):
            d = np.abs(signed_distance(self.arrays, points[start:start + chunk]))  # (p, N)
            prim[start:start + chunk] = d.argmin(axis=1)
            dist[start:start + chunk] = d.min(axis=1)
        return SurfaceQuery(self.arrays.label[prim], self.arrays.instance[prim], prim, dist)

    def labels_at(self, points: np.ndarray) -> np.ndarray:
        """(P, 3) world points -> (P,) uint16 NYU40 label of the nearest surface."""
        return self.nearest_surface(points).label

    def clearance(self, points: np.ndarray) -> np.ndarray:
        """(P, 3) world points -> (P,) float64 signed distance to the nearest solid
        (negative inside one), metres."""
        return signed_distance(self.arrays, np.asarray(points, dtype=np.float64)).min(axis=1)

    def render(self, intrinsics: Intrinsics, pose: np.ndarray) -> RenderResult:
        """Noise-free colour, depth, labels and instances seen from ``pose`` (4, 4)
        camera-to-world, OpenCV axes."""
        return render(self.arrays, intrinsics, pose, self.light, self.ambient)


def make_scene(rng: np.random.Generator, room_type: str | None = None) -> Scene:
    """A random furnished room (``room_type`` drawn when ``None``) and its lighting."""
    if room_type is None:
        room_type = str(rng.choice(ROOM_TYPES))
    room = build_room(rng, room_type)
    light = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), 1.0])
    return Scene(
        room_type=room.room_type,
        size=room.size,
        primitives=tuple(room.primitives),
        light=light / np.linalg.norm(light),
        ambient=float(rng.uniform(0.3, 0.5)),
    )
