"""Kitchen and bathroom fixtures, and other furniture.

Counters with sinks in them, refrigerators, toilets, bathtubs with shower curtains,
pedestal sinks, night stands and the "other furniture" class. Local frames as in
:mod:`fapc.data.synthetic.parts` (back against the wall at -y).
"""

from __future__ import annotations

import itertools

import numpy as np

from fapc.data.synthetic.materials import random_material
from fapc.data.synthetic.parts import Item
from fapc.data.synthetic.primitives import yaw_matrix


def _basin(item: Item, x: tuple[float, float], y: tuple[float, float], z_top: float,
           depth: float, mat, group: int) -> None:
    """An open basin (bottom + 4 walls) whose rim lies at ``z_top``; label sink."""
    t = 0.012
    z0 = z_top - depth
    item.block(x, y, (z0, z0 + t), "sink", mat, group)
    item.block((x[0], x[0] + t), y, (z0, z_top), "sink", mat, group)
    item.block((x[1] - t, x[1]), y, (z0, z_top), "sink", mat, group)
    item.block(x, (y[0], y[0] + t), (z0, z_top), "sink", mat, group)
    item.block(x, (y[1] - t, y[1]), (z0, z_top), "sink", mat, group)


def _faucet(item: Item, x: float, y: float, z: float, mat, group: int) -> None:
    item.cylinder((x, y, z + 0.1), 0.015, 0.1, "sink", mat, group)
    item.block((x - 0.012, x + 0.012), (y, y + 0.15), (z + 0.18, z + 0.2), "sink", mat, group)


def _top_with_hole(item: Item, x: tuple[float, float], y: tuple[float, float],
                   z: tuple[float, float], hole_x: tuple[float, float],
                   hole_y: tuple[float, float], mat) -> None:
    """A counter top (group 0) with a rectangular hole for a sink."""
    item.block((x[0], hole_x[0]), y, z, "counter", mat)
    item.block((hole_x[1], x[1]), y, z, "counter", mat)
    item.block(hole_x, (y[0], hole_y[0]), z, "counter", mat)
    item.block(hole_x, (hole_y[1], y[1]), z, "counter", mat)


def _cabinet_unit(item: Item, x0: float, x1: float, hy: float, z_top: float, mat, handle,
                  group: int, toe: bool = True) -> None:
    """A base cabinet from x0 to x1, front at +hy: body, door panel, handle, toe kick."""
    z0 = 0.1 if toe else 0.0
    item.block((x0, x1), (-hy, hy - 0.02), (z0, z_top), "cabinet", mat, group)
    item.block((x0 + 0.005, x1 - 0.005), (hy - 0.02, hy), (z0 + 0.02, z_top - 0.02), "cabinet",
               mat, group)
    hx = x1 - 0.06
    item.block((hx - 0.01, hx + 0.01), (hy, hy + 0.025), (z_top - 0.25, z_top - 0.1), "cabinet",
               handle, group)
    if toe:
        item.block((x0, x1), (-hy, hy - 0.07), (0.0, 0.1), "cabinet", mat, group)


def kitchen_counter(rng: np.random.Generator, length: float, uppers: bool) -> Item:
    """A run of base cabinets under a counter top with a sink, optional wall cabinets."""
    hx, hy, top = length / 2, 0.3, rng.uniform(0.86, 0.92)
    item = Item("counter", hx, hy, 2.2 if uppers else top + 0.25)
    cab, handle = random_material(rng, "cabinet"), random_material(rng, "cabinet")
    top_mat, sink_mat = random_material(rng, "counter"), random_material(rng, "sink")
    n = max(round(length / rng.uniform(0.45, 0.7)), 1)
    width = length / n
    sink_unit = int(rng.integers(0, n))
    for k in range(n):
        x0 = -hx + k * width
        under = top - 0.04 - (0.22 if k == sink_unit else 0.0)
        _cabinet_unit(item, x0, x0 + width, hy, under, cab, handle, group=1 + k)
        if k == sink_unit:  # close the space under the counter around the basin
            item.block((x0, x0 + width), (hy - 0.04, hy), (under, top - 0.04), "cabinet", cab,
                       1 + k)
    sx = -hx + (sink_unit + 0.5) * width
    sw = min(width / 2 - 0.05, rng.uniform(0.18, 0.3))
    hole_x, hole_y = (sx - sw, sx + sw), (-0.15, 0.2)
    _top_with_hole(item, (-hx, hx), (-hy, hy + 0.02), (top - 0.04, top), hole_x, hole_y, top_mat)
    _basin(item, hole_x, hole_y, top, 0.2, sink_mat, group=100)
    _faucet(item, sx, -0.25, top, sink_mat, group=100)
    for x0, x1 in ((-hx + 0.03, hole_x[0] - 0.05), (hole_x[1] + 0.05, hx - 0.03)):
        if x1 - x0 > 0.2:
            item.tops.append((x0, x1, -hy + 0.03, hy - 0.05, top))
    if uppers:
        upper_mat = cab if rng.random() < 0.7 else random_material(rng, "cabinet")
        z0, z1 = rng.uniform(1.4, 1.5), rng.uniform(2.0, 2.2)
        for k in range(n):
            x0 = -hx + k * width
            item.block((x0, x0 + width), (-hy, -hy + 0.32), (z0, z1), "cabinet", upper_mat,
                       200 + k)
            item.block((x0 + 0.005, x0 + width - 0.005), (-hy + 0.32, -hy + 0.34),
                       (z0 + 0.01, z1 - 0.01), "cabinet", upper_mat, 200 + k)
    return item


def refrigerator(rng: np.random.Generator) -> Item:
    """A fridge: tall body, one or two doors with handles."""
    hx, hy, height = rng.uniform(0.3, 0.45), rng.uniform(0.32, 0.38), rng.uniform(1.55, 1.95)
    mat, handle = random_material(rng, "refrigerator"), random_material(rng, "refrigerator")
    item = Item("refrigerator", hx, hy, height)
    item.block((-hx, hx), (-hy, hy - 0.04), (0.0, height), "refrigerator", mat)
    split = height * rng.uniform(0.55, 0.7) if rng.random() < 0.7 else 0.0
    edges = [0.02, split, height - 0.01] if split else [0.02, height - 0.01]
    for z0, z1 in itertools.pairwise(edges):
        item.block((-hx + 0.005, hx - 0.005), (hy - 0.04, hy), (z0 + 0.005, z1 - 0.005),
                   "refrigerator", mat)
        item.block((hx - 0.08, hx - 0.05), (hy, hy + 0.04), (z0 + 0.1, min(z1 - 0.1, z0 + 0.5)),
                   "refrigerator", handle)
    return item


def toilet(rng: np.random.Generator) -> Item:
    """A toilet: tank against the wall, bowl, seat, pedestal."""
    mat = random_material(rng, "toilet")
    r = rng.uniform(0.17, 0.21)
    tank_d, tank_top = rng.uniform(0.16, 0.22), rng.uniform(0.72, 0.82)
    hy = (tank_d + 2 * r + 0.05) / 2
    item = Item("toilet", 0.22, hy, tank_top)
    item.block((-0.2, 0.2), (-hy, -hy + tank_d), (0.38, tank_top), "toilet", mat)
    item.block((-0.08, 0.08), (-hy, -hy + tank_d + 0.05), (0.0, 0.4), "toilet", mat)
    by = -hy + tank_d + r
    item.cylinder((0, by, 0.2), r, 0.2, "toilet", mat)
    item.cylinder((0, by, 0.41), r + 0.01, 0.012, "toilet", mat)
    if rng.random() < 0.5:  # lid up, leaning on the tank
        item.block((-r, r), (-hy + tank_d, -hy + tank_d + 0.02), (0.42, 0.42 + 2 * r), "toilet",
                   mat)
    return item


def bathtub(rng: np.random.Generator) -> Item:
    """An open bathtub (bottom + 4 walls), long side against the wall."""
    hx, hy, height = rng.uniform(0.72, 0.88), rng.uniform(0.34, 0.4), rng.uniform(0.48, 0.6)
    t = rng.uniform(0.06, 0.1)
    mat = random_material(rng, "bathtub")
    item = Item("bathtub", hx, hy, height)
    item.block((-hx, hx), (-hy, hy), (0.0, 0.12), "bathtub", mat)
    item.block((-hx, -hx + t), (-hy, hy), (0.0, height), "bathtub", mat)
    item.block((hx - t, hx), (-hy, hy), (0.0, height), "bathtub", mat)
    item.block((-hx + t, hx - t), (-hy, -hy + t), (0.0, height), "bathtub", mat)
    item.block((-hx + t, hx - t), (hy - t, hy), (0.0, height), "bathtub", mat)
    return item


def folds(item: Item, rng: np.random.Generator, x: tuple[float, float], y: float,
          z: tuple[float, float], label: str, mat, group: int) -> None:
    """A hanging cloth from x[0] to x[1] at depth y: thin panels zig-zagging in yaw."""
    width = rng.uniform(0.08, 0.15)
    n = max(int((x[1] - x[0]) / width), 1)
    width = (x[1] - x[0]) / n
    angle = rng.uniform(0.25, 0.5)
    half_w = width / 2 / np.cos(angle)
    for k in range(n):
        sign = 1 if k % 2 == 0 else -1
        rot = yaw_matrix(sign * angle)
        cx = x[0] + (k + 0.5) * width
        item.box((cx, y, (z[0] + z[1]) / 2), (half_w, 0.006, (z[1] - z[0]) / 2), label, mat,
                 group, rotation=rot)


def bathtub_with_curtain(rng: np.random.Generator) -> Item:
    """A bathtub and a shower curtain hanging along its open side (and a rod)."""
    item = bathtub(rng)
    hx, hy = item.half_x, item.half_y
    closed = rng.uniform(0.35, 1.0)
    x0 = -hx if rng.random() < 0.5 else hx - 2 * hx * closed
    mat = random_material(rng, "shower curtain")
    rod = rng.uniform(1.9, 2.05)
    folds(item, rng, (x0, x0 + 2 * hx * closed), hy - 0.06, (rng.uniform(0.3, 0.5), rod - 0.02),
          "shower curtain", mat, group=1)
    item.block((-hx, hx), (hy - 0.075, hy - 0.045), (rod - 0.015, rod + 0.015), "otherprop",
               random_material(rng, "otherprop"), group=2)
    item.height = rod + 0.02
    return item


def bathroom_sink(rng: np.random.Generator) -> Item:
    """A vanity (cabinet + counter + sink) or a pedestal sink."""
    sink_mat = random_material(rng, "sink")
    if rng.random() < 0.4:
        top = rng.uniform(0.8, 0.9)
        item = Item("sink", 0.28, 0.25, top + 0.2)
        item.cylinder((0, -0.05, (top - 0.15) / 2), rng.uniform(0.06, 0.1), (top - 0.15) / 2,
                      "sink", sink_mat)
        _basin(item, (-0.28, 0.28), (-0.25, 0.25), top, 0.17, sink_mat, group=0)
        _faucet(item, 0.0, -0.22, top, sink_mat, group=0)
        return item
    hx, hy, top = rng.uniform(0.35, 0.6), rng.uniform(0.22, 0.28), rng.uniform(0.8, 0.9)
    item = Item("sink", hx, hy, top + 0.2)
    cab, handle = random_material(rng, "cabinet"), random_material(rng, "cabinet")
    _cabinet_unit(item, -hx, hx, hy, top - 0.26, cab, handle, group=1, toe=False)
    item.block((-hx, hx), (hy - 0.04, hy), (top - 0.26, top - 0.03), "cabinet", cab, 1)
    sw = min(hx - 0.06, rng.uniform(0.18, 0.26))
    hole_x, hole_y = (-sw, sw), (-hy + 0.1, hy - 0.05)
    top_mat = random_material(rng, "counter")
    _top_with_hole(item, (-hx, hx), (-hy, hy + 0.02), (top - 0.03, top), hole_x, hole_y, top_mat)
    _basin(item, hole_x, hole_y, top, 0.16, sink_mat, group=2)
    _faucet(item, 0.0, -hy + 0.05, top, sink_mat, group=2)
    return item


def night_stand(rng: np.random.Generator) -> Item:
    """A night stand (NYU40 night stand; not one of the 20 classes)."""
    hx, hy, height = rng.uniform(0.2, 0.28), rng.uniform(0.18, 0.24), rng.uniform(0.45, 0.65)
    item = Item("night stand", hx, hy, height)
    item.block((-hx, hx), (-hy, hy), (0.0, height), "night stand", random_material(rng, "wood"))
    item.tops.append((-hx + 0.03, hx - 0.03, -hy + 0.03, hy - 0.03, height))
    return item


def _ottoman(rng: np.random.Generator, mat) -> Item:
    h, w = rng.uniform(0.35, 0.45), rng.uniform(0.2, 0.35)
    item = Item("otherfurniture", w, w, h)
    item.block((-w, w), (-w, w), (0.0, h), "otherfurniture", mat)
    return item


def _bench(rng: np.random.Generator, mat) -> Item:
    hx, hy, h = rng.uniform(0.45, 0.75), rng.uniform(0.15, 0.22), rng.uniform(0.4, 0.48)
    item = Item("otherfurniture", hx, hy, h)
    item.block((-hx, hx), (-hy, hy), (h - 0.05, h), "otherfurniture", mat)
    for sx in (-1, 1):
        x = sx * (hx - 0.05)
        item.block((x - 0.03, x + 0.03), (-hy, hy), (0.0, h - 0.05), "otherfurniture", mat)
    return item


def _trash_bin(rng: np.random.Generator, mat) -> Item:
    r, h = rng.uniform(0.12, 0.2), rng.uniform(0.3, 0.6)
    item = Item("otherfurniture", r, r, h)
    item.cylinder((0, 0, h / 2), r, h / 2, "otherfurniture", mat)
    return item


def _tv_stand(rng: np.random.Generator, mat) -> Item:
    """A low stand with a television (NYU40 television) on it."""
    hx, hy, h = rng.uniform(0.5, 0.8), rng.uniform(0.18, 0.25), rng.uniform(0.4, 0.6)
    tv_w = min(hx, rng.uniform(0.4, 0.7))
    item = Item("otherfurniture", hx, hy, h + 0.05 + tv_w * 1.1)
    item.block((-hx, hx), (-hy, hy), (0.0, h), "otherfurniture", mat)
    screen = random_material(rng, "dark")
    item.block((-tv_w, tv_w), (-0.03, 0.0), (h + 0.05, h + 0.05 + tv_w * 1.1), "television",
               screen, group=1)
    item.block((-0.1, 0.1), (-0.1, 0.05), (h, h + 0.05), "television", screen, group=1)
    return item


def _coat_rack(rng: np.random.Generator, mat) -> Item:
    h = rng.uniform(1.6, 1.8)
    item = Item("otherfurniture", 0.22, 0.22, h)
    item.cylinder((0, 0, h / 2), 0.02, h / 2, "otherfurniture", mat)
    item.cylinder((0, 0, 0.015), 0.22, 0.015, "otherfurniture", mat)
    item.block((-0.15, 0.15), (-0.01, 0.01), (h - 0.15, h - 0.13), "otherfurniture", mat)
    return item


_OTHER = (_ottoman, _bench, _trash_bin, _tv_stand, _coat_rack)


def other_furniture(rng: np.random.Generator, kinds: tuple[int, ...] = (0, 1, 2, 3, 4)) -> Item:
    """One of ``kinds``: 0 ottoman, 1 bench, 2 trash bin, 3 TV stand (with a television),
    4 coat rack (NYU40 otherfurniture)."""
    mat = random_material(rng, "otherfurniture")
    return _OTHER[int(rng.choice(kinds))](rng, mat)
