"""Things that are not the 20 classes (generator version 3): plants, people, bags, boxes,
floor lamps on the floor; monitors, plants, boxes and bags on desks, tables, cabinets and
bookshelves.

Each is labelled with the NYU40 id ScanNet gives it (``scannetv2-labels.combined.tsv``:
plant and monitor -> 40 otherprop, person -> 31, bag/backpack -> 37, box -> 29, lamp ->
35), all of which map to "no label" in the 20-class benchmark. They are drawn from their
own generator after the room of version 2 is complete, so a version-3 room holds every
primitive of the version-2 room with the same seed, and these on top of it.
"""

from __future__ import annotations

import colorsys

import numpy as np

from fapc.data.synthetic.layout import Layout
from fapc.data.synthetic.materials import random_material
from fapc.data.synthetic.parts import Item, Placement
from fapc.data.synthetic.primitives import NOISE, PLAIN, Material, yaw_matrix

_CLUTTER_GROUP = 500  # clutter.dress's part groups start here: parts standing on tops


def _hsv(rng: np.random.Generator, h, s, v) -> tuple[float, float, float]:
    rgb = colorsys.hsv_to_rgb(rng.uniform(*h) % 1.0, rng.uniform(*s), rng.uniform(*v))
    return (float(rgb[0]), float(rgb[1]), float(rgb[2]))


def _foliage(rng: np.random.Generator) -> Material:
    base = _hsv(rng, (0.2, 0.4), (0.4, 0.9), (0.15, 0.6))
    return Material(base, tuple(c * 0.6 for c in base), NOISE, float(rng.uniform(0.02, 0.06)))


def plant(rng: np.random.Generator, small: bool = False) -> Item:
    """A potted plant: a pot and a crown of leaf blocks at random yaws (otherprop)."""
    r = rng.uniform(0.06, 0.1) if small else rng.uniform(0.12, 0.22)
    pot_h = rng.uniform(0.08, 0.15) if small else rng.uniform(0.2, 0.4)
    crown = rng.uniform(0.15, 0.35) if small else rng.uniform(0.4, 1.1)
    item = Item("plant", r * 1.6, r * 1.6, pot_h + crown)
    item.cylinder((0, 0, pot_h / 2), r, pot_h / 2, "otherprop", random_material(rng, "dark"))
    leaf = _foliage(rng)
    for _ in range(int(rng.integers(4, 9))):
        z = pot_h + rng.uniform(0.2, 0.8) * crown
        half = (rng.uniform(0.3, 0.6) * r * 1.5, rng.uniform(0.02, 0.05), rng.uniform(0.1, 0.25)
                * crown)
        half = (half[0], half[1], min(half[2], z - pot_h + 0.01, pot_h + crown - z + 0.01))
        item.box((rng.normal(0, r * 0.3), rng.normal(0, r * 0.3), z), half, "otherprop", leaf,
                 rotation=yaw_matrix(rng.uniform(0, np.pi)))
    return item


def person(rng: np.random.Generator) -> Item:
    """A standing person-sized shape: legs, torso, arms, head (NYU40 person)."""
    h = rng.uniform(1.55, 1.9)
    clothes, trousers = random_material(rng, "fabric"), random_material(rng, "fabric")
    skin = Material(_hsv(rng, (0.02, 0.1), (0.2, 0.6), (0.3, 0.9)), texture=PLAIN)
    w, d = h * rng.uniform(0.11, 0.14), h * rng.uniform(0.06, 0.08)
    item = Item("person", w + 0.08, d + 0.05, h)
    leg = 0.47 * h
    for sx in (-1, 1):
        item.box((sx * w * 0.45, 0, leg / 2), (w * 0.4, d * 0.8, leg / 2), "person", trousers)
        item.cylinder((sx * (w + 0.04), 0, leg + 0.17 * h), 0.04, 0.16 * h, "person", clothes)
    item.box((0, 0, leg + 0.18 * h), (w, d, 0.18 * h), "person", clothes)
    item.cylinder((0, 0, h - 0.065 * h), 0.055 * h, 0.065 * h, "person", skin)
    return item


def bag(rng: np.random.Generator) -> Item:
    """A bag or backpack standing on its base (NYU40 bag)."""
    hx, hy, h = rng.uniform(0.12, 0.22), rng.uniform(0.06, 0.14), rng.uniform(0.2, 0.45)
    item = Item("bag", hx, hy, h)
    mat = random_material(rng, "fabric")
    item.block((-hx, hx), (-hy, hy), (0, h), "bag", mat)
    item.block((-hx * 0.6, hx * 0.6), (hy, hy + 0.03), (h * 0.15, h * 0.6), "bag", mat)
    return item


def box_stack(rng: np.random.Generator, small: bool = False) -> Item:
    """One to three cardboard boxes stacked (NYU40 box)."""
    hx = rng.uniform(0.05, 0.15) if small else rng.uniform(0.15, 0.35)
    hy = hx * rng.uniform(0.6, 1.0)
    item = Item("box", hx, hy, 0.0)
    z = 0.0
    for k in range(1 if small else int(rng.integers(1, 4))):
        h = rng.uniform(0.05, 0.15) if small else rng.uniform(0.15, 0.4)
        s = 1.0 - 0.15 * k
        cardboard = Material(_hsv(rng, (0.07, 0.11), (0.35, 0.6), (0.45, 0.8)), texture=PLAIN)
        item.block((-hx * s, hx * s), (-hy * s, hy * s), (z, z + h), "box", cardboard, group=k)
        z += h
    item.height = z
    return item


def floor_lamp(rng: np.random.Generator) -> Item:
    """A floor lamp: base, pole, shade (NYU40 lamp)."""
    h, r = rng.uniform(1.3, 1.8), rng.uniform(0.15, 0.25)
    metal, shade = random_material(rng, "lamp"), random_material(rng, "lamp")
    item = Item("lamp", r, r, h)
    item.cylinder((0, 0, 0.015), r * 0.8, 0.015, "lamp", metal)
    item.cylinder((0, 0, h / 2), 0.015, h / 2, "lamp", metal)
    item.cylinder((0, 0, h - 0.12), r, 0.12, "lamp", shade)
    return item


def monitor(rng: np.random.Generator) -> Item:
    """A computer screen on a foot, dark or showing a bright picture (otherprop)."""
    hw, h = rng.uniform(0.2, 0.36), rng.uniform(0.26, 0.42)
    frame = random_material(rng, "dark")
    if rng.random() < 0.5:  # switched on
        screen = Material(_hsv(rng, (0, 1), (0.1, 0.6), (0.6, 1.0)),
                          _hsv(rng, (0, 1), (0.1, 0.8), (0.2, 0.9)), NOISE,
                          float(rng.uniform(0.01, 0.05)))
    else:
        screen = frame
    item = Item("monitor", hw, 0.1, 0.12 + h)
    item.block((-0.1, 0.1), (-0.1, 0.06), (0.0, 0.015), "otherprop", frame)
    item.block((-0.025, 0.025), (-0.06, -0.03), (0.015, 0.14), "otherprop", frame)
    item.block((-hw, hw), (-0.03, 0.0), (0.12, 0.12 + h), "otherprop", frame)
    item.block((-hw + 0.015, hw - 0.015), (0.0, 0.004), (0.135, 0.105 + h), "otherprop", screen)
    return item


# floor objects by room type: (builder, weight)
_FLOOR = {
    "bedroom": ((plant, 2), (bag, 3), (box_stack, 2), (person, 1), (floor_lamp, 1)),
    "office": ((plant, 3), (bag, 2), (box_stack, 3), (person, 2), (floor_lamp, 1)),
    "living_room": ((plant, 3), (bag, 1), (box_stack, 1), (person, 2), (floor_lamp, 2)),
    "kitchen": ((plant, 1), (bag, 2), (box_stack, 2), (person, 2)),
    "bathroom": ((plant, 1), (bag, 1), (box_stack, 1)),
}
_COUNTS = {"bedroom": (1, 4), "office": (2, 6), "living_room": (2, 5), "kitchen": (1, 4),
           "bathroom": (0, 2)}
_ON_TOP = ("desk", "table", "cabinet", "night stand", "counter", "bookshelf")


def _choose(rng: np.random.Generator, table) -> object:
    weights = np.array([w for _, w in table], float)
    return table[int(rng.choice(len(table), p=weights / weights.sum()))][0]


def add_outside_objects(lay: Layout, room_type: str) -> None:
    """Objects outside the 20 classes in a furnished room, drawn from ``lay.rng``: on the
    floor where they fit, and on the free parts of furniture tops."""
    rng = lay.rng
    placed = list(lay.placed)  # the furniture, before these are added
    low, high = _COUNTS[room_type]
    for _ in range(int(rng.integers(low, high + 1))):
        item = _choose(rng, _FLOOR[room_type])(rng)
        if rng.random() < 0.5 or lay.free_standing(item, aligned=False, border=0.3) is None:
            lay.against_wall(item, gap=rng.uniform(0.02, 0.3))
    for item, where in placed:
        if item.name in _ON_TOP:
            _on_tops(lay, item, where, rng)


def _tops(item: Item) -> list[tuple[float, float, float, float, float]]:
    """An item's free surfaces; a bookshelf's top board too (it records none)."""
    if item.name == "bookshelf":
        return [(-item.half_x + 0.03, item.half_x - 0.03, -item.half_y + 0.02,
                 item.half_y - 0.02, item.height)]
    return list(item.tops)


def _taken(item: Item, z: float) -> list[tuple[float, float]]:
    """x ranges (local) of the clutter already standing at height ``z`` on ``item``."""
    return [(p.center[0] - p.half[0] - 0.03, p.center[0] + p.half[0] + 0.03)
            for p in item.parts
            if p.group >= _CLUTTER_GROUP and abs(p.center[2] - p.half[2] - z) < 0.03]


def _on_tops(lay: Layout, item: Item, where: Placement, rng: np.random.Generator) -> None:
    rot = yaw_matrix(where.yaw)
    for x0, x1, y0, y1, z in _tops(item):
        if y1 - y0 < 0.12 or lay.size[2] - (where.z + z) < 0.5:
            continue
        taken = _taken(item, z)
        slots = max(int((x1 - x0) / 0.45), 1)
        width = (x1 - x0) / slots
        for k in range(slots):
            lo, hi = x0 + k * width, x0 + (k + 1) * width
            if any(a < hi and lo < b for a, b in taken) or rng.random() > 0.55:
                continue
            obj = _top_object(rng, item.name, hi - lo, y1 - y0)
            if obj is None:
                continue
            x = (lo + hi) / 2
            y = float(np.clip(rng.uniform(y0, y1), y0 + obj.half_y, y1 - obj.half_y)) \
                if y1 - y0 > 2 * obj.half_y else (y0 + y1) / 2
            at = rot @ np.array([x, y, 0.0]) + np.array([where.x, where.y, 0.0])
            yaw = where.yaw + (rng.normal(0, 0.3) if obj.name != "monitor" else 0.0)
            lay.put(obj, Placement(float(at[0]), float(at[1]), float(yaw), where.z + z))


def _build_top(rng: np.random.Generator, kind: int) -> Item:
    if kind == 0:
        return plant(rng, small=True)
    if kind == 1:
        return box_stack(rng, small=True)
    return bag(rng) if kind == 2 else monitor(rng)


def _top_object(rng: np.random.Generator, host: str, width: float, depth: float):
    """Something to stand in a ``width`` x ``depth`` slot of a ``host``'s top, or None."""
    kind = 3 if host == "desk" and rng.random() < 0.6 else int(rng.integers(0, 3))
    item = _build_top(rng, kind)
    if 2 * item.half_x > width or 2 * item.half_y > depth:
        return None
    return item
