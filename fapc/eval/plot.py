"""The PNG of ``fapc evaluate --plot``: accuracy by number of fusions, per class and per
variant, and 2D mIoU by neighbourhood size."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fapc.data.labels import CLASS_NAMES, PALETTE
from fapc.eval.report import pooled
from fapc.metrics import scores


def plot_fusion_curves(results, variants, out: Path, min_points: int = 50) -> None:
    """PNG: per-class accuracy (first variant) and mean accuracy per variant by fusion
    count (bins of at least ``min_points`` points); with a neighbourhood sweep, a third
    panel of 2D mIoU by neighbourhood size."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    sweep = [v for v in variants if v.neighbours is not None]
    curves = {v.name: pooled(results[v.name], "fusion") for v in variants
              if v.neighbours is None}
    first = variants[0] if variants[0].neighbours is None else sweep[0]
    full = pooled(results[first.name], "fusion")
    fig, axes = plt.subplots(1, 3 if sweep else 2, figsize=(16 if sweep else 11, 4.2))
    left, right = axes[0], axes[1]
    x, cohort_size = full.fusions, 0
    for c, name in enumerate(CLASS_NAMES):
        ok = full.total[:, c] >= min_points
        if ok.sum() >= 2:
            left.plot(x[ok], full.class_accuracy[ok, c], marker=".", label=name,
                      color=PALETTE[c] / 255.0)
    left.set(title=f"per class ({first.name})", xlabel="times fused", ylabel="accuracy")
    if left.get_legend_handles_labels()[0]:
        left.legend(fontsize=7, ncol=2)
    for name, curve in curves.items():
        ok = curve.total.sum(axis=1) >= min_points
        line, = right.plot(curve.fusions[ok], curve.accuracy[ok], marker="o", label=name)
        cohort = pooled(results[name], "cohort")
        if cohort is not None and cohort.points:
            right.plot(np.arange(1, cohort.correct.size + 1), cohort.accuracy, ls="--",
                       color=line.get_color())
            cohort_size = cohort.points
    right.set(title="accuracy by times fused", xlabel="times fused (last point: or more)")
    if cohort_size:
        right.plot([], [], ls="--", color="grey", label=f"same {cohort_size} points")
    if right.get_legend_handles_labels()[0]:
        right.legend(fontsize=8)
    if sweep:
        _plot_sweep(axes[2], results, sweep)
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


def _plot_sweep(ax, results, sweep) -> None:
    for kind in ("octree", "euclidean"):
        rows = sorted((v.neighbours, scores(pooled(results[v.name], "online")).mean_iou)
                      for v in sweep if v.neighbourhood == kind)
        if rows:
            ax.plot([k for k, _ in rows], [m for _, m in rows], marker="o", label=kind)
    ax.set(title="neighbourhood size", xlabel="K neighbours", ylabel="2D online mIoU")
    ax.legend(fontsize=8)


__all__ = ["plot_fusion_curves"]
