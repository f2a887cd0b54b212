"""GLTree against brute force over all points: fusion, octant children, n-rings, kNN.

The references below are slow and obviously correct: every decision is a scan over the
whole map with numpy, in the same float64 arithmetic on the stored float32 coordinates.
"""

from __future__ import annotations

import numpy as np
import pytest
from _point_frames import hall_frames, random_frames, surface_frames

from fapc.gltree import GLTree, GLTreeConfig
from fapc.gltree.intervals import cell_order, frame_offsets
from fapc.gltree.stream import frame_points

# ---- brute-force references ----------------------------------------------------------


def reference_fuse(frames, cfg: GLTreeConfig):
    """Replay ``frames`` point by point; returns per-frame (ids, is_new) and the map arrays.

    Points of a frame are taken in the documented order (Z-order of their lattice cell
    relative to the first point's cell, then frame order); each decision is brute force.
    """
    cap = sum(len(f) for f in frames) + 1
    xyz = np.zeros((cap, 3), np.float32)
    obs = np.zeros(cap, np.int64)
    last = np.zeros(cap, np.int64)
    n = 0
    results = []
    limit = cfg.max_points if cfg.max_points is not None else cap
    step = 2 * cfg.interval_half_size
    origin = None
    for f, pts in enumerate(frames):
        pts = np.asarray(pts, np.float32)
        ids = np.full(len(pts), -1, np.int64)
        new = np.zeros(len(pts), bool)
        if origin is None and len(pts):
            origin = np.floor(pts[0].astype(np.float64) / step + 0.5).astype(np.int64)
        order = cell_order(frame_offsets(pts, step, origin)) if len(pts) else []
        for i in order:
            p = pts[i]
            d = np.abs(xyz[:n].astype(np.float64) - p.astype(np.float64))
            l1 = (d[:, 0] + d[:, 1]) + d[:, 2]
            near = np.nonzero(l1 < cfg.fuse_threshold)[0]
            if near.size:
                best = near[np.argmin(l1[near])]  # first minimum = smallest id
                ids[i] = best
                obs[best] += 1
                last[best] = f
            elif n < limit:
                xyz[n], obs[n], last[n], ids[i], new[i] = p, 1, f, n, True
                n += 1
        results.append((ids, new))
    return results, xyz[:n], obs[:n], last[:n]


def reference_children(xyz: np.ndarray, threshold: float) -> np.ndarray:
    """(N, 8) nearest point per octant within ``threshold`` (ties: smaller id), -1 = none."""
    n = len(xyz)
    out = np.full((n, 8), -1, np.int64)
    pos = xyz.astype(np.float64)
    for p in range(n):
        d = pos - pos[p]
        d2 = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2]
        octant = (d[:, 0] >= 0) + 2 * (d[:, 1] >= 0) + 4 * (d[:, 2] >= 0)
        ok = d2 < threshold * threshold
        ok[p] = False
        for o in range(8):
            cand = np.nonzero(ok & (octant == o))[0]
            if cand.size:
                out[p, o] = cand[np.argmin(d2[cand])]
    return out


def reference_ring(children: np.ndarray, p: int, k: int, rule: str) -> list[int]:
    """Plain-Python n-ring of point p under the chaining rule documented in neighbours.py."""
    out = [p]
    if rule == "breadth":
        ring = [p]
        while ring and len(out) < k:
            nxt = []
            for q in ring:
                for c in children[q]:
                    if c >= 0 and c not in out and len(out) < k:
                        out.append(int(c))
                        nxt.append(int(c))
            ring = nxt
        return out
    chains = [p] * 8
    for _ in range(k):
        if all(c < 0 for c in chains):
            break
        for o in range(8):
            if chains[o] >= 0:
                chains[o] = int(children[chains[o], o])
                if chains[o] >= 0 and chains[o] not in out and len(out) < k:
                    out.append(chains[o])
    return out


def reference_knn(xyz: np.ndarray, p: int, k: int) -> np.ndarray:
    d = xyz.astype(np.float64) - xyz[p].astype(np.float64)
    d2 = d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2]
    return np.lexsort((np.arange(len(xyz)), d2))[:k]


def padded(rows: list[list[int]], ids: np.ndarray, k: int):
    index = np.repeat(ids[:, None].astype(np.int64), k, axis=1)
    valid = np.zeros((len(ids), k), bool)
    for i, row in enumerate(rows):
        index[i, : len(row)] = row
        valid[i, : len(row)] = True
    return index, valid


# ---- scenes --------------------------------------------------------------------------


def synthetic_frames(frames: int, points: int):
    from fapc.data.synthetic import SyntheticScan

    return list(frame_points(SyntheticScan(1, frames, 80, 60), points, 0))


def build(frames, cfg: GLTreeConfig):
    tree = GLTree(cfg)
    results = [tree.update(f, i) for i, f in enumerate(frames)]
    return tree, results


SCENES = {
    "random": lambda: random_frames(0, 4, 300),
    "surfaces": lambda: surface_frames(1, 5, 300),
    "hall": lambda: hall_frames(6, 250),
    "synthetic_scan": lambda: synthetic_frames(4, 300),
    "offset_3e4": lambda: [f + np.float32(3e4) for f in random_frames(2, 3, 300, 1.0)],
}


# ---- fusion --------------------------------------------------------------------------


@pytest.mark.parametrize("scene", sorted(SCENES))
def test_fuse_decisions_match_brute_force(scene):
    frames = SCENES[scene]()
    cfg = GLTreeConfig(initial_capacity=64)  # forces growth of every array along the way
    tree, results = build(frames, cfg)
    ref, xyz, obs, last = reference_fuse(frames, cfg)
    for got, (ids, new) in zip(results, ref, strict=True):
        np.testing.assert_array_equal(got.ids, ids)
        np.testing.assert_array_equal(got.is_new, new)
        assert got.num_new == new.sum()
        assert got.num_fused == (~new).sum()
    np.testing.assert_array_equal(tree.xyz, xyz)
    np.testing.assert_array_equal(tree.observations, obs)
    np.testing.assert_array_equal(tree.last_seen, last)
    assert sum(r.num_fused for r in results) > 0  # the scene exercises fusion


def test_map_points_are_pairwise_at_least_the_fuse_threshold_apart():
    frames = surface_frames(3, 4, 400)
    tree, _ = build(frames, GLTreeConfig())
    pos = tree.xyz.astype(np.float64)
    l1 = np.abs(pos[:, None, :] - pos[None, :, :]).sum(-1)
    np.fill_diagonal(l1, np.inf)
    assert l1.min() >= tree.config.fuse_threshold


def test_fuse_threshold_is_strict_on_exact_values():
    cfg = GLTreeConfig(fuse_threshold=0.0625, interval_half_size=0.03125)
    tree = GLTree(cfg)
    res = tree.update(np.array([[0, 0, 0], [0.0625, 0, 0], [0, 0.0625 - 2**-20, 0]],
                               np.float32), 0)
    np.testing.assert_array_equal(res.ids, [0, 1, 0])
    np.testing.assert_array_equal(res.is_new, [True, True, False])


def test_points_of_one_frame_fuse_with_each_other():
    pts = np.array([[1, 1, 1], [1.01, 1, 1], [1.5, 1, 1], [1.0, 1.0, 1.02]], np.float32)
    res = GLTree().update(pts, 7)
    assert res.ids[0] == res.ids[1] == res.ids[3] != res.ids[2]
    assert res.is_new.sum() == 2 and res.num_fused == 2


# ---- octant children -----------------------------------------------------------------


@pytest.mark.parametrize("scene", sorted(SCENES))
def test_every_octant_child_matches_brute_force_after_many_inserts(scene):
    tree, _ = build(SCENES[scene](), GLTreeConfig(initial_capacity=64))
    want = reference_children(tree.xyz, tree.config.octant_threshold)
    got = tree.children(np.arange(tree.num_points))
    np.testing.assert_array_equal(got, want)
    assert (got >= 0).any(axis=1).mean() > 0.5  # most points have children: a real check


def test_children_exact_with_points_on_interval_boundaries():
    h = 2.0**-5  # exact in binary: new intervals [x - h, x + h) end exactly on later points
    rng = np.random.default_rng(4)
    grid = np.stack(np.meshgrid(*[np.arange(8) * h] * 3, indexing="ij"), -1).reshape(-1, 3)
    cfg = GLTreeConfig(interval_half_size=h, fuse_threshold=h / 2, octant_threshold=4 * h)
    frames = [grid[rng.permutation(len(grid))].astype(np.float32) for _ in range(2)]
    tree, results = build(frames, cfg)
    ref, xyz, _, _ = reference_fuse(frames, cfg)
    np.testing.assert_array_equal(tree.xyz, xyz)
    np.testing.assert_array_equal(results[0].ids, ref[0][0])
    np.testing.assert_array_equal(results[1].ids, ref[1][0])
    assert tree.num_points == len(grid) and results[1].num_new == 0
    want = reference_children(tree.xyz, cfg.octant_threshold)
    np.testing.assert_array_equal(tree.children(np.arange(tree.num_points)), want)


@pytest.mark.parametrize("scene", sorted(SCENES))
def test_a_moved_tree_keeps_ids_and_matches_brute_force(scene):
    """``transformed``: the same points moved rigidly keep their ids, counters and slots;
    octant children and kNN are those of brute force over the moved points, and an update
    after the move fuses as a tree built on the moved points would."""
    tree, _ = build(SCENES[scene](), GLTreeConfig(initial_capacity=64))
    tree.add_slot("f", (2,), np.float32, -1.0)
    tree.slot("f")[:] = np.random.default_rng(0).normal(size=(tree.num_points, 2))
    a = np.radians(33.0)
    rot = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    t = np.array([4.0, -2.0, 0.5]) - rot @ tree.xyz.mean(axis=0)  # near the origin
    moved = tree.transformed(rot, t)
    want_xyz = (tree.xyz.astype(np.float64) @ rot.T + t).astype(np.float32)
    np.testing.assert_array_equal(moved.xyz, want_xyz)
    np.testing.assert_array_equal(moved.observations, tree.observations)
    np.testing.assert_array_equal(moved.last_seen, tree.last_seen)
    np.testing.assert_array_equal(moved.slot("f"), tree.slot("f"))
    want = reference_children(moved.xyz, moved.config.octant_threshold)
    np.testing.assert_array_equal(moved.children(np.arange(moved.num_points)), want)
    ids = np.arange(0, moved.num_points, 7)
    for p in ids[:20]:
        np.testing.assert_array_equal(moved.knn(np.array([p]), 6).index[0],
                                      reference_knn(moved.xyz, int(p), 6))
    extra = moved.xyz[:50] + np.float32(0.01)  # within the fuse threshold of their points
    res = moved.update(extra, 99)
    assert res.num_new == 0 and (res.ids >= 0).all()
    assert tree.num_points == moved.num_points - res.num_new  # the original is untouched
    with pytest.raises(ValueError, match="32768 m"):  # out of reach: refused, nothing made
        tree.transformed(rot, np.array([4e4, 0.0, 0.0]))


# ---- n-rings and kNN -----------------------------------------------------------------


@pytest.mark.parametrize("rule", ["direction", "breadth"])
@pytest.mark.parametrize("k", [1, 8, 16, 33])
def test_ring_neighbours_match_reference(rule, k):
    tree, _ = build(hall_frames(5, 300), GLTreeConfig(ring_rule=rule))
    ids = np.arange(tree.num_points)
    children = reference_children(tree.xyz, tree.config.octant_threshold)
    want = padded([reference_ring(children, p, k, rule) for p in ids], ids, k)
    got = tree.ring_neighbours(ids, k)
    np.testing.assert_array_equal(got.index, want[0])
    np.testing.assert_array_equal(got.valid, want[1])
    assert got.index.dtype == np.int64 and got.index.shape == (len(ids), k)


def test_first_ring_is_the_octant_children_in_octant_order():
    tree, _ = build(surface_frames(5, 3, 300), GLTreeConfig())
    ids = np.arange(tree.num_points)
    nb = tree.ring_neighbours(ids, 9, rule="direction")
    kids = tree.children(ids)
    assert (kids[:200] >= 0).sum(axis=1).min() >= 1  # no row compares two empty lists
    for p in ids[:200]:
        first = [c for c in kids[p] if c >= 0]
        assert list(nb.index[p, 1 : 1 + len(first)]) == first


@pytest.mark.parametrize("scene", ["random", "hall", "offset_3e4", "synthetic_scan"])
@pytest.mark.parametrize("k", [1, 16, 40])
def test_knn_matches_brute_force(scene, k):
    tree, _ = build(SCENES[scene](), GLTreeConfig())
    ids = np.arange(0, tree.num_points, 3)
    rows = [list(reference_knn(tree.xyz, p, k)) for p in ids]
    want = padded(rows, ids, k)
    got = tree.knn(ids, k)
    np.testing.assert_array_equal(got.index, want[0])
    np.testing.assert_array_equal(got.valid, want[1])
    assert (got.index[:, 0] == ids).all()


def test_knn_pads_when_the_map_is_smaller_than_k():
    tree = GLTree()
    tree.update(np.array([[0, 0, 0], [0.1, 0, 0], [5, 5, 5]], np.float32), 0)
    nb = tree.knn(np.array([2]), 5)
    np.testing.assert_array_equal(nb.index, [[2, 1, 0, 2, 2]])
    np.testing.assert_array_equal(nb.valid, [[True, True, True, False, False]])


def test_budget_decisions_match_brute_force():
    frames = surface_frames(6, 4, 300)
    cfg = GLTreeConfig(max_points=250, initial_capacity=32)
    tree, results = build(frames, cfg)
    ref, xyz, obs, _ = reference_fuse(frames, cfg)
    for got, (ids, new) in zip(results, ref, strict=True):
        np.testing.assert_array_equal(got.ids, ids)
        np.testing.assert_array_equal(got.is_new, new)
    np.testing.assert_array_equal(tree.xyz, xyz)
    np.testing.assert_array_equal(tree.observations, obs)
    assert tree.refused_total == sum((r.ids < 0).sum() for r in results) > 0
    want = reference_children(tree.xyz, cfg.octant_threshold)
    np.testing.assert_array_equal(tree.children(np.arange(tree.num_points)), want)


def test_every_numba_kernel_releases_the_gil():
    """The server steps sessions in worker threads: a kernel that held the GIL would make
    the other workers wait (benchmarks/bench_threads.py: 1.4x on 2 threads, against 1.9x)."""
    import importlib

    from numba.core.registry import CPUDispatcher

    modules = ("fapc.gltree.box", "fapc.gltree.hashgrid", "fapc.gltree.intervals",
               "fapc.gltree.kernels", "fapc.gltree.neighbours", "fapc.pipeline.vote",
               "fapc.pipeline.gather", "fapc.model.pixels")
    kernels = {f"{m}.{name}": obj for m in modules
               for name, obj in vars(importlib.import_module(m)).items()
               if isinstance(obj, CPUDispatcher)}
    assert len(kernels) >= 33
    assert [k for k, d in kernels.items() if not d.targetoptions.get("nogil")] == []
