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
    # camera effects (fapc.data.synthetic.camera), all off by default; harsh() sets them
    disparity_fb: float = 0.0  # focal length x baseline, px * m (Kinect v1 43.5); 0 = off
    disparity_step: float = 0.125  # disparity resolution, pixels (Kinect v1: 1/8)
    flying_pixels: float = 0.0  # probability that a depth-edge pixel reads between sides
    dark_dropout: float = 0.0  # probability of no depth on black surfaces
    dark_level: float = 0.12  # luminance 0..1 below which dark surfaces lose depth
    shiny_dropout: float = 0.0  # probability of no depth on glass, screens, mirrors, metal
    exposure: float = 0.0  # amplitude of the auto exposure's slow drift, stops
    white_balance: float = 0.0  # sigma of the per-scan log gain of each colour channel
    shot_noise: float = 0.0  # colour noise sigma = shot_noise * sqrt(level), 8-bit levels
    motion_blur: float = 0.0  # exposure time as a share of the frame interval (0 = off)
    misregistration_px: float = 0.0  # colour shifted against depth by up to this, px at 640
    jpeg_quality: int = 0  # JPEG round trip of the colour at this quality (0 = none)

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not value >= 0 or (math.isinf(value) and f.name != "max_depth"):
                raise ValueError(f"sensor.{f.name} must be finite and >= 0, got {value}")
        if self.jpeg_quality > 100 or self.jpeg_quality != int(self.jpeg_quality):
            raise ValueError(f"sensor.jpeg_quality must be an integer in 0..100, "
                             f"got {self.jpeg_quality}")
        if self.disparity_step <= 0:
            raise ValueError(f"sensor.disparity_step must be > 0, got {self.disparity_step}")
        if not 0 < self.dark_level <= 1:
            raise ValueError(f"sensor.dark_level must be in (0, 1], got {self.dark_level}")
        for name in ("edge_dropout", "speckle", "flying_pixels", "dark_dropout",
                     "shiny_dropout"):
            if getattr(self, name) > 1:
                raise ValueError(f"sensor.{name} is a probability, got {getattr(self, name)}")
        if self.grazing_deg > 90 or self.grazing_ramp_deg > self.grazing_deg:
            raise ValueError(f"sensor.grazing_deg must be in 0..90 and >= grazing_ramp_deg, "
                             f"got {self.grazing_deg}, {self.grazing_ramp_deg}")
        if self.max_depth <= self.min_depth:
            raise ValueError(f"sensor.max_depth must exceed min_depth, got {self.max_depth}")

    @property
    def camera_effects(self) -> bool:
        """Whether any effect of :mod:`fapc.data.synthetic.camera` is on."""
        return any(getattr(self, name) > 0 for name in CAMERA_EFFECTS)

    @classmethod
    def harsh(cls) -> SensorConfig:
        """A consumer RGB-D camera at its worst, with parameters from the literature.

        Depth: Kinect v1 structured light (Khoshelham and Elberink 2012: disparity in 1/8
        px of f b = 580 px x 7.5 cm, so readings 7 cm apart at 5 m; random error growing
        with z^2, here 3.5 mm/m^2, between Kinect v1's and a RealSense D435's), more
        dropout at grazing angles than the default (Nguyen et al. 2012: the error grows
        fast beyond 70 degrees), at edges, on dark and shiny surfaces, flying pixels, a
        4.5 m range. Colour: auto exposure drifting by up to half a stop, white balance
        off by ~8 % per channel, shot noise, motion blur over half the frame interval,
        colour 3 px (at 640) off depth, JPEG at quality 70.
        """
        return cls(depth_noise_a=0.0015, depth_noise_b=0.0035, grazing_deg=75.0,
                   grazing_ramp_deg=15.0, edge_jump=0.04, edge_dropout=0.7, edge_width=2,
                   speckle=0.005, min_depth=0.4, max_depth=4.5, color_noise=2.0,
                   disparity_fb=43.5, disparity_step=0.125, flying_pixels=0.5,
                   dark_dropout=0.8, dark_level=0.12, shiny_dropout=0.5, exposure=0.5,
                   white_balance=0.08, shot_noise=0.6, motion_blur=0.5,
                   misregistration_px=3.0, jpeg_quality=70)

    @classmethod
    def preset(cls, name: str) -> SensorConfig:
        """``"default"``, ``"harsh"`` or ``"ideal"`` (:data:`SENSOR_PRESETS`)."""
        if name not in SENSOR_PRESETS:
            raise ValueError(f"sensor must be one of {SENSOR_PRESETS}, got {name!r}")
        return {"default": cls, "harsh": cls.harsh, "ideal": cls.ideal}[name]()

    @classmethod
    def ideal(cls) -> SensorConfig:
        """A perfect sensor: exact depth everywhere, exact colour and pose."""
        return cls(depth_noise_a=0.0, depth_noise_b=0.0, grazing_deg=90.0, grazing_ramp_deg=0.0,
                   edge_jump=0.0, edge_dropout=0.0, edge_width=0, speckle=0.0, min_depth=0.0,
                   max_depth=math.inf, color_noise=0.0, pose_noise_m=0.0, pose_noise_deg=0.0)


SENSOR_PRESETS = ("default", "harsh", "ideal")
CAMERA_EFFECTS = ("disparity_fb", "flying_pixels", "dark_dropout", "shiny_dropout", "exposure",
                  "white_balance", "shot_noise", "motion_blur", "misregistration_px",
                  "jpeg_quality")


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
