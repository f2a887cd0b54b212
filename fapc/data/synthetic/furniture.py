"""Procedural furniture: tables, desks, chairs, sofas, beds, cabinets, bookshelves, ...

Each builder draws plausible dimensions and materials from ``rng`` and returns an
:class:`~fapc.data.synthetic.parts.Item` in its local frame (front = +y).
"""

from __future__ import annotations

import numpy as np

from fapc.data.synthetic.materials import random_material
from fapc.data.synthetic.parts import Item
from fapc.data.synthetic.primitives import rotation_x


def _legs(item: Item, hx: float, hy: float, top: float, size: float, label: str, mat,
          round_legs: bool) -> None:
    """Four legs from the floor to ``top`` at the corners of a (hx, hy) rectangle."""
    for sx in (-1, 1):
        for sy in (-1, 1):
            cx, cy = sx * (hx - size), sy * (hy - size)
            if round_legs:
                item.cylinder((cx, cy, top / 2), size * 0.6, top / 2, label, mat)
            else:
                item.box((cx, cy, top / 2), (size / 2, size / 2, top / 2), label, mat)


def table(rng: np.random.Generator, coffee: bool = False) -> Item:
    """A dining table (or a low coffee table), rectangular or round."""
    height = rng.uniform(0.35, 0.48) if coffee else rng.uniform(0.71, 0.78)
    top_mat, leg_mat = random_material(rng, "table"), random_material(rng, "table")
    thick = rng.uniform(0.025, 0.05)
    if rng.random() < 0.25:
        r = rng.uniform(0.35, 0.6)
        item = Item("table", r, r, height)
        item.cylinder((0, 0, height - thick / 2), r, thick / 2, "table", top_mat)
        item.cylinder((0, 0, (height - thick) / 2), rng.uniform(0.03, 0.06),
                      (height - thick) / 2, "table", leg_mat)
        item.cylinder((0, 0, 0.015), r * rng.uniform(0.4, 0.6), 0.015, "table", leg_mat)
        item.tops.append((-r * 0.7, r * 0.7, -r * 0.4, r * 0.4, height))
        return item
    hx = rng.uniform(0.4, 0.6) if coffee else rng.uniform(0.4, 0.9)
    hy = rng.uniform(0.22, 0.35) if coffee else rng.uniform(0.3, 0.5)
    item = Item("table", hx, hy, height)
    item.box((0, 0, height - thick / 2), (hx, hy, thick / 2), "table", top_mat)
    _legs(item, hx, hy, height - thick, rng.uniform(0.035, 0.07), "table", leg_mat,
          rng.random() < 0.3)
    if coffee and rng.random() < 0.5:  # lower shelf
        item.box((0, 0, 0.12), (hx * 0.9, hy * 0.9, 0.012), "table", top_mat)
    item.tops.append((-hx + 0.05, hx - 0.05, -hy + 0.05, hy - 0.05, height))
    return item


def desk(rng: np.random.Generator) -> Item:
    """A desk: top on legs or panels, often with a drawer pedestal, modesty panel."""
    hx, hy, height = rng.uniform(0.5, 0.8), rng.uniform(0.28, 0.4), rng.uniform(0.72, 0.77)
    mat = random_material(rng, "desk")
    thick = rng.uniform(0.025, 0.04)
    item = Item("desk", hx, hy, height)
    item.box((0, 0, height - thick / 2), (hx, hy, thick / 2), "desk", mat)
    top = height - thick
    if rng.random() < 0.5:
        for sx in (-1, 1):
            item.block((sx * hx - 0.02 if sx > 0 else -hx, sx * hx if sx > 0 else -hx + 0.02),
                       (-hy, hy), (0, top), "desk", mat)
    else:
        _legs(item, hx, hy, top, rng.uniform(0.035, 0.06), "desk", random_material(rng, "desk"),
              rng.random() < 0.4)
    if rng.random() < 0.7:
        side = rng.choice([-1, 1])
        w = rng.uniform(0.35, 0.45)
        x0 = side * hx - side * w
        item.block((min(x0, side * hx), max(x0, side * hx)), (-hy + 0.03, hy - 0.03),
                   (0.02, top), "desk", mat)
        for k in range(3):  # drawer fronts
            z = 0.08 + k * (top - 0.1) / 3
            item.block((min(x0, side * hx) + 0.02, max(x0, side * hx) - 0.02),
                       (hy - 0.03, hy - 0.015), (z, z + (top - 0.1) / 3 - 0.02), "desk", mat)
    if rng.random() < 0.5:
        item.block((-hx + 0.05, hx - 0.05), (-hy + 0.02, -hy + 0.04), (0.3, top), "desk", mat)
    item.tops.append((-hx + 0.05, hx - 0.05, -hy + 0.03, hy - 0.05, height))
    return item


def chair(rng: np.random.Generator) -> Item:
    """A chair with seat, back and legs (four legs, or an office chair's pedestal)."""
    s = rng.uniform(0.2, 0.26)
    seat_z, seat_t = rng.uniform(0.42, 0.5), rng.uniform(0.03, 0.08)
    back_h = rng.uniform(0.3, 0.5)
    mat = random_material(rng, "chair")
    leg_mat = mat if rng.random() < 0.5 else random_material(rng, "chair")
    item = Item("chair", s, s, seat_z + back_h)
    item.box((0, 0, seat_z - seat_t / 2), (s, s, seat_t / 2), "chair", mat)
    if rng.random() < 0.3:  # office chair
        item.cylinder((0, 0, (seat_z - seat_t) / 2), 0.025, (seat_z - seat_t) / 2, "chair",
                      leg_mat)
        item.cylinder((0, 0, 0.04), rng.uniform(0.24, 0.3), 0.03, "chair", leg_mat)
    else:
        _legs(item, s, s, seat_z - seat_t, rng.uniform(0.025, 0.045), "chair", leg_mat,
              rng.random() < 0.4)
    tilt = rng.uniform(0.02, 0.2)  # the back leans backwards (top towards -y)
    back_t = rng.uniform(0.02, 0.05)
    centre_z = seat_z + back_h / 2
    item.box((0, -s + back_t, centre_z),
             (s * rng.uniform(0.8, 1.0), back_t, back_h / 2), "chair", mat,
             rotation=rotation_x(tilt))
    if rng.random() < 0.25:  # arm rests
        for sx in (-1, 1):
            item.box((sx * (s - 0.02), 0, seat_z + 0.2), (0.02, s * 0.8, 0.015), "chair", leg_mat)
            item.box((sx * (s - 0.02), s * 0.5, seat_z + 0.1), (0.015, 0.015, 0.1), "chair",
                     leg_mat)
    return item


def sofa(rng: np.random.Generator) -> Item:
    """A sofa: base, seat cushions, back and arm rests."""
    hx, hy = rng.uniform(0.75, 1.2), rng.uniform(0.4, 0.5)
    base_h, seat_h = rng.uniform(0.2, 0.3), rng.uniform(0.12, 0.18)
    back_h, arm_h = rng.uniform(0.75, 0.95), rng.uniform(0.55, 0.68)
    arm_w, back_t = rng.uniform(0.1, 0.2), rng.uniform(0.15, 0.25)
    mat = random_material(rng, "sofa")
    item = Item("sofa", hx, hy, back_h)
    item.block((-hx, hx), (-hy, hy), (0.08, base_h + 0.08), "sofa", mat)
    feet = random_material(rng, "sofa")
    _legs(item, hx, hy, 0.08, 0.05, "sofa", feet, rng.random() < 0.5)
    n = int(rng.integers(1, 4))
    inner = hx - arm_w
    for k in range(n):
        x0 = -inner + 2 * inner * k / n
        item.block((x0 + 0.01, x0 + 2 * inner / n - 0.01), (-hy + back_t, hy),
                   (base_h + 0.08, base_h + 0.08 + seat_h), "sofa", mat)
    item.block((-hx, hx), (-hy, -hy + back_t), (base_h + 0.08, back_h), "sofa", mat)
    for sx in (-1, 1):
        item.block((-hx, -hx + arm_w) if sx < 0 else (hx - arm_w, hx), (-hy, hy),
                   (base_h + 0.08, arm_h), "sofa", mat)
    return item


def bed(rng: np.random.Generator) -> Item:
    """A bed: frame, mattress, headboard (at -y, against the wall), pillows."""
    hx = rng.choice([rng.uniform(0.45, 0.55), rng.uniform(0.7, 0.95)])
    hy = rng.uniform(0.98, 1.08)
    frame_h, mattress = rng.uniform(0.2, 0.35), rng.uniform(0.18, 0.28)
    head_h = rng.uniform(0.8, 1.25)
    frame_mat, sheet = random_material(rng, "bed"), random_material(rng, "bed")
    item = Item("bed", hx, hy, head_h)
    item.block((-hx, hx), (-hy + 0.05, hy), (0.05, frame_h), "bed", frame_mat)
    _legs(item, hx, hy, 0.05, 0.06, "bed", frame_mat, False)
    item.block((-hx + 0.02, hx - 0.02), (-hy + 0.07, hy - 0.02),
               (frame_h, frame_h + mattress), "bed", sheet)
    item.block((-hx, hx), (-hy, -hy + 0.06), (0, head_h), "bed", frame_mat)
    if rng.random() < 0.4:
        item.block((-hx, hx), (hy - 0.05, hy), (0, frame_h + rng.uniform(0.05, 0.3)), "bed",
                   frame_mat)
    if rng.random() < 0.6:  # blanket over the lower part
        item.block((-hx, hx), (-hy * 0.2, hy - 0.01),
                   (frame_h + mattress, frame_h + mattress + 0.03), "bed",
                   random_material(rng, "bed"))
    n_pillows = 1 if hx < 0.6 else 2
    pillow = random_material(rng, "bed")
    top = frame_h + mattress
    for k in range(n_pillows):
        cx = 0.0 if n_pillows == 1 else (-hx / 2 if k == 0 else hx / 2)
        item.box((cx, -hy + 0.3, top + 0.06), (min(0.33, hx * 0.45), 0.2, 0.06), "pillow",
                 pillow, group=1 + k)
    return item


def cabinet(rng: np.random.Generator, tall: bool | None = None) -> Item:
    """A cabinet or wardrobe: body, door panels and handles."""
    tall = rng.random() < 0.4 if tall is None else tall
    hx, hy = rng.uniform(0.3, 0.6), rng.uniform(0.2, 0.3)
    height = rng.uniform(1.6, 2.1) if tall else rng.uniform(0.6, 1.0)
    mat = random_material(rng, "cabinet")
    item = Item("cabinet", hx, hy, height)
    item.block((-hx, hx), (-hy, hy - 0.02), (0.0, height), "cabinet", mat)
    doors = 1 if hx < 0.4 else 2
    handle = random_material(rng, "cabinet")
    for k in range(doors):
        x0 = -hx + 2 * hx * k / doors
        x1 = x0 + 2 * hx / doors
        item.block((x0 + 0.01, x1 - 0.01), (hy - 0.02, hy), (0.03, height - 0.03), "cabinet", mat)
        hxp = x1 - 0.05 if k == 0 else x0 + 0.05
        item.block((hxp - 0.01, hxp + 0.01), (hy, hy + 0.025),
                   (height * 0.5 - 0.08, height * 0.5 + 0.08), "cabinet", handle)
    if height < 1.2:
        item.tops.append((-hx + 0.03, hx - 0.03, -hy + 0.03, hy - 0.05, height))
    return item


def bookshelf(rng: np.random.Generator) -> Item:
    """An open bookshelf: sides, top, back, shelves and books (NYU40 books)."""
    hx, hy, height = rng.uniform(0.3, 0.6), rng.uniform(0.13, 0.2), rng.uniform(1.1, 2.0)
    t = rng.uniform(0.015, 0.03)
    mat = random_material(rng, "bookshelf")
    item = Item("bookshelf", hx, hy, height)
    for sx in (-1, 1):
        item.block((-hx, -hx + t) if sx < 0 else (hx - t, hx), (-hy, hy), (0, height),
                   "bookshelf", mat)
    item.block((-hx, hx), (-hy, -hy + 0.01), (0, height), "bookshelf", mat)
    n = int(rng.integers(3, 6))
    for k in range(n + 1):
        z = 0.05 + k * (height - 0.05 - t) / n
        item.block((-hx + t, hx - t), (-hy + 0.01, hy), (z, z + t), "bookshelf", mat)
        if k < n and rng.random() < 0.7:
            _books(rng, item, -hx + t, hx - t, z + t, (height - 0.05) / n - t, hy, k + 1)
    return item


def _books(rng: np.random.Generator, item: Item, x0: float, x1: float, z: float, gap: float,
           hy: float, group: int) -> None:
    """A row of books on a shelf from x0 to x1 with clear height ``gap``."""
    x = x0 + rng.uniform(0.0, 0.2)
    mat = random_material(rng, "books")
    while x < x1 - 0.03:
        w = rng.uniform(0.015, 0.05)
        if rng.random() < 0.15:
            x += rng.uniform(0.05, 0.2)
            continue
        h = min(gap - 0.01, rng.uniform(0.15, 0.3))
        depth = rng.uniform(0.6, 0.95) * (hy * 2 - 0.03)
        item.block((x, min(x + w, x1)), (-hy + 0.015, -hy + 0.015 + depth), (z, z + h), "books",
                   mat, group=group)
        x += w + 0.002
