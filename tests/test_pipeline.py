"""OnlineSegmenter: outputs, fusions against brute-force references, bad frames, snapshots."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from _cameras import random_camera
from _segmenters import H, W, make_seg, room_frame, tiny_model

from fapc.data.frame import Intrinsics
from fapc.data.labels import IGNORE
from fapc.geometry import backproject, project
from fapc.gltree import GLTree
from fapc.model import (
    sample_pixel_features_by_depth,
    uncertainty,
)
from fapc.pipeline import (
    TIMING_KEYS,
    FrameError,
    OnlineSegmenter,
    SegmenterConfig,
    render_labels,
    zbuffer,
)
from fapc.pipeline import memory as mem
from fapc.pipeline.render import near_surface


def run(seg: OnlineSegmenter, frames: range) -> list:
    return [seg.step(room_frame(i)) for i in frames]


def test_step_outputs_follow_the_contract():
    seg = make_seg(splat_size_m=0.1)  # 500 of 3072 pixels sampled: points ~3 px apart
    out = seg.step(room_frame(0), label_image=True)
    n = out.point_ids.size
    assert 0 < n <= 500 and out.map_points == seg.num_points == n
    assert out.point_ids.dtype == np.int64 and np.all(np.diff(out.point_ids) > 0)
    assert out.xyz.shape == (n, 3) and out.xyz.dtype == np.float32
    assert out.labels.dtype == np.uint8 and out.labels.max() < 20
    assert out.confidence.dtype == np.float32
    assert np.all((out.confidence > 0) & (out.confidence <= 1))
    assert set(out.timings_ms) == {*TIMING_KEYS, "label_image"}
    assert out.timings_ms["label_image"] <= out.timings_ms["total"]
    assert out.label_image.shape == (H, W) and out.label_image.dtype == np.uint8
    assert (out.label_image != IGNORE).mean() > 0.9  # the map covers the frame it came from
    assert out.frame_index == 0 and seg.frames_seen == 1
    assert np.allclose(out.xyz, seg.map_points().xyz[out.point_ids])
    points = seg.map_points()
    assert points.xyz.shape == (n, 3) and points.observations.min() >= 1
    assert np.array_equal(points.labels[out.point_ids], out.labels)
    assert set(seg.step(room_frame(1)).timings_ms) == set(TIMING_KEYS)  # no image, no timing


def test_same_seed_same_outputs_and_seed_changes_sampling():
    a, b, c = make_seg(), make_seg(), make_seg(seed=1)
    for i in range(3):
        oa, ob = a.step(room_frame(i)), b.step(room_frame(i))
        c.step(room_frame(i))
        assert np.array_equal(oa.point_ids, ob.point_ids)
        assert np.array_equal(oa.confidence, ob.confidence)
    assert a.state_bytes() == b.state_bytes()
    assert not np.array_equal(a.tree.xyz, c.tree.xyz)


def test_2d3d_fusion_is_the_max_over_every_observation():
    model = tiny_model()
    seg = make_seg(model)
    shadow = GLTree(seg.tree.config)  # same updates -> same ids for every sampled pixel
    best: dict[int, np.ndarray] = {}
    for i in range(6):
        frame = room_frame(i)
        plan = seg.world.plan(frame, seg.config.min_depth, seg.config.max_depth)
        _, pix = seg._sample(frame, plan)  # the pixels step() is about to sample
        with torch.inference_mode():
            fmap = model.encode_frame(frame.color, frame.depth, frame.intrinsics, plan.pose,
                                      plan.floor)
            # the default sampling (SegmenterConfig.pixel_sampling)
            feats = sample_pixel_features_by_depth(fmap, pix.rows, pix.cols,
                                                   frame.depth).numpy()
        ids = shadow.update(pix.points, i).ids
        for pid, f in zip(ids, feats, strict=True):  # brute force, one observation at a time
            best[pid] = np.maximum(best.get(pid, np.full_like(f, -np.inf)), f)
        seg.step(frame)
    stored = seg.tree.slot(mem.F2D)
    assert len(best) == seg.num_points
    for pid, f in best.items():
        np.testing.assert_array_equal(stored[pid], f.astype(np.float16))


def test_without_2d3d_fusion_the_latest_observation_is_stored():
    on, off = make_seg(), make_seg(fusion_2d3d=False)
    run(on, range(4))
    run(off, range(4))
    seen_last = off.tree.last_seen == 3
    assert seen_last.any()
    # points observed several times: fused >= latest everywhere, and strictly somewhere
    both = seen_last & (off.tree.observations > 1)
    f_on, f_off = on.tree.slot(mem.F2D)[both], off.tree.slot(mem.F2D)[both]
    assert np.all(f_on >= f_off) and np.any(f_on > f_off)


def test_f2f_fused_rule_keeps_the_feature_of_the_lowest_output_uncertainty():
    seg = make_seg(tiny_model(f2f_uncertainty="fused"))
    lowest: dict[int, float] = {}
    for out in run(seg, range(6)):
        for pid, u in zip(out.point_ids, out.uncertainty, strict=True):
            lowest[pid] = min(lowest.get(pid, np.inf), float(u))
    stored = seg.tree.slot(mem.BEST_UNC)
    for pid, u in lowest.items():
        assert stored[pid] == np.float32(u)


def stored_vs_own_uncertainty(rule: str) -> tuple[np.ndarray, np.ndarray]:
    """After 6 frames: each point's stored best uncertainty, and the uncertainty of the
    classifier on its stored best feature alone."""
    model = tiny_model(f2f_uncertainty=rule)
    seg = make_seg(model)
    previous = np.zeros(0, np.float32)
    for i in range(6):
        seg.step(room_frame(i))
        stored = seg.tree.slot(mem.BEST_UNC)
        assert np.all(stored[:previous.size] <= previous)  # only ever replaced by lower
        previous = stored.copy()
    best = torch.from_numpy(seg.tree.slot(mem.BEST).astype(np.float32))
    with torch.no_grad():
        own = uncertainty(model.classify(best), model.config.uncertainty).numpy()
    assert np.isfinite(previous).all()
    return previous, own


def test_f2f_conv_rule_keeps_the_conv_feature_whose_own_prediction_was_most_certain():
    # the paper's U(p, i), "given by the convoluted feature" of frame i: the stored
    # uncertainty is that of the stored feature classified alone (float16 storage aside)
    stored, own = stored_vs_own_uncertainty("conv")
    np.testing.assert_allclose(stored, own, atol=2e-3)
    # the fused rule scores the output after the max with the stored feature instead,
    # which differs for points whose feature was replaced after a first observation
    stored, own = stored_vs_own_uncertainty("fused")
    assert np.abs(stored - own).max() > 1e-2


def test_record_predictions_replaces_only_strictly_lower_uncertainty():
    seg = make_seg()
    seg.step(room_frame(0))
    tree, ids = seg.tree, np.arange(4)
    before = tree.slot(mem.BEST)[ids].copy()
    old = tree.slot(mem.BEST_UNC)[ids].copy()
    conv = torch.full((4, seg.model.feature_dim), 7.0)
    unc = old + np.array([-0.01, 0.0, 0.01, -0.5], np.float32)  # lower, tie, higher, lower
    mem.record_predictions(tree, ids, conv, unc, np.zeros(4, np.uint8), np.ones(4), True)
    after = tree.slot(mem.BEST)[ids]
    assert np.all(after[[0, 3]] == 7.0)
    np.testing.assert_array_equal(after[[1, 2]], before[[1, 2]])
    np.testing.assert_array_equal(tree.slot(mem.BEST_UNC)[ids], np.minimum(old, unc))


BAD_FRAMES = {
    "no pose": lambda f: dataclasses.replace(f, pose=None),
    "nan pose": lambda f: dataclasses.replace(f, pose=np.full((4, 4), np.nan)),
    "no depth": lambda f: dataclasses.replace(f, depth=np.zeros_like(f.depth)),
    "depth out of range": lambda f: dataclasses.replace(f, depth=f.depth + 20.0),
    "resolution": lambda f: room_frame(f.index, width=W // 2, height=H // 2),
    "camera": lambda f: dataclasses.replace(
        f, intrinsics=dataclasses.replace(f.intrinsics, fx=f.intrinsics.fx * 2)),
    "depth dtype": lambda f: dataclasses.replace(f, depth=f.depth.astype(np.float64)),
    "nan depth": lambda f: dataclasses.replace(f, depth=np.full_like(f.depth, np.nan)),
    "color shape": lambda f: dataclasses.replace(f, color=f.color[:, :-1]),
    "index beyond int32": lambda f: dataclasses.replace(f, index=2**40),
    "pose 1e6 m away": lambda f: dataclasses.replace(f, pose=_moved(f.pose, 1e6)),
    "pose 1e30 m away": lambda f: dataclasses.replace(f, pose=_moved(f.pose, 1e30)),
}


def _moved(pose: np.ndarray, x: float) -> np.ndarray:
    """The same rigid pose, translated ``x`` metres along x: finite, valid, absurd."""
    out = pose.copy()
    out[0, 3] += x
    return out


@pytest.fixture(scope="module")
def three_frames_state() -> bytes:
    seg = make_seg()
    run(seg, range(3))
    return seg.state_bytes()


@pytest.mark.parametrize("name", sorted(BAD_FRAMES))
def test_bad_frames_raise_and_leave_the_map_unchanged(name, three_frames_state):
    seg = make_seg()
    run(seg, range(2))
    state = seg.state_bytes()
    with pytest.raises(FrameError, match=r"frame (2|index \d+)"):
        seg.step(BAD_FRAMES[name](room_frame(2)))
    assert seg.state_bytes() == state and seg.frames_seen == 2
    seg.step(room_frame(2))  # still usable, and as if the bad frame never came
    assert seg.state_bytes() == three_frames_state


def test_snapshot_round_trip_gives_identical_next_steps():
    model = tiny_model()
    seg = make_seg(model)
    run(seg, range(3))
    copy = OnlineSegmenter.from_state_bytes(seg.state_bytes(), model=model)
    assert copy.num_points == seg.num_points and copy.frames_seen == 3
    for i in range(3, 5):
        a, b = seg.step(room_frame(i)), copy.step(room_frame(i))
        np.testing.assert_array_equal(a.point_ids, b.point_ids)
        np.testing.assert_array_equal(a.confidence, b.confidence)
        np.testing.assert_array_equal(a.labels, b.labels)
    assert seg.state_bytes() == copy.state_bytes()


def test_snapshot_rejects_other_models_and_garbage():
    seg = make_seg()
    run(seg, range(1))
    other = tiny_model(neighbours=4)
    with pytest.raises(ValueError, match="model"):
        OnlineSegmenter.from_state_bytes(seg.state_bytes(), model=other)
    with pytest.raises(ValueError, match="magic"):
        OnlineSegmenter.from_state_bytes(b"nonsense", model=seg.model)


@pytest.mark.parametrize("switch", [{"neighbourhood": "euclidean"}, {"fusion_f2f": False},
                                    {"fusion_2d3d": False, "fusion_f2f": False}])
def test_ablation_switches_change_the_outputs(switch):
    base, ablated = make_seg(), make_seg(**switch)
    a, b = run(base, range(3))[-1], run(ablated, range(3))[-1]
    np.testing.assert_array_equal(a.point_ids, b.point_ids)  # same map
    assert not np.array_equal(a.confidence, b.confidence)


def test_max_points_budget_is_respected():
    seg = make_seg(max_points=300)
    outs = run(seg, range(3))
    assert seg.num_points == 300 and outs[-1].point_ids.max() < 300


@pytest.mark.parametrize("neighbourhood", ["octree", "euclidean"])
def test_a_frame_whose_points_the_full_budget_refuses_answers_none(neighbourhood):
    model = tiny_model()
    seg = make_seg(model, max_points=50, neighbourhood=neighbourhood)
    seg.step(room_frame(0))  # fills the budget
    far = seg.step(room_frame(200), label_image=True)  # new space only: every point refused
    assert far.point_ids.size == far.labels.size == far.xyz.shape[0] == 0
    assert far.label_image is not None and seg.num_points == 50
    assert (seg.frames_seen, seg.tree.frames) == (2, 2)  # seen, like any fused frame
    copy = OnlineSegmenter.from_state_bytes(seg.state_bytes(), model=model)
    for seg_ in (seg, copy):  # still usable, and the snapshot continues identically
        assert seg_.step(room_frame(1)).point_ids.size > 0
    assert seg.state_bytes() == copy.state_bytes()


def test_bytes_per_point_counts_feature_memory():
    seg = make_seg(points_per_frame=2000)
    run(seg, range(4))
    slot_bytes = sum(seg.tree.slot(s)[0].nbytes for s in mem.SLOTS)
    assert seg.bytes_per_point() > slot_bytes + 12  # features + at least xyz


def test_cuda_device_is_refused_without_cuda():
    if torch.cuda.is_available():
        pytest.skip("CUDA present")
    with pytest.raises(ValueError, match="cuda"):
        OnlineSegmenter(SegmenterConfig(device="cuda"), model=tiny_model())


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_gives_the_cpu_map_and_labels():
    """The same frames on CUDA and CPU: identical geometry (the tree lives on the host),
    labels equal but for float rounding, every stage timed."""
    from fapc.data.synthetic import SyntheticScan
    from fapc.model import load_default_model

    frames = list(SyntheticScan(10_000, num_frames=4, width=160, height=120))
    outs = {}
    for device in ("cpu", "cuda"):
        seg = OnlineSegmenter(SegmenterConfig(points_per_frame=1024, device=device),
                              model=load_default_model(device))
        outs[device] = [seg.step(f) for f in frames]
        assert seg.model.device.type == device
    for cpu, gpu in zip(outs["cpu"], outs["cuda"], strict=True):
        np.testing.assert_array_equal(cpu.point_ids, gpu.point_ids)
        np.testing.assert_array_equal(cpu.xyz, gpu.xyz)
        assert (cpu.labels == gpu.labels).mean() > 0.99
        np.testing.assert_allclose(cpu.confidence, gpu.confidence, atol=2e-2)
        assert set(gpu.timings_ms) == set(TIMING_KEYS)


def test_shipped_weights_label_a_held_out_synthetic_scan():
    from fapc.data.labels import nyu40_to_class
    from fapc.data.synthetic import SyntheticScan
    from fapc.model import DEFAULT_WEIGHTS, load_default_model

    if not DEFAULT_WEIGHTS.exists():
        pytest.skip("no shipped weights in this checkout")
    scan = SyntheticScan(2003, num_frames=40, width=160, height=120)  # not a training scene
    seg = OnlineSegmenter(SegmenterConfig(points_per_frame=2048, device="cpu"),
                          model=load_default_model("cpu"))
    for i in (0, 1, 2):
        out = seg.step(scan[i], label_image=True)
    gt = nyu40_to_class(scan[2].label)
    scored = (gt != IGNORE) & (out.label_image != IGNORE)
    assert scored.mean() > 0.5
    assert (out.label_image[scored] == gt[scored]).mean() > 0.5  # chance is ~0.05


def zbuffer_reference(rows, cols, z, values, h, w):
    image = np.full((h, w), IGNORE, np.uint8)
    zmap = np.full((h, w), np.inf, np.float32)
    for r, c, d, v in zip(rows, cols, z, values, strict=True):
        if d < zmap[r, c]:
            zmap[r, c], image[r, c] = d, v
    return image, zmap


@pytest.mark.parametrize("n", [0, 1, 7, 500])
def test_zbuffer_matches_brute_force(n):
    rng = np.random.default_rng(n)
    rows, cols = rng.integers(0, 6, n), rng.integers(0, 5, n)
    z = rng.choice(np.linspace(0.5, 3.0, 2 * n + 1), n, replace=False).astype(np.float32)
    values = rng.integers(0, 20, n).astype(np.uint8)
    got, want = zbuffer(rows, cols, z, values, 6, 5), zbuffer_reference(rows, cols, z, values, 6, 5)
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])


def test_render_labels_keeps_the_nearest_surface():
    intr = Intrinsics(50.0, 50.0, 15.5, 15.5, 32, 32)
    xs = np.linspace(-0.6, 0.6, 80)
    grid = np.stack(np.meshgrid(xs, xs), -1).reshape(-1, 2)
    far = np.c_[grid * 2, np.full(len(grid), 2.0)]
    band = grid[np.abs(grid[:, 0]) < 0.2] * 0.5
    near = np.c_[band, np.full(len(band), 0.5)]
    xyz = np.concatenate([far, near]).astype(np.float32)
    labels = np.r_[np.full(len(far), 1), np.full(len(near), 5)].astype(np.uint8)
    image = render_labels(xyz, labels, intr, np.eye(4))
    assert image[16, 16] == 5 and image[16, 1] == 1 and image[1, 16] == 5
    assert (image != IGNORE).all()


@pytest.mark.parametrize("seed", range(6))
def test_the_surface_box_keeps_every_point_the_occlusion_test_keeps(seed):
    """The render projects only the points inside the box of the frame's readings; every
    point that passes the occlusion test must be in it, at the worst: the image corners,
    half a pixel off the ray and just inside the depth tolerance, any rotation."""
    rng = np.random.default_rng(seed)
    intr, pose, depth = random_camera(rng)  # wide to narrow, any rotation
    h, w = depth.shape
    tol = 0.1
    n = 20_000
    r, c = rng.integers(0, h, n), rng.integers(0, w, n)
    u = c + rng.uniform(-0.4999, 0.4999, n)  # still rounds to pixel (r, c)
    v = r + rng.uniform(-0.4999, 0.4999, n)
    z = depth[r, c] + rng.choice([-1, 1], n) * tol * rng.uniform(0.9, 0.9999, n)
    cam = np.c_[(u - intr.cx) / intr.fx * z, (v - intr.cy) / intr.fy * z, z]
    xyz = (cam @ pose[:3, :3].T + pose[:3, 3]).astype(np.float32)
    xyz = np.concatenate([xyz, rng.uniform(-50, 50, (n, 3)).astype(np.float32)])  # others
    proj = project(xyz, intr, pose)
    on = proj.visible.copy()
    d = np.zeros(len(xyz), np.float32)
    d[on] = depth[proj.rows[on], proj.cols[on]]
    on &= (d > 0) & (np.abs(proj.depth - d) < tol)
    assert on.sum() > n // 3
    surface = backproject(depth, intr, pose).points
    labels = np.zeros(len(xyz), np.uint8)
    labels[rng.random(len(xyz)) < 0.1] = IGNORE
    near = np.zeros(len(xyz), bool)
    near[near_surface(xyz, labels, surface, depth, intr, tol)] = True
    assert near[on & (labels != IGNORE)].all() and not near[labels == IGNORE].any()
    assert near[n:].mean() < 0.5  # and it does leave points out


def edge_scene(fx: float = 200.0):
    """A board at 1 m (label 5) over the left 16 columns of a wall at 2 m (label 1).

    Map points are the depth image back-projected on every 2nd row, at columns 0, 4, 8,
    12 and 15 on the board and 21, 25, ... on the wall: the wall pixels at columns 16 and
    17 are nearer in the image to a board point than to a wall one.
    """
    intr = Intrinsics(fx, fx, 31.5, 23.5, 64, 48)
    depth = np.full((48, 64), 2.0, np.float32)
    depth[:, :16] = 1.0
    cols = np.r_[0, 4, 8, 12, 15, np.arange(21, 64, 4)]
    rr, cc = np.meshgrid(np.arange(0, 48, 2), cols, indexing="ij")
    z = depth[rr, cc].ravel()
    xyz = np.c_[(cc.ravel() - intr.cx) / fx * z, (rr.ravel() - intr.cy) / fx * z, z]
    labels = np.where(cc.ravel() < 16, 5, 1).astype(np.uint8)
    return xyz.astype(np.float32), labels, intr, depth


def test_surface_render_labels_a_pixel_by_its_neighbours_in_3d():
    xyz, labels, intr, depth = edge_scene()
    surface = render_labels(xyz, labels, intr, np.eye(4), depth)
    splat = render_labels(xyz, labels, intr, np.eye(4), depth, method="splat")
    # beside the board's silhouette the wall pixels are 1 m from every board point
    assert np.all(surface[:, 16:18] == 1)
    assert np.all(splat[:, 16:18] == 5)  # the image-space fill bleeds the board onto the wall
    assert np.all(surface[:, :16] == 5) and np.all(surface[:, 16:] == 1)


def test_surface_render_with_one_neighbour_is_the_nearest_point_within_the_radius():
    xyz, labels, intr, depth = edge_scene()
    depth[10:20, 30:40] = 0.0  # no reading: never labelled
    image = render_labels(xyz, labels, intr, np.eye(4), depth, neighbours=1, radius_m=0.03)
    rows, cols = np.mgrid[0:48, 0:64]
    lifted = np.stack([(cols - intr.cx) / intr.fx * depth, (rows - intr.cy) / intr.fy * depth,
                       depth], -1).reshape(-1, 3)
    dist = np.linalg.norm(lifted[:, None] - xyz[None].astype(np.float64), axis=2)  # brute force
    want = np.where(dist.min(axis=1) < 0.03, labels[dist.argmin(axis=1)], IGNORE)
    want[depth.ravel() == 0] = IGNORE
    assert 0 < (want == IGNORE).sum() < want.size  # the radius leaves gaps on the wall
    np.testing.assert_array_equal(image.ravel(), want)


def test_surface_render_votes_by_inverse_distance():
    intr = Intrinsics(100.0, 100.0, 10.0, 10.0, 21, 21)
    depth = np.full((21, 21), 1.0, np.float32)
    centre = np.array([0.0, 0.0, 1.0])  # pixel (10, 10) lifted to 3D
    ring = centre + 0.05 * np.c_[np.cos(np.arange(7)), np.sin(np.arange(7)), np.zeros(7)]
    labels = np.r_[3, np.full(7, 7)].astype(np.uint8)

    def centre_label(offset_m: float) -> int:
        xyz = np.concatenate([centre[None] + [offset_m, 0, 0], ring]).astype(np.float32)
        return int(render_labels(xyz, labels, intr, np.eye(4), depth, neighbours=8)[10, 10])

    assert centre_label(0.0) == 3  # one point on the pixel outweighs seven 5 cm away
    assert centre_label(0.04) == 7  # 4 cm away it does not
    with pytest.raises(ValueError, match="method"):
        render_labels(ring.astype(np.float32), labels[1:], intr, np.eye(4), depth,
                      method="raytrace")


def test_segmenter_renders_by_its_config():
    seg_surface, seg_splat = make_seg(), make_seg(render="splat")
    for seg in (seg_surface, seg_splat):
        seg.step(room_frame(0))
    frame = room_frame(0)
    a = seg_surface.render_labels(frame.intrinsics, frame.pose, frame.depth)
    b = seg_splat.render_labels(frame.intrinsics, frame.pose, frame.depth)
    assert np.array_equal(seg_surface.tree.xyz, seg_splat.tree.xyz)
    assert not np.array_equal(a, b)
    for bad in ({"render": "raytrace"}, {"render_neighbours": 0}, {"render_radius_m": 0.0}):
        (field,) = bad
        with pytest.raises(ValueError, match=rf"^{field} must be"):
            SegmenterConfig(**bad)


def test_segmenter_samples_pixel_features_by_its_config():
    """pixel_sampling="depth" (the default) changes the features of points beside depth
    edges against "bilinear", not the map's geometry; an unknown value is refused."""
    frame = room_frame(0)
    depth = frame.depth.copy()
    depth[8:20, 10:26] = 1.0  # a box 1 m in front of the wall
    frame = dataclasses.replace(frame, depth=depth)
    plain, guided = make_seg(pixel_sampling="bilinear"), make_seg()
    assert guided.config.pixel_sampling == "depth"
    a, b = plain.step(frame), guided.step(frame)
    assert np.array_equal(plain.tree.xyz, guided.tree.xyz)
    assert np.array_equal(a.point_ids, b.point_ids)
    fa = plain.tree.slot(mem.F2D)[a.point_ids].astype(np.float32)
    fb = guided.tree.slot(mem.F2D)[b.point_ids].astype(np.float32)
    same = np.all(np.isclose(fa, fb, atol=1e-3), axis=1)
    assert 0.5 < same.mean() < 1.0  # most points lie away from a depth edge
    with pytest.raises(ValueError, match="pixel_sampling"):
        SegmenterConfig(pixel_sampling="nearest")


def kdtree_vote(points, labels, queries, k, radius, softening):
    """The surface vote by scipy's k-d tree: the reference of fapc.pipeline.vote."""
    from scipy.spatial import cKDTree

    dist, index = cKDTree(points).query(queries, k=k, distance_upper_bound=radius)
    dist, index = dist.reshape(len(queries), k), index.reshape(len(queries), k)
    found = np.isfinite(dist)
    votes = np.zeros((len(queries), 20))
    for j in range(k):
        rows = np.flatnonzero(found[:, j])
        np.add.at(votes, (rows, labels[index[rows, j]]), 1.0 / (dist[rows, j] + softening))
    return np.where(found[:, 0], votes.argmax(axis=1), IGNORE).astype(np.uint8)


@pytest.mark.parametrize("k,radius", [(8, 0.08), (1, 0.05), (3, 0.3)])
def test_vote_labels_match_a_kdtree_on_objects(k, radius):
    """Labels in blocks, as a map's objects are: most queries have one class in reach
    (the kernel's shortcut), those along a block's edge several; both match the k-d tree."""
    from fapc.pipeline import vote

    rng = np.random.default_rng(k)
    points = rng.uniform(0, 1, (6000, 3)).astype(np.float32)
    points[:, 2] *= 0.05
    labels = (np.floor(points[:, 0] * 3) * 3 + np.floor(points[:, 1] * 3)).astype(np.uint8)
    queries = rng.uniform(-0.4, 1.4, (5000, 3)).astype(np.float32)
    queries[:, 2] *= 0.1
    got = vote.vote_labels(points, labels, queries, k, radius, 0.005, 20)
    want = kdtree_vote(points, labels, queries, k, radius, 0.005)
    assert 0 < (want == IGNORE).sum() < len(want)
    assert len(np.unique(want[want != IGNORE])) == 9
    np.testing.assert_array_equal(got, want)
    one = np.full_like(labels, 7)  # one class everywhere: every query takes the shortcut
    want_one = kdtree_vote(points, one, queries, k, radius, 0.005)
    np.testing.assert_array_equal(vote.vote_labels(points, one, queries, k, radius, 0.005, 20),
                                  want_one)
    assert set(np.unique(want_one)) == {7, IGNORE}


@pytest.mark.parametrize("k,radius,max_cells", [(8, 0.08, None), (1, 0.05, None), (4, 0.3, None),
                                                 (8, 0.08, 64)])
def test_vote_labels_match_a_kdtree(monkeypatch, k, radius, max_cells):
    from fapc.pipeline import vote

    if max_cells is not None:  # a coarse grid: cells grow past the radius
        monkeypatch.setattr(vote, "MAX_CELLS", max_cells)
    rng = np.random.default_rng(k)
    points = rng.uniform(0, 1, (3000, 3)).astype(np.float32)
    points[:, 2] *= 0.05  # a slab, as surface points are
    labels = (rng.integers(0, 3, 3000) + 4 * (points[:, 0] > 0.5)).astype(np.uint8)
    queries = rng.uniform(-0.5, 1.5, (4000, 3)).astype(np.float32)
    queries[:, 2] *= 0.1
    got = vote.vote_labels(points, labels, queries, k, radius, 0.005, 20)
    want = kdtree_vote(points, labels, queries, k, radius, 0.005)
    assert 0 < (want == IGNORE).sum() < len(want)  # some queries have no point in reach
    np.testing.assert_array_equal(got, want)
    empty = vote.vote_labels(points[:0], labels[:0], queries, k, radius, 0.005, 20)
    assert np.all(empty == IGNORE)
    for bad_k, bad_radius in ((0, radius), (k, 0.0), (k, float("nan"))):
        with pytest.raises(ValueError, match="k >= 1 and radius > 0"):
            vote.vote_labels(points, labels, queries, bad_k, bad_radius, 0.005, 20)
