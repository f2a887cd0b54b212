"""A vectorised CPU ray caster for scenes of oriented boxes and cylinders.

Every pixel of a pinhole camera (OpenCV convention: x right, y down, z forward; pose
camera-to-world) casts one ray. Rays are tested against one primitive at a time, but
only the rays inside that primitive's projected bounding rectangle, all of them at once
in numpy (slab test in the box's local frame, quadratic for cylinders); the nearest hit
wins through a z-buffer. Ray directions have camera z = 1, so the ray parameter of a hit
is its depth along the optical axis.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from fapc.data.frame import Intrinsics
from fapc.data.synthetic.primitives import (
    CHECKER,
    CYLINDER,
    NOISE,
    STRIPES,
    PrimitiveArrays,
    box_corners,
)

EPS = 1e-6  # rays start this far (in depth) in front of the camera
NEAR = 1e-3  # corners closer than this (camera z) disable screen-space culling


class RayHits(NamedTuple):
    """Nearest hit of every pixel's ray."""

    depth: np.ndarray  # (H, W) float32 metres along the optical axis, inf = no hit
    primitive: np.ndarray  # (H, W) int32 primitive index, -1 = no hit
    local: np.ndarray  # (3, H, W) float32 hit point in its primitive's frame, metres


class RenderResult(NamedTuple):
    """One rendered view, noise-free."""

    color: np.ndarray  # (H, W, 3) uint8 RGB, shaded
    depth: np.ndarray  # (H, W) float32 metres along the optical axis, 0 = no hit
    label: np.ndarray  # (H, W) uint16 NYU40 ids, 0 = no hit
    instance: np.ndarray  # (H, W) uint16 instance ids, 0 = no hit
    primitive: np.ndarray  # (H, W) int32 primitive index, -1 = no hit
    normal: np.ndarray  # (H, W, 3) float32 world unit normals facing the camera, 0 = no hit
    cos_incidence: np.ndarray  # (H, W) float32 |cos| of ray vs normal, 0 = no hit


def camera_rays(intrinsics: Intrinsics) -> np.ndarray:
    """Ray direction of every pixel: (H, W, 3) float64, camera frame, z = 1."""
    cols = (np.arange(intrinsics.width) - intrinsics.cx) / intrinsics.fx
    rows = (np.arange(intrinsics.height) - intrinsics.cy) / intrinsics.fy
    rays = np.empty((intrinsics.height, intrinsics.width, 3))
    rays[..., 0] = cols[None, :]
    rays[..., 1] = rows[:, None]
    rays[..., 2] = 1.0
    return rays


def rotate_columns(rot: np.ndarray, vecs: np.ndarray, k: int) -> np.ndarray:
    """Component ``k`` of ``rot @ v`` for every vector: (3, 3), (..., 3) -> (...).

    Three multiply-adds per element; numpy's matmul over a long (..., 3) array is many
    times slower than this (it does not vectorise tiny inner dimensions well)."""
    r = rot[k]
    return vecs[..., 0] * float(r[0]) + vecs[..., 1] * float(r[1]) + vecs[..., 2] * float(r[2])


def box_hit(origin: np.ndarray, dirs: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Entry parameter of rays into an axis-aligned box ``[-half, half]`` (slab test).

    Args:
        origin: (3,) ray origin, box frame.
        dirs: (..., 3) ray directions, box frame.
        half: (3,) half extents.
    Returns:
        (...) float64 ray parameter of the entry point, inf where the ray misses or
        starts inside the box.
    """
    return _box_hit(origin, [dirs[..., k] for k in range(3)], half)


def _box_hit(origin, dirs: list[np.ndarray], half) -> np.ndarray:
    """:func:`box_hit` on the three direction components, each (...)."""
    t_near = t_far = None
    for k in range(3):
        d = dirs[k]
        inv = 1.0 / np.where(np.abs(d) < 1e-12, 1e-12, d)
        t1 = (-half[k] - origin[k]) * inv
        t2 = (half[k] - origin[k]) * inv
        lo, hi = np.minimum(t1, t2), np.maximum(t1, t2)
        t_near = lo if t_near is None else np.maximum(t_near, lo)
        t_far = hi if t_far is None else np.minimum(t_far, hi)
    hit = (t_near <= t_far) & (t_near > EPS)
    return np.where(hit, t_near, np.inf)


def cylinder_hit(origin: np.ndarray, dirs: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Entry parameter of rays into a z-axis cylinder of radius ``half[0]``, half-height
    ``half[2]``, centred at the origin. Shapes as :func:`box_hit`."""
    return _cylinder_hit(origin, [dirs[..., k] for k in range(3)], half)


def _cylinder_hit(origin, dirs: list[np.ndarray], half) -> np.ndarray:
    """:func:`cylinder_hit` on the three direction components, each (...)."""
    r, hh = half[0], half[2]
    # float64: the quadratic cancels (b^2 ~ 4ac far from a thin cylinder); cylinders
    # cover few pixels, so this costs little
    dx, dy, dz = (np.asarray(v, dtype=np.float64) for v in dirs)
    a = dx * dx + dy * dy
    b = 2.0 * (origin[0] * dx + origin[1] * dy)
    c = origin[0] ** 2 + origin[1] ** 2 - r * r
    disc = b * b - 4.0 * a * c
    with np.errstate(divide="ignore", invalid="ignore"):
        t_side = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * a)
        z = origin[2] + t_side * dz
        ok = (disc >= 0) & (a > 1e-12) & (t_side > EPS) & (np.abs(z) <= hh)
    best = np.where(ok, t_side, np.inf)
    safe_dz = np.where(np.abs(dz) < 1e-12, 1e-12, dz)
    for z_cap in (-hh, hh):
        t_cap = (z_cap - origin[2]) / safe_dz
        x, y = origin[0] + t_cap * dx, origin[1] + t_cap * dy
        ok = (t_cap > EPS) & (x * x + y * y <= r * r)
        best = np.minimum(best, np.where(ok, t_cap, np.inf))
    return best


def screen_window(
    corners: np.ndarray, intrinsics: Intrinsics, pose: np.ndarray
) -> tuple[int, int, int, int] | None:
    """Pixel rectangle ``(row0, row1, col0, col1)`` (exclusive ends) that holds the
    projection of a convex solid with these (8, 3) world corners; ``None`` when it is
    behind the camera or off-screen; the whole image when it straddles the camera plane."""
    cam = (corners - pose[:3, 3]) @ pose[:3, :3]  # (8, 3) camera frame
    z = cam[:, 2]
    if np.all(z <= NEAR):
        return None
    h, w = intrinsics.height, intrinsics.width
    if np.any(z <= NEAR):
        return 0, h, 0, w
    u = cam[:, 0] / z * intrinsics.fx + intrinsics.cx
    v = cam[:, 1] / z * intrinsics.fy + intrinsics.cy
    c0, c1 = max(int(np.floor(u.min())) - 1, 0), min(int(np.ceil(u.max())) + 2, w)
    r0, r1 = max(int(np.floor(v.min())) - 1, 0), min(int(np.ceil(v.max())) + 2, h)
    if c0 >= c1 or r0 >= r1:
        return None
    return r0, r1, c0, c1


def cast_rays(
    arrays: PrimitiveArrays, intrinsics: Intrinsics, pose: np.ndarray, cull: bool = True
) -> RayHits:
    """Nearest primitive along every pixel's ray (pose: (4, 4) camera-to-world).

    ``cull=False`` tests every ray against every primitive (the benchmark's baseline)."""
    pose = np.asarray(pose, dtype=np.float64)
    rays = camera_rays(intrinsics)  # (H, W, 3) camera frame
    # world directions as float32 planes, one per component: half the memory traffic of
    # float64, and depth stays exact to ~1e-6 relative (scalars are Python floats)
    dirs = np.stack([rotate_columns(pose[:3, :3], rays, k) for k in range(3)]).astype(np.float32)
    origin = pose[:3, 3]
    shape = (intrinsics.height, intrinsics.width)
    depth = np.full(shape, np.inf, dtype=np.float32)
    prim = np.full(shape, -1, dtype=np.int32)
    local_hit = np.zeros((3, *shape), dtype=np.float32)
    for j in range(len(arrays.kind)):
        rot, centre, half = arrays.rotation[j], arrays.center[j], arrays.half[j]
        window = (
            screen_window(box_corners(centre, rot, half), intrinsics, pose)
            if cull else (0, intrinsics.height, 0, intrinsics.width)
        )
        if window is None:
            continue
        r0, r1, c0, c1 = window
        d = dirs[:, r0:r1, c0:c1]  # (3, h, w)
        local = [_dot3(d, rot[:, k]) for k in range(3)]  # R^T d, three (h, w)
        local_origin = [float(v) for v in (origin - centre) @ rot]
        hit = _cylinder_hit if arrays.kind[j] == CYLINDER else _box_hit
        t = hit(local_origin, local, [float(v) for v in half])  # (h, w)
        zbuf = depth[r0:r1, c0:c1]
        closer = t < zbuf
        if not closer.any():
            continue
        tc = t[closer]
        zbuf[closer] = tc
        prim[r0:r1, c0:c1][closer] = j
        for k in range(3):
            local_hit[k, r0:r1, c0:c1][closer] = local_origin[k] + tc * local[k][closer]
    return RayHits(depth, prim, local_hit)


def _dot3(d: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """(3, h, w) vectors . (3,) axis -> (h, w), skipping zero terms (common: most
    primitives are only turned about z)."""
    out = None
    for k in range(3):
        if axis[k] != 0.0:
            term = d[k] * float(axis[k]) if axis[k] != 1.0 else d[k]
            out = term if out is None else out + term
    return np.zeros(d.shape[1:], dtype=d.dtype) if out is None else out


def surface_normals(arrays: PrimitiveArrays, prim: np.ndarray, local: np.ndarray) -> np.ndarray:
    """Outward normals at surface points.

    Args:
        prim: (M,) int primitive of each point.
        local: (M, 3) float64 points in their primitive's frame.
    Returns:
        (M, 3) float64 unit normals, world frame.
    """
    half = arrays.half[prim]  # (M, 3)
    excess = np.abs(local) - half  # (M, 3): the face a point lies on has excess ~ 0
    axis = excess.argmax(axis=1)
    rows = np.arange(len(prim))
    sign = np.sign(local[rows, axis])
    normal = arrays.rotation[prim, :, axis] * sign[:, None]  # (M, 3) = R e_axis * sign
    cyl = np.flatnonzero(arrays.kind[prim] == CYLINDER)
    if len(cyl):
        lc, hc, pc = local[cyl], half[cyl], prim[cyl]
        radial = np.hypot(lc[:, 0], lc[:, 1])
        side = (radial - hc[:, 0]) > (np.abs(lc[:, 2]) - hc[:, 2])
        safe = np.maximum(radial, 1e-12)
        n_local = np.where(side[:, None],
                           np.stack([lc[:, 0] / safe, lc[:, 1] / safe, np.zeros_like(safe)], 1),
                           np.stack([np.zeros_like(safe), np.zeros_like(safe),
                                     np.sign(lc[:, 2])], 1))
        normal[cyl] = np.einsum("mj,mkj->mk", n_local, arrays.rotation[pc])  # R @ n
    return normal


def albedo(arrays: PrimitiveArrays, prim: np.ndarray, local: np.ndarray) -> np.ndarray:
    """Procedural surface colour: (M,) primitives, (M, 3) local points -> (M, 3) 0..1."""
    kind = arrays.texture[prim]
    mix = np.zeros(len(prim))
    for texture in (STRIPES, CHECKER, NOISE):
        sel = np.flatnonzero(kind == texture)
        if not len(sel):
            continue
        p = local[sel] / arrays.scale[prim[sel]][:, None]  # (S, 3) in texture cells
        if texture == STRIPES:
            coord = p[np.arange(len(sel)), arrays.axis[prim[sel]]]
            mix[sel] = ((np.floor(coord).astype(np.int64) & 1) == 0) * 0.8
        elif texture == CHECKER:
            mix[sel] = ((np.floor(p).astype(np.int64).sum(axis=1) & 1) == 0) * 0.9
        else:
            mix[sel] = 0.7 * _hash(np.floor(p)) + 0.3 * _hash(np.floor(p * 4.0))
    base = arrays.base[prim]
    return base + (arrays.alt[prim] - base) * mix[:, None]


def _hash(cells: np.ndarray) -> np.ndarray:
    """(M, 3) integer-valued cells -> (M,) pseudo-random values in [0, 1).

    Integer arithmetic only (wrapping uint64), so textures are bit-identical on every
    machine, unlike hashes built on ``sin``."""
    c = cells.astype(np.int64).astype(np.uint64)
    h = (c[:, 0] * np.uint64(73856093)) ^ (c[:, 1] * np.uint64(19349663)) \
        ^ (c[:, 2] * np.uint64(83492791))
    h ^= h >> np.uint64(13)
    h *= np.uint64(0x5BD1E995)
    h ^= h >> np.uint64(15)
    return (h & np.uint64(0xFFFF)).astype(np.float64) / 65536.0


def shade(
    albedo_rgb: np.ndarray, normal: np.ndarray, cos_inc: np.ndarray, light: np.ndarray,
    ambient: float,
) -> np.ndarray:
    """Lambertian + ambient + a weak head light: (M, 3) albedo, (M, 3) normals facing the
    camera, (M,) |cos| of incidence, (3,) unit light direction -> (M, 3) RGB 0..255."""
    diffuse = np.maximum(
        normal[:, 0] * light[0] + normal[:, 1] * light[1] + normal[:, 2] * light[2], 0.0
    )
    intensity = ambient + (1.0 - ambient) * (0.65 * diffuse + 0.35 * cos_inc)
    return np.clip(albedo_rgb * intensity[:, None] * 255.0, 0.0, 255.0)


def render(
    arrays: PrimitiveArrays,
    intrinsics: Intrinsics,
    pose: np.ndarray,
    light: np.ndarray,
    ambient: float = 0.35,
) -> RenderResult:
    """Render colour, depth, labels and instances of a scene, noise-free.

    Args:
        arrays: the scene's primitives.
        intrinsics: the pinhole camera (any resolution).
        pose: (4, 4) camera-to-world, OpenCV axes.
        light: (3,) unit direction towards the light, world frame.
        ambient: share of light that reaches every surface, 0..1.
    """
    pose = np.asarray(pose, dtype=np.float64)
    hits = cast_rays(arrays, intrinsics, pose)
    h, w = hits.depth.shape
    flat = np.flatnonzero(hits.primitive.reshape(-1) >= 0)
    prim = hits.primitive.reshape(-1)[flat]
    t = hits.depth.reshape(-1)[flat]
    local = hits.local.reshape(3, -1)[:, flat].T  # (M, 3) primitive frames
    normal = surface_normals(arrays, prim, local)  # (M, 3) world
    rays = camera_rays(intrinsics).reshape(-1, 3)[flat]  # (M, 3) camera frame, z = 1
    # normal . (R ray) / |ray|, with rays at camera z = 1
    facing = sum(rotate_columns(pose[:3, :3].T, normal, k) * rays[:, k] for k in range(3))
    facing /= np.sqrt(rays[:, 0] ** 2 + rays[:, 1] ** 2 + 1.0)
    normal[facing > 0] *= -1.0
    cos_inc = np.abs(facing)
    rgb = shade(albedo(arrays, prim, local), normal, cos_inc, light, ambient)
    return RenderResult(
        color=_scatter(flat, rgb.astype(np.uint8), (h, w, 3), np.uint8),
        depth=_scatter(flat, t.astype(np.float32), (h, w), np.float32),
        label=_scatter(flat, arrays.label[prim], (h, w), np.uint16),
        instance=_scatter(flat, arrays.instance[prim], (h, w), np.uint16),
        primitive=hits.primitive,
        normal=_scatter(flat, normal.astype(np.float32), (h, w, 3), np.float32),
        cos_incidence=_scatter(flat, cos_inc.astype(np.float32), (h, w), np.float32),
    )


def _scatter(flat: np.ndarray, values: np.ndarray, shape: tuple[int, ...], dtype) -> np.ndarray:
    """Values of the hit pixels (flat indices) into a zero image of ``shape``."""
    if len(flat) == shape[0] * shape[1]:  # every pixel hit (a closed room): no scatter
        return np.ascontiguousarray(values, dtype=dtype).reshape(shape)
    out = np.zeros((shape[0] * shape[1], *shape[2:]), dtype=dtype)
    out[flat] = values
    return out.reshape(shape)
