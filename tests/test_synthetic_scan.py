"""Synthetic scans: sensor knobs, trajectories, rooms, determinism, ScanNet round trip, CLI."""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest

from fapc.cli import main as fapc_main
from fapc.data import FrameSource, open_source
from fapc.data.labels import NYU40
from fapc.data.scannet import ScanNetReader
from fapc.data.synthetic import (
    ROOM_TYPES,
    SensorConfig,
    SyntheticScan,
    build_room,
    scene_numbers,
    write_dataset,
)
from fapc.data.synthetic.sensor import depth_sigma, edge_mask, noisy_depth
from fapc.data.synthetic.trajectory import catmull_rom
from fapc.geometry import backproject

IDEAL = SensorConfig.ideal()


def test_ideal_sensor_reports_the_render_exactly():
    scan = SyntheticScan(5, num_frames=2, width=48, height=36, sensor=IDEAL)
    frame = scan[1]
    view = scan.scene.render(scan.intrinsics, scan.true_poses[1])
    np.testing.assert_array_equal(frame.depth, view.depth)
    np.testing.assert_array_equal(frame.color, view.color)
    np.testing.assert_array_equal(frame.pose, scan.true_poses[1])
    np.testing.assert_array_equal(frame.label, view.label)
    frame.validate()


def test_noisy_depth_residuals_follow_the_noise_model():
    scan = SyntheticScan(21, num_frames=3, width=96, height=72)
    for i, frame in enumerate(scan):
        true = scan.scene.render(scan.intrinsics, scan.true_poses[i]).depth
        ok = frame.depth > 0
        z = true[ok].astype(np.float64)
        residual = (frame.depth[ok] - z) / depth_sigma(z, scan.sensor)
        assert abs(residual.mean()) < 0.05 and 0.93 < residual.std() < 1.07
        # the noisy points still lie on the surface, within the noise, from the true pose
        pts = backproject(frame.depth, scan.intrinsics, scan.true_poses[i])
        dist = np.abs(scan.scene.clearance(pts.points.astype(np.float64)))
        sigma = depth_sigma(frame.depth[pts.rows, pts.cols].astype(np.float64), scan.sensor)
        assert np.mean(dist < 4 * sigma + 1e-4) > 0.999
        # floor points at floor height within the noise
        floor = frame.label[pts.rows, pts.cols] == NYU40["floor"]
        if floor.any():
            assert np.median(np.abs(pts.points[floor, 2])) < 0.01
        assert 0.0 < np.abs(frame.pose - scan.true_poses[i]).max() < 0.05


def test_far_range_and_min_range_cut_depth():
    scan = SyntheticScan(3, num_frames=1, width=64, height=48, sensor=IDEAL)
    view = scan.scene.render(scan.intrinsics, scan.true_poses[0])
    cfg = SensorConfig(depth_noise_a=0, depth_noise_b=0, grazing_deg=90, grazing_ramp_deg=0,
                       edge_dropout=0, speckle=0, min_depth=1.0, max_depth=2.5)
    depth = noisy_depth(view.depth, view.cos_incidence, cfg, np.random.default_rng(0))
    assert depth[depth > 0].min() >= 1.0 and depth.max() <= 2.5
    kept = (view.depth >= 1.0) & (view.depth <= 2.5)
    np.testing.assert_array_equal(depth > 0, kept)


def test_grazing_angles_lose_depth():
    scan = SyntheticScan(8, num_frames=1, width=96, height=72, sensor=IDEAL)
    view = scan.scene.render(scan.intrinsics, scan.true_poses[0])
    cfg = SensorConfig(grazing_deg=75, grazing_ramp_deg=0, edge_dropout=0, speckle=0)
    depth = noisy_depth(view.depth, view.cos_incidence, cfg, np.random.default_rng(0))
    grazing = (view.depth > 0) & (view.cos_incidence < np.cos(np.deg2rad(75)))
    assert grazing.sum() > 10 and not depth[grazing].any()
    head_on = (view.cos_incidence > 0.5) & (view.depth > 0.3)
    assert np.mean(depth[head_on] > 0) > 0.99


def _edge_mask_reference(depth: np.ndarray, jump: float, width: int) -> np.ndarray:
    h, w = depth.shape
    step = np.zeros((h, w), bool)
    for r in range(h):
        for c in range(w):
            for dr, dc in ((0, 1), (1, 0), (0, -1), (-1, 0)):
                rr, cc = r + dr, c + dc
                if 0 <= rr < h and 0 <= cc < w:
                    a, b = depth[r, c], depth[rr, cc]
                    if abs(a - b) > jump * min(a, b) or (a > 0) != (b > 0):
                        step[r, c] = True
    out = np.zeros_like(step)
    for r in range(h):
        for c in range(w):  # within Manhattan distance width - 1 of an edge pixel
            rs, cs = np.nonzero(step)
            out[r, c] = bool(np.any(np.abs(rs - r) + np.abs(cs - c) <= width - 1))
    return out


@pytest.mark.parametrize("width", [1, 2, 3])
def test_edge_mask_matches_reference(width):
    rng = np.random.default_rng(width)
    depth = np.where(rng.random((9, 11)) < 0.15, 0.0, 2.0)
    depth[:, 6:] += 1.0
    np.testing.assert_array_equal(edge_mask(depth, 0.05, width),
                                  _edge_mask_reference(depth, 0.05, width))
    assert not edge_mask(np.full((5, 5), 2.0), 0.05, width).any()


def test_edge_dropout_happens_at_depth_edges():
    scan = SyntheticScan(14, num_frames=1, width=96, height=72, sensor=IDEAL)
    view = scan.scene.render(scan.intrinsics, scan.true_poses[0])
    cfg = SensorConfig(grazing_deg=90, grazing_ramp_deg=0, edge_dropout=0.8, speckle=0)
    depth = noisy_depth(view.depth, view.cos_incidence, cfg, np.random.default_rng(1))
    edges = edge_mask(view.depth, cfg.edge_jump, 1)
    assert edges.sum() > 20
    assert np.mean(depth[edges] == 0) > 0.6
    assert np.mean(depth[~edges & (view.depth > 0)] == 0) < 0.01


@pytest.mark.parametrize("field, value", [("depth_noise_a", -1.0), ("speckle", 2.0),
                                          ("grazing_deg", 95.0), ("max_depth", 0.1)])
def test_sensor_config_names_the_bad_field(field, value):
    with pytest.raises(ValueError, match=field):
        SensorConfig(**{field: value})


def test_catmull_rom_passes_through_its_control_points():
    pts = np.array([[0.0, 0], [1, 0], [1, 1], [0, 1]])
    curve = catmull_rom(pts, 40)
    np.testing.assert_allclose(curve[::10], pts, atol=1e-12)


def test_trajectory_is_smooth_at_head_height_and_clear_of_furniture():
    for seed in range(5):
        scan = SyntheticScan(seed, num_frames=60, width=32, height=24)
        poses = scan.true_poses
        for pose in poses:
            np.testing.assert_allclose(pose[:3, :3].T @ pose[:3, :3], np.eye(3), atol=1e-9)
        eyes = poses[:, :3, 3]
        assert np.all((eyes[:, 2] >= 1.3) & (eyes[:, 2] <= 1.7))
        steps = np.linalg.norm(np.diff(eyes, axis=0), axis=1)
        assert steps.max() < 0.4 and steps.max() < 4 * np.median(steps) + 0.05
        turn = np.einsum("fi,fi->f", poses[1:, :3, 2], poses[:-1, :3, 2])
        assert np.degrees(np.arccos(np.clip(turn, -1, 1))).max() < 25
        assert np.all(scan.scene.clearance(eyes) > 0.1)  # never inside or against a solid
        assert np.mean(poses[:, 2, 2] < 0) > 0.8  # looking down at the furniture


EXPECTED = {
    "bedroom": {"bed", "wall", "floor", "door"},
    "office": {"desk", "door"},
    "living_room": {"sofa"},
    "kitchen": {"counter", "sink", "refrigerator", "cabinet"},
    "bathroom": {"toilet", "sink"},
}


@pytest.mark.parametrize("room_type", ROOM_TYPES)
def test_rooms_hold_what_their_type_needs_inside_their_walls(room_type):
    names = {v: k for k, v in NYU40.items()}
    for seed in range(4):
        room = build_room(np.random.default_rng(seed), room_type)
        labels = {names[p.label] for p in room.primitives}
        assert EXPECTED[room_type] <= labels, (seed, labels)
        inner = [p for p in room.primitives if names[p.label] not in ("wall", "floor", "ceiling")]
        for p in inner:
            reach = np.abs(p.rotation) @ p.half  # half extent of the world AABB
            assert np.all(p.center - reach > -0.06) and np.all(p.center + reach < room.size + 0.06)
        assert len({p.instance for p in room.primitives}) > 8


def test_scan_is_deterministic_by_seed_and_a_frame_source():
    a, b = SyntheticScan(9, 3, 40, 30), SyntheticScan(9, 3, 40, 30)
    assert isinstance(a, FrameSource) and a.has_labels and len(a) == 3 and a.name == "scene0009_00"
    for fa, fb in zip(a, b, strict=True):
        for name in ("color", "depth", "label", "instance", "pose"):
            np.testing.assert_array_equal(getattr(fa, name), getattr(fb, name))
    np.testing.assert_array_equal(a[-1].depth, b[2].depth)
    c = SyntheticScan(10, 3, 40, 30)
    assert not np.array_equal(a[0].depth, c[0].depth)
    with pytest.raises(IndexError):
        a[3]
    with pytest.raises(ValueError, match="room_type"):
        SyntheticScan(1, room_type="garage")


def test_write_read_round_trip(tmp_path):
    paths = write_dataset(tmp_path, scenes=2, frames=3, width=48, height=36, seed=4)
    assert [p.name for p in paths] == ["scene4000_00", "scene4001_00"]
    for path in paths:
        scan = SyntheticScan(int(path.name[5:9]), 3, 48, 36)
        reader = ScanNetReader(path)
        assert len(reader) == 3 and reader.has_labels
        np.testing.assert_allclose(reader.intrinsics.matrix, scan.intrinsics.matrix, rtol=1e-8)
        assert open_source(path).name == path.name
        meta = json.loads((path / "synthetic.json").read_text())
        assert meta["room_type"] == scan.room_type and meta["seed"] == scan.seed
        for got, want in zip(reader, scan, strict=True):
            np.testing.assert_allclose(got.depth, want.depth, atol=0.0005 + 1e-6)  # mm PNG
            np.testing.assert_array_equal(got.label, want.label)
            np.testing.assert_array_equal(got.instance, want.instance)
            np.testing.assert_allclose(got.pose, want.pose, atol=1e-7)
            assert np.abs(got.color.astype(int) - want.color).mean() < 8  # JPEG of noise


def test_sets_with_different_seeds_never_share_scenes():
    assert set(scene_numbers(1000, 0)).isdisjoint(scene_numbers(1000, 1))
    with pytest.raises(ValueError, match="scenes"):
        scene_numbers(1001, 0)
    with pytest.raises(ValueError, match="room_types"):
        write_dataset("/nonexistent", 1, 1, room_types=["garage"])


def test_cli_writes_readable_scans(tmp_path, capsys):
    out = tmp_path / "synth"
    code = fapc_main(["data", "synth", "--scenes", "2", "--frames", "2", "--width", "32",
                      "--height", "24", "--seed", "7", "--out", str(out), "--no-progress"])
    assert code == 0
    assert sorted(p.name for p in out.iterdir()) == ["scene7000_00", "scene7001_00"]
    assert "wrote 2 scans" in capsys.readouterr().out
    assert len(ScanNetReader(out / "scene7001_00")) == 2
    bad = fapc_main(["data", "synth", "--scenes", "0", "--out", str(out), "--no-progress"])
    assert bad == 2 and "fapc data synth: error: scenes" in capsys.readouterr().err


def test_a_scene_folder_written_before_is_refused_unless_forced(tmp_path, capsys):
    """Writing scene 1000 again with fewer frames left the old frames 3-5 beside the new
    ones (and a synthetic.json describing 3): refused, the folder untouched; --force
    replaces it; scenes of other sets in the same --out are no conflict."""
    out = tmp_path / "synth"
    base = ["data", "synth", "--scenes", "1", "--width", "32", "--height", "24", "--seed", "1",
            "--out", str(out), "--no-progress"]
    assert fapc_main([*base, "--frames", "6"]) == 0
    scan = out / "scene1000_00"
    before = {p: p.read_bytes() for p in scan.rglob("*") if p.is_file()}
    capsys.readouterr()
    assert fapc_main([*base, "--frames", "3", "--room-types", "kitchen"]) == 2
    err = capsys.readouterr().err
    assert f"fapc data synth: error: {scan} already holds files" in err and "--force" in err
    assert {p: p.read_bytes() for p in scan.rglob("*") if p.is_file()} == before
    assert fapc_main([*base, "--frames", "3", "--room-types", "kitchen", "--force"]) == 0
    assert len(list((scan / "color").iterdir())) == 3 and len(ScanNetReader(scan)) == 3
    meta = json.loads((scan / "synthetic.json").read_text())
    assert (meta["frames"], meta["room_type"]) == (3, "kitchen")
    assert fapc_main([*base, "--frames", "1", "--seed", "2"]) == 0  # another set beside it
    assert sorted(p.name for p in out.iterdir()) == ["scene1000_00", "scene2000_00"]


def test_clutter_stands_on_free_surfaces_without_overlapping():
    from fapc.data.labels import nyu40_to_class
    from fapc.data.synthetic.clutter import dress
    from fapc.data.synthetic.furniture import desk

    for seed in range(6):
        rng = np.random.default_rng(seed)
        item = desk(rng)
        before = len(item.parts)
        dress(item, rng, density=1.0)
        added = item.parts[before:]
        assert added and all(nyu40_to_class(p.label) == 255 for p in added)  # never a class
        (x0, x1, _, _, z), = item.tops
        groups: dict[int, list] = {}
        for p in added:
            groups.setdefault(p.group, []).append(p)
        spans = []
        for parts in groups.values():
            lo = min(p.center[2] - p.half[2] for p in parts)
            assert lo == pytest.approx(z, abs=0.02)  # stands on the top
            spans.append((min(p.center[0] - p.half[0] for p in parts),
                          max(p.center[0] + p.half[0] for p in parts)))
            assert item.height >= max(p.center[2] + p.half[2] for p in parts) - 1e-9
        spans.sort()
        assert all(a[1] <= b[0] + 1e-9 for a, b in itertools.pairwise(spans))
        assert spans[0][0] >= x0 - 1e-9 and spans[-1][1] <= x1 + 1e-9
