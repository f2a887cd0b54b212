import json
import logging
import os
import shutil

import cv2
import numpy as np
import pytest
import torch

from fapc import cli
from fapc.data.frame import Frame, Intrinsics
from fapc.data.labels import IGNORE, NUM_CLASSES, NYU40, nyu40_to_class
from fapc.data.synthetic import SensorConfig, SyntheticScan
from fapc.eval import (
    ABLATIONS,
    BASELINE,
    EvalConfig,
    ScanResult,
    ablation_key,
    evaluate,
    evaluate_scan,
    neighbourhood_sweep,
    with_neighbours,
)
from fapc.eval import heldout as eval_heldout
from fapc.eval import plot as eval_plot
from fapc.eval import report as eval_report
from fapc.eval.scans import Scan
from fapc.eval.scoring import (
    FusionCounter,
    SceneTruth,
    boundary_confusion,
    boundary_mask,
    frame_confusion,
    neighbourhood_extent,
    point_ground_truth,
)
from fapc.geometry.backproject import backproject
from fapc.metrics import (
    Confusion,
    FusionCurve,
    accuracy_by_fusions,
    confusion_matrix,
    fusion_cohort,
    scores,
)
from fapc.model import FAPCNet, ModelConfig, load_weights, save_weights
from fapc.pipeline import OnlineSegmenter, SegmenterConfig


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


def test_boundary_band_is_the_pixels_near_another_ground_truth_class():
    classes = np.full((12, 16), 3, np.uint8)
    classes[:, 8:] = 0  # class 0 must count: it is a real class (wall)
    classes[:3, :] = IGNORE  # unlabelled rows: their edge is no boundary
    band = boundary_mask(classes, 2)
    cols = np.flatnonzero(band.any(axis=0))
    assert cols.tolist() == [6, 7, 8, 9]  # 2 px either side of the 8 | 0 edge
    assert not band[:3].any() and band[3:, 6:10].all()
    assert boundary_mask(classes, 1)[3:].sum() == 9 * 2
    assert not boundary_mask(np.full((5, 5), 7, np.uint8), 3).any()
    with pytest.raises(ValueError, match="width_px"):
        boundary_mask(classes, 0)


def test_boundary_confusion_scores_only_the_band():
    frame = step_frame()  # table | floor edge between columns 15 and 16, row 0 IGNORE
    truth = nyu40_to_class(frame.label)
    wrong = truth.copy()
    table, floor = truth[1, 0], truth[1, -1]
    wrong[1:, 0] = floor  # wrong, far from the edge
    conf = boundary_confusion(frame, wrong, 2)
    band = boundary_mask(truth, 2)
    assert conf.counts.sum() + conf.missing.sum() == band.sum() == 23 * 4
    assert scores(conf).accuracy == 1.0  # the wrong column is outside the band
    assert scores(frame_confusion(frame, wrong)).accuracy < 1.0
    wrong[1:, 14:17] = table  # the table spills one column across the edge
    assert scores(boundary_confusion(frame, wrong, 2)).accuracy == pytest.approx(0.75)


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


def test_fusion_counter_cohort_follows_the_same_points():
    counter = FusionCounter(cohort_size=2)
    gt = np.array([1, 1, 1], np.uint8)
    for ids, pred in (([0, 1, 2], [0, 1, 1]), ([0, 1], [1, 1]), ([0, 2], [1, 1])):
        ids = np.array(ids)
        counts = counter.observe(ids)
        counter.record(ids, counts, gt[: len(ids)], np.array(pred, np.uint8))
    cohort = counter.cohort()  # every point was seen twice: 0 (wrong, right), 1 (right,
    assert cohort.points == 3  # right), 2 (right, right); 0's third view is past the cohort
    assert cohort.correct.tolist() == [2, 3]
    counter.record(np.array([5]), np.array([1]), np.array([IGNORE], np.uint8),
                   np.array([0], np.uint8))  # no GT: stays out of the cohort
    assert counter.cohort().points == 3


def test_scene_truth_caches_by_id_and_relabels_moved_points():
    truth = SceneTruth(PlaneScene(), tolerance=0.02)
    ids = np.array([3, 0])
    xyz = np.array([[0, 0, 0.1], [0, 0, 2.0]], np.float32)
    assert truth.labels(ids, xyz).tolist() == [1, 0]
    nudged = xyz + np.float32(0.01)  # within tolerance: the cached label
    nudged[0, 2] = 0.51  # ... unless the point moved past it: relabelled (floor -> wall)
    assert truth.labels(ids, nudged).tolist() == [0, 0]
    assert truth.labels(np.array([5000]), xyz[:1]).tolist() == [1]  # grows
    brute = nyu40_to_class(PlaneScene().labels_at(nudged))
    assert np.array_equal(truth.labels(ids, nudged), brute)


def test_eval_config_rejects_bad_fields():
    with pytest.raises(ValueError, match="points_per_frame"):
        EvalConfig(points_per_frame=0)
    with pytest.raises(ValueError, match="max_fusions"):
        EvalConfig(max_fusions=0)
    with pytest.raises(ValueError, match="boundary_px"):
        EvalConfig(boundary_px=0)
    with pytest.raises(ValueError, match="render"):
        EvalConfig(render="raytrace")
    with pytest.raises(ValueError, match="pixel_sampling"):
        EvalConfig(pixel_sampling="nearest")


def made_up_result(rng, name, quality) -> ScanResult:
    """Scores of random labels that agree with GT at rate ``quality`` (real metric objects)."""
    gt = rng.integers(0, 6, 4000).astype(np.uint8)
    pred = np.where(rng.random(4000) < quality, gt, rng.integers(0, NUM_CLASSES, 4000))
    pred = pred.astype(np.uint8)
    pred[:200] = IGNORE
    fusions = rng.integers(1, 8, 4000)
    conf = confusion_matrix(gt, pred)
    curve = accuracy_by_fusions(fusions, gt, pred, max_fusions=5)
    history = (rng.random((300, 3)) < quality).astype(np.int8)
    return ScanResult(name, conf, conf, conf, curve, frames=10, total_ms=500.0,
                      stage_ms={"encoder2d": 200.0, "total": 500.0}, map_points=99,
                      cohort=fusion_cohort(history),
                      boundary=confusion_matrix(gt[:1000], pred[:1000]))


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
    in_gt = [full["iou"][n] for n, c in full["gt_count"].items() if c > 0]
    assert len(in_gt) == 6 and full["mean_iou_gt_classes"] == pytest.approx(np.mean(in_gt))
    assert back["variants"]["full"]["frames"] == 20
    assert back["variants"]["full"]["cohort"]["points"] == 600
    assert back["variants"]["full"]["ms_per_frame"] == pytest.approx(50.0)
    assert back["variants"]["full"]["stage_ms_per_frame"]["encoder2d"] == pytest.approx(20.0)
    ci_low, ci_high = back["variants"]["full"]["online_2d_ci95"]
    assert ci_low < full["mean_iou_gt_classes"] < ci_high  # two scans of different quality
    band = back["variants"]["full"]["online_2d_boundary"]
    assert band["gt_count"] and sum(band["gt_count"].values()) == 2 * 1000
    assert set(back["comparisons"]) == {f"full vs {v.name}" for v in ABLATIONS[1:]}
    for c in back["comparisons"].values():  # the band is compared too, by its own figures
        low, high = c["boundary"]["ci95"]
        assert low <= c["boundary"]["delta"] <= high and c["boundary"]["scans"] == 2
        a, b = (back["variants"][c[k]]["online_2d_boundary"]["mean_iou_gt_classes"]
                for k in "ab")
        assert c["boundary"]["delta"] == pytest.approx(a - b, abs=1e-5)
        assert c["boundary"]["delta"] != pytest.approx(c["delta"], abs=1e-4)
    table = eval_report.format_report(report)
    assert "ablations" in table and "euclidean kNN" in table and "coverage" in table
    assert "near class boundaries: " in table and "bound" in table
    assert f"95% over 2 scans {ci_low:.3f} .. {ci_high:.3f}" in table
    png = tmp_path / "curve.png"
    eval_plot.plot_fusion_curves(results, ABLATIONS, png)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000


def test_empty_confusions_report_null_not_nan():
    empty = ScanResult("x", Confusion.empty(), Confusion.empty(), None, FusionCurve.empty(3))
    report = eval_report.build_report({"full": [empty]}, ABLATIONS[:1], EvalConfig(), {}, None)
    v = json.loads(json.dumps(report, allow_nan=False))["variants"]["full"]
    assert v["online_2d"]["mean_iou"] is None and v["points_3d"] is None
    assert v["ms_per_frame"] is None
    table = eval_report.format_report(report)  # printed as "-", never as nan
    assert "mIoU - over 0 classes" in table and "nan" not in table.lower()


def test_held_out_check_reads_training_records(tmp_path):
    data = tmp_path / "train"
    for number in (1000, 1001):  # a folder of ScanNet-layout scans, as fapc data synth writes
        scan = data / f"scene{number:04d}_00"
        for sub in ("color", "depth", "pose"):
            (scan / sub).mkdir(parents=True)
        (scan / "synthetic.json").write_text(json.dumps({"seed": number}))
    shipped = tmp_path / "weights" / "light.pt"  # a record paired with the weights file
    shipped.parent.mkdir()
    record = {"data": {"train": str(data), "val": "runs/val/scene2000_00"}, "seed": 0}
    shipped.with_suffix(".json").write_text(json.dumps(record))
    (shipped.parent / "other.json").write_text(json.dumps({"x": "scene0042_00"}))  # not paired
    assert eval_heldout.training_seeds(shipped) == {1000, 1001, 2000}
    assert eval_heldout.check_held_out(10_000, 4, shipped) == 3
    with pytest.raises(ValueError, match=r"scenes \[1001\] were used in training"):
        eval_heldout.check_held_out(1001, 4, shipped)
    run = tmp_path / "run" / "best.pt"  # a fapc train run folder: config.yaml records data
    run.parent.mkdir()
    (run.parent / "config.yaml").write_text(f"data:\n  train: {data}\n")
    (run.parent / "eval.json").write_text(json.dumps(
        {"protocol": {}, "variants": {}, "data": {"seeds": [10000]}, "n": ["scene10000_00"]}))
    assert eval_heldout.training_seeds(run) == {1000, 1001}  # the evaluation report is skipped
    assert eval_heldout.check_held_out(0, 4, tmp_path / "none" / "w.pt") == 0
    quoted = tmp_path / "quoted" / "w.pt"  # data folders gone (CI): the synth commands remain
    quoted.parent.mkdir()
    command = ("fapc data synth --scenes 3 --seed 1 --out /gone/train && fapc data synth "
               "--seed 2 --scenes 2 --out /gone/val && fapc train --data /gone/train --seed 0")
    quoted.with_suffix(".json").write_text(json.dumps({"command": command}))
    assert eval_heldout.training_seeds(quoted) == {1000, 1001, 1002, 2000, 2001}
    prose = tmp_path / "prose" / "w.pt"  # a long comment is not a folder (no OSError)
    prose.parent.mkdir()
    prose.with_suffix(".json").write_text(json.dumps({"commands": ["# " + "x" * 300 + "/y"]}))
    assert eval_heldout.training_seeds(prose) == set()


CLEAN = SensorConfig(depth_noise_a=0, depth_noise_b=0, grazing_deg=90, grazing_ramp_deg=0,
                     edge_dropout=0, speckle=0, color_noise=0, pose_noise_m=0, pose_noise_deg=0)


@pytest.mark.parametrize("sensor", [CLEAN, None])
def test_synthetic_ground_truth_paths_agree(sensor):
    """GT label image, scene surface labels and projection give the same answer."""
    scan = SyntheticScan(20_001, num_frames=2, width=64, height=48, sensor=sensor)
    frame = scan[1]
    perfect = scores(frame_confusion(frame, nyu40_to_class(frame.label)))
    assert perfect.mean_iou == 1.0 and perfect.accuracy == 1.0 and perfect.present.sum() >= 2
    pts = backproject(frame.depth, frame.intrinsics, frame.pose)
    pixel_gt = nyu40_to_class(frame.label[pts.rows, pts.cols])
    scene_gt = point_ground_truth(frame, pts.points, scan.scene)
    projected_gt = point_ground_truth(frame, pts.points, None)
    agree = (scene_gt == pixel_gt).mean()
    if sensor is CLEAN:
        assert agree == 1.0 and np.array_equal(projected_gt, pixel_gt)
    else:  # the reported pose is noisy: only edge pixels may disagree
        assert agree > 0.95 and (projected_gt == pixel_gt).mean() > 0.8
    # the agreement above is over real classes, not two arrays of IGNORE
    labelled = scene_gt != IGNORE
    assert labelled.mean() > 0.8 and len(np.unique(scene_gt[labelled])) >= 3


@pytest.fixture(scope="module")
def random_weights(tmp_path_factory):
    """A real (untrained, seeded) light model saved as a weights file."""
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("weights") / "light.pt"
    save_weights(FAPCNet(ModelConfig.light()), path)
    return path


def test_evaluate_scan_accounts_for_every_labelled_pixel_and_point(random_weights):
    model = load_weights(random_weights, "cpu")
    scan = SyntheticScan(20_002, num_frames=3, width=64, height=48)
    frames = list(scan)
    config = EvalConfig(points_per_frame=300, max_fusions=3, cohort_fusions=2, device="cpu")
    res = evaluate_scan(scan.name, frames, ABLATIONS[0], config, model, SceneTruth(scan.scene))
    labelled = sum(int((nyu40_to_class(f.label) != IGNORE).sum()) for f in frames)
    for conf in (res.online, res.final):
        assert conf.counts.sum() + conf.missing.sum() == labelled
        assert 0 < conf.counts.sum() < labelled  # some pixels covered, not all
    band = sum(int(boundary_mask(nyu40_to_class(f.label), config.boundary_px).sum())
               for f in frames)
    assert 0 < res.boundary.counts.sum() + res.boundary.missing.sum() == band < labelled
    assert res.frames == 3 and not res.skipped and res.map_points > 300
    assert res.points.counts.sum() + res.points.missing.sum() <= res.map_points
    assert res.fusion.total[0].sum() > 0 and res.fusion.total.sum() <= 3 * 300
    assert 0 < res.cohort.points <= res.fusion.total[1:].sum()  # seen >= 2 times


def test_neighbourhood_extent_is_how_far_the_convolution_reaches(random_weights):
    from scipy.spatial import cKDTree

    model = load_weights(random_weights, "cpu")
    frames = list(SyntheticScan(20_004, num_frames=2, width=64, height=48))
    segs = {}
    for kind in ("octree", "euclidean"):
        config = SegmenterConfig(device="cpu", points_per_frame=300, neighbourhood=kind)
        segs[kind] = OnlineSegmenter(config, model=model)
        assert neighbourhood_extent(segs[kind]) is None  # an empty map reaches nothing
        for frame in frames:
            segs[kind].step(frame)
    euclidean = segs["euclidean"]
    n, k = euclidean.num_points, model.config.pointconv.neighbours
    assert n == segs["octree"].num_points > 300  # the same geometry for both
    mean, radius = neighbourhood_extent(euclidean, sample=n)  # every point
    xyz = euclidean.tree.xyz.astype(np.float64)
    dist, _ = cKDTree(xyz).query(xyz, k + 1)  # brute force; column 0 is the point itself
    assert mean == pytest.approx(dist[:, 1:].mean(), rel=1e-4)
    assert radius == pytest.approx(dist[:, k].mean(), rel=1e-4)
    octree = segs["octree"]
    octree_mean, octree_radius = neighbourhood_extent(octree, sample=n)
    nb = octree.neighbourhood(np.arange(n))
    valid = nb.valid[:, 1:]
    far = np.linalg.norm(xyz[nb.index[:, 1:]] - xyz[:, None], axis=2)
    assert octree_mean == pytest.approx(far[valid].mean(), rel=1e-4)
    assert octree_radius > radius  # the n-rings spread over every octant: farther out


def test_bad_frames_are_skipped_and_reported(random_weights):
    model = load_weights(random_weights, "cpu")
    scan = SyntheticScan(20_003, num_frames=3, width=48, height=36)
    frames = list(scan)
    frames[1] = frames[1].with_pose(None)
    config = EvalConfig(points_per_frame=200, max_fusions=2, device="cpu")
    res = evaluate_scan(scan.name, frames, ABLATIONS[0], config, model, SceneTruth(scan.scene))
    assert res.frames == 2 and len(res.skipped) == 1 and res.skipped[0].startswith("1: ")


def test_fapc_evaluate_end_to_end(tmp_path, random_weights, capsys):
    out_json, out_png = tmp_path / "eval.json", tmp_path / "fusions.png"
    argv = ["evaluate", "--synthetic", "1", "--seed", "20000", "--frames", "3", "--width", "64",
            "--height", "48", "--points", "256", "--max-fusions", "3", "--weights",
            str(random_weights), "--device", "cpu", "--ablations", "--json", str(out_json),
            "--plot", str(out_png), "--neighbourhood-sizes", "4"]
    assert cli.main(argv) == 0
    printed = capsys.readouterr().out
    assert "2D online" in printed and "ablations" in printed and "by number of fusions" in printed
    report = json.loads(out_json.read_text())
    assert report["data"]["seeds"] == [20000, 20000]
    names = [v.name for v in ABLATIONS] + ["octree K=4", "euclidean K=4"]
    assert list(report["variants"]) == names
    assert report["variants"]["octree K=4"]["switches"]["neighbours"] == 4
    assert "octree K=4 " in printed and " euclidean K=4: " in printed and "r cm" in printed
    assert set(report["comparisons"]) == {f"full vs {v.name}" for v in ABLATIONS[1:]} | {
        "octree K=4 vs euclidean K=4"}
    assert "no verdict: too few scans (a verdict needs 5)" in printed
    for c in report["comparisons"].values():
        low, high = c["ci95"]
        assert low <= c["delta"] <= high and c["scans"] == 1
        assert c["verdict"] == "too few scans" and c["undefined_resamples"] == 0
        a, b = (report["variants"][c[k]]["online_2d"]["mean_iou_gt_classes"] for k in "ab")
        assert c["delta"] == pytest.approx(a - b, abs=1e-5)
    for v in report["variants"].values():
        assert v["frames"] == 3
        for key in ("online_2d", "online_2d_boundary", "final_2d", "points_3d"):
            fig = v[key]
            ious = [x for x in fig["iou"].values() if x is not None]
            assert 0.0 <= fig["mean_iou"] <= 1.0 and 0.0 <= fig["accuracy"] <= 1.0
            assert fig["mean_iou"] == pytest.approx(np.mean(ious), abs=1e-5)
            assert len(ious) == fig["classes_in_mean"]
        assert 0.0 < v["online_2d"]["coverage"] <= 1.0
        assert 0.0 < v["reach_m"]["mean"] < v["reach_m"]["radius"] < 1.0
        assert sum(v["fusion"]["points"]) > 0 and v["ms_per_frame"] > 0
        assert v["stage_ms_per_frame"]["total"] == pytest.approx(v["ms_per_frame"], rel=1e-4)
    assert out_png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_fapc_evaluate_render_flag_reaches_the_report(tmp_path, random_weights):
    figures = {}
    for render in ("surface", "splat"):
        out_json = tmp_path / f"{render}.json"
        argv = ["evaluate", "--synthetic", "1", "--seed", "20000", "--frames", "2", "--width",
                "64", "--height", "48", "--points", "256", "--weights", str(random_weights),
                "--device", "cpu", "--render", render, "--json", str(out_json)]
        assert cli.main(argv) == 0
        report = json.loads(out_json.read_text())
        assert report["config"]["render"] == render
        figures[render] = report["variants"]["full"]
    # the same maps (3D points agree), projected two ways
    assert figures["surface"]["points_3d"] == figures["splat"]["points_3d"]
    assert figures["surface"]["online_2d"] != figures["splat"]["online_2d"]


def test_with_neighbours_shares_the_weights_and_changes_k(random_weights):
    model = load_weights(random_weights, "cpu")
    assert with_neighbours(model, None) is model
    assert with_neighbours(model, model.config.pointconv.neighbours) is model
    four = with_neighbours(model, 4)
    assert four.config.pointconv.neighbours == 4 and model.config.pointconv.neighbours != 4
    for key, value in model.state_dict().items():
        assert torch.equal(four.state_dict()[key], value)
    frames = list(SyntheticScan(20_004, num_frames=2, width=48, height=36))
    config = EvalConfig(points_per_frame=200, max_fusions=2, device="cpu")
    sweep = neighbourhood_sweep([4])
    assert [v.neighbourhood for v in sweep] == ["octree", "euclidean"]
    a = evaluate_scan("s", frames, sweep[0], config, four)
    b = evaluate_scan("s", frames, ABLATIONS[0], config, model)
    assert a.map_points == b.map_points  # same geometry, a different convolution
    with pytest.raises(ValueError, match="neighbourhood-sizes"):
        neighbourhood_sweep([0])


def test_ablations_can_be_named(tmp_path, random_weights, capsys):
    """--ablations KEY ... runs the full row and the rows named, in the table's order, and
    compares full with each of them only; an unknown name is refused by the parser (a
    file for a row not named: test_fapc_evaluate_with_separately_trained_...)."""
    out_json = tmp_path / "eval.json"
    base = ["evaluate", "--synthetic", "1", "--seed", "20000", "--frames", "2", "--width", "64",
            "--height", "48", "--points", "128", "--weights", str(random_weights), "--device",
            "cpu"]
    assert cli.main([*base, "--ablations", "euclidean", "no-2d3d", "--json", str(out_json)]) == 0
    report = json.loads(out_json.read_text())
    assert list(report["variants"]) == ["full", "no 2D-3D fusion", "euclidean kNN"]
    assert set(report["comparisons"]) == {"full vs no 2D-3D fusion", "full vs euclidean kNN"}
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_:
        cli.main([*base, "--ablations", "no-2d3d", "2d3d"])
    assert exit_.value.code == 2 and "invalid choice: '2d3d'" in capsys.readouterr().err


def test_ablation_weights_run_only_their_rows(random_weights):
    """The paper trains each variant: weights given for an ablation key run exactly the
    rows with that key's switches (every Euclidean row, the sweep's included); every other
    row runs the main weights."""
    model = load_weights(random_weights, "cpu")
    torch.manual_seed(1)
    euclid_model, no2d3d_model = (FAPCNet(ModelConfig.light()).eval() for _ in range(2))
    frames = list(SyntheticScan(20_005, num_frames=2, width=48, height=36))
    config = EvalConfig(points_per_frame=200, max_fusions=2, device="cpu")
    assert [ablation_key(v) for v in ABLATIONS] == [None, "no-2d3d", "no-f2f", "vanilla",
                                                    "euclidean"]
    variants = (*ABLATIONS, *neighbourhood_sweep([4]))
    own = {"euclidean": euclid_model, "no-2d3d": no2d3d_model}
    results = evaluate([Scan("s", frames, None)], variants, config, model, own)
    for variant in variants:
        runs = own.get(ablation_key(variant), model)
        alone = evaluate_scan("s", frames, variant, config,
                              with_neighbours(runs, variant.neighbours))
        got = results[variant.name][0].online
        assert np.array_equal(got.counts, alone.online.counts), variant.name
    same = evaluate([Scan("s", frames, None)], ABLATIONS[1:2], config, model)
    assert not np.array_equal(same[ABLATIONS[1].name][0].online.counts,
                              results[ABLATIONS[1].name][0].online.counts)


def test_fapc_evaluate_with_euclidean_weights(tmp_path, random_weights, capsys):
    torch.manual_seed(2)
    euclid, octree = tmp_path / "euc.pt", tmp_path / "oct.pt"
    save_weights(FAPCNet(ModelConfig.light()), euclid, {"neighbourhood": "euclidean"})
    save_weights(FAPCNet(ModelConfig.light()), octree, {"neighbourhood": "octree"})
    base = ["evaluate", "--synthetic", "1", "--seed", "20000", "--frames", "2", "--width", "48",
            "--height", "36", "--points", "200", "--weights", str(random_weights),
            "--device", "cpu", "--ablations"]
    out_json = tmp_path / "eval.json"
    assert cli.main([*base, "--euclidean-weights", str(euclid), "--json", str(out_json)]) == 0
    printed = capsys.readouterr().out
    assert f"euclidean weights: {euclid}" in printed and f"Euclidean kNN rows: {euclid}" in printed
    report = json.loads(out_json.read_text())
    assert report["euclidean_weights"] == str(euclid)
    assert report["ablation_weights"] == {"euclidean": str(euclid)}
    assert report["trained_neighbourhood"] == {"weights": None, "euclidean_weights": "euclidean"}
    assert {n: v["weights"] for n, v in report["variants"].items()} == {
        v.name: "euclidean_weights" if v.neighbourhood == "euclidean" else "weights"
        for v in ABLATIONS}
    assert cli.main([*base, "--euclidean-weights", str(octree)]) == 2
    assert "were trained with octree neighbourhoods" in capsys.readouterr().err
    assert cli.main([*base, "--euclidean-weights", str(tmp_path / "none.pt")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_fapc_evaluate_with_separately_trained_fusion_ablations(tmp_path, random_weights,
                                                                capsys):
    """--ablation-weights no-2d3d=... no-f2f=...: each row runs the file trained with its
    switches, the report says which file each row ran and what it was trained with, and
    files trained with other switches, unknown keys and rows that do not run are refused."""
    torch.manual_seed(4)
    files = {}
    for name, f2d, f2f in (("no2d3d", False, True), ("nof2f", True, False),
                           ("full", True, True)):
        files[name] = tmp_path / f"{name}.pt"
        meta = {"neighbourhood": "octree", "fusion_2d3d": f2d, "fusion_f2f": f2f}
        if name == "nof2f":
            meta["pixel_sampling"] = "depth"
        save_weights(FAPCNet(ModelConfig.light()), files[name], meta)
    base = ["evaluate", "--synthetic", "1", "--seed", "20000", "--frames", "2", "--width", "48",
            "--height", "36", "--points", "200", "--weights", str(random_weights),
            "--device", "cpu"]
    out_json = tmp_path / "eval.json"
    own = [f"no-2d3d={files['no2d3d']}", f"no-f2f={files['nof2f']}"]
    assert cli.main([*base, "--ablations", "--ablation-weights", *own,
                     "--json", str(out_json)]) == 0
    printed = capsys.readouterr().out
    assert f"no 2D-3D fusion rows: {files['no2d3d']}" in printed
    assert f"no-f2f weights: {files['nof2f']}" in printed
    report = json.loads(out_json.read_text())
    assert report["ablation_weights"] == {"no-2d3d": str(files["no2d3d"]),
                                          "no-f2f": str(files["nof2f"])}
    assert report["euclidean_weights"] is None
    assert report["trained"]["no-2d3d_weights"] == {
        "neighbourhood": "octree", "fusion_2d3d": False, "fusion_f2f": True,
        "pixel_sampling": "bilinear"}  # not recorded: trained before the setting
    assert report["trained"]["no-f2f_weights"]["pixel_sampling"] == "depth"
    assert report["trained"]["weights"]["fusion_2d3d"] is True  # not recorded: both were on
    assert {n: v["weights"] for n, v in report["variants"].items()} == {
        "full": "weights", "no 2D-3D fusion": "no-2d3d_weights",
        "no frame-to-frame fusion": "no-f2f_weights", "no fusion (vanilla)": "weights",
        "euclidean kNN": "weights"}
    refused = (
        (["--ablations", "--ablation-weights", f"no-2d3d={files['full']}"],
         "were trained with 2D-3D fusion on"),
        (["--ablations", "--ablation-weights", f"vanilla={files['no2d3d']}"],
         "were trained with frame-to-frame fusion on"),
        (["--ablations", "--ablation-weights", f"no-f2f={files['no2d3d']}"],
         "were trained with 2D-3D fusion off"),
        (["--ablations", "--ablation-weights", f"2d3d={files['no2d3d']}"], "KEY must be one of"),
        (["--ablations", "--ablation-weights", str(files["no2d3d"])], "expected KEY=PATH"),
        (["--ablations", "--ablation-weights", f"no-f2f={files['nof2f']}",
          f"no-f2f={files['nof2f']}"], "no-f2f given twice"),
        (["--ablation-weights", f"no-2d3d={files['no2d3d']}"], "no row runs them"),
        (["--ablations", "no-f2f", "--ablation-weights", f"no-2d3d={files['no2d3d']}"],
         "no-2d3d: no row runs them"),
    )
    for extra, message in refused:
        assert cli.main([*base, *extra]) == 2, extra
        assert message in capsys.readouterr().err, extra


def test_jobs_give_the_serial_figures(tmp_path, random_weights, capsys):
    """--jobs 2 scores the scans in two worker processes: every figure but the timings is
    the serial run's, scan by scan in the same order, separately trained rows included."""
    torch.manual_seed(5)
    euclid = tmp_path / "euc.pt"
    save_weights(FAPCNet(ModelConfig.light()), euclid, {"neighbourhood": "euclidean"})
    base = ["evaluate", "--synthetic", "3", "--seed", "20000", "--frames", "2", "--width",
            "48", "--height", "36", "--points", "200", "--weights", str(random_weights),
            "--device", "cpu", "--ablations", "--euclidean-weights", str(euclid)]
    serial, parallel = tmp_path / "serial.json", tmp_path / "parallel.json"
    assert cli.main([*base, "--json", str(serial)]) == 0
    assert cli.main([*base, "--jobs", "2", "--threads", "1", "--json", str(parallel)]) == 0
    a, b = json.loads(serial.read_text()), json.loads(parallel.read_text())
    assert (a["jobs"], b["jobs"], b["torch_threads"]) == (1, 2, 1)
    timings = {"ms_per_frame", "stage_ms_per_frame"}
    assert list(a["variants"]) == list(b["variants"])
    for name, row in a["variants"].items():
        assert [s["name"] for s in row["scans"]] == ["scene20000_00", "scene20001_00",
                                                     "scene20002_00"]
        for key, value in row.items():
            if key not in timings:
                assert b["variants"][name][key] == value, (name, key)
    assert a["comparisons"] == b["comparisons"]
    capsys.readouterr()
    assert cli.main([*base, "--jobs", "0"]) == 2
    assert "--jobs must be >= 1" in capsys.readouterr().err


def test_workers_get_their_thread_pools_from_the_environment(monkeypatch):
    """Spawned workers size their BLAS/OpenMP pools from the environment before our code
    runs: the pool sets it for them, keeps what the caller set, and restores the rest."""
    from fapc.eval import parallel as eval_parallel

    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "3")
    with eval_parallel._thread_pools(1):
        assert os.environ["OMP_NUM_THREADS"] == "1"
        assert os.environ["OPENBLAS_NUM_THREADS"] == "3"
    assert "OMP_NUM_THREADS" not in os.environ
    assert os.environ["OPENBLAS_NUM_THREADS"] == "3"
    with eval_parallel._thread_pools(0):  # 0: the libraries' own defaults
        assert "OMP_NUM_THREADS" not in os.environ


def test_fapc_evaluate_on_a_dataset_folder(tmp_path, random_weights, capsys):
    """--data on a folder of ScanNet-layout scans (as fapc data synth writes them) scores
    each scan, in workers too; a scan without label images is refused before any runs."""
    data = tmp_path / "data"
    assert cli.main(["data", "synth", "--scenes", "2", "--frames", "2", "--width", "48",
                     "--height", "36", "--seed", "7", "--out", str(data), "--no-progress"]) == 0
    base = ["evaluate", "--data", str(data), "--points", "200", "--weights",
            str(random_weights), "--device", "cpu"]
    serial, parallel = tmp_path / "serial.json", tmp_path / "parallel.json"
    assert cli.main([*base, "--json", str(serial)]) == 0
    assert cli.main([*base, "--jobs", "2", "--threads", "1", "--json", str(parallel)]) == 0
    a, b = json.loads(serial.read_text()), json.loads(parallel.read_text())
    assert a["data"]["data"] == [str(data)]
    assert [s["name"] for s in a["variants"]["full"]["scans"]] == ["scene7000_00",
                                                                   "scene7001_00"]
    assert a["variants"]["full"]["online_2d"] == b["variants"]["full"]["online_2d"]
    assert a["variants"]["full"]["frames"] == 4
    for label in (data / "scene7001_00" / "label-filt").iterdir():
        label.unlink()
    (data / "scene7001_00" / "label-filt").rmdir()
    capsys.readouterr()
    assert cli.main(base) == 2
    assert ("scene7001_00 has no labels to score: no label-filt/ folder"
            in capsys.readouterr().err)


def test_fapc_evaluate_reads_scannet_ids_through_the_label_map(tmp_path, random_weights,
                                                               capsys):
    """ScanNet's own label-filt images hold ScanNet category ids: --data refuses such a
    scan when no label map is given or found, saying what to pass; with --label-map it
    scores exactly as the same scan stored with NYU40 ids."""
    data = tmp_path / "data"
    assert cli.main(["data", "synth", "--scenes", "1", "--frames", "2", "--width", "48",
                     "--height", "36", "--seed", "8", "--out", str(data), "--no-progress"]) == 0
    base = ["evaluate", "--points", "200", "--weights", str(random_weights), "--device", "cpu"]
    nyu40 = tmp_path / "nyu40.json"
    assert cli.main([*base, "--data", str(data), "--json", str(nyu40)]) == 0
    # the same scan as ScanNet ships one: ScanNet ids (here 100 + NYU40 id), no fapc files
    scan = tmp_path / "scans" / "scene8000_00"
    shutil.copytree(data / "scene8000_00", scan)
    (scan / "synthetic.json").unlink()
    (scan / "fapc-labels.json").unlink()
    for png in (scan / "label-filt").iterdir():
        label = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(png), np.where(label > 0, label + 100, 0).astype(np.uint16))
    capsys.readouterr()
    assert cli.main([*base, "--data", str(scan)]) == 2
    err = capsys.readouterr().err
    assert "scene8000_00 has no labels to score: label-filt/ holds ScanNet category ids" in err
    assert "--label-map" in err
    tsv = tmp_path / "elsewhere" / "scannetv2-labels.combined.tsv"
    tsv.parent.mkdir()
    tsv.write_text("id\tcategory\tnyu40id\n"
                   + "".join(f"{100 + n}\tc{n}\t{n}\n" for n in range(1, 41)))
    mapped = tmp_path / "mapped.json"
    assert cli.main([*base, "--data", str(scan), "--label-map", str(tsv),
                     "--json", str(mapped)]) == 0
    a, b = json.loads(nyu40.read_text()), json.loads(mapped.read_text())
    assert b["data"]["label_map"] == str(tsv)
    assert b["variants"]["full"]["online_2d"] == a["variants"]["full"]["online_2d"]


def test_weights_trained_with_a_fusion_off_are_flagged(tmp_path, caplog):
    """The full row of weights trained without a fusion is not the full model as trained:
    the run says so."""
    weights = tmp_path / "no2d3d.pt"
    save_weights(FAPCNet(ModelConfig.light()), weights, {"fusion_2d3d": False})
    argv = ["evaluate", "--synthetic", "1", "--seed", "20000", "--frames", "1", "--width",
            "48", "--height", "36", "--points", "100", "--weights", str(weights),
            "--device", "cpu"]
    with caplog.at_level(logging.WARNING, logger="fapc.eval.cli"):
        assert cli.main(argv) == 0
    assert "trained with 2D-3D fusion off and frame-to-frame fusion on" in caplog.text


def test_training_scenes_are_refused(tmp_path, random_weights, capsys):
    weights = tmp_path / "w.pt"
    weights.write_bytes(random_weights.read_bytes())
    (tmp_path / "w.json").write_text(json.dumps({"scenes": ["scene0005_00"]}))
    argv = ["evaluate", "--synthetic", "2", "--seed", "4", "--weights", str(weights)]
    assert cli.main(argv) == 2
    assert "scenes [5] were used in training" in capsys.readouterr().err


def test_training_scenes_of_ablation_weights_are_refused(tmp_path, random_weights, capsys):
    """A row on separately trained weights must not be scored on its own training scenes
    either, or that row is favoured."""
    ablation = tmp_path / "own" / "no2d3d.pt"
    ablation.parent.mkdir()
    save_weights(FAPCNet(ModelConfig.light()), ablation, {"fusion_2d3d": False})
    (tmp_path / "own" / "no2d3d.json").write_text(json.dumps({"scenes": ["scene0005_00"]}))
    argv = ["evaluate", "--synthetic", "2", "--seed", "4", "--weights", str(random_weights),
            "--ablations", "--ablation-weights", f"no-2d3d={ablation}"]
    assert cli.main(argv) == 2
    assert "scenes [5] were used in training" in capsys.readouterr().err


def test_baseline_weights_run_only_the_baseline_row(random_weights):
    """The baseline row is the full model with the other weights; every other row, the
    Euclidean ones included, keeps its own."""
    model = load_weights(random_weights, "cpu")
    torch.manual_seed(3)
    other = FAPCNet(ModelConfig.light()).eval()
    frames = list(SyntheticScan(20_006, num_frames=2, width=48, height=36))
    config = EvalConfig(points_per_frame=200, max_fusions=2, device="cpu")
    variants = (ABLATIONS[0], BASELINE, ABLATIONS[-1])
    results = evaluate([Scan("s", frames, None)], variants, config, model, None, other)
    for variant, runs in ((ABLATIONS[0], model), (BASELINE, other), (ABLATIONS[-1], model)):
        alone = evaluate_scan("s", frames, variant, config, runs)
        assert np.array_equal(results[variant.name][0].online.counts, alone.online.counts)
    assert not np.array_equal(results[BASELINE.name][0].online.counts,
                              results[ABLATIONS[0].name][0].online.counts)
    with pytest.raises(ValueError, match="needs baseline weights"):
        evaluate([Scan("s", frames, None)], (BASELINE,), config, model)


def test_fapc_evaluate_against_baseline_weights(tmp_path, random_weights, capsys):
    """--baseline-weights adds the row right after the full model and compares the two;
    baseline weights trained on the evaluation's scenes are refused like --weights."""
    torch.manual_seed(4)
    baseline = tmp_path / "baseline.pt"
    save_weights(FAPCNet(ModelConfig.light()), baseline)
    base = ["evaluate", "--synthetic", "2", "--seed", "20000", "--frames", "2", "--width", "48",
            "--height", "36", "--points", "200", "--weights", str(random_weights),
            "--device", "cpu"]
    out_json = tmp_path / "eval.json"
    assert cli.main([*base, "--baseline-weights", str(baseline), "--json", str(out_json)]) == 0
    printed = capsys.readouterr().out
    assert f"baseline weights: {baseline}" in printed
    assert "full " in printed and " baseline weights: " in printed.split("ablations")[-1]
    report = json.loads(out_json.read_text())
    assert report["baseline_weights"] == str(baseline)
    assert {n: v["weights"] for n, v in report["variants"].items()} == {
        "full": "weights", "baseline weights": "baseline_weights"}
    (c,) = report["comparisons"].values()
    assert (c["a"], c["b"], c["scans"]) == ("full", "baseline weights", 2)
    a = report["variants"]["full"]["online_2d"]
    assert c["delta"] != 0 and a["mean_iou"] is not None
    trained_on_it = tmp_path / "seen.pt"
    trained_on_it.write_bytes(baseline.read_bytes())
    (tmp_path / "seen.json").write_text(json.dumps({"scenes": ["scene20001_00"]}))
    assert cli.main([*base, "--baseline-weights", str(trained_on_it)]) == 2
    assert "scenes [20001] were used in training" in capsys.readouterr().err
    assert cli.main([*base, "--baseline-weights", str(tmp_path / "none.pt")]) == 2
    assert "no such file" in capsys.readouterr().err


def _error_lines(capsys) -> list[str]:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return [line for line in err.splitlines() if line.startswith("fapc evaluate: error:")]


def test_source_flags_are_checked_before_anything_runs(tmp_path, random_weights, capsys):
    """Flags out of range (which crashed or scored nothing) and flags of the other source
    (which were silently ignored) are refused in one line."""
    data = tmp_path / "data"
    assert cli.main(["data", "synth", "--scenes", "1", "--frames", "1", "--width", "32",
                     "--height", "24", "--seed", "30", "--out", str(data), "--no-progress"]) == 0
    base = ["evaluate", "--weights", str(random_weights), "--device", "cpu", "--points", "64"]
    tiny = ["--synthetic", "1", "--frames", "1", "--width", "32", "--height", "24"]
    cases = (
        (["--synthetic", "0"], "--synthetic must be >= 1, got 0"),
        (["--synthetic", "-2"], "--synthetic must be >= 1, got -2"),
        (["--synthetic", "1", "--frames", "0"], "--frames must be >= 1, got 0"),
        (["--synthetic", "1", "--width", "0"], "--width must be >= 1, got 0"),
        (["--synthetic", "1", "--height", "-1"], "--height must be >= 1, got -1"),
        (["--synthetic", "1", "--seed", "-3"], "--seed must be >= 0, got -3"),
        (["--data", str(data), "--max-frames", "0"], "--max-frames must be >= 1"),
        (["--data", str(data), "--max-frames", "-1"], "--max-frames must be >= 1"),
        (["--data", str(data), "--synthetic", "3", "--seed", "0"],
         "--data scores the scans it names: --synthetic, --seed describe(s) a synthetic set"),
        (["--data", str(data), "--frames", "2"], "--frames describe(s) a synthetic set"),
        ([*tiny, "--max-frames", "2"], "--max-frames applies to --data scans"),
        ([*tiny, "--label-map", "nyu40"], "--label-map applies to --data scans"),
    )
    capsys.readouterr()
    for flags, message in cases:
        assert cli.main([*base, *flags]) == 2, flags
        (line,) = _error_lines(capsys)
        assert message in line, (flags, line)


def test_a_checkpoint_or_a_damaged_file_as_weights_is_a_one_line_error(tmp_path, capsys):
    """--weights run/checkpoint.pt (what --resume reads, not weights) says so and names
    best.pt / final.pt; a truncated weights file says it cannot be read."""
    tiny = tmp_path / "tiny.yaml"
    tiny.write_text(json.dumps({
        "model": {"encoder": {"widths": [8, 8, 16, 16], "out_channels": 8,
                              "input_width": 0, "input_height": 0},
                  "pointconv": {"weight_out": 4, "fc": [16, 12]}},
        "device": "cpu", "data": {"width": 0, "height": 0},
        "schedule": {"steps": 1, "scenes_per_batch": 1, "frames_per_sequence": 2,
                     "points_per_frame": 64, "label_sample": 2}}))
    data, run = tmp_path / "data", tmp_path / "run"
    assert cli.main(["data", "synth", "--scenes", "1", "--frames", "2", "--width", "32",
                     "--height", "24", "--seed", "31", "--out", str(data), "--no-progress"]) == 0
    assert cli.main(["train", "--config", str(tiny), "--data", str(data), "--out", str(run),
                     "--no-progress"]) == 0
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes((run / "final.pt").read_bytes()[:5000])
    base = ["evaluate", "--synthetic", "1", "--frames", "1", "--width", "32", "--height", "24",
            "--points", "64", "--device", "cpu"]
    checkpoint = run / "checkpoint.pt"
    capsys.readouterr()
    for flags, message in (
            (["--weights", str(checkpoint)], f"{checkpoint} is a training checkpoint"),
            (["--baseline-weights", str(checkpoint)], "use the run's best.pt or final.pt"),
            (["--weights", str(truncated)], f"{truncated} cannot be read as weights: truncated")):
        assert cli.main([*base, *flags]) == 2, flags
        (line,) = _error_lines(capsys)
        assert message in line, line


def test_world_frames_score_the_same_scans_in_other_clients_conventions(tmp_path,
                                                                        random_weights):
    """--world-frames re-expresses the poses (y up and OpenGL axes here): with the up
    given, every figure equals the canonical run's; with it estimated, the rows exist."""
    out_json = tmp_path / "eval.json"
    argv = ["evaluate", "--synthetic", "1", "--seed", "20000", "--frames", "3", "--width", "64",
            "--height", "48", "--points", "256", "--weights", str(random_weights), "--device",
            "cpu", "--world-frames", "arkit", "random", "--json", str(out_json)]
    assert cli.main(argv) == 0
    report = json.loads(out_json.read_text())
    names = ["full", "world arkit, up given", "world arkit, up estimated",
             "world random, up given", "world random, up estimated"]
    assert list(report["variants"]) == names
    full = report["variants"]["full"]
    for name in ("world arkit, up given", "world random, up given"):
        row = report["variants"][name]
        assert row["switches"]["world"] in name
        for part in ("online_2d", "final_2d", "points_3d"):
            assert row[part]["mean_iou"] == pytest.approx(full[part]["mean_iou"], abs=1e-9)


def test_an_unknown_world_view_is_refused():
    from fapc.eval import world_variants

    with pytest.raises(ValueError, match="--world-frames"):
        world_variants(["unity"], "given")
    with pytest.raises(ValueError, match="--world-up"):
        world_variants(["yaw"], "sometimes")


def test_calibration_figures_are_those_of_the_streamed_and_the_map_points(random_weights):
    from fapc.data.labels import OUTSIDE_NYU40_IDS
    from fapc.eval import segmenter_config
    from fapc.eval.calibration import reliability

    model = load_weights(random_weights, "cpu")
    model.temperature = 0.05  # an untrained model's confidences, spread out
    scan = SyntheticScan(20_001, num_frames=3, width=64, height=48)
    frames = list(scan)
    config = EvalConfig(points_per_frame=300, device="cpu")
    res = evaluate_scan(scan.name, frames, ABLATIONS[0], config, model, SceneTruth(scan.scene))
    seg = OnlineSegmenter(segmenter_config(ABLATIONS[0], config), model=model)  # by hand
    conf, right, outside = [], [], []
    for frame in frames:
        out = seg.step(frame)
        nyu = scan.scene.labels_at(out.xyz.astype(np.float64))
        gt = nyu40_to_class(nyu)
        known = gt != IGNORE
        conf.append(out.confidence[known])
        right.append(out.labels[known] == gt[known])
        outside.append(out.confidence[np.isin(nyu, OUTSIDE_NYU40_IDS)])
    want = reliability(np.concatenate(conf), np.concatenate(right))
    got = res.frame_calibration
    assert got.points == want.points > 0 and np.array_equal(got.count, want.count)
    assert got.ece == pytest.approx(want.ece) and got.wrong_high == want.wrong_high
    assert res.frame_outside.points() == sum(len(o) for o in outside) > 0
    mp = seg.map_points()
    gt = nyu40_to_class(scan.scene.labels_at(mp.xyz.astype(np.float64)))
    known = gt != IGNORE
    want = reliability(mp.confidence[known], mp.labels[known] == gt[known])
    assert res.map_calibration.points == want.points == res.points.counts.sum()
    assert res.map_calibration.ece == pytest.approx(want.ece)


def test_fapc_evaluate_reports_calibration_and_draws_the_reliability_diagram(
        tmp_path, random_weights, capsys):
    out_json, out_png = tmp_path / "eval.json", tmp_path / "rel.png"
    argv = ["evaluate", "--synthetic", "1", "--seed", "20000", "--frames", "2", "--width", "64",
            "--height", "48", "--points", "256", "--weights", str(random_weights), "--device",
            "cpu", "--json", str(out_json), "--reliability", str(out_png)]
    assert cli.main(argv) == 0
    printed = capsys.readouterr().out
    assert "confidence per frame: ECE" in printed and "confidence final map: ECE" in printed
    full = json.loads(out_json.read_text())["variants"]["full"]
    frame, final = full["calibration"]["per_frame"], full["calibration"]["final_map"]
    assert frame["points"] == sum(full["fusion"]["points"])  # every touched point with a truth
    assert final["points"] == full["points_3d"]["scored"]
    for c in (frame, final):
        assert sum(c["bins"]["points"]) == c["points"] and len(c["bins"]["points"]) == 15
        assert 0.0 <= c["ece"] <= 1.0
    assert set(full["outside_classes"]["per_frame"]) == {"objects", "all", "by_id"}
    assert out_png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_fapc_evaluate_scores_harsh_sensor_and_version_3_scans(tmp_path, random_weights,
                                                              capsys):
    out_json = tmp_path / "harsh.json"
    base = ["evaluate", "--synthetic", "1", "--seed", "20000", "--frames", "2", "--width", "64",
            "--height", "48", "--points", "256", "--weights", str(random_weights), "--device",
            "cpu"]
    assert cli.main([*base, "--sensor", "harsh", "--generator-version", "3", "--json",
                     str(out_json)]) == 0
    report = json.loads(out_json.read_text())
    assert report["data"]["sensor"] == "harsh" and report["data"]["generator_version"] == 3
    from fapc.eval.scans import SyntheticSpec

    scan = SyntheticSpec(20000, 2, 64, 48, "harsh", 3).load()
    plain = SyntheticSpec(20000, 2, 64, 48).load()
    assert not np.array_equal(scan.frames[0].depth, plain.frames[0].depth)
    assert len(scan.scene.primitives) > len(plain.scene.primitives)
    capsys.readouterr()
    assert cli.main(["evaluate", "--data", str(tmp_path), "--sensor", "harsh"]) == 2
    assert "--sensor describe(s) a synthetic set" in capsys.readouterr().err
