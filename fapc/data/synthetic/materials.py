"""Random surface materials, drawn per instance from families shared across classes.

Each class draws from several families (wood, painted, fabric, ...), and each family is
used by several classes, so colour and texture alone do not give the class away;
geometry and layout do.
"""

from __future__ import annotations

import colorsys

import numpy as np

from fapc.data.synthetic.primitives import CHECKER, NOISE, PLAIN, STRIPES, Material

# family -> (hue range 0..1, saturation range, value range, texture kinds to draw from)
FAMILIES: dict[str, tuple[tuple[float, float], tuple[float, float], tuple[float, float],
                          tuple[int, ...]]] = {
    "wood": ((0.04, 0.12), (0.3, 0.7), (0.25, 0.8), (STRIPES, NOISE, PLAIN)),
    "painted": ((0.0, 1.0), (0.0, 0.45), (0.45, 0.95), (PLAIN, PLAIN, NOISE)),
    "pastel": ((0.0, 1.0), (0.03, 0.25), (0.65, 0.97), (PLAIN, PLAIN, NOISE, STRIPES)),
    "fabric": ((0.0, 1.0), (0.15, 0.8), (0.2, 0.85), (NOISE, CHECKER, STRIPES, PLAIN)),
    "dark": ((0.0, 1.0), (0.0, 0.3), (0.08, 0.3), (PLAIN, NOISE)),
    "metal": ((0.5, 0.7), (0.0, 0.12), (0.45, 0.85), (PLAIN, NOISE)),
    "ceramic": ((0.0, 1.0), (0.0, 0.12), (0.75, 0.98), (PLAIN, PLAIN, CHECKER)),
    "tile": ((0.0, 1.0), (0.0, 0.35), (0.35, 0.9), (CHECKER, NOISE)),
    "vivid": ((0.0, 1.0), (0.45, 0.95), (0.35, 0.95), (NOISE, STRIPES, CHECKER, PLAIN)),
}

# NYU40 class name -> families it draws materials from
CLASS_FAMILIES: dict[str, tuple[str, ...]] = {
    "wall": ("pastel", "painted", "tile"),
    "floor": ("wood", "tile", "dark", "fabric", "painted"),
    "ceiling": ("pastel",),
    "cabinet": ("wood", "painted", "dark", "metal"),
    "bed": ("fabric", "pastel", "painted", "vivid"),
    "chair": ("wood", "fabric", "dark", "metal", "vivid"),
    "sofa": ("fabric", "dark", "vivid", "painted"),
    "table": ("wood", "painted", "dark", "metal"),
    "door": ("wood", "painted", "dark"),
    "window": ("painted", "metal", "wood"),
    "bookshelf": ("wood", "painted", "dark"),
    "picture": ("vivid", "fabric", "painted"),
    "counter": ("tile", "painted", "dark", "wood"),
    "desk": ("wood", "painted", "dark", "metal"),
    "curtain": ("fabric", "vivid", "pastel"),
    "refrigerator": ("metal", "ceramic", "painted", "dark"),
    "shower curtain": ("fabric", "pastel", "vivid"),
    "toilet": ("ceramic",),
    "sink": ("ceramic", "metal"),
    "bathtub": ("ceramic", "painted"),
    "otherfurniture": ("wood", "painted", "dark", "metal", "fabric", "vivid"),
}
DEFAULT_FAMILIES = ("painted", "wood", "fabric", "vivid", "dark")


def _colour(rng: np.random.Generator, family: str) -> tuple[float, float, float]:
    hue, sat, val = FAMILIES[family][:3]
    rgb = colorsys.hsv_to_rgb(rng.uniform(*hue) % 1.0, rng.uniform(*sat), rng.uniform(*val))
    return (float(rgb[0]), float(rgb[1]), float(rgb[2]))


def random_material(rng: np.random.Generator, name: str) -> Material:
    """A material for one instance of NYU40 class ``name``."""
    family = str(rng.choice(CLASS_FAMILIES.get(name, DEFAULT_FAMILIES)))
    base = _colour(rng, family)
    texture = int(rng.choice(FAMILIES[family][3]))
    shift = rng.uniform(0.55, 0.9) if rng.random() < 0.7 else rng.uniform(1.1, 1.4)
    alt = tuple(float(np.clip(c * shift, 0.0, 1.0)) for c in base)
    if texture == CHECKER and rng.random() < 0.4:
        alt = _colour(rng, family)
    scale = float(rng.uniform(0.02, 0.3) if texture != CHECKER else rng.uniform(0.08, 0.5))
    return Material(base, alt, texture, scale, int(rng.integers(0, 3)))  # type: ignore[arg-type]


def plain(rgb: tuple[float, float, float]) -> Material:
    """An untextured material."""
    return Material(rgb, rgb, PLAIN, 1.0, 0)


def glass(rng: np.random.Generator) -> Material:
    """Window panes: bright, bluish or grey (daylight)."""
    v = rng.uniform(0.7, 1.0)
    return plain((v * rng.uniform(0.75, 0.95), v * rng.uniform(0.85, 1.0), v))
