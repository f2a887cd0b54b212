"""The feature memory of one scan: per-point slots of the GLTree and their updates."""

from __future__ import annotations

import numpy as np
import torch

from fapc.data.labels import IGNORE
from fapc.gltree import GLTree

# slot name -> meaning (shapes per point)
F2D = "f2d"  # (C2d,) max over every observation's 2D feature (2D-3D fusion), -inf = none
BEST = "best"  # (D,) conv feature of the frame of lowest uncertainty (frame-to-frame)
BEST_UNC = "best_unc"  # () float32 that frame's uncertainty, +inf = none yet
LABEL = "label"  # () uint8 latest predicted class, IGNORE = never classified
CONF = "conf"  # () float32 latest softmax probability of the label (float16 in snapshots
#   of releases before frames_observed: kept so, see stored_confidence)
COLOR = "color"  # (3,) uint8 RGB of the latest observation
FRAMES = "frames"  # () int32 frames that observed the point (once per frame)
SLOTS = (F2D, BEST, BEST_UNC, LABEL, CONF, COLOR, FRAMES)
# the feature slots' dtypes (SegmenterConfig.feature_dtype)
_TORCH_DTYPES = {np.dtype(np.float16): torch.float16, np.dtype(np.float32): torch.float32}


def add_slots(tree: GLTree, feature_2d: int, feature: int, dtype: str) -> None:
    """Create the memory slots on a fresh tree."""
    tree.add_slot(F2D, (feature_2d,), dtype, float("-inf"))
    tree.add_slot(BEST, (feature,), dtype, 0.0)
    tree.add_slot(BEST_UNC, (), np.float32, float("inf"))
    tree.add_slot(LABEL, (), np.uint8, IGNORE)
    tree.add_slot(CONF, (), np.float32, 0.0)
    tree.add_slot(COLOR, (3,), np.uint8, 0)
    tree.add_slot(FRAMES, (), np.int32, 0)


def add_missing_slots(tree: GLTree) -> None:
    """Slots a restored tree lacks because an older release wrote it: ``FRAMES`` (added
    after the first snapshots) is derived as min(observations, frames fused), an upper
    bound of each point's frames, since several pixels of a frame can fuse into it."""
    if FRAMES not in tree.slot_names:
        tree.add_slot(FRAMES, (), np.int32, 0)
        tree.slot(FRAMES)[:] = np.minimum(tree.observations, tree.frames)


def check_slots(tree: GLTree, feature_2d: int, feature: int) -> None:
    """ValueError when a restored tree's memory does not fit the model."""
    missing = [s for s in SLOTS if s not in tree.slot_names]
    if missing:
        raise ValueError(f"state has no memory slot(s) {missing}")
    have = (tree.slot(F2D).shape[1:], tree.slot(BEST).shape[1:])
    if have != ((feature_2d,), (feature,)):
        raise ValueError(f"state features are {have}, the model's ({feature_2d},), ({feature},)")


def read_features(tree: GLTree, name: str, ids: np.ndarray, device: torch.device) -> torch.Tensor:
    """(U, C) float32 tensor of slot ``name`` at ``ids`` (rows copied in the slot's dtype,
    widened by torch on ``device``: numpy's float16 conversion is several times slower)."""
    return torch.from_numpy(tree.slot(name)[ids]).to(device).float()


def write_features(tree: GLTree, name: str, ids: np.ndarray, values: torch.Tensor) -> None:
    """Store (U, C) ``values`` (detached, rounded to the slot dtype on their device) at
    ``ids``."""
    slot = tree.slot(name)
    slot[ids] = values.detach().to(_TORCH_DTYPES[slot.dtype]).cpu().numpy()


def record_predictions(
    tree: GLTree,
    ids: np.ndarray,
    conv: torch.Tensor,
    unc: np.ndarray,
    labels: np.ndarray,
    confidence: np.ndarray,
    keep_best: bool,
) -> None:
    """Memory update after classification.

    Args:
        ids: (U,) int64 unique touched ids.
        conv: (U, D) this frame's conv features (stored where ``unc`` beats the stored one).
        unc: (U,) float32 uncertainty; labels: (U,) uint8; confidence: (U,) float32.
        keep_best: frame-to-frame fusion on (store lower-uncertainty features).

    ``ids`` are the frame's touched points, each once: their frame count goes up by one.
    """
    if keep_best:
        better = unc < tree.slot(BEST_UNC)[ids]  # strictly lower: keep the earlier on ties
        if better.any():
            write_features(tree, BEST, ids[better], conv[torch.from_numpy(better).to(conv.device)])
            tree.slot(BEST_UNC)[ids[better]] = unc[better]
    tree.slot(LABEL)[ids] = labels
    tree.slot(CONF)[ids] = confidence
    tree.slot(FRAMES)[ids] += 1


def stored_confidence(tree: GLTree, confidence: np.ndarray) -> np.ndarray:
    """(U,) float32 ``confidence`` as the map stores it (``CONF``: float32, or float16 in a
    map restored from an older snapshot), so that a frame's results and the map it leaves
    give one value per point."""
    return confidence.astype(tree.slot(CONF).dtype).astype(np.float32)
