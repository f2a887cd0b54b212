"""Room programs: what a bedroom, office, living room, kitchen or bathroom holds, and where.

:func:`build_room` draws a room size, the shell (floor, walls, optional ceiling), a door,
windows with curtains, furniture placed by the room type's program, and pictures on the
free wall space, all from one random generator.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np

from fapc.data.synthetic import fixtures, furniture, outliers, walls
from fapc.data.synthetic.clutter import dress
from fapc.data.synthetic.layout import Layout
from fapc.data.synthetic.parts import Item, Placement
from fapc.data.synthetic.primitives import Primitive

ROOM_TYPES: tuple[str, ...] = ("bedroom", "office", "living_room", "kitchen", "bathroom")

# room type -> ((Lx range), (Ly range)) interior size, metres
_SIZES = {
    "bedroom": ((3.2, 5.0), (3.0, 4.5)),
    "office": ((3.6, 6.5), (3.2, 5.5)),
    "living_room": ((4.0, 6.5), (3.5, 5.5)),
    "kitchen": ((3.0, 5.0), (2.8, 4.5)),
    "bathroom": ((2.2, 3.2), (2.0, 3.0)),
}


class Room(NamedTuple):
    """A furnished room."""

    room_type: str
    size: np.ndarray  # (3,) float64 interior Lx, Ly, Lz, metres (interior starts at 0)
    primitives: list[Primitive]


def _door(lay: Layout) -> None:
    item = walls.door(lay.rng)
    for _ in range(20):
        wall = int(lay.rng.integers(0, 4))
        length = lay.wall_length(wall)
        if length < 2 * item.half_x + 0.2:
            continue
        s = lay.rng.uniform(item.half_x + 0.1, length - item.half_x - 0.1)
        where = lay.on_wall(wall, s, 0.0)
        if lay.try_at(item, where, margin=0.0, space=lay.on_wall(wall, s, item.half_y)):
            swing = lay.on_wall(wall, s, 0.45)
            box = lay.box_of(Item("swing", item.half_x, 0.45, 2.1), swing)
            lay.reserve(box)
            return


def _windows(lay: Layout, count: int, curtain_p: float, sill: tuple[float, float]) -> None:
    for _ in range(count):
        hw = lay.rng.uniform(0.35, 0.9)
        low = lay.rng.uniform(*sill)
        top = min(lay.rng.uniform(1.9, 2.3), lay.size[2] - 0.15)
        if top - low < 0.4:
            continue
        where = _wall_item(lay, walls.window(lay.rng, hw, top - low), low)
        if where is None or lay.rng.random() > curtain_p:
            continue
        bottom = 0.02 if lay.rng.random() < 0.6 else max(low - 0.15, 0.3)
        cur = walls.curtains(lay.rng, hw, min(top + 0.1, lay.size[2] - 0.02), bottom)
        window_box = lay.boxes.pop()  # curtains hang over their own window, nothing else
        at = Placement(where.x, where.y, where.yaw, 0.0)
        lay.try_at(cur, at, margin=0.0, space=lay.in_front(at, cur.half_y))
        lay.reserve(window_box)


def _wall_item(lay: Layout, item: Item, z: float, tries: int = 30) -> Placement | None:
    """A thin item on a wall at height ``z`` (its own heights are relative to ``z``)."""
    for _ in range(tries):
        wall = int(lay.rng.integers(0, 4))
        length = lay.wall_length(wall)
        if length < 2 * item.half_x + 0.1:
            continue
        s = lay.rng.uniform(item.half_x + 0.05, length - item.half_x - 0.05)
        where = lay.on_wall(wall, s, 0.0, z)
        if lay.try_at(item, where, margin=0.0, space=lay.on_wall(wall, s, item.half_y, z)):
            return where
    return None


def _decorate(lay: Layout, pictures: int) -> None:
    for _ in range(pictures):
        item = walls.picture(lay.rng)
        z = lay.rng.uniform(1.1, 1.9) - item.height / 2
        _wall_item(lay, item, max(z, 0.9))


def _with_chair(lay: Layout, desk_at: Placement | None, desk_hy: float) -> None:
    if desk_at is None:
        return
    chair = furniture.chair(lay.rng)
    dist = desk_hy + chair.half_y + lay.rng.uniform(0.03, 0.3)
    where = lay.in_front(desk_at, dist, lay.rng.uniform(-0.2, 0.2), np.pi + lay.rng.normal(0, 0.3))
    lay.try_at(chair, where, margin=0.0)


def _dining(lay: Layout, rng: np.random.Generator, chairs: int) -> None:
    table = dress(furniture.table(rng), rng)
    at = lay.free_standing(table, border=0.6)
    if at is None:
        return
    sides = [(0.0, table.half_y), (np.pi, table.half_y),
             (np.pi / 2, table.half_x), (-np.pi / 2, table.half_x)]
    order = rng.permutation(4)
    for k in order[:chairs]:
        angle, reach = sides[k]
        chair = furniture.chair(rng)
        side = Placement(at.x, at.y, at.yaw + angle)
        dist = reach + chair.half_y + rng.uniform(0.03, 0.25)
        where = lay.in_front(side, dist, rng.uniform(-0.1, 0.1), np.pi + rng.normal(0, 0.2))
        lay.try_at(chair, where, margin=0.0)


def _bedroom(lay: Layout, rng: np.random.Generator) -> None:
    bed = furniture.bed(rng)
    at = lay.against_wall(bed)
    if at is not None:
        for side in (-1, 1):
            if rng.random() < 0.7:
                stand = dress(fixtures.night_stand(rng), rng)
                offset = side * (bed.half_x + stand.half_x + 0.05)
                where = lay.in_front(at, stand.half_y - bed.half_y, offset)
                lay.try_at(stand, where, margin=0.0)
    for _ in range(int(rng.integers(1, 3))):
        lay.against_wall(dress(furniture.cabinet(rng), rng, 0.4))
    if rng.random() < 0.5:
        d = dress(furniture.desk(rng), rng, 0.7)
        _with_chair(lay, lay.against_wall(d), d.half_y)
    if rng.random() < 0.4:
        lay.against_wall(furniture.bookshelf(rng))
    if rng.random() < 0.4:
        lay.against_wall(fixtures.other_furniture(rng))
    if rng.random() < 0.3:
        lay.free_standing(furniture.chair(rng), aligned=False)


def _office(lay: Layout, rng: np.random.Generator) -> None:
    for _ in range(int(rng.integers(1, 4))):
        d = dress(furniture.desk(rng), rng, 0.7)
        _with_chair(lay, lay.against_wall(d), d.half_y)
    for _ in range(int(rng.integers(1, 3))):
        lay.against_wall(furniture.bookshelf(rng))
    for _ in range(int(rng.integers(0, 3))):
        lay.against_wall(dress(furniture.cabinet(rng), rng, 0.4))
    if rng.random() < 0.4:
        _dining(lay, rng, int(rng.integers(2, 5)))
    for _ in range(int(rng.integers(1, 3))):
        lay.against_wall(fixtures.other_furniture(rng))
    if rng.random() < 0.2:
        lay.against_wall(furniture.sofa(rng))
    if rng.random() < 0.5:
        board = walls.whiteboard(rng)
        _wall_item(lay, board, 0.9)


def _living_room(lay: Layout, rng: np.random.Generator) -> None:
    for k in range(int(rng.integers(1, 3))):
        sofa = furniture.sofa(rng)
        at = lay.against_wall(sofa)
        if at is not None and k == 0:
            table = dress(furniture.table(rng, coffee=True), rng)
            where = lay.in_front(at, sofa.half_y + rng.uniform(0.35, 0.55) + table.half_y)
            lay.try_at(table, where, margin=0.0)
    for _ in range(int(rng.integers(0, 3))):
        lay.against_wall(furniture.bookshelf(rng))
    if rng.random() < 0.5:
        lay.against_wall(dress(furniture.cabinet(rng, tall=False), rng, 0.4))
    if rng.random() < 0.4:
        _dining(lay, rng, int(rng.integers(2, 5)))
    for _ in range(int(rng.integers(0, 3))):
        lay.free_standing(furniture.chair(rng), aligned=False, border=0.3)
    for _ in range(int(rng.integers(1, 3))):
        lay.against_wall(fixtures.other_furniture(rng))


def _kitchen(lay: Layout, rng: np.random.Generator) -> None:
    wall = None
    for attempt in range(8):  # a run of counters along one wall, shorter if it won't fit
        wall = int(rng.integers(0, 4))
        length = lay.wall_length(wall) * rng.uniform(0.5, 0.85) * 0.9**attempt
        run = dress(fixtures.kitchen_counter(rng, max(length, 1.0), rng.random() < 0.7), rng, 0.4)
        if lay.against_wall(run, walls=(wall,), tries=10) is not None:
            break
    if wall is not None and rng.random() < 0.4:
        side = (wall + 1) % 4
        run2 = fixtures.kitchen_counter(rng, lay.wall_length(side) * rng.uniform(0.3, 0.5), False)
        dress(run2, rng, 0.4)
        lay.against_wall(run2, walls=(side, (wall + 3) % 4))
    lay.against_wall(fixtures.refrigerator(rng))
    if rng.random() < 0.7:
        _dining(lay, rng, int(rng.integers(1, 5)))
    if rng.random() < 0.4:
        lay.against_wall(furniture.cabinet(rng, tall=True))
    if rng.random() < 0.5:
        lay.against_wall(fixtures.other_furniture(rng))


def _bathroom(lay: Layout, rng: np.random.Generator) -> None:
    if rng.random() < 0.85:
        lay.against_wall(fixtures.bathtub_with_curtain(rng), corner=True)
    lay.against_wall(fixtures.toilet(rng))
    lay.against_wall(fixtures.bathroom_sink(rng))
    if rng.random() < 0.4:
        lay.against_wall(dress(furniture.cabinet(rng), rng, 0.4))
    if rng.random() < 0.4:
        lay.against_wall(fixtures.other_furniture(rng, kinds=(0, 1, 2)))


_PROGRAMS: dict[str, Callable[[Layout, np.random.Generator], None]] = {
    "bedroom": _bedroom,
    "office": _office,
    "living_room": _living_room,
    "kitchen": _kitchen,
    "bathroom": _bathroom,
}


def build_room(rng: np.random.Generator, room_type: str,
               outside_rng: np.random.Generator | None = None) -> Room:
    """A furnished room of ``room_type`` (one of :data:`ROOM_TYPES`).

    ``outside_rng`` (generator version 3): then also objects outside the 20 classes
    (:mod:`.outliers`), drawn from it once the room is complete, so ``rng`` draws
    exactly what it draws without them."""
    if room_type not in _PROGRAMS:
        raise ValueError(f"room_type must be one of {ROOM_TYPES}, got {room_type!r}")
    (x0, x1), (y0, y1) = _SIZES[room_type]
    size = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1), rng.uniform(2.5, 3.0)])
    lay = Layout(rng, size)
    lay.primitives.extend(walls.shell(rng, size, ceiling=rng.random() < 0.75, first_instance=1))
    lay.next_instance = max(p.instance for p in lay.primitives) + 1
    _door(lay)
    bath = room_type == "bathroom"
    windows = int(rng.integers(0, 2) if bath else rng.integers(1, 3))
    _windows(lay, windows, 0.3 if room_type in ("kitchen", "bathroom") else 0.85,
             (1.2, 1.5) if bath else (0.6, 1.0))
    _PROGRAMS[room_type](lay, rng)
    _decorate(lay, int(rng.integers(0, 2) if bath else rng.integers(1, 5)))
    if outside_rng is not None:
        lay.rng = outside_rng
        outliers.add_outside_objects(lay, room_type)
    return Room(room_type, size, lay.primitives)
