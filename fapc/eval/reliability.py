"""The calibration part of ``fapc evaluate``'s report: JSON, table lines and the
reliability diagram (``--reliability OUT.png``). The figures are :mod:`fapc.eval.calibration`'s.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fapc.data.labels import NYU40_NAMES, OUTSIDE_OBJECT_NYU40_IDS
from fapc.eval.calibration import HIGH, ConfidenceHistogram, Reliability

PROTOCOL = {
    "calibration": "confidence = the softmax probability of the label (after the weights' "
    "temperature); per_frame: every point a frame touched, as streamed, against its "
    "ground truth (synthetic: the scene's surface label, else the label pixel it projects "
    "onto); final_map: the finished map's points and their stored confidences (synthetic "
    "scans only); ece over 15 equal-width bins [k/15, (k+1)/15); wrong_high_share: the "
    "share of wrong points with confidence >= 0.9",
    "outside_classes": "points whose truth is an NYU40 id outside the 20 classes (ScanNet's "
    "'no label'): the median of their confidences, to 0.002; 'objects' leaves out the "
    "ceiling (22), a room's shell, whose one plane would outweigh every object",
}


def _num(value: float) -> float | None:
    value = float(value)
    return None if math.isnan(value) else round(value, 6)


def reliability_dict(rel: Reliability | None) -> dict[str, Any] | None:
    if rel is None:
        return None
    edges = np.linspace(0.0, 1.0, len(rel.count) + 1)
    return {
        "points": rel.points, "ece": _num(rel.ece), "accuracy": _num(rel.accuracy),
        "mean_confidence": _num(rel.mean_confidence),
        "wrong_high_share": _num(rel.wrong_high_share), "wrong_high": rel.wrong_high,
        "bins": {"low": [round(float(e), 6) for e in edges[:-1]],
                 "points": rel.count.tolist(),
                 "confidence": [_num(v) for v in rel.bin_confidence],
                 "accuracy": [_num(v) for v in rel.bin_accuracy]},
    }


def outside_dict(hist: ConfidenceHistogram | None) -> dict[str, Any] | None:
    if hist is None:
        return None
    by_id = {f"{i} {NYU40_NAMES.get(int(i), '?')}": {"points": hist.points([i]),
                                                      "median_confidence": _num(hist.median([i]))}
             for i in hist.ids if hist.points([i])}
    return {"objects": {"points": hist.points(OUTSIDE_OBJECT_NYU40_IDS),
                        "median_confidence": _num(hist.median(OUTSIDE_OBJECT_NYU40_IDS))},
            "all": {"points": hist.points(), "median_confidence": _num(hist.median())},
            "by_id": by_id}


def variant_part(pooled_of) -> dict[str, Any]:
    """The calibration entries of one variant's report; ``pooled_of(attr)`` sums a
    ScanResult attribute over the scans."""
    return {
        "calibration": {"per_frame": reliability_dict(pooled_of("frame_calibration")),
                        "final_map": reliability_dict(pooled_of("map_calibration"))},
        "outside_classes": {"per_frame": outside_dict(pooled_of("frame_outside")),
                            "final_map": outside_dict(pooled_of("map_outside"))},
    }


def _f(value: float | None, spec: str = ".3f") -> str:
    return "-" if value is None else format(value, spec)


def summary_lines(v: dict[str, Any]) -> list[str]:
    """Lines of the text summary: calibration and the points outside the 20 classes."""
    cal, out = v.get("calibration"), v.get("outside_classes")
    if not cal:
        return []
    lines = []
    for key, name in (("per_frame", "per frame"), ("final_map", "final map")):
        c = cal.get(key)
        if c is None or not c["points"]:
            continue
        lines.append(f"  confidence {name}: ECE {_f(c['ece'], '.4f')} (15 bins), mean "
                     f"{_f(c['mean_confidence'])} vs accuracy {_f(c['accuracy'])}, "
                     f"{_f(c['wrong_high_share'], '.1%')} of wrong points >= {HIGH} "
                     f"({c['points']} points)")
    parts = []
    for key, name in (("per_frame", "per frame"), ("final_map", "final map")):
        o = (out or {}).get(key)
        if o is not None and o["objects"]["points"]:
            parts.append(f"{name} {_f(o['objects']['median_confidence'])} "
                         f"({o['objects']['points']} points)")
    if parts:
        lines.append("  objects outside the 20 classes: median confidence " + ", ".join(parts))
    return lines


def plot_reliability(report: dict[str, Any], out: Path, names: Sequence[str] | None = None) -> None:
    """PNG: reliability diagrams (accuracy against confidence per bin, the diagonal,
    the points per bin) of per-frame and final-map confidences, one line per variant."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(names or [n for n, v in report["variants"].items()
                           if v["switches"]["neighbours"] is None])
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.6))
    for ax, key, title in zip(axes, ("per_frame", "final_map"),
                              ("points as streamed, per frame", "final map points"),
                              strict=True):
        ax.plot([0, 1], [0, 1], color="grey", ls=":", lw=1)
        twin = ax.twinx()
        for name in names:
            c = report["variants"][name].get("calibration", {}).get(key)
            if not c or not c["points"]:
                continue
            conf = np.array([np.nan if x is None else x for x in c["bins"]["confidence"]])
            acc = np.array([np.nan if x is None else x for x in c["bins"]["accuracy"]])
            ok = ~np.isnan(conf)
            line, = ax.plot(conf[ok], acc[ok], marker="o",
                            label=f"{name}: ECE {c['ece']:.3f}, wrong >= 0.9: "
                                  f"{_f(c['wrong_high_share'], '.0%')}")
            width = 1.0 / len(c["bins"]["points"])
            twin.bar(np.array(c["bins"]["low"]) + width / 2, c["bins"]["points"], width=width,
                     alpha=0.15, color=line.get_color())
        twin.set_yscale("log")
        twin.set_ylabel("points per bin (bars)")
        ax.set(title=title, xlabel="confidence (softmax probability of the label)",
               ylabel="accuracy", xlim=(0, 1), ylim=(0, 1.02))
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


__all__ = ["PROTOCOL", "plot_reliability", "summary_lines", "variant_part"]
