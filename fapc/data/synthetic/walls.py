"""Things on walls: doors, windows, curtains, pictures, whiteboards; and the room shell.

Wall items have their local origin on the wall surface at floor height; +y points into
the room, x runs along the wall.
"""

from __future__ import annotations

import numpy as np

from fapc.data.labels import NYU40
from fapc.data.synthetic.fixtures import folds
from fapc.data.synthetic.materials import glass, plain, random_material
from fapc.data.synthetic.parts import Item
from fapc.data.synthetic.primitives import BOX, Primitive

WALL_T = 0.1  # wall, floor and ceiling slab thickness, metres


def _frame(item: Item, hw: float, z: tuple[float, float], bar: float, depth: float, label: str,
           mat, bottom: bool = True) -> None:
    """A rectangular frame of four bars (three without ``bottom``) standing off the wall."""
    item.block((-hw, -hw + bar), (0.0, depth), z, label, mat)
    item.block((hw - bar, hw), (0.0, depth), z, label, mat)
    item.block((-hw + bar, hw - bar), (0.0, depth), (z[1] - bar, z[1]), label, mat)
    if bottom:
        item.block((-hw + bar, hw - bar), (0.0, depth), (z[0], z[0] + bar), label, mat)


def door(rng: np.random.Generator) -> Item:
    """A closed door with its frame and a handle."""
    hw, height = rng.uniform(0.4, 0.48), rng.uniform(1.98, 2.1)
    mat = random_material(rng, "door")
    frame_mat = mat if rng.random() < 0.5 else random_material(rng, "door")
    item = Item("door", hw + 0.06, 0.05, height + 0.06)
    _frame(item, hw + 0.06, (0.0, height + 0.06), 0.06, 0.035, "door", frame_mat, bottom=False)
    item.block((-hw, hw), (0.0, 0.02), (0.0, height), "door", mat)
    hx = hw - 0.08 if rng.random() < 0.5 else -hw + 0.08
    item.cylinder((hx, 0.05, 1.0), 0.02, 0.04, "door", random_material(rng, "metal"))
    return item


def window(rng: np.random.Generator, hw: float, height: float) -> Item:
    """A window ``2 hw`` wide, ``height`` tall above its sill (z = 0): frame, mullion,
    glass and the sill ledge below."""
    mat = random_material(rng, "window")
    item = Item("window", hw, 0.06, height)
    _frame(item, hw, (0.0, height), rng.uniform(0.04, 0.07), 0.05, "window", mat)
    item.block((-hw, hw), (0.0, 0.01), (0.0, height), "window", glass(rng))
    if rng.random() < 0.6:
        item.block((-0.02, 0.02), (0.0, 0.04), (0.0, height), "window", mat)
    item.block((-hw - 0.03, hw + 0.03), (0.0, rng.uniform(0.08, 0.16)), (-0.03, 0.0),
               "window", mat)
    return item


def curtains(rng: np.random.Generator, hw: float, top: float, bottom: float) -> Item:
    """Two curtains pulled open beside a window of half width ``hw``."""
    width = rng.uniform(0.25, 0.5)
    item = Item("curtain", hw + width, 0.14, top)
    mat = random_material(rng, "curtain")
    for k, sx in enumerate((-1, 1)):
        x = (-hw - width, -hw + 0.05) if sx < 0 else (hw - 0.05, hw + width)
        folds(item, rng, x, 0.1, (bottom, top), "curtain", mat, group=k)
    return item


def picture(rng: np.random.Generator) -> Item:
    """A framed picture (frame + canvas with a random texture)."""
    hw, hh = rng.uniform(0.15, 0.5), rng.uniform(0.15, 0.4)
    item = Item("picture", hw, 0.03, 2 * hh)
    depth = rng.uniform(0.015, 0.04)
    item.block((-hw, hw), (0.0, depth * 0.6), (0.0, 2 * hh), "picture",
               random_material(rng, "picture"))
    if rng.random() < 0.7:
        _frame(item, hw, (0.0, 2 * hh), rng.uniform(0.015, 0.05), depth, "picture",
               random_material(rng, "picture"))
    return item


def whiteboard(rng: np.random.Generator) -> Item:
    """An office whiteboard (NYU40 whiteboard; not one of the 20 classes)."""
    hw, h = rng.uniform(0.5, 0.9), rng.uniform(0.8, 1.1)
    item = Item("whiteboard", hw, 0.03, h)
    v = rng.uniform(0.85, 1.0)
    item.block((-hw, hw), (0.0, 0.02), (0.0, h), "whiteboard", plain((v, v, v * 0.98)))
    return item


def shell(rng: np.random.Generator, size: np.ndarray, ceiling: bool, first_instance: int
          ) -> list[Primitive]:
    """Floor, four walls and optionally a ceiling around the interior [0, size].

    Each slab is WALL_T thick and lies outside the interior (floor top at z = 0)."""
    lx, ly, lz = (float(v) for v in size)
    t, eye = WALL_T, np.eye(3)
    slabs = [
        ("floor", (lx / 2, ly / 2, -t / 2), (lx / 2 + t, ly / 2 + t, t / 2)),
        ("wall", (lx / 2, -t / 2, lz / 2), (lx / 2 + t, t / 2, lz / 2 + t)),
        ("wall", (lx + t / 2, ly / 2, lz / 2), (t / 2, ly / 2 + t, lz / 2 + t)),
        ("wall", (lx / 2, ly + t / 2, lz / 2), (lx / 2 + t, t / 2, lz / 2 + t)),
        ("wall", (-t / 2, ly / 2, lz / 2), (t / 2, ly / 2 + t, lz / 2 + t)),
    ]
    if ceiling:
        slabs.append(("ceiling", (lx / 2, ly / 2, lz + t / 2), (lx / 2 + t, ly / 2 + t, t / 2)))
    wall_mat = random_material(rng, "wall")
    out = []
    for k, (name, centre, half) in enumerate(slabs):
        mat = wall_mat if name == "wall" and rng.random() < 0.8 else random_material(rng, name)
        out.append(Primitive(BOX, np.array(centre), eye, np.array(half), NYU40[name],
                             first_instance + k, mat))
    return out
