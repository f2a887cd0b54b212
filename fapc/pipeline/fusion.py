"""The two fusions of the paper, as pure tensor functions (the gather is in ``gather.py``).

- 2D-3D fusion: a point's input feature is the elementwise max over the 2D features of
  every pixel that ever observed it (``scatter_max`` over this frame's pixels, then max
  with the stored value).
- Frame-to-frame fusion: the point's conv feature is max-pooled with the stored conv
  feature of the frame where its uncertainty was lowest (``f2f_fuse``); the memory
  (``memory.record_predictions``) replaces it when the current uncertainty is lower.
"""

from __future__ import annotations

import numpy as np
import torch


def scatter_max(values: torch.Tensor, inverse: np.ndarray, count: int) -> torch.Tensor:
    """Elementwise max of the rows of ``values`` that share an output row.

    Args:
        values: (P, C) float32.
        inverse: (P,) int64 output row of each input row, every row in 0..count-1 used.
    Returns:
        (count, C) float32.
    """
    c = values.shape[1]
    idx = torch.from_numpy(inverse).to(values.device).view(-1, 1).expand(-1, c)
    out = torch.full((count, c), float("-inf"), dtype=values.dtype, device=values.device)
    return out.scatter_reduce(0, idx, values, reduce="amax", include_self=True)


def fuse_2d3d(current: torch.Tensor, stored: torch.Tensor, enabled: bool) -> torch.Tensor:
    """(U, C) this frame's per-point max and (U, C) stored max (-inf when new) -> (U, C)."""
    return torch.maximum(current, stored) if enabled else current


def f2f_fuse(
    conv: torch.Tensor, best: torch.Tensor, has_best: torch.Tensor, enabled: bool
) -> torch.Tensor:
    """Frame-to-frame fusion.

    Args:
        conv: (U, D) this frame's conv features.
        best: (U, D) stored lowest-uncertainty features.
        has_best: (U,) bool, whether a feature is stored.
    Returns:
        (U, D) max(conv, best) where stored, else conv.
    """
    if not enabled:
        return conv
    return torch.where(has_best.unsqueeze(1), torch.maximum(conv, best), conv)
