"""Small objects on the free surfaces of furniture: cups, boxes, books, lamps, monitors.

None of them is one of the 20 benchmark classes (NYU40 otherprop, box, books, lamp), so
they only hide parts of the furniture, as clutter does in real scans.
"""

from __future__ import annotations

import numpy as np

from fapc.data.synthetic.materials import random_material
from fapc.data.synthetic.parts import Item

_GROUP = 500  # clutter instance groups start here, clear of the builders' groups


def _cup(item: Item, rng: np.random.Generator, x: float, y: float, z: float, room: float,
         group: int) -> float:
    r = min(room, rng.uniform(0.03, 0.07))
    h = rng.uniform(0.08, 0.3)
    item.cylinder((x, y, z + h / 2), r, h / 2, "otherprop", random_material(rng, "otherprop"),
                  group)
    return h


def _box(item: Item, rng: np.random.Generator, x: float, y: float, z: float, room: float,
         group: int) -> float:
    hx, hy = min(room, rng.uniform(0.04, 0.15)), rng.uniform(0.04, 0.12)
    h = rng.uniform(0.03, 0.2)
    label = str(rng.choice(["box", "books", "otherprop"]))
    item.box((x, y, z + h / 2), (hx, hy, h / 2), label, random_material(rng, label), group)
    return h


def _lamp(item: Item, rng: np.random.Generator, x: float, y: float, z: float, room: float,
          group: int) -> float:
    r = min(room, rng.uniform(0.08, 0.14))
    pole = rng.uniform(0.2, 0.35)
    metal, shade = random_material(rng, "lamp"), random_material(rng, "lamp")
    item.cylinder((x, y, z + 0.01), r * 0.7, 0.01, "lamp", metal, group)
    item.cylinder((x, y, z + pole / 2), 0.012, pole / 2, "lamp", metal, group)
    item.cylinder((x, y, z + pole + 0.08), r, 0.08, "lamp", shade, group)
    return pole + 0.16


def _monitor(item: Item, rng: np.random.Generator, x: float, y: float, z: float, room: float,
             group: int) -> float:
    hw, h = min(room, rng.uniform(0.2, 0.32)), rng.uniform(0.28, 0.4)
    dark = random_material(rng, "dark")
    item.box((x, y - 0.05, z + 0.01), (0.1, 0.08, 0.01), "otherprop", dark, group)
    item.box((x, y - 0.08, z + 0.12), (0.025, 0.015, 0.11), "otherprop", dark, group)
    item.box((x, y - 0.05, z + 0.1 + h / 2), (hw, 0.015, h / 2), "otherprop", dark, group)
    return 0.1 + h


_KINDS = (_cup, _box, _box, _lamp, _monitor)


def dress(item: Item, rng: np.random.Generator, density: float = 0.6) -> Item:
    """Put a few small objects on ``item``'s free surfaces (``item.tops``), in slots along
    x so they never overlap; raises ``item.height`` to cover them. Returns ``item``."""
    group = _GROUP
    for x0, x1, y0, y1, z in item.tops:
        slots = max(int((x1 - x0) / 0.3), 1)
        width = (x1 - x0) / slots
        for k in range(slots):
            if rng.random() > density:
                continue
            room = width / 2 - 0.01
            x = x0 + (k + 0.5) * width
            y = rng.uniform(y0 + 0.07, y1 - 0.07) if y1 - y0 > 0.14 else (y0 + y1) / 2
            kind = _KINDS[int(rng.integers(0, 3 if item.name != "desk" else 5))]
            if item.name == "night stand" and rng.random() < 0.6:
                kind = _lamp
            if kind is _monitor and (room < 0.2 or y1 - y0 < 0.3):
                kind = _box
            item.height = max(item.height, z + kind(item, rng, x, y, z, room, group))
            group += 1
    return item
