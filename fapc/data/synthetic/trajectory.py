"""Camera paths like a person scanning a room with a hand-held depth camera.

Waypoints go round the room at head height, clear of furniture; a closed Catmull-Rom
spline through them gives smooth positions, and a second one through unit viewing
directions (towards furniture ahead of the person, below eye level) smooth turns.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fapc.data.synthetic.scene import Scene


@dataclass(frozen=True)
class TrajectoryConfig:
    """How the scanning person moves."""

    height: tuple[float, float] = (1.3, 1.7)  # camera height range above the floor, metres
    waypoints: int = 6  # waypoints per loop round the room
    wall_margin: float = 0.5  # keep the camera this far from the walls, metres
    clearance: float = 0.3  # keep the camera this far from any solid, metres
    target_height: tuple[float, float] = (0.3, 1.0)  # height of look-at targets, metres
    roll_deg: float = 3.0  # standard deviation of camera roll, degrees

    def __post_init__(self) -> None:
        if not 0 < self.height[0] <= self.height[1]:
            raise ValueError(f"trajectory height must be an increasing positive range, "
                             f"got {self.height}")
        if self.waypoints < 3:
            raise ValueError(f"trajectory waypoints must be >= 3, got {self.waypoints}")


def catmull_rom(points: np.ndarray, samples: int) -> np.ndarray:
    """A closed, uniform Catmull-Rom spline through control points.

    Args:
        points: (K, D) control points, K >= 3; the curve returns to the first.
        samples: number of samples along the whole loop.
    Returns:
        (samples, D) float64; sample 0 is ``points[0]``.
    """
    k = len(points)
    u = np.arange(samples) * k / max(samples, 1)
    seg = np.floor(u).astype(np.int64) % k
    t = (u - np.floor(u))[:, None]
    p0, p1 = points[(seg - 1) % k], points[seg]
    p2, p3 = points[(seg + 1) % k], points[(seg + 2) % k]
    return 0.5 * (
        2 * p1 + (-p0 + p2) * t + (2 * p0 - 5 * p1 + 4 * p2 - p3) * t**2
        + (-p0 + 3 * p1 - 3 * p2 + p3) * t**3
    )


def look_at(eye: np.ndarray, target: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """(4, 4) float64 camera-to-world pose at ``eye`` looking at ``target`` (OpenCV axes:
    x right, y down, z forward; world z up), rolled by ``roll`` radians."""
    forward = target - eye
    forward = forward / np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    if np.linalg.norm(right) < 1e-6:  # looking straight up or down
        right = np.array([1.0, 0.0, 0.0])
    right = right / np.linalg.norm(right)
    down = np.cross(forward, right)
    c, s = np.cos(roll), np.sin(roll)
    right, down = c * right + s * down, -s * right + c * down
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = right, down, forward, eye
    return pose


def _waypoints(scene: Scene, rng: np.random.Generator, cfg: TrajectoryConfig) -> np.ndarray:
    """(K, 3) free camera positions round the room, in loop order."""
    lx, ly = scene.size[0], scene.size[1]
    m = min(cfg.wall_margin, lx / 2 - 0.05, ly / 2 - 0.05)
    centre = np.array([lx / 2, ly / 2])
    start = rng.uniform(0, 2 * np.pi)
    out = []
    for k in range(cfg.waypoints):
        angle = start + 2 * np.pi * k / cfg.waypoints
        best = None
        for _ in range(30):
            radius = rng.uniform(0.2, 1.0)
            xy = centre + radius * (centre - m) * np.array([np.cos(angle), np.sin(angle)])
            p = np.array([xy[0], xy[1], rng.uniform(*cfg.height)])
            gap = scene.clearance(p[None])[0]
            if best is None or gap > best[0]:
                best = (gap, p)
            if gap >= cfg.clearance:
                break
        out.append(best[1])
    return np.array(out)


def _targets(scene: Scene, rng: np.random.Generator, cfg: TrajectoryConfig,
             eyes: np.ndarray) -> np.ndarray:
    """(K, 3) look-at targets, one per eye: the person faces into the room (towards the
    centre, give or take 45 degrees) and looks at the furniture nearest that direction,
    so targets move round the room with the eyes and the view turns smoothly."""
    a = scene.arrays
    furniture = (a.center[:, 2] < 1.5) & (a.center[:, 2] > 0.05) & (a.half.max(axis=1) < 1.5)
    centres = a.center[furniture]
    mid = scene.size[:2] / 2
    out = []
    previous = None
    for eye in eyes:
        inward = np.arctan2(*(mid - eye[:2])[::-1]) + rng.uniform(-0.6, 0.6)
        heading = np.array([np.cos(inward), np.sin(inward)])
        target = eye[:2] + heading * rng.uniform(1.5, 2.5)
        if len(centres) and rng.random() < 0.7:
            rel = centres[:, :2] - eye[:2]
            dist = np.linalg.norm(rel, axis=1)
            cos = rel @ heading / np.maximum(dist, 1e-9)
            ok = (cos > np.cos(np.deg2rad(35))) & (dist > 1.0)
            if np.any(ok):
                target = centres[ok][np.argmin(dist[ok]), :2]
        way = target - eye[:2]
        if previous is not None and way @ previous < np.cos(np.deg2rad(100)) * np.linalg.norm(way):
            target = eye[:2] + heading * 2.0  # turning too far from the last view
        previous = (target - eye[:2]) / np.linalg.norm(target - eye[:2])
        out.append([target[0], target[1], rng.uniform(*cfg.target_height)])
    return np.array(out)


def scan_trajectory(scene: Scene, num_frames: int, rng: np.random.Generator,
                    cfg: TrajectoryConfig | None = None) -> np.ndarray:
    """Smooth camera-to-world poses of one scan: (num_frames, 4, 4) float64."""
    cfg = cfg or TrajectoryConfig()
    if num_frames < 1:
        raise ValueError(f"num_frames must be >= 1, got {num_frames}")
    eyes = _waypoints(scene, rng, cfg)
    targets = _targets(scene, rng, cfg, eyes)
    path = catmull_rom(eyes, num_frames)  # (F, 3)
    views = targets - eyes
    views /= np.linalg.norm(views, axis=1, keepdims=True)
    forward = catmull_rom(views, num_frames)  # (F, 3) viewing directions, then normalised
    forward /= np.linalg.norm(forward, axis=1, keepdims=True)
    lo = np.array([0.15, 0.15, 0.3])
    path = np.clip(path, lo, scene.size - lo)
    path[:, 2] = np.clip(path[:, 2], *cfg.height)  # the spline overshoots a little
    rolls = catmull_rom(rng.normal(0.0, np.deg2rad(cfg.roll_deg), (cfg.waypoints, 1)),
                        num_frames)[:, 0]
    look = path + forward
    return np.stack([look_at(p, t, r) for p, t, r in zip(path, look, rolls, strict=True)])

