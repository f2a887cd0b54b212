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
    _boxes: list = field(init=False, repr=False)  # per primitive (min, max) world corners
    _one: list = field(init=False, repr=False)  # per primitive, packed alone

    def __post_init__(self) -> None:
        object.__setattr__(self, "arrays", pack(list(self.primitives)))
        corners = [box_corners(p.center, p.rotation, p.half) for p in self.primitives]
        boxes = [(c.min(axis=0), c.max(axis=0)) for c in corners]  # world AABBs
        object.__setattr__(self, "_boxes", boxes)
        object.__setattr__(self, "_one", [pack([p]) for p in self.primitives])

    @property
    def bounds(self) -> np.ndarray:
        """(2, 3) float64 min and max corner of all primitives, world frame, metres."""
        return np.stack([np.min([lo for lo, _ in self._boxes], axis=0),
                         np.max([hi for _, hi in self._boxes], axis=0)])

    def nearest_surface(self, points: np.ndarray, margin: float = 0.1) -> SurfaceQuery:
        """Nearest primitive surface to each point, exactly.

        Each primitive is only measured against the points inside its bounding box grown
        by ``margin`` metres; points left farther than ``margin`` from every surface (rare:
        map points lie on surfaces) are measured against all primitives. A primitive whose
        surface is nearer than the best found so far (<= margin) always has the point
        inside its grown box, so the answer equals brute force over all primitives.

        Args:
            points: (P, 3) float, world frame, metres.
        """
        points = np.asarray(points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"points must be (P, 3), got {points.shape}")
        best = np.full(len(points), np.inf)
        prim = np.zeros(len(points), dtype=np.int64)
        for j, (lo, hi) in enumerate(self._boxes):
            near = np.flatnonzero(np.all((points >= lo - margin) & (points <= hi + margin), 1))
            if len(near):
                d = np.abs(signed_distance(self._one[j], points[near]))[:, 0]
                closer = d < best[near]
                best[near[closer]], prim[near[closer]] = d[closer], j
        far = np.flatnonzero(best > margin)
        for start in range(0, len(far), 4096):
            idx = far[start:start + 4096]
            d = np.abs(signed_distance(self.arrays, points[idx]))  # (p, N)
            prim[idx], best[idx] = d.argmin(axis=1), d.min(axis=1)
        return SurfaceQuery(self.arrays.label[prim], self.arrays.instance[prim], prim, best)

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


def make_scene(rng: np.random.Generator, room_type: str | None = None,
               outside_rng: np.random.Generator | None = None) -> Scene:
    """A random furnished room (``room_type`` drawn when ``None``) and its lighting;
    ``outside_rng``: with objects outside the 20 classes too (generator version 3)."""
    if room_type is None:
        room_type = str(rng.choice(ROOM_TYPES))
    room = build_room(rng, room_type, outside_rng)
    light = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), 1.0])
    return Scene(
        room_type=room.room_type,
        size=room.size,
        primitives=tuple(room.primitives),
        light=light / np.linalg.norm(light),
        ambient=float(rng.uniform(0.3, 0.5)),
    )
