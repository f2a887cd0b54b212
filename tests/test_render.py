"""The label image's cull from the map's cells (``render.near_surface`` with a tree) against
the pass over every point it replaced: the same ids, the same label images bit for bit."""

from __future__ import annotations

import numpy as np
import pytest
from _cameras import random_camera
from _segmenters import make_seg, room_frame, tiny_model

from fapc.data.frame import Intrinsics
from fapc.data.labels import IGNORE
from fapc.geometry import backproject
from fapc.gltree import GLTree, GLTreeConfig, box
from fapc.pipeline import OnlineSegmenter, render, render_labels
from fapc.pipeline.render import near_surface

ALWAYS_CELLS = {"cells": lambda tree, blocks: tree.num_cells, "scan": lambda tree, blocks: 0}




def map_around(rng, intr: Intrinsics, pose: np.ndarray, depth: np.ndarray, cfg=None):
    """A tree of points on and near the frame's surface (just inside and outside the
    occlusion tolerance) and scattered far beyond it, and labels with IGNORE among them."""
    surface = backproject(depth, intr, pose).points
    jitter = rng.normal(0, 0.06, (4, *surface.shape)).astype(np.float32)
    far = rng.uniform(-12, 12, (3000, 3)).astype(np.float32)
    tree = GLTree(cfg)
    for i, pts in enumerate([*(surface + jitter), far]):
        tree.update(pts, i)
    labels = rng.integers(0, 20, tree.num_points).astype(np.uint8)
    labels[rng.random(tree.num_points) < 0.1] = IGNORE
    return tree, labels


@pytest.mark.parametrize("seed", range(8))
@pytest.mark.parametrize("path", sorted(ALWAYS_CELLS))
def test_the_cull_from_cells_keeps_the_ids_of_the_pass(monkeypatch, seed, path):
    monkeypatch.setattr(box, "_cell_limit", ALWAYS_CELLS[path])
    rng = np.random.default_rng(seed)
    intr, pose, depth = random_camera(rng)
    cfg = GLTreeConfig(max_points=int(rng.integers(500, 20_000))) if seed % 2 else None
    tree, labels = map_around(rng, intr, pose, depth, cfg)
    surface = backproject(depth, intr, pose).points
    want = near_surface(tree.xyz, labels, surface, depth, intr, 0.1)
    got = near_surface(tree.xyz, labels, surface, depth, intr, 0.1, tree)
    np.testing.assert_array_equal(got, want)
    assert 0 < len(want) < tree.num_points and (labels[want] != IGNORE).all()
    for method in ("surface", "splat"):
        a = render_labels(tree.xyz, labels, intr, pose, depth, method=method)
        b = render_labels(tree.xyz, labels, intr, pose, depth, method=method, tree=tree)
        np.testing.assert_array_equal(a, b)


def test_a_frame_with_nothing_of_the_map_in_view():
    rng = np.random.default_rng(1)
    intr, pose, depth = random_camera(rng)
    tree, labels = map_around(rng, intr, pose, depth)
    pose[:3, 3] += 100.0  # the same camera 170 m away
    surface = backproject(depth, intr, pose).points
    assert len(near_surface(tree.xyz, labels, surface, depth, intr, 0.1, tree)) == 0
    image = render_labels(tree.xyz, labels, intr, pose, depth, tree=tree)
    assert (image == IGNORE).all()
    empty = np.zeros_like(depth)
    assert len(near_surface(tree.xyz, labels, surface[:0], empty, intr, 0.1, tree)) == 0


@pytest.mark.parametrize("seed", range(4))
def test_depth_readings_of_inf_and_nan_cull_nothing_the_render_would_use(monkeypatch, seed):
    """+inf (ROS's "too far"), -inf and NaN among the readings: they pass no occlusion
    test, so the image is that of projecting every labelled point (no cull at all), with
    and without the tree; the lifted +inf readings (inf and NaN coordinates) once made the
    box NaN: an empty image without the tree, ValueError("lo holds NaN") with it."""
    rng = np.random.default_rng(seed)
    intr, pose, depth = random_camera(rng)
    tree, labels = map_around(rng, intr, pose, depth)
    bad = rng.random(depth.shape) < 0.1
    depth[bad] = rng.choice(np.array([np.inf, -np.inf, np.nan], np.float32), bad.sum())
    depth[0, 0] = np.inf
    with np.errstate(invalid="ignore"):  # inf x 0 lifting the +inf readings
        images = {m: [render_labels(tree.xyz, labels, intr, pose, depth, method=m, tree=t)
                      for t in (None, tree)] for m in ("surface", "splat")}
        monkeypatch.setattr(render, "near_surface",
                            lambda xyz, labels, *args: np.flatnonzero(labels != IGNORE))
        for method, got in images.items():
            want = render_labels(tree.xyz, labels, intr, pose, depth, method=method)
            assert (want != IGNORE).any()
            for image in got:
                np.testing.assert_array_equal(image, want, err_msg=method)


@pytest.mark.parametrize("path", sorted(ALWAYS_CELLS))
def test_segmenter_label_images_are_those_of_the_pass(monkeypatch, path):
    """The segmenter's render (with its tree) against the render of the same arrays
    without one, before and after a snapshot round trip, under a budget that refuses."""
    monkeypatch.setattr(box, "_cell_limit", ALWAYS_CELLS[path])
    model = tiny_model()
    seg = make_seg(model, max_points=600)
    for i in range(6):
        seg.step(room_frame(i))
    assert seg.tree.refused_total > 0
    copy = OnlineSegmenter.from_state_bytes(seg.state_bytes(), model=model)
    for s in (seg, copy):
        labels = s.tree.slot("label")
        for i in (0, 3, 9):
            frame = room_frame(i)
            inner = s.world.alignment.pose(frame.pose)  # the map's frame
            for method in ("surface", "splat"):
                want = render_labels(s.tree.xyz, labels, frame.intrinsics, inner,
                                     frame.depth, s.config.splat_size_m,
                                     s.config.occlusion_tolerance_m, method=method,
                                     neighbours=s.config.render_neighbours,
                                     radius_m=s.config.render_radius_m)
                got = s.render_labels(frame.intrinsics, frame.pose, frame.depth, method)
                np.testing.assert_array_equal(got, want)
                assert (got != IGNORE).any()


def test_render_refuses_a_tree_that_is_not_the_map_of_xyz():
    tree = GLTree()
    tree.update(np.zeros((1, 3), np.float32), 0)
    frame = room_frame(0)
    with pytest.raises(ValueError, match="tree"):
        render_labels(np.zeros((2, 3), np.float32), np.zeros(2, np.uint8), frame.intrinsics,
                      frame.pose, frame.depth, tree=tree)
