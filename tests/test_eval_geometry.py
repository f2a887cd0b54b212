"""fapc evaluate --geometry: planes of a map, label flips and regions against brute force,
and the command on the shared TUM sequence."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest

from fapc import cli
from fapc.data.labels import CLASS_NAMES
from fapc.eval.geometry import FlipCounter, label_shares, plane_figures, read_regions
from fapc.geometry import floor_and_desk, horizontal_planes, point_normals, vertical_planes
from fapc.model import save_weights

REPO = Path(__file__).resolve().parents[1]
TUM = next((p / "shared/data/tum_rgbd_fr1_xyz" for p in Path(__file__).resolve().parents
            if (p / "shared/data/tum_rgbd_fr1_xyz").is_dir()), None)
needs_tum = pytest.mark.skipif(TUM is None, reason="the shared TUM sequence is absent")


def grid(x, y, z):
    """Points of the box x × y × z ranges sampled on a 4 cm grid (one range may be flat)."""
    axes = [np.arange(lo, hi + 1e-9, 0.04) if hi > lo else np.array([lo]) for lo, hi in (x, y, z)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


def room(rng):
    """A floor (sparse, z = 0), a desk top (z = 0.75), a wall (x = 3, 2 x 2 m) and a
    monitor on the desk (0.5 x 0.35 m), with 5 mm noise; and each part's label."""
    parts = [(grid((0, 2.5), (0, 2), (0, 0))[::3], "floor"),
             (grid((0.5, 2), (0.5, 1.3), (0.75, 0.75)), "desk"),
             (grid((3, 3), (0, 2), (0, 2)), "wall"),
             (grid((1.2, 1.2), (0.7, 1.2), (0.8, 1.15)), "chair")]
    xyz = np.concatenate([p for p, _ in parts]) + rng.normal(0, 0.005, (sum(len(p) for p, _ in
                                                                            parts), 3))
    labels = np.concatenate([np.full(len(p), CLASS_NAMES.index(n), np.uint8) for p, n in parts])
    return xyz, labels, [len(p) for p, _ in parts]


def test_planes_of_a_room_are_found_and_their_inliers_are_those_near_them():
    xyz, labels, sizes = room(np.random.default_rng(0))
    up = np.array([0.0, 0.0, 1.0])
    normals = point_normals(xyz)
    floor_pts = slice(0, sizes[0])
    assert np.median(np.abs(normals[floor_pts] @ up)) > 0.99
    planes = horizontal_planes(xyz, normals, up)
    found = floor_and_desk(planes, camera_height=1.5)
    assert found.floor.offset == pytest.approx(0.0, abs=0.01)
    assert found.desk.offset == pytest.approx(0.75, abs=0.01)
    for p in (found.floor, found.desk):  # brute force: every point within 3 cm of its height
        np.testing.assert_array_equal(p.inliers, np.abs(xyz @ up - p.offset) <= 0.03)
    walls = vertical_planes(xyz, normals, up)
    assert len(walls) == 1  # the monitor is too small to be a wall
    assert abs(walls[0].normal @ [1, 0, 0]) > 0.99
    assert abs(walls[0].offset) == pytest.approx(3, abs=0.01)
    assert walls[0].width_m > 1.5 and walls[0].height_m > 1.5
    assert walls[0].inliers[sum(sizes[:2]):sum(sizes[:3])].mean() > 0.9
    # up is an argument: the same room with y up
    swap = xyz[:, [0, 2, 1]]
    again = floor_and_desk(horizontal_planes(swap, point_normals(swap), [0, 1, 0]), 1.5)
    assert again.desk.offset == pytest.approx(0.75, abs=0.01)
    with pytest.raises(ValueError, match="up must be"):
        horizontal_planes(xyz, normals, [0, 0, 0])
    report = plane_figures(xyz, labels, up, 1.5)
    floor = CLASS_NAMES.index("floor")  # the wall's foot lies on the floor plane too
    assert report["floor"]["share_labelled_floor"] == pytest.approx(
        (labels[found.floor.inliers] == floor).mean(), abs=1e-6)
    assert report["floor"]["share_labelled_floor"] > 0.9
    assert report["desk"]["share_labelled_desk_or_table"] == pytest.approx(
        (labels[found.desk.inliers] == CLASS_NAMES.index("desk")).mean(), abs=1e-6)
    assert report["walls"]["share_labelled_wall"] > 0.95


def test_a_map_without_a_second_plane_has_a_floor_only():
    xyz = grid((0, 2), (0, 2), (0, 0))
    planes = horizontal_planes(xyz, point_normals(xyz), [0, 0, 1])
    found = floor_and_desk(planes, 1.5)
    assert found.floor is not None and found.desk is None
    assert floor_and_desk(planes, -1.0) == (None, None)  # nothing below the camera


def test_flip_counter_matches_brute_force():
    rng = np.random.default_rng(1)
    history: dict[int, list[int]] = {}
    counter = FlipCounter()
    for _ in range(30):
        ids = np.unique(rng.integers(0, 50, 20))
        labels = rng.integers(0, 3, len(ids)).astype(np.uint8)
        counter.observe(ids, labels)
        for i, lab in zip(ids, labels, strict=True):
            history.setdefault(int(i), []).append(int(lab))
    flips = sum(sum(a != b for a, b in itertools.pairwise(h)) for h in history.values())
    pairs = sum(len(h) - 1 for h in history.values())
    twice = [h for h in history.values() if len(h) > 1]
    fig = counter.figures()
    assert fig["flip_rate"] == pytest.approx(flips / pairs, abs=1e-6)
    assert fig["observation_pairs"] == pairs and fig["points_seen_twice"] == len(twice)
    assert fig["points_ever_flipped"] == pytest.approx(
        np.mean([len(set(h)) > 1 for h in twice]), abs=1e-6)
    assert label_shares(np.array([0, 0, 1, 255], np.uint8)) == {"wall": 0.5, "floor": 0.25}


def test_regions_are_read_and_bad_ones_refused(tmp_path):
    shipped = read_regions(REPO / "docs/tum_fr1_xyz_monitors.json")
    assert sorted(shipped) == [0, 31] and "front monitor" in shipped[0]
    bad = tmp_path / "bad.json"
    for text, said in (("[]", "expected"), ('{"frames": {"0": {"m": [5, 5, 2, 9]}}}',
                                           r"is not \[x0, y0, x1, y1\]")):
        bad.write_text(text)
        with pytest.raises(ValueError, match=said):
            read_regions(bad)


@needs_tum
def test_fapc_evaluate_geometry_on_the_tum_sequence(tmp_path, capsys):
    from _segmenters import tiny_model

    weights = tmp_path / "tiny.pt"
    save_weights(tiny_model(0), weights)
    regions = tmp_path / "regions.json"
    regions.write_text(json.dumps({"frames": {"0": {"monitor": [312, 122, 588, 292]},
                                              "3": {"all": [0, 0, 640, 480]}}}))
    out_json, out_png = tmp_path / "g.json", tmp_path / "g.png"
    argv = ["evaluate", "--geometry", "--data", str(TUM), "--max-frames", "4", "--points",
            "600", "--weights", str(weights), "--device", "cpu", "--regions", str(regions),
            "--json", str(out_json), "--picture", str(out_png)]
    assert cli.main(argv) == 0
    printed = capsys.readouterr().out
    assert "label flips" in printed and "frame 0: monitor, streamed" in printed
    report = json.loads(out_json.read_text())
    # the planes take the segmenter's up: the one the TUM reader declares (mocap +z)
    assert report["frames"] == 4 and report["up"] == [0.0, 0.0, 1.0]
    assert report["segmenter_world"]["up_source"] == "given"
    whole = report["regions"]["frame 3: all"]["streamed"]
    # every (fused, so unique) point frame 3 streamed lies in the whole image
    assert 300 < whole["points"] <= 600
    assert report["label_flips"]["observation_pairs"] > 0
    assert out_png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert cli.main([*argv, "--floor-height", "0"]) == 0  # the floor given to the segmenter
    given = json.loads(out_json.read_text())["segmenter_world"]
    assert given["floor_source"] == "given" and given["floor_height"] == pytest.approx(0.0)
    capsys.readouterr()
    assert cli.main([*argv[:4], "--up", "0", "0", "0"]) == 2
    assert "--up must be" in capsys.readouterr().err
    regions.write_text(json.dumps({"frames": {"9": {"m": [0, 0, 5, 5]}}}))
    assert cli.main(argv) == 2
    assert "frame 9 is not in the sequence" in capsys.readouterr().err
