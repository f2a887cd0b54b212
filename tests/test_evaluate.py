import json

import numpy as np
import pytest

from fapc import eval_report
from fapc.data.frame import Frame, Intrinsics
from fapc.data.labels import IGNORE, NUM_CLASSES, NYU40, nyu40_to_class
from fapc.evaluate import (
    ABLATIONS,
    EvalConfig,
    FusionCounter,
    ScanResult,
    frame_confusion,
    point_ground_truth,
)
from fapc.geometry.backproject import backproject
from fapc.metrics import Confusion, FusionCurve, accuracy_by_fusions, confusion_matrix, scores


def step_frame(w=32, h=24, seed=0) -> Frame:
    """A camera 2 m above a floor, looking down, with a step (table) in the left half."""
    rng = np.random.default_rng(seed)
    intr = Intrinsics(30.0, 30.0, (w - 1) / 2, (h - 1) / 2, w, h)
    depth = np.full((h, w), 2.0, np.float32)
    depth[:, : w // 2] = 1.2
    label = np.full((h, w), NYU40["floor"], np.uint16)
    label[:, : w // 2] = NYU40["table"]
    label[0, :] = NYU40["ceiling"]  # a non-benchmark class: IGNORE
    depth[-1, -3:] = 0.0  # no reading
    pose = np.eye(4)
    pose[:3, 3] = rng.normal(size=3)
    color = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    return Frame(color, depth, intr, pose, label=label)


def test_gt_label_image_through_the_metric_path_scores_one():
    frame = step_frame()
    perfect = nyu40_to_class(frame.label)
    s = scores(frame_confusion(frame, perfect))
    assert s.accuracy == 1.0 and s.mean_iou == 1.0 and s.coverage == 1.0
    assert s.present.sum() == 2  # floor and table; ceiling is IGNORE
    assert s.scored == (frame.label != NYU40["ceiling"]).sum()
    wrong = perfect.copy()
    wrong[perfect == 6] = 1  # table pixels called floor
    assert scores(frame_confusion(frame, wrong)).mean_iou == pytest.approx(0.25)  # (0.5+0)/2


def test_frame_confusion_rejects_bad_shapes_and_missing_labels():
    frame = step_frame()
    with pytest.raises(ValueError, match="predicted label image"):
        frame_confusion(frame, np.zeros((3, 3), np.uint8))
    with pytest.raises(ValueError, match="no label image"):
        frame_confusion(Frame(frame.color, frame.depth, frame.intrinsics, frame.pose), frame.label)


def test_point_ground_truth_by_projection_matches_the_pixels_it_came_from():
    frame = step_frame()
    pts = backproject(frame.depth, frame.intrinsics, frame.pose)
    gt = point_ground_truth(frame, pts.points, scene=None)
    assert np.array_equal(gt, nyu40_to_class(frame.label[pts.rows, pts.cols]))
    # a point in front of the surface (occluding nothing in the depth image) has no GT
    cam_ray = pts.points[5] - frame.pose[:3, 3]
    floating = (frame.pose[:3, 3] + 0.5 * cam_ray)[None].astype(np.float32)
    assert point_ground_truth(frame, floating, scene=None).tolist() == [IGNORE]
    behind = (frame.pose[:3, 3] - cam_ray)[None].astype(np.float32)
    assert point_ground_truth(frame, behind, scene=None).tolist() == [IGNORE]


class PlaneScene:
    """A real (if tiny) scene: everything below z = 0.5 is floor, above it wall."""

    def labels_at(self, points):
        return np.where(points[:, 2] < 0.5, NYU40["floor"], NYU40["wall"]).astype(np.uint16)


def test_point_ground_truth_uses_the_scene_when_there_is_one():
    xyz = np.array([[0, 0, 0.1], [0, 0, 2.0]], np.float32)
    gt = point_ground_truth(step_frame(), xyz, PlaneScene())
    assert gt.tolist() == [1, 0]


def test_fusion_counter_counts_frames_not_duplicates_and_grows():
    counter = FusionCounter()
    assert counter.observe(np.array([0, 1, 1])).tolist() == [1, 1, 1]
    assert counter.observe(np.array([1, 5000])).tolist() == [2, 1]
    assert counter.observe(np.array([], np.int64)).tolist() == []
    assert counter.observe(np.array([0, 1, 5000])).tolist() == [2, 3, 2]
    with pytest.raises(ValueError, match="point_ids"):
        counter.observe(np.array([-1]))


def test_eval_config_rejects_bad_fields():
    with pytest.raises(ValueError, match="points_per_frame"):
        EvalConfig(points_per_frame=0)
    with pytest.raises(ValueError, match="max_fusions"):
        EvalConfig(max_fusions=0)


def made_up_result(rng, name, quality) -> ScanResult:
    """Scores of random labels that agree with GT at rate ``quality`` (real metric objects)."""
    gt = rng.integers(0, 6, 4000).astype(np.uint8)
    pred = np.where(rng.random(4000) < quality, gt, rng.integers(0, NUM_CLASSES, 4000))
    pred = pred.astype(np.uint8)
    pred[:200] = IGNORE
    fusions = rng.integers(1, 8, 4000)
    conf = confusion_matrix(gt, pred)
    curve = accuracy_by_fusions(fusions, gt, pred, max_fusions=5)
    return ScanResult(name, conf, conf, conf, curve, frames=10, total_ms=500.0, map_points=99)


def test_report_json_table_and_plot(tmp_path):
    rng = np.random.default_rng(1)
    results = {v.name: [made_up_result(rng, "a", 0.9 - 0.1 * i), made_up_result(rng, "b", 0.8)]
               for i, v in enumerate(ABLATIONS)}
    report = eval_report.build_report(results, ABLATIONS, EvalConfig(), {"synthetic": 2}, None)
    text = json.dumps(report, allow_nan=False)  # every figure finite or null
    back = json.loads(text)
    full = back["variants"]["full"]["online_2d"]
    ious = [v for v in full["iou"].values() if v is not None]
    assert full["mean_iou"] == pytest.approx(np.mean(ious), abs=1e-5)
    assert 0.0 <= full["mean_iou"] <= 1.0 and full["classes_in_mean"] == len(ious) > 6
    assert back["variants"]["full"]["frames"] == 20
    assert back["variants"]["full"]["ms_per_frame"] == pytest.approx(50.0)
    table = eval_report.format_report(report)
    assert "ablations" in table and "euclidean kNN" in table and "coverage" in table
    png = tmp_path / "curve.png"
    eval_report.plot_fusion_curves(results, ABLATIONS, png)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000


def test_empty_confusions_report_null_not_nan():
    empty = ScanResult("x", Confusion.empty(), Confusion.empty(), None, FusionCurve.empty(3))
    report = eval_report.build_report({"full": [empty]}, ABLATIONS[:1], EvalConfig(), {}, None)
    v = json.loads(json.dumps(report, allow_nan=False))["variants"]["full"]
    assert v["online_2d"]["mean_iou"] is None and v["points_3d"] is None
    assert v["ms_per_frame"] is None
    eval_report.format_report(report)


def test_held_out_check_reads_training_seeds(tmp_path):
    record = {"data": {"synth": {"seed": 100, "scene_seeds": [100, 101, 102]}}, "epochs": 3}
    (tmp_path / "light.json").write_text(json.dumps(record))
    assert eval_report.training_seeds(tmp_path) == {100, 101, 102}
    eval_report.check_held_out(10_000, 4, tmp_path)
    with pytest.raises(ValueError, match="used in training"):
        eval_report.check_held_out(98, 4, tmp_path)

