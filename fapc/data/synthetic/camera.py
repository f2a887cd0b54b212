"""What a real RGB-D camera does beyond Gaussian noise and dropouts (``SensorConfig``'s
camera effects, all off by default; :meth:`SensorConfig.harsh` turns them on).

Depth, as a structured-light or stereo camera measures it:

- **disparity quantisation**: the camera measures disparity d = f b / z in steps of
  ``disparity_step`` pixels, so depth comes in steps that grow with z^2 (Kinect v1:
  f b = 580 px x 7.5 cm, 1/8 px, about 7 cm between readings at 5 m; Khoshelham and
  Elberink 2012);
- **flying pixels**: a pixel on a depth edge reads a depth between the two sides;
- **dark and shiny surfaces**: no reading on IR-absorbing dark surfaces (by the true
  colour's luminance) and on glass, mirrors, screens and metal (by NYU40 label).

Colour, as a consumer camera's auto exposure and white balance deliver it:

- **exposure** drifting smoothly over the scan, **white balance** off per scan;
- **motion blur** along the image motion of the frame, over ``motion_blur`` of the frame
  interval; **shot noise** (sigma proportional to the square root of the level);
- **misregistration**: colour shifted against depth by a per-scan offset;
- **JPEG** artefacts of a lossy encoding.

Every random draw comes from the generators passed in, so a scan stays a function of its
seed; none is drawn when an effect is off.
"""

from __future__ import annotations

from typing import NamedTuple

import cv2
import numpy as np

from fapc.data.labels import NYU40

# surfaces a structured-light camera reads badly: glass, mirrors, screens, polished metal
SHINY_NYU40_IDS = (NYU40["window"], NYU40["mirror"], NYU40["television"],
                   NYU40["refrigerator"], NYU40["sink"], NYU40["whiteboard"])


class ScanDraw(NamedTuple):
    """The per-scan part of the camera effects."""

    white_balance: np.ndarray  # (3,) float64 RGB gains
    exposure_phase: np.ndarray  # (3,) float64 radians of the exposure drift's components
    shift_px: np.ndarray  # (2,) float64 colour offset against depth (x, y), pixels at 640


def draw_scan(cfg, rng: np.random.Generator) -> ScanDraw:
    """The per-scan draws of ``cfg`` (a :class:`SensorConfig`)."""
    wb = np.exp(rng.normal(0.0, cfg.white_balance, 3)) if cfg.white_balance > 0 else np.ones(3)
    phase = rng.uniform(0, 2 * np.pi, 3) if cfg.exposure > 0 else np.zeros(3)
    shift = np.zeros(2)
    if cfg.misregistration_px > 0:
        angle = rng.uniform(0, 2 * np.pi)
        shift = cfg.misregistration_px * rng.uniform(0.5, 1.0) * np.array(
            [np.cos(angle), np.sin(angle)])
    return ScanDraw(wb, phase, shift)


def exposure_gain(cfg, draw: ScanDraw, t: float) -> float:
    """The auto exposure's gain at ``t`` seconds: 2^(``exposure`` stops x the mean of
    three slow waves, periods 3.1, 5.3 and 8.9 s), so within +-``exposure`` stops."""
    if cfg.exposure <= 0:
        return 1.0
    waves = np.sin(2 * np.pi * t / np.array([3.1, 5.3, 8.9]) + draw.exposure_phase)
    return float(2.0 ** (cfg.exposure * waves.mean()))


def optics(color: np.ndarray, cfg, draw: ScanDraw, t: float,
           motion_px: tuple[float, float]) -> np.ndarray:
    """Motion blur, exposure and white balance of the light reaching the sensor.

    Args:
        color: (H, W, 3) uint8 true colour.
        motion_px: (2,) image motion over one frame interval, pixels (x, y).
    Returns:
        (H, W, 3) uint8.
    """
    out = color.astype(np.float32)
    length = cfg.motion_blur * float(np.hypot(*motion_px))
    if length >= 1.0:
        out = cv2.filter2D(out, -1, _line_kernel(length, np.arctan2(motion_px[1], motion_px[0])),
                           borderType=cv2.BORDER_REFLECT)
    gain = exposure_gain(cfg, draw, t) * draw.white_balance.astype(np.float32)
    return np.clip(np.rint(out * gain), 0, 255).astype(np.uint8)


def _line_kernel(length: float, angle: float) -> np.ndarray:
    """A normalised line of ``length`` pixels at ``angle`` radians: (k, k) float32."""
    k = int(np.ceil(length)) | 1
    kernel = np.zeros((k, k), np.float32)
    c = (k - 1) / 2
    for s in np.linspace(-length / 2, length / 2, max(int(4 * length), 2)):
        x, y = c + s * np.cos(angle), c + s * np.sin(angle)
        kernel[int(np.clip(round(y), 0, k - 1)), int(np.clip(round(x), 0, k - 1))] += 1
    return kernel / kernel.sum()


def sensor_color(color: np.ndarray, cfg, draw: ScanDraw, rng: np.random.Generator) -> np.ndarray:
    """Shot noise, misregistration and JPEG of the read-out image: (H, W, 3) uint8 ->
    (H, W, 3) uint8."""
    out = color
    if cfg.shot_noise > 0:
        f = color.astype(np.float64)
        f += rng.standard_normal(f.shape) * cfg.shot_noise * np.sqrt(np.maximum(f, 0.0))
        out = np.clip(np.rint(f), 0, 255).astype(np.uint8)
    if np.any(draw.shift_px):
        dx, dy = draw.shift_px * color.shape[1] / 640.0
        m = np.float32([[1, 0, dx], [0, 1, dy]])
        out = cv2.warpAffine(out, m, (color.shape[1], color.shape[0]), flags=cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_REPLICATE)
    if cfg.jpeg_quality > 0:
        _, data = cv2.imencode(".jpg", out[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY,
                                                        int(cfg.jpeg_quality)])
        out = cv2.imdecode(data, cv2.IMREAD_COLOR)[..., ::-1].copy()
    return out


def flying_pixels(depth: np.ndarray, true_depth: np.ndarray, cfg,
                  rng: np.random.Generator) -> np.ndarray:
    """Pixels on a depth edge of ``true_depth`` read, with probability ``flying_pixels``,
    a depth drawn between the nearest and the farthest true depth of their 3x3
    neighbourhood. (H, W) float32 metres -> (H, W) float32 (0 stays 0)."""
    if cfg.flying_pixels <= 0:
        return depth
    z = np.where(true_depth > 0, true_depth, np.nan).astype(np.float32)
    big = np.where(np.isnan(z), -np.inf, z)
    small = np.where(np.isnan(z), np.inf, z)
    kernel, edge_mode = np.ones((3, 3), np.uint8), cv2.BORDER_REPLICATE
    near = cv2.erode(small, kernel, borderType=edge_mode)
    far = cv2.dilate(big, kernel, borderType=edge_mode)
    known = np.isfinite(near) & np.isfinite(far)
    near, far = np.where(known, near, 0.0), np.where(known, far, 0.0)
    edge = known & (far - near > cfg.edge_jump * near)
    fly = edge & (depth > 0) & (rng.random(depth.shape) < cfg.flying_pixels)
    out = depth.copy()
    u = rng.random(depth.shape).astype(np.float32)
    out[fly] = (near + u * (far - near))[fly]
    return out


def quantise_disparity(depth: np.ndarray, cfg) -> np.ndarray:
    """Depth through a disparity measured in ``disparity_step`` pixels: (H, W) float32
    metres -> (H, W) float32, 0 where no reading or the disparity rounds to 0."""
    if cfg.disparity_fb <= 0:
        return depth
    with np.errstate(divide="ignore"):
        d = np.where(depth > 0, cfg.disparity_fb / depth.astype(np.float64), 0.0)
    dq = np.rint(d / cfg.disparity_step) * cfg.disparity_step
    with np.errstate(divide="ignore"):
        return np.where(dq > 0, cfg.disparity_fb / np.maximum(dq, 1e-12), 0.0).astype(np.float32)


def surface_dropout(depth: np.ndarray, color: np.ndarray, label: np.ndarray | None, cfg,
                    rng: np.random.Generator) -> np.ndarray:
    """No reading on dark surfaces (luminance of the true ``color`` below ``dark_level``:
    probability rising to ``dark_dropout`` at black) and on shiny ones (``label`` in
    :data:`SHINY_NYU40_IDS`: ``shiny_dropout``). (H, W) float32 -> (H, W) float32."""
    p = np.zeros(depth.shape)
    if cfg.dark_dropout > 0:
        lum = (color.astype(np.float64) @ np.array([0.299, 0.587, 0.114])) / 255.0
        p = np.maximum(p, cfg.dark_dropout * np.clip(1 - lum / cfg.dark_level, 0, 1))
    if cfg.shiny_dropout > 0 and label is not None:
        p = np.maximum(p, cfg.shiny_dropout * np.isin(label, SHINY_NYU40_IDS))
    if not p.any():
        return depth
    return np.where(rng.random(depth.shape) < p, 0.0, depth).astype(np.float32)


def depth_effects(depth: np.ndarray, true_depth: np.ndarray, color: np.ndarray,
                  label: np.ndarray | None, cfg, rng: np.random.Generator) -> np.ndarray:
    """Flying pixels, disparity quantisation and dark/shiny dropout on a noisy depth."""
    depth = flying_pixels(depth, true_depth, cfg, rng)
    depth = quantise_disparity(depth, cfg)
    return surface_dropout(depth, color, label, cfg, rng)


def image_motion(pose_a: np.ndarray, pose_b: np.ndarray, intrinsics,
                 depth_m: float = 2.0) -> tuple[float, float]:
    """Pixels the image centre moves from camera ``pose_a`` to ``pose_b`` (4, 4 camera-to-
    world), for a point ``depth_m`` in front of ``a``: (dx, dy)."""
    centre = pose_a[:3, :3] @ np.array([0.0, 0.0, depth_m]) + pose_a[:3, 3]
    local = pose_b[:3, :3].T @ (centre - pose_b[:3, 3])
    if local[2] <= 1e-6:
        return 0.0, 0.0
    u = intrinsics.fx * local[0] / local[2] + intrinsics.cx
    v = intrinsics.fy * local[1] / local[2] + intrinsics.cy
    return float(u - intrinsics.cx), float(v - intrinsics.cy)


def incidence_from_depth(depth: np.ndarray, intrinsics) -> np.ndarray:
    """|cos| of the angle between each pixel's ray and the surface normal estimated from
    the depth (cross product of the neighbours' differences): (H, W) float32 metres ->
    (H, W) float32, 1 where no normal can be estimated (no reading, image border)."""
    h, w = depth.shape
    cols = (np.arange(w) - intrinsics.cx) / intrinsics.fx
    rows = (np.arange(h) - intrinsics.cy) / intrinsics.fy
    rays = np.stack(np.broadcast_arrays(cols[None, :], rows[:, None], np.ones((h, w))), -1)
    pts = rays * depth[..., None]  # (H, W, 3) camera frame
    dx = np.zeros_like(pts)
    dy = np.zeros_like(pts)
    dx[:, 1:-1] = pts[:, 2:] - pts[:, :-2]
    dy[1:-1] = pts[2:] - pts[:-2]
    n = np.cross(dx, dy)
    norm = np.linalg.norm(n, axis=-1) * np.linalg.norm(rays, axis=-1)
    cos = np.abs((n * rays).sum(-1)) / np.maximum(norm, 1e-12)
    valid = (norm > 0) & (depth > 0)
    valid[:, [0, -1]] = valid[[0, -1], :] = False
    return np.where(valid, cos, 1.0).astype(np.float32)
