"""Tables and JSON of ``fapc evaluate`` (the figures themselves come from fapc.metrics;
the plot is :mod:`fapc.eval.plot`).

Kept apart from :mod:`fapc.eval.evaluate` so that module holds only the measuring loop.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from fapc.data.labels import CLASS_NAMES
from fapc.eval import reliability
from fapc.eval.evaluate import variant_model
from fapc.metrics import (
    MIN_VERDICT_SCANS,
    Confusion,
    FusionCohort,
    FusionCurve,
    compare_miou,
    miou_interval,
    scores,
)

PROTOCOL = {
    "online_2d": "after frame i is fused, the map's labels are projected into frame i and "
    "compared per pixel with its ground-truth label image (the paper's protocol); "
    "config.render 'surface': each pixel with depth, lifted to 3D, takes the "
    "inverse-distance vote of its nearest map points on the observed surface; 'splat': "
    "z-buffer, then fill from the nearest filled pixel",
    "online_2d_boundary": "online_2d over the pixels within config.boundary_px of another "
    "ground-truth class only (a trimap band; an edge to unlabelled pixels is no boundary): "
    "where a neighbourhood can reach across to another object",
    "reach_m": "how far the convolution reaches on each finished map (2000 sampled points): "
    "mean distance to a valid neighbour, and mean distance to the farthest one (radius); "
    "the mean over scans, metres",
    "final_2d": "the finished map's labels projected into every frame of the scan",
    "points_3d": "labels of the finished map's points vs the synthetic scene's surface label",
    "fusion": "each point a frame touches, scored with the number of frames that have "
    "observed it so far (last bin: that many or more); different points in each bin",
    "cohort": "the same points (observed by at least m frames, with a ground truth each "
    "time) scored at their 1st .. m-th observation",
    "mean_iou": "mean over classes present in the ground truth or the prediction; classes "
    "absent from both are excluded (a class only predicted counts with IoU 0, and so does "
    "a class in the ground truth that nothing was predicted for)",
    "mean_iou_gt_classes": "mean over the classes present in the ground truth only",
    "online_2d_ci95": "2.5% and 97.5% quantiles of online_2d's mean_iou_gt_classes over 2000 "
    "resamplings of the scans with replacement",
    "verdict": "a comparison 'better' or 'worse' when its whole 95% interval is above or "
    f"below 0, else 'tie'; 'too few scans' under {MIN_VERDICT_SCANS} scans, where the "
    "bootstrap has too few distinct resamples for an interval",
    **reliability.PROTOCOL,
    "missing": "pixels with a ground-truth class but no projected map point are left out of "
    "accuracy/IoU and reported as coverage; 'strict' counts them as errors",
}


def _num(value: float) -> float | None:
    """JSON-safe float: NaN (undefined figure) becomes null."""
    value = float(value)
    return None if math.isnan(value) else round(value, 6)


def scores_dict(conf: Confusion) -> dict[str, Any]:
    s, strict = scores(conf), scores(conf, count_missing=True)
    gt_pixels = conf.gt_count
    return {
        "accuracy": _num(s.accuracy),
        "mean_iou": _num(s.mean_iou),
        "classes_in_mean": int(s.present.sum()),
        "mean_iou_gt_classes": _num(s.mean_iou_gt_classes),
        "coverage": _num(s.coverage),
        "scored": s.scored,
        "strict_accuracy": _num(strict.accuracy),
        "strict_mean_iou": _num(strict.mean_iou),
        "iou": {n: _num(v) for n, v in zip(CLASS_NAMES, s.iou, strict=True)},
        "class_accuracy": {n: _num(v) for n, v in zip(CLASS_NAMES, s.class_accuracy, strict=True)},
        "gt_count": {n: int(v) for n, v in zip(CLASS_NAMES, gt_pixels, strict=True)},
    }


def curve_dict(curve: FusionCurve) -> dict[str, Any]:
    per_class = curve.class_accuracy
    return {
        "fusions": curve.fusions.tolist(),
        "accuracy": [_num(v) for v in curve.accuracy],
        "points": curve.total.sum(axis=1).tolist(),
        "class_accuracy": {
            n: [_num(v) for v in per_class[:, c]] for c, n in enumerate(CLASS_NAMES)
        },
    }


def cohort_dict(cohort: FusionCohort | None) -> dict[str, Any] | None:
    if cohort is None:
        return None
    return {"observations": int(cohort.correct.size), "points": cohort.points,
            "accuracy": [_num(v) for v in cohort.accuracy]}


def pooled(results, attr: str):
    """The sum over scans of each ScanResult's ``attr`` (None where no scan has one)."""
    parts = [getattr(r, attr) for r in results if getattr(r, attr) is not None]
    if not parts:
        return None
    total = parts[0]
    for part in parts[1:]:
        total = total + part
    return total


def _stages(results: Sequence, frames: int) -> dict[str, float | None]:
    stages: dict[str, float] = {}
    for r in results:
        for stage, ms in r.stage_ms.items():
            stages[stage] = stages.get(stage, 0.0) + ms
    return {k: _num(v / frames) for k, v in stages.items()} if frames else {}


def variant_dict(variant, results: Sequence) -> dict[str, Any]:
    frames = sum(r.frames for r in results)
    total_ms = sum(r.total_ms for r in results)
    points = pooled(results, "points")
    curve = pooled(results, "fusion")
    return {
        "switches": {**asdict(variant), "world": None if variant.world is None
                     else variant.world.key},
        "online_2d": scores_dict(pooled(results, "online")),
        # how far another draw of as many scans could move mean_iou_gt_classes
        "online_2d_ci95": [_num(x) for x in miou_interval([r.online for r in results])]
        if results else [None, None],
        "online_2d_boundary": scores_dict(pooled(results, "boundary")),
        "final_2d": scores_dict(pooled(results, "final")),
        "points_3d": None if points is None else scores_dict(points),
        "fusion": curve_dict(curve),
        "cohort": cohort_dict(pooled(results, "cohort")),
        "frames": frames,
        "skipped": [f"{r.name} {s}" for r in results for s in r.skipped],
        "ms_per_frame": _num(total_ms / frames) if frames else None,
        "reach_m": _reach(results),
        **reliability.variant_part(lambda attr: pooled(results, attr)),
        "stage_ms_per_frame": _stages(results, frames),
        "scans": [
            {
                "name": r.name,
                "frames": r.frames,
                "map_points": r.map_points,
                "online_mean_iou": _num(scores(r.online).mean_iou),
                "final_mean_iou": _num(scores(r.final).mean_iou),
                "points_mean_iou": None if r.points is None else _num(scores(r.points).mean_iou),
            }
            for r in results
        ],
    }


def _reach(results: Sequence) -> dict[str, float | None] | None:
    reaches = [r.reach for r in results if r.reach is not None]
    if not reaches:
        return None
    mean, radius = np.mean(reaches, axis=0)
    return {"mean": _num(mean), "radius": _num(radius)}


def _pairs(variants) -> list[tuple[str, str]]:
    """(a, b) names to compare: the first variant against every other row with the
    model's own K, and octree K against Euclidean K of the neighbourhood sweep."""
    names = {v.name for v in variants}
    first = variants[0]
    pairs = [(first.name, v.name) for v in variants[1:]
             if v.neighbours is None and first.neighbours is None]
    for v in variants:
        twin = f"euclidean K={v.neighbours}"
        if v.neighbours is not None and v.neighbourhood == "octree" and twin in names:
            pairs.append((v.name, twin))
    return pairs


def _comparison(results, a: str, b: str, attr: str, resamples: int) -> dict[str, Any]:
    c = compare_miou([getattr(r, attr) for r in results[a]],
                     [getattr(r, attr) for r in results[b]], resamples)
    return {"delta": _num(c.delta), "ci95": [_num(c.low), _num(c.high)], "scans": c.scans,
            "resamples": c.resamples, "undefined_resamples": c.undefined,
            "verdict": c.verdict}


def comparisons(results, variants, resamples: int = 2000) -> dict[str, dict[str, Any]]:
    """2D online mIoU differences of :func:`_pairs` (mean over the ground truth's
    classes), each with a paired bootstrap 95% interval over the scans
    (:func:`fapc.metrics.compare_miou`); ``boundary``: the same over the boundary band."""
    return {f"{a} vs {b}": {"a": a, "b": b, **_comparison(results, a, b, "online", resamples),
                            "boundary": _comparison(results, a, b, "boundary", resamples)}
            for a, b in _pairs(variants)}


def build_report(results, variants, config, data: dict, weights: Path | None,
                 ablation_weights: Mapping[str, Path] | None = None,
                 trained: dict[str, dict[str, Any]] | None = None,
                 baseline_weights: Path | None = None) -> dict[str, Any]:
    """Every figure of an evaluation as a JSON-ready dict.

    ``ablation_weights``: separately trained weights of ablation rows, by
    :data:`fapc.eval.evaluate.TRAINED_ABLATIONS` key; ``trained``: the switches each weights
    file records it was trained with (by label: "weights", "<key>_weights");
    ``baseline_weights``: the weights of the baseline row, if any.
    """
    ablation_weights = dict(ablation_weights or {})
    labels = {key: f"{key}_weights" for key in ablation_weights}
    trained = trained or {}
    euclidean = ablation_weights.get("euclidean")
    return {
        "protocol": PROTOCOL,
        "data": data,
        "weights": str(weights) if weights else "shipped default (fapc.model.load_default_model)",
        "ablation_weights": {key: str(path) for key, path in ablation_weights.items()},
        "euclidean_weights": str(euclidean) if euclidean else None,  # as before 2026-12-13
        "baseline_weights": str(baseline_weights) if baseline_weights else None,
        "trained": trained,
        "trained_neighbourhood": {label: t.get("neighbourhood") for label, t in trained.items()},
        "config": asdict(config),
        "classes": list(CLASS_NAMES),
        "comparisons": comparisons(results, variants),
        # which file each row ran, by the rule evaluate() chose its model with
        "variants": {v.name: {**variant_dict(v, results[v.name]),
                              "weights": variant_model(v, "weights", labels,
                                                       "baseline_weights")}
                     for v in variants},
    }


# --- text tables -------------------------------------------------------------------------


def _f(value: float | None, width: int = 6) -> str:
    return f"{'-':>{width}}" if value is None else f"{value:>{width}.3f}"


def _class_table(full: dict[str, Any]) -> list[str]:
    p3 = full["points_3d"]
    lines = [f"{'class':<16} {'pixels':>9} {'IoU 2D':>6} {'final':>6} {'IoU 3D':>6}"]
    for name in CLASS_NAMES:
        count = full["online_2d"]["gt_count"][name]
        iou = full["online_2d"]["iou"][name]
        if count == 0 and iou is None:
            continue
        final = full["final_2d"]["iou"][name]
        iou3 = None if p3 is None else p3["iou"][name]
        lines.append(f"{name:<16} {count:>9} {_f(iou)} {_f(final)} {_f(iou3)}")
    return lines


def _interval(v: dict[str, Any], scans: int) -> str:
    low, high = v.get("online_2d_ci95") or (None, None)
    return "" if low is None else f"; 95% over {scans} scans {low:.3f} .. {high:.3f}"


def _summary(name: str, v: dict[str, Any]) -> list[str]:
    o, fin, p3 = v["online_2d"], v["final_2d"], v["points_3d"]
    lines = [
        f"[{name}] {v['frames']} frames, {len(v['skipped'])} skipped, "
        f"{_f(v['ms_per_frame'], 0)} ms/frame (segmenter total)",
        f"  2D online: pixel accuracy {_f(o['accuracy'], 0)}, mIoU {_f(o['mean_iou'], 0)} over "
        f"{o['classes_in_mean']} classes ({_f(o['mean_iou_gt_classes'], 0)} over the "
        f"{sum(1 for c in o['gt_count'].values() if c)} in GT{_interval(v, len(v['scans']))}), "
        f"coverage {_f(o['coverage'], 0)} "
        f"(strict: acc {_f(o['strict_accuracy'], 0)}, mIoU {_f(o['strict_mean_iou'], 0)})",
        f"  2D final:  pixel accuracy {_f(fin['accuracy'], 0)}, mIoU {_f(fin['mean_iou'], 0)}, "
        f"coverage {_f(fin['coverage'], 0)}",
    ]
    b = v.get("online_2d_boundary")
    if b is not None:
        lines.append(f"  2D online near class boundaries: pixel accuracy {_f(b['accuracy'], 0)}, "
                     f"mIoU {_f(b['mean_iou'], 0)}")
    if p3 is not None:
        lines.append(f"  3D points: accuracy {_f(p3['accuracy'], 0)}, mIoU {_f(p3['mean_iou'], 0)}")
    lines += reliability.summary_lines(v)
    if v["stage_ms_per_frame"]:
        stages = ", ".join(f"{k} {ms:.1f}" for k, ms in v["stage_ms_per_frame"].items()
                           if ms is not None and k != "total")
        lines.append(f"  ms per frame by stage: {stages}")
    return lines


def _fusion_table(report: dict[str, Any]) -> list[str]:
    names = list(report["variants"])
    first = report["variants"][names[0]]["fusion"]
    shorts = [report["variants"][n]["switches"]["short"] for n in names]
    head = f"{'fusions':>7} {'points':>9} " + " ".join(f"{n:>9}" for n in shorts)
    lines = ["accuracy of touched points by number of fusions", head]
    for b, fus in enumerate(first["fusions"]):
        label = f"{fus}" if b + 1 < len(first["fusions"]) else f">={fus}"
        accs = " ".join(_f(report["variants"][n]["fusion"]["accuracy"][b], 9) for n in names)
        lines.append(f"{label:>7} {first['points'][b]:>9} {accs}")
    for name, v in report["variants"].items():
        c = v["cohort"]
        if c is not None and c["points"]:
            accs = " ".join(_f(a, 0) for a in c["accuracy"])
            lines.append(f"same {c['points']} points at observations 1..{c['observations']} "
                         f"({name}): {accs}")
    return lines


def _variant_row(name: str, v: dict[str, Any]) -> str:
    sw, o, p3 = v["switches"], v["online_2d"], v["points_3d"]
    k = "-" if sw["neighbours"] is None else str(sw["neighbours"])
    band = (v.get("online_2d_boundary") or {}).get("mean_iou")
    reach = (v.get("reach_m") or {}).get("radius")
    cm = f"{'-':>5}" if reach is None else f"{100 * reach:>5.1f}"
    return (
        f"{name:<30} {'on' if sw['fusion_2d3d'] else 'off':>4} "
        f"{'on' if sw['fusion_f2f'] else 'off':>4} {sw['neighbourhood']:>9} {k:>3} {cm} "
        f"{_f(o['accuracy'])} {_f(o['mean_iou'])} {_f(band)} {_f(v['final_2d']['mean_iou'])} "
        f"{_f(None if p3 is None else p3['mean_iou'])} {_f(v['ms_per_frame'], 6)}"
    )


def _verdicts(report: dict[str, Any]) -> list[str]:
    """One line per comparison: the mIoU difference, its 95% interval over scans, and
    whether the interval clears zero."""
    words = {"better": "beats", "worse": "is beaten by", "tie": "ties (interval spans 0)",
             "too few scans": "vs"}
    lines = []
    for c in report.get("comparisons", {}).values():
        if c["delta"] is None:
            continue
        few = (f"; no verdict: too few scans (a verdict needs {MIN_VERDICT_SCANS})"
               if c["verdict"] == "too few scans" else "")
        lines.append(f"{c['a']} {words[c['verdict']]} {c['b']}: {c['delta']:+.4f} 2D mIoU "
                     f"over the GT classes (95% over {c['scans']} scans: {_ci(c)}){few}")
        band = c.get("boundary")
        if band and band["delta"] is not None:
            said = "no verdict" if band["verdict"] == "too few scans" else words[band["verdict"]]
            lines.append(f"  near class boundaries: {said}, "
                         f"{band['delta']:+.4f} ({_ci(band)})")
    return lines


def _ci(comparison: dict[str, Any]) -> str:
    low, high = comparison["ci95"]
    return "-" if low is None else f"{low:+.4f} .. {high:+.4f}"


def _ablation_weights(report: dict[str, Any]) -> dict[str, str]:
    """The separately trained ablation weights a report names, by key; a report written
    before 2026-12-13 names only ``euclidean_weights``."""
    own = report.get("ablation_weights") or {}
    if not own and report.get("euclidean_weights"):
        own = {"euclidean": report["euclidean_weights"]}
    return dict(own)


def _trained_rows(own: Mapping[str, str]) -> str:
    """"no 2D-3D fusion rows: PATH; Euclidean kNN rows: PATH" for the table's head."""
    names = {"no-2d3d": "no 2D-3D fusion", "no-f2f": "no frame-to-frame fusion",
             "vanilla": "no fusion", "euclidean": "Euclidean kNN"}
    return "; ".join(f"{names.get(key, key)} rows: {path}" for key, path in own.items())


def _ablation_table(report: dict[str, Any]) -> list[str]:
    own = _ablation_weights(report)
    head = ("ablations (same weights; each switch changes at test time; K - = the model's own)"
            if not own else
            "ablations (switches change at test time, except rows run on weights trained "
            f"with their switches: {_trained_rows(own)}; K - = the model's own)")
    if report.get("baseline_weights"):
        head += f"; 'baseline weights' runs {report['baseline_weights']}, every switch on"
    lines = [
        head,
        "(r cm: mean distance to a point's farthest neighbour on the finished maps; "
        "bound: 2D mIoU near class boundaries)",
        f"{'variant':<30} {'2D3D':>4} {'f2f':>4} {'nbhd':>9} {'K':>3} {'r cm':>5} {'acc':>6} "
        f"{'mIoU':>6} {'bound':>6} {'final':>6} {'3D':>6} {'ms/fr':>6}",
    ]
    lines += [_variant_row(n, v) for n, v in report["variants"].items()]
    return lines + _verdicts(report)


def format_report(report: dict[str, Any]) -> str:
    """The tables a person reads, as one string."""
    names = list(report["variants"])
    full = report["variants"][names[0]]
    lines = [f"data: {json.dumps(report['data'])}", f"weights: {report['weights']}"]
    own = _ablation_weights(report)
    lines += [f"{key} weights: {path}" for key, path in own.items()]
    if report.get("baseline_weights"):
        lines.append(f"baseline weights: {report['baseline_weights']}")
    lines.append("")
    lines += [*_summary(names[0], full), "", *_class_table(full), ""]
    lines += _fusion_table(report)
    if len(names) > 1:
        lines += ["", *_ablation_table(report)]
    return "\n".join(lines)


__all__ = ["build_report", "format_report", "pooled"]


def write_json(report: dict[str, Any], path: Path | None) -> None:
    """Write ``report`` to ``path`` as JSON (nothing for None) and say so."""
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(report, indent=1, allow_nan=False) + "\n")
        print(f"wrote {path}")
