"""2D features at sampled pixels: bilinear, or bilinear guided by depth.

The encoders' feature maps may be coarser than the frame (the light one is at half the
input, which is a quarter of a 320x240 frame); each sampled pixel reads them at its
centre. The depth-guided sample weighs the four cells a pixel interpolates between by
their agreement with its depth as well; those weights depend on the depth image only, so
a numba kernel computes them on the CPU (one pass over the depth, then a few operations
per pixel) and torch does the weighted gather of the features, on their device and with
their gradients.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from numba import njit

FAR_CELL_LOG_WEIGHT = math.log(1e-3)  # a cell with no reading weighs as a 1e-3 match


class CornerWeights(NamedTuple):
    """The four feature cells each of P pixels reads, and how much of each."""

    cells: np.ndarray  # (P, 4) int64 flat cell index row * w + col of the (h, w) map
    weights: np.ndarray  # (P, 4) float32, rows sum to 1


def sample_pixel_features(
    features: torch.Tensor, rows: np.ndarray, cols: np.ndarray, height: int, width: int
) -> torch.Tensor:
    """Bilinearly sample a feature map at pixel centres of the full-resolution frame.

    Args:
        features: (C, h, w) float32 feature map covering the (height, width) frame.
        rows, cols: (P,) int64 pixel positions in the full-resolution frame.
    Returns:
        (P, C) float32 on the device of ``features``.
    """
    device = features.device
    gx = (torch.from_numpy(cols.astype(np.float32)).to(device) + 0.5) / width * 2.0 - 1.0
    gy = (torch.from_numpy(rows.astype(np.float32)).to(device) + 0.5) / height * 2.0 - 1.0
    grid = torch.stack([gx, gy], dim=-1).view(1, 1, -1, 2)  # (1, 1, P, 2)
    out = F.grid_sample(features.unsqueeze(0), grid, mode="bilinear", align_corners=False,
                        padding_mode="border")  # (1, C, 1, P)
    return out[0, :, 0].t()  # (P, C)


def sample_pixel_features_by_depth(
    features: torch.Tensor, rows: np.ndarray, cols: np.ndarray, depth: np.ndarray,
    sigma: float = 0.02,
) -> torch.Tensor:
    """:func:`sample_pixel_features` guided by depth (joint bilateral upsampling): each of
    the four feature cells a pixel interpolates between also weighs
    exp(-((d_cell - d) / (sigma d))^2 / 2), d the pixel's depth and d_cell the mean
    depth of the cell's readings, so a pixel beside a depth edge takes the features of its
    own side rather than a mix of both. With equal depths it is the bilinear sample.

    Args:
        features: (C, h, w) float32 feature map covering the frame.
        rows, cols: (P,) int64 pixel positions with a valid reading in ``depth``.
        depth: (H, W) float32 metres of the frame (0, NaN or inf: no reading).
        sigma: the depth tolerance, a fraction of the pixel's depth.
    Returns:
        (P, C) float32 on the device of ``features``.
    """
    c, h, w = features.shape
    corners = depth_corner_weights(depth, rows, cols, h, w, sigma)
    device = features.device
    cells = torch.from_numpy(corners.cells).to(device).view(-1)
    weights = torch.from_numpy(corners.weights).to(device, features.dtype)
    table = features.reshape(c, h * w).t().contiguous()  # (h * w, C), one row per cell
    corner = table.index_select(0, cells).view(-1, 4, c)  # (P, 4, C)
    return (corner * weights.unsqueeze(-1)).sum(1)  # (P, C)


def depth_corner_weights(
    depth: np.ndarray, rows: np.ndarray, cols: np.ndarray, h: int, w: int, sigma: float = 0.02,
) -> CornerWeights:
    """The cells and weights of :func:`sample_pixel_features_by_depth`.

    Args:
        depth: (H, W) float metres (0, NaN or inf: no reading).
        rows, cols: (P,) int pixel positions, each with a reading.
        h, w: the feature map's size; cell (i, j) covers the pixels of
            ``adaptive_avg_pool2d``'s bin (i, j).
    Returns:
        :class:`CornerWeights`, (P, 4) each, corners in the order (y0, x0), (y0, x1),
        (y1, x0), (y1, x1).
    """
    d = np.ascontiguousarray(depth, np.float32)
    cell_depth = _cell_depths(d, h, w)
    r = np.ascontiguousarray(rows, np.int64)
    q = np.ascontiguousarray(cols, np.int64)
    cells, weights = _corner_weights(d, r, q, cell_depth, h, w, sigma)
    return CornerWeights(cells, weights)


@njit(cache=True, nogil=True)
def _cell_depths(depth, h, w):
    """(h * w,) float64 mean of the readings (> 0, finite) in each cell's bin, NaN for
    none; bin (i, j) is rows floor(i H / h) .. ceil((i + 1) H / h), as adaptive pooling."""
    height, width = depth.shape
    out = np.empty(h * w, np.float64)
    for i in range(h):
        y0, y1 = (i * height) // h, -((-(i + 1) * height) // h)
        for j in range(w):
            x0, x1 = (j * width) // w, -((-(j + 1) * width) // w)
            total, count = 0.0, 0
            for y in range(y0, y1):
                for x in range(x0, x1):
                    v = depth[y, x]
                    if v > 0.0 and v < np.inf:
                        total += v
                        count += 1
            out[i * w + j] = total / count if count else np.nan
    return out


@njit(cache=True, nogil=True)
def _corner_weights(depth, rows, cols, cell_depth, h, w, sigma):
    """(P, 4) int64 cells and (P, 4) float32 weights: bilinear times depth agreement,
    normalised in log space (a softmax), so that where every cell is far from the pixel's
    depth the nearest wins instead of every weight underflowing to 0."""
    height, width = depth.shape
    p_count = rows.shape[0]
    cells = np.empty((p_count, 4), np.int64)
    weights = np.empty((p_count, 4), np.float32)
    logits = np.empty(4, np.float64)
    for p in range(p_count):
        d = np.float64(depth[rows[p], cols[p]])
        tolerance = max(sigma * d, 1e-6)  # metres; a tiny depth is no 0/0
        y = (rows[p] + 0.5) * (h / height) - 0.5  # align_corners=False, as grid_sample
        x = (cols[p] + 0.5) * (w / width) - 0.5
        y0, x0 = math.floor(y), math.floor(x)
        fy, fx = y - y0, x - x0
        for a in range(4):
            dy, dx = a // 2, a % 2
            wy = fy if dy else 1.0 - fy
            wx = fx if dx else 1.0 - fx
            cell = (min(max(y0 + dy, 0), h - 1) * w
                    + min(max(x0 + dx, 0), w - 1))  # border padding, as grid_sample
            cd = cell_depth[cell]
            gap = (cd - d) / tolerance
            near = FAR_CELL_LOG_WEIGHT if np.isnan(cd) else -0.5 * gap * gap
            logits[a] = (math.log(wy * wx) if wy * wx > 0.0 else -np.inf) + near
            cells[p, a] = cell
        top = logits.max()
        total = 0.0
        for a in range(4):
            logits[a] = math.exp(logits[a] - top)
            total += logits[a]
        for a in range(4):
            weights[p, a] = logits[a] / total
    return cells, weights
