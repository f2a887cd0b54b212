"""Depth-camera realism applied to noise-free renders: each effect is one knob."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np


@dataclass(frozen=True)
class SensorConfig:
    """What the simulated RGB-D sensor gets wrong (defaults: a Kinect-like camera)."""

    depth_noise_a: float = 0.0012  # depth noise sigma = a + b z^2: constant part, metres
    depth_noise_b: float = 0.0019  # ... quadratic part, 1 / metre
    grazing_deg: float = 80.0  # no depth where the ray meets the surface beyond this, degrees
    grazing_ramp_deg: float = 8.0  # dropout probability rises over this many degrees below it
    edge_jump: float = 0.05  # a neighbour step larger than this fraction of depth is an edge
    edge_dropout: float = 0.5  # probability that a pixel next to a depth edge has no depth
    edge_width: int = 1  # pixels on each side of an edge that may drop out
    speckle: float = 0.002  # probability that any pixel has no depth
    min_depth: float = 0.2  # no depth closer than this, metres
    max_depth: float = 6.0  # far range cutoff, metres (inf = none)
    color_noise: float = 3.0  # sigma of Gaussian colour noise, 8-bit levels
    pose_noise_m: float = 0.005  # sigma of the reported pose's translation error, metres
    pose_noise_deg: float = 0.25  # sigma of the reported pose's rotation error, degrees

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not value >= 0 or (math.isinf(value) and f.name != "max_depth"):
                raise ValueError(f"sensor.{f.name} must be finite and >= 0, got {value}")
        for name in ("edge_dropout", "speckle"):
            if getattr(self, name) > 1:
                raise ValueError(f"sensor.{name} is a probability, got {getattr(self, name)}")
        if self.grazing_deg > 90 or self.grazing_ramp_deg > self.grazing_deg:
            raise ValueError(f"sensor.grazing_deg must be in 0..90 and >= grazing_ramp_deg, "
                             f"got {self.grazing_deg}, {self.grazing_ramp_deg}")
        if self.max_depth <= self.min_depth:
            raise ValueError(f"sensor.max_depth must exceed min_depth, got {self.max_depth}")

    @classmethod
    def ideal(cls) -> SensorConfig:
        """A perfect sensor: exact depth everywhere, exact colour and pose."""
        return cls(depth_noise_a=0.0, depth_noise_b=0.0, grazing_deg=90.0, grazing_ramp_deg=0.0,
                   edge_jump=0.0, edge_dropout=0.0, edge_width=0, speckle=0.0, min_depth=0.0,
                   max_depth=math.inf, color_noise=0.0, pose_noise_m=0.0, pose_noise_deg=0.0)


def depth_sigma(z: np.ndarray, cfg: SensorConfig) -> np.ndarray:
    """Depth noise standard deviation at depth ``z`` (metres), same shape."""
    return cfg.depth_noise_a + cfg.depth_noise_b * z * z


def edge_mask(depth: np.ndarray, jump: float, width: int) -> np.ndarray:
    """Pixels within ``width`` of a depth discontinuity: (H, W) float depth -> (H, W) bool.

    A pixel is on an edge when a 4-neighbour differs by more than ``jump`` times the
    nearer depth, or one of the two has no depth."""
    edge = np.zeros(depth.shape, dtype=bool)
    for axis in (0, 1):
        a = depth[:-1] if axis == 0 else depth[:, :-1]
        b = depth[1:] if axis == 0 else depth[:, 1:]
        step = (np.abs(a - b) > jump * np.minimum(a, b)) | ((a > 0) != (b > 0))
        if axis == 0:
            edge[:-1] |= step
            edge[1:] |= step
        else:
            edge[:, :-1] |= step
            edge[:, 1:] |= step
    for _ in range(max(width - 1, 0)):
        grown = edge.copy()
        grown[1:] |= edge[:-1]
        grown[:-1] |= edge[1:]
        grown[:, 1:] |= edge[:, :-1]
        grown[:, :-1] |= edge[:, 1:]
        edge = grown
    return edge


def noisy_depth(depth: np.ndarray, cos_incidence: np.ndarray, cfg: SensorConfig,
                rng: np.random.Generator) -> np.ndarray:
    """Sensor depth from a true render.

    Args:
        depth: (H, W) float32 true depth, metres, 0 = no hit.
        cos_incidence: (H, W) |cos| of the angle between ray and surface normal.
    Returns:
        (H, W) float32 metres, 0 = no reading.
    """
    z = depth.astype(np.float64)
    out = z + rng.standard_normal(z.shape) * depth_sigma(z, cfg)
    drop = (z <= 0) | (z < cfg.min_depth) | (z > cfg.max_depth) | (out <= 0)
    if cfg.grazing_deg < 90:
        hard = np.cos(np.deg2rad(cfg.grazing_deg))
        soft = np.cos(np.deg2rad(cfg.grazing_deg - cfg.grazing_ramp_deg))
        p = np.clip((soft - cos_incidence) / max(soft - hard, 1e-9), 0.0, 1.0)
        drop |= rng.random(z.shape) < p
    if cfg.edge_dropout > 0 and cfg.edge_width > 0:
        near_edge = edge_mask(z, cfg.edge_jump, cfg.edge_width)
        drop |= near_edge & (rng.random(z.shape) < cfg.edge_dropout)
    if cfg.speckle > 0:
        drop |= rng.random(z.shape) < cfg.speckle
    out[drop] = 0.0
    return out.astype(np.float32)


def noisy_color(color: np.ndarray, cfg: SensorConfig, rng: np.random.Generator) -> np.ndarray:
    """(H, W, 3) uint8 -> (H, W, 3) uint8 with Gaussian noise of ``cfg.color_noise`` levels."""
    if cfg.color_noise <= 0:
        return color.copy()
    noisy = color + rng.standard_normal(color.shape) * cfg.color_noise
    return np.clip(np.rint(noisy), 0, 255).astype(np.uint8)


def axis_angle(rotvec: np.ndarray) -> np.ndarray:
    """(3,) rotation vector (radians) -> (3, 3) rotation matrix (Rodrigues)."""
    angle = float(np.linalg.norm(rotvec))
    if angle < 1e-12:
        return np.eye(3)
    k = rotvec / angle
    cross = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * cross + (1 - np.cos(angle)) * cross @ cross


def noisy_pose(pose: np.ndarray, cfg: SensorConfig, rng: np.random.Generator) -> np.ndarray:
    """(4, 4) true camera-to-world -> (4, 4) float64 as a tracker would report it."""
    out = np.array(pose, dtype=np.float64)
    if cfg.pose_noise_deg > 0:
        out[:3, :3] = axis_angle(rng.normal(0.0, np.deg2rad(cfg.pose_noise_deg), 3)) @ out[:3, :3]
    if cfg.pose_noise_m > 0:
        out[:3, 3] += rng.normal(0.0, cfg.pose_noise_m, 3)
    return out
