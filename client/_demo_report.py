"""What ``fapc demo`` measured and how it reports it: the stream's results and 2D
confusion (:class:`StreamStats`), the JSON-ready figures of ``demo.json``
(:func:`figures`) and the lines it prints (:func:`summary_lines`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from fapc.client._codec import FrameResult, MapData
from fapc.client._report import percentiles
from fapc.data.frame import Frame
from fapc.data.labels import CLASS_NAMES, nyu40_to_class
from fapc.metrics import Confusion, confusion_matrix, scores


@dataclass
class StreamStats:
    """What streaming the scan measured."""

    results: list[FrameResult] = field(default_factory=list)
    confusion: Confusion = field(default_factory=Confusion.empty)
    labelled_frames: int = 0  # frames whose label image was scored against ground truth
    seconds: float = 0.0  # first frame sent -> last result read
    error: str | None = None  # what ended the stream early

    def add(self, result: FrameResult, frame: Frame | None) -> None:
        """Keep ``result``; score its label image against ``frame``'s ground truth (when
        both exist)."""
        self.results.append(result)
        if result.label_image is None or frame is None or frame.label is None:
            return
        gt = nyu40_to_class(frame.label)
        self.confusion = self.confusion + confusion_matrix(gt, result.label_image)
        self.labelled_frames += 1


def _nan_none(value: float) -> float | None:
    return None if value is None or not math.isfinite(value) else float(value)


def _iou_figures(conf: Confusion) -> dict[str, Any] | None:
    if int(conf.counts.sum()) + int(conf.missing.sum()) == 0:
        return None
    s = scores(conf)
    return {
        # the headline: the mean over the classes the scan really has (a pixel given a
        # class it lacks still counts, as a miss of its true class)
        "miou_gt_classes": _nan_none(s.mean_iou_gt_classes),
        "classes_in_gt": int(s.in_gt.sum()),
        # fapc evaluate's mean: also each class only predicted, at IoU 0 (over many scans
        # nearly every class is in the ground truth; in one scan of a few it weighs a lot)
        "miou": _nan_none(s.mean_iou),
        "classes_in_mean": int(s.present.sum()),
        "pixel_accuracy": _nan_none(s.accuracy),
        "coverage": _nan_none(s.coverage),
        "iou": {CLASS_NAMES[c]: float(s.iou[c]) for c in range(len(s.iou)) if s.present[c]},
    }


def figures(stats: StreamStats, map_data: MapData, truth_3d: np.ndarray | None
            ) -> dict[str, Any]:
    """Everything the demo prints (JSON-ready).

    ``truth_3d``: (M,) ground-truth class of each of ``map_data``'s M points (a synthetic
    scan's surfaces), or ``None``: no 3D mIoU.
    """
    by_status = {k: sum(r.status == k for r in stats.results)
                 for k in ("processed", "skipped", "rejected", "dropped")}
    processed = [r for r in stats.results if r.status == "processed"]
    latency = percentiles(r.latency_ms for r in processed)
    pipeline = percentiles(r.timings_ms.get("total") for r in processed)
    label_image = percentiles(r.timings_ms.get("label_image") for r in processed)
    iou_3d = None
    if truth_3d is not None:
        iou_3d = _iou_figures(confusion_matrix(truth_3d, map_data.labels))
    return {
        "results": len(stats.results),
        **by_status,
        "seconds": stats.seconds,
        "fps": by_status["processed"] / stats.seconds if stats.seconds > 0 else None,
        "latency_ms": {k: _nan_none(v) for k, v in latency._asdict().items() if k != "count"},
        "server_pipeline_ms": _nan_none(pipeline.mean),
        # of it, the label image the demo asks for each frame (not part of the method's step)
        "server_label_image_ms": _nan_none(label_image.mean),
        "map_points": len(map_data),
        "labelled_frames": stats.labelled_frames,
        "iou_2d": _iou_figures(stats.confusion) if stats.labelled_frames else None,
        "iou_3d": iou_3d,
        "error": stats.error,
        "rejections": [str(r.error) for r in stats.results if r.error is not None][:5],
    }


def fmt(value: float | None, spec: str = ".1f") -> str:
    """``value`` formatted, ``-`` for none."""
    return "-" if value is None else format(value, spec)


def miou_lines(iou: dict[str, Any] | None) -> list[str]:
    """The 2D score: the mean over the classes in the ground truth first, then (when
    classes the scan lacks were predicted) the mean that counts them too."""
    if iou is None:
        return ["no ground truth labels, so no 2D mIoU"]
    lines = [f"{fmt(iou['miou_gt_classes'], '.3f')} over the {iou['classes_in_gt']} classes "
             "in the ground truth"]
    extra = iou["classes_in_mean"] - iou["classes_in_gt"]
    if extra:
        lines.append(f"{fmt(iou['miou'], '.3f')} counting also the {extra} classes predicted "
                     "but not in the scan, at IoU 0 each (fapc evaluate's mean over many "
                     "scans)")
    return lines


def summary_lines(fig: dict[str, Any]) -> list[str]:
    """What the demo prints of :func:`figures`, one line each."""
    lat = fig["latency_ms"]
    lines = [
        f"frames   {fig['processed']} processed, {fig['skipped']} skipped (no pose), "
        f"{fig['rejected']} rejected",
        f"speed    {fmt(fig['fps'])} FPS; end-to-end latency p50 {fmt(lat['p50'], '.0f')} ms, "
        f"p90 {fmt(lat['p90'], '.0f')}, p99 {fmt(lat['p99'], '.0f')}, "
        f"max {fmt(lat['max'], '.0f')}; server pipeline {fmt(fig['server_pipeline_ms'])} "
        f"ms/frame ({fmt(fig['server_label_image_ms'])} of it the label image)",
        f"map      {fig['map_points']} points",
    ]
    iou = fig["iou_2d"]
    head, *rest = miou_lines(iou)
    if iou is None:
        lines.append("2D mIoU  - (the scan has no ground-truth labels)")
    else:
        lines.append(f"2D mIoU  {head} (pixel accuracy {fmt(iou['pixel_accuracy'], '.3f')}, "
                     f"coverage {fmt(iou['coverage'], '.3f')}, {fig['labelled_frames']} "
                     "frames)")
        lines += [f"         {line}" for line in rest]
        per_class = ", ".join(f"{k} {v:.2f}" for k, v in iou["iou"].items())
        lines.append(f"         per class: {per_class}")
    if fig["iou_3d"] is not None:
        lines.append(f"3D mIoU  {fmt(fig['iou_3d']['miou'], '.3f')} (map points against the "
                     "synthetic scene's surfaces)")
    if fig["error"]:
        lines.append(f"stream ended early: {fig['error']}")
    lines += [f"rejected: {text}" for text in fig["rejections"]]
    return lines
