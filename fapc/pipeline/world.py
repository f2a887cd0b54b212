"""A scan's world frame: the client's pose conventions, world up and floor, given or estimated.

Each frame's pose is brought to the scan's internal frame (``fapc.geometry.frames``: z up,
the first camera at the origin facing +x) before anything uses it, so the map, its
octants, the point convolution's offsets and the HHA input are the same whatever world
frame and camera axes the client sends. The map's coordinates go back to the client in
its own world frame.

- **Up**, when the client does not give it, is estimated from the frames' surface normals:
  floors, table tops and ceilings are perpendicular to it and walls parallel, and the
  cameras' image "up" says which way round (:func:`estimate_up`). A bounded sample of the
  normals seen so far is kept until the estimate is reliable (enough horizontal surface
  seen and the estimate steady over a few frames, or after ``FIX_AFTER_FRAMES``), then it
  is fixed. While it is not, a change of more than ``REALIGN_DEG`` moves the map into the
  new internal frame (its points keep their ids).
- **The floor** is the lowest large up-facing surface below the cameras (a histogram of
  the heights of up-facing surface area over the frames, :func:`_floor_seen`): one frame
  must see at least ``FLOOR_MIN_AREA_M2`` of it, and it must lie ``FLOOR_HAND_HELD_M``
  below every camera (a hand-held or head-mounted camera is 1.2 to 1.7 m above the floor,
  0.5 to 0.9 m above a desk it looks at; a robot's lower camera gives ``floor_height``).
  Before one is seen, a prior puts it ``camera_height_prior`` below the first camera. It
  only feeds the HHA height channel.
"""

from __future__ import annotations

import base64
from dataclasses import dataclass, field, replace
from typing import Any, NamedTuple

import cv2
import numpy as np

from fapc.data.frame import Frame, Intrinsics
from fapc.geometry.backproject import rotate
from fapc.geometry.frames import (
    Alignment,
    WorldInfo,
    alignment,
    angle_deg,
    opencv_pose,
    unit_up,
)

SAMPLE_COLUMNS = 80  # normals per image row the estimators look at (depth decimated to it)
RESERVOIR = 8192  # normals kept for the up estimate until it is fixed
PER_FRAME = 1024  # of them drawn from each frame
HORIZONTAL_COS = np.cos(np.radians(20.0))  # |n . up| above: a horizontal surface
VERTICAL_SIN = np.sin(np.radians(20.0))  # |n . up| below: a vertical surface
FIX_AREA_M2 = 1.0  # horizontal surface area seen before the up estimate may be fixed
STABLE_DEG, STABLE_FRAMES = 0.5, 3  # ... and steady to this angle over this many frames
FIX_AFTER_FRAMES = 30  # fixed after this many frames whatever it has seen
REALIGN_DEG = 1.0  # an unfixed estimate moving this far moves the map
FLOOR_COS = np.cos(np.radians(15.0))  # normal . up above: an up-facing surface
FLOOR_BIN_M, FLOOR_RANGE_M = 0.02, 16.0  # height histogram: bin, +- range around camera 1
FLOOR_MIN_AREA_M2 = 0.25  # an up-facing plane with this much area in view may be the floor
FLOOR_HAND_HELD_M = 1.0  # ... when it lies this far below every camera
_BINS = round(2 * FLOOR_RANGE_M / FLOOR_BIN_M)


class WorldSettings(NamedTuple):
    """What the client said about its frames (``SegmenterConfig``'s fields)."""

    camera_axes: str  # "opencv" or "opengl"
    world_up: tuple[float, float, float] | None  # None: estimate
    floor_height: float | None  # along world up, client world metres; None: estimate
    camera_height_prior: float  # metres above the floor, before a floor is seen


@dataclass(frozen=True, eq=False)
class WorldState:
    """The estimators' state; replaced, never changed, so a failed step changes nothing."""

    align: Alignment | None = None  # None before the first frame
    first_pose: np.ndarray | None = None  # (4, 4) the first frame's client pose, OpenCV axes
    up: np.ndarray | None = None  # (3,) unit, client world: given, or the latest estimate
    up_fixed: bool = False
    aligned_up: np.ndarray | None = None  # (3,) the ``up`` that ``align`` was made from
    prior: np.ndarray = field(default_factory=lambda: np.zeros(3))  # (3,) sum of the
    # cameras' image-up directions
    normals: np.ndarray = field(  # (R, 3) client world sample of normals
        default_factory=lambda: np.zeros((0, 3), np.float32))
    weights: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))  # (R,)
    # m^2 each normal stands for
    support: float = 0.0  # m^2 of horizontal surface seen (by the estimate of its frame)
    stable: int = 0  # frames in a row the estimate moved less than STABLE_DEG
    frames: int = 0  # frames observed
    floor_hist: np.ndarray = field(  # (B, 3) per internal z bin: area, area * z over all
        default_factory=lambda: np.zeros((_BINS, 3)))  # frames, most area (+-1 bin) in one
    lowest_camera: float = np.inf  # internal z of the lowest camera so far


class WorldPlan(NamedTuple):
    """What one frame does to the world frame (committed only if the frame is fused)."""

    state: WorldState  # the state after the frame
    pose: np.ndarray  # (4, 4) float64 the frame's camera-to-internal pose, OpenCV axes
    floor: float  # internal z of the floor for this frame's HHA, metres
    move: tuple[np.ndarray, np.ndarray] | None  # (R (3, 3), t (3,)) taking the map's
    # internal coordinates to the new internal frame, or None when it did not change


class WorldFrame:
    """The world frame of one scan: ``plan`` a frame (pure), ``commit`` it when fused."""

    def __init__(self, settings: WorldSettings, state: WorldState | None = None) -> None:
        self.settings = settings
        if state is None:
            up = None if settings.world_up is None else unit_up(settings.world_up)
            state = WorldState(up=up, up_fixed=up is not None)
        self.state = state

    # ---- what a client sees ------------------------------------------------------------
    @property
    def alignment(self) -> Alignment | None:
        return self.state.align

    def info(self) -> WorldInfo:
        s, g = self.state, self.settings
        up = None if s.align is None else s.align.up()
        floor = None
        if s.align is not None:
            floor = floor_internal(s, g) + float(up @ s.align.origin)
        return WorldInfo(
            None if up is None else tuple(float(v) for v in up),
            "given" if g.world_up is not None else "estimated",
            bool(s.up_fixed), floor,
            "given" if g.floor_height is not None else
            ("estimated" if _floor_seen(s, g) is not None else "prior"),
        )

    # ---- one frame ---------------------------------------------------------------------
    def plan(self, frame: Frame, min_depth: float, max_depth: float) -> WorldPlan:
        """The frame's internal pose and floor, and the state after it (nothing changes)."""
        g, s = self.settings, self.state
        pose = opencv_pose(frame.pose, g.camera_axes)  # client world, OpenCV axes
        cam_n, cam_p, area = _surface_sample(frame.depth, frame.intrinsics, min_depth,
                                             max_depth)
        first = s.first_pose if s.first_pose is not None else pose
        s = replace(s, first_pose=first, frames=s.frames + 1,
                    prior=s.prior - pose[:3, 1])  # image up = -y of an OpenCV camera
        if not s.up_fixed:
            s = _update_up(s, rotate(cam_n, pose[:3, :3]), area)  # normals: client world
        move = None
        if s.align is None or _needs_realign(s):
            new_align = alignment(s.up, s.first_pose)
            if s.align is not None:
                move = s.align.moved_to(new_align)
                if angle_deg(s.aligned_up, s.up) >= REALIGN_DEG:  # heights moved: start over
                    s = replace(s, floor_hist=np.zeros((_BINS, 3)), lowest_camera=np.inf)
            s = replace(s, align=new_align, aligned_up=s.up)
        internal = s.align.pose(pose)
        if g.floor_height is None:
            s = _update_floor(s, internal, cam_n, cam_p, area)
        return WorldPlan(s, internal, floor_internal(s, g), move)

    def commit(self, plan: WorldPlan) -> None:
        self.state = plan.state

    # ---- snapshots ---------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        s = self.state
        out: dict[str, Any] = {
            "up_fixed": s.up_fixed, "support": s.support, "stable": s.stable,
            "frames": s.frames, "prior": s.prior.tolist(),
            "lowest_camera": None if not np.isfinite(s.lowest_camera) else s.lowest_camera,
            "up": None if s.up is None else s.up.tolist(),
            "aligned_up": None if s.aligned_up is None else s.aligned_up.tolist(),
            "first_pose": None if s.first_pose is None else s.first_pose.tolist(),
            "align": None if s.align is None else
            [s.align.rotation.tolist(), s.align.origin.tolist()],
            "normals": _b64(s.normals, np.float32), "weights": _b64(s.weights, np.float32),
        }
        nz = np.flatnonzero(s.floor_hist.any(axis=1))
        out["floor_bins"] = nz.tolist()
        out["floor_values"] = _b64(s.floor_hist[nz], np.float64)
        return out

    @classmethod
    def from_dict(cls, settings: WorldSettings, data: dict[str, Any]) -> WorldFrame:
        hist = np.zeros((_BINS, 3))
        hist[np.asarray(data["floor_bins"], np.int64)] = \
            _unb64(data["floor_values"], np.float64).reshape(-1, 3)
        align = None
        if data["align"] is not None:
            align = Alignment(np.asarray(data["align"][0], np.float64),
                              np.asarray(data["align"][1], np.float64))
        state = WorldState(
            align=align,
            first_pose=None if data["first_pose"] is None else np.asarray(data["first_pose"]),
            up=None if data["up"] is None else np.asarray(data["up"], np.float64),
            aligned_up=None if data["aligned_up"] is None else
            np.asarray(data["aligned_up"], np.float64),
            up_fixed=bool(data["up_fixed"]), prior=np.asarray(data["prior"], np.float64),
            normals=_unb64(data["normals"], np.float32).reshape(-1, 3),
            weights=_unb64(data["weights"], np.float32), support=float(data["support"]),
            stable=int(data["stable"]), frames=int(data["frames"]), floor_hist=hist,
            lowest_camera=np.inf if data["lowest_camera"] is None else data["lowest_camera"],
        )
        return cls(settings, state)

    @classmethod
    def identity(cls, settings: WorldSettings) -> WorldFrame:
        """The frame of a snapshot written before world frames existed: the client's world
        as it is (+z up, floor at z = 0), as that release assumed."""
        up = np.array([0.0, 0.0, 1.0])
        align = Alignment(np.eye(3), np.zeros(3))
        pose = np.eye(4)
        fixed = WorldSettings(settings.camera_axes, (0.0, 0.0, 1.0), 0.0,
                              settings.camera_height_prior)
        return cls(fixed, WorldState(align=align, first_pose=pose, up=up, up_fixed=True,
                                     aligned_up=up))


# ---- up ------------------------------------------------------------------------------------
def estimate_up(normals: np.ndarray, weights: np.ndarray, prior: np.ndarray) -> np.ndarray:
    """(3,) unit world up from surface normals.

    Horizontal surfaces (floor, table tops, ceiling) have normals along up, walls
    across it. The candidate is the principal direction of the normals nearest to the
    cameras' image up (``prior``); three re-weightings then make it the direction most
    parallel to the horizontal surfaces' normals and most perpendicular to the walls'.
    With no horizontal surface near the prior, up is the prior made perpendicular to the
    dominant wall normals.

    Args:
        normals: (M, 3) unit normals, world frame; weights: (M,) their areas, m^2.
        prior: (3,) unit, roughly up (the cameras' mean image up direction).
    """
    w = weights.astype(np.float64)
    n = normals.astype(np.float64)
    if n.shape[0] == 0:
        return prior
    vals, vecs = np.linalg.eigh((n * w[:, None]).T @ n)  # ascending
    strong = vals >= 0.05 * vals.sum()
    cosines = np.abs(vecs.T @ prior) * strong
    best = int(np.argmax(cosines))
    if cosines[best] < np.cos(np.radians(50.0)):
        g = prior.copy()
        for i in np.flatnonzero(vals >= 0.2 * vals.sum()):
            g -= (g @ vecs[:, i]) * vecs[:, i]
        norm = np.linalg.norm(g)
        return g / norm if norm > 1e-6 else prior
    g = vecs[:, best] * np.sign(vecs[:, best] @ prior)
    for _ in range(3):
        c = np.abs(n @ g)
        h, v = c > HORIZONTAL_COS, c < VERTICAL_SIN
        m = (n[h] * w[h, None]).T @ n[h] - (n[v] * w[v, None]).T @ n[v]
        top = np.linalg.eigh(m)[1][:, -1]
        g = top * (1.0 if top @ g >= 0 else -1.0)
    return g


def _update_up(s: WorldState, normals: np.ndarray, area: np.ndarray) -> WorldState:
    rng = np.random.default_rng(s.frames)
    if normals.shape[0] > PER_FRAME:
        pick = rng.choice(normals.shape[0], PER_FRAME, replace=False)
        scale = area.sum() / max(area[pick].sum(), 1e-12)
        normals, area = normals[pick], area[pick] * scale
    pool_n = np.concatenate([s.normals, normals.astype(np.float32)])
    pool_w = np.concatenate([s.weights, area.astype(np.float32)])
    if pool_n.shape[0] > RESERVOIR:
        keep = np.sort(rng.choice(pool_n.shape[0], RESERVOIR, replace=False))
        pool_w = pool_w[keep] * (pool_w.sum() / max(pool_w[keep].sum(), 1e-12))
        pool_n = pool_n[keep]
    prior = s.prior / max(np.linalg.norm(s.prior), 1e-12)
    up = estimate_up(pool_n, pool_w, prior)
    support = s.support + float(area[np.abs(_dot(normals, up)) > HORIZONTAL_COS].sum())
    steady = s.up is not None and angle_deg(up, s.up) < STABLE_DEG
    stable = s.stable + 1 if steady else 0
    fixed = (support >= FIX_AREA_M2 and stable >= STABLE_FRAMES) or \
        s.frames >= FIX_AFTER_FRAMES
    if fixed:  # the sample is no longer needed
        pool_n, pool_w = np.zeros((0, 3), np.float32), np.zeros(0, np.float32)
    return replace(s, up=up, up_fixed=fixed, normals=pool_n, weights=pool_w,
                   support=support, stable=stable)


def _needs_realign(s: WorldState) -> bool:
    """Whether the up estimate has moved far enough from the one the alignment was made
    from (any distance once the estimate is fixed: the fixed frame is exact)."""
    if s.up_fixed:
        return not np.array_equal(s.aligned_up, s.up)
    return angle_deg(s.aligned_up, s.up) > REALIGN_DEG


# ---- floor ---------------------------------------------------------------------------------
def floor_internal(s: WorldState, g: WorldSettings) -> float:
    """Internal z of the floor: given, the lowest large up-facing plane, or the prior."""
    if g.floor_height is not None:
        return float(g.floor_height) - float(s.align.up() @ s.align.origin) \
            if s.align is not None else 0.0
    seen = _floor_seen(s, g)
    return seen if seen is not None else -float(g.camera_height_prior)


def _floor_seen(s: WorldState, g: WorldSettings) -> float | None:
    """Internal z of the lowest up-facing plane that can be the floor, or None.

    A plane is a peak of the height histogram that one frame saw at least
    ``FLOOR_MIN_AREA_M2`` of (within +-1 bin). It can be the floor when it lies
    ``FLOOR_HAND_HELD_M`` below every camera: a hand-held or head-mounted camera is 1.2 to
    1.7 m above the floor but only 0.5 to 0.9 m above a desk it looks at. A camera lower
    than that (a robot's) never finds its floor this way: its client gives
    ``floor_height`` (a ROS ``map`` frame on the floor: 0)."""
    area, mass = s.floor_hist[:, 0], s.floor_hist[:, 2]
    inner = mass[1:-1]
    peaks = 1 + np.flatnonzero((inner >= mass[:-2]) & (inner > mass[2:]) &
                               (inner >= FLOOR_MIN_AREA_M2))
    for peak in peaks:  # lowest first
        sl = slice(peak - 1, peak + 2)
        z = float(s.floor_hist[sl, 1].sum() / max(area[sl].sum(), 1e-12))
        if z <= s.lowest_camera - FLOOR_HAND_HELD_M:
            return z
    return None


def _update_floor(s: WorldState, pose: np.ndarray, cam_n: np.ndarray, cam_p: np.ndarray,
                  area: np.ndarray) -> WorldState:
    up_cam = pose[2, :3]  # internal +z in camera coordinates
    up_facing = _dot(cam_n, up_cam) > FLOOR_COS
    z = _dot(cam_p[up_facing], up_cam) + pose[2, 3]
    at = np.floor((z + FLOOR_RANGE_M) / FLOOR_BIN_M)  # float: a far pose must not wrap
    inside = (at >= 0) & (at < _BINS)
    bins = at[inside].astype(np.int64)
    hist = s.floor_hist.copy()
    a = area[up_facing][inside]
    seen = np.bincount(bins, a, _BINS)
    hist[:, 0] += seen
    hist[:, 1] += np.bincount(bins, a * z[inside], _BINS)
    hist[:, 2] = np.maximum(hist[:, 2], np.convolve(seen, np.ones(3), mode="same"))
    return replace(s, floor_hist=hist, lowest_camera=min(s.lowest_camera, float(pose[2, 3])))


# ---- the sample of a frame's surface ------------------------------------------------------
def _surface_sample(depth: np.ndarray, k: Intrinsics, min_depth: float, max_depth: float
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Normals, points (camera frame) and areas of a coarse grid over the depth image, where
    the surface is smooth: (M, 3) float32 unit normals (towards the camera), (M, 3) float32
    metres and (M,) float64 m^2 (the area of the grid cell each sample stands for, on
    its plane). Depth is averaged over cells of ``step`` x ``step`` pixels (cells with a
    missing reading are left out), so the normals see no more noise than a smoothed image."""
    step = max(1, round(depth.shape[1] / SAMPLE_COLUMNS))
    h, w = depth.shape[0] // step, depth.shape[1] // step
    d = depth[: h * step, : w * step]
    ok = ((d > min_depth) & (d < max_depth)).astype(np.float32)
    z = cv2.resize(d * ok, (w, h), interpolation=cv2.INTER_AREA)  # cell means
    full = cv2.resize(ok, (w, h), interpolation=cv2.INTER_AREA) > 0.999  # no gap in the cell
    rows = (np.arange(h, dtype=np.float32) * step + (step - 1) / 2 - k.cy) / k.fy
    cols = (np.arange(w, dtype=np.float32) * step + (step - 1) / 2 - k.cx) / k.fx
    x, y = cols[None, :] * z, rows[:, None] * z  # (h, w)
    # central differences across the grid: an edge (a step in depth) is not a surface
    dzx, dzy = z[1:-1, 2:] - z[1:-1, :-2], z[2:, 1:-1] - z[:-2, 1:-1]
    zc = z[1:-1, 1:-1]
    smooth = (full[1:-1, 2:] & full[1:-1, :-2] & full[2:, 1:-1] & full[:-2, 1:-1]
              & full[1:-1, 1:-1] & (np.abs(dzx) < 0.1 * zc) & (np.abs(dzy) < 0.1 * zc))
    ux, uy = (x[1:-1, 2:] - x[1:-1, :-2])[smooth], (y[1:-1, 2:] - y[1:-1, :-2])[smooth]
    vx, vy = (x[2:, 1:-1] - x[:-2, 1:-1])[smooth], (y[2:, 1:-1] - y[:-2, 1:-1])[smooth]
    dzx, dzy, zc = dzx[smooth], dzy[smooth], zc[smooth]
    px, py = x[1:-1, 1:-1][smooth], y[1:-1, 1:-1][smooth]
    nx, ny, nz = uy * dzy - dzx * vy, dzx * vx - ux * dzy, ux * vy - uy * vx
    inv = 1.0 / np.maximum(np.sqrt(nx * nx + ny * ny + nz * nz), 1e-12)
    along = (nx * px + ny * py + nz * zc) * inv  # n . p: > 0 faces away from the camera
    flip = np.where(along > 0, -inv, inv)
    n = np.stack([nx * flip, ny * flip, nz * flip], axis=1)
    p = np.stack([px, py, zc], axis=1)
    slant = np.maximum(np.abs(along) / np.maximum(np.sqrt(px * px + py * py + zc * zc), 1e-9),
                       0.2)
    area = (zc.astype(np.float64) * step) ** 2 / (k.fx * k.fy) / slant
    return n.astype(np.float32), p.astype(np.float32), area


def _dot(points: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(M,) float64 ``points @ v`` of (M, 3) points, without BLAS (``rotate`` says why)."""
    p = points.astype(np.float64)
    return p[:, 0] * v[0] + p[:, 1] * v[1] + p[:, 2] * v[2]


def _b64(a: np.ndarray, dtype) -> str:
    return base64.b64encode(np.ascontiguousarray(a, dtype=np.dtype(dtype).newbyteorder("<"))
                            .tobytes()).decode()


def _unb64(text: str, dtype) -> np.ndarray:
    return np.frombuffer(base64.b64decode(text), dtype=np.dtype(dtype).newbyteorder("<")) \
        .astype(dtype)
