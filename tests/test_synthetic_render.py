"""The synthetic ray caster against a per-ray brute-force reference, and its geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fapc.data.frame import Intrinsics
from fapc.data.labels import NYU40
from fapc.data.synthetic import Scene, SyntheticScan, make_scene, scannet_intrinsics
from fapc.data.synthetic.primitives import BOX, CYLINDER, Primitive, signed_distance, yaw_matrix
from fapc.data.synthetic.render import camera_rays
from fapc.data.synthetic.trajectory import look_at
from fapc.geometry import backproject

# --- slow, obviously-correct references: one ray, one primitive at a time, plain floats ---


def _ref_box(o: np.ndarray, d: np.ndarray, half: np.ndarray) -> float:
    t_min, t_max = -math.inf, math.inf
    for k in range(3):
        if abs(d[k]) < 1e-12:
            if abs(o[k]) > half[k]:
                return math.inf
            continue
        t1, t2 = (-half[k] - o[k]) / d[k], (half[k] - o[k]) / d[k]
        t_min, t_max = max(t_min, min(t1, t2)), min(t_max, max(t1, t2))
    return t_min if t_min <= t_max and t_min > 1e-6 else math.inf


def _ref_cylinder(o: np.ndarray, d: np.ndarray, half: np.ndarray) -> float:
    r, hh = half[0], half[2]
    best = math.inf
    a = d[0] ** 2 + d[1] ** 2
    if a > 1e-12:
        b = 2 * (o[0] * d[0] + o[1] * d[1])
        c = o[0] ** 2 + o[1] ** 2 - r * r
        disc = b * b - 4 * a * c
        if disc >= 0:
            for t in ((-b - math.sqrt(disc)) / (2 * a), (-b + math.sqrt(disc)) / (2 * a)):
                if t > 1e-6 and abs(o[2] + t * d[2]) <= hh:
                    best = min(best, t)
    if abs(d[2]) > 1e-12:
        for zc in (-hh, hh):
            t = (zc - o[2]) / d[2]
            x, y = o[0] + t * d[0], o[1] + t * d[1]
            if t > 1e-6 and x * x + y * y <= r * r:
                best = min(best, t)
    return best


def reference_cast(scene: Scene, intrinsics: Intrinsics, pose: np.ndarray):
    """Depth (H, W) and primitive (H, W) by testing every ray against every primitive."""
    a = scene.arrays
    rays = camera_rays(intrinsics)
    h, w = rays.shape[:2]
    depth, prim = np.full((h, w), np.inf), np.full((h, w), -1)
    for r in range(h):
        for c in range(w):
            d = pose[:3, :3] @ rays[r, c]
            for j in range(len(a.kind)):
                rot = a.rotation[j]
                ol, dl = rot.T @ (pose[:3, 3] - a.center[j]), rot.T @ d
                hit = _ref_cylinder if a.kind[j] == CYLINDER else _ref_box
                t = hit(ol, dl, a.half[j])
                if t < depth[r, c]:
                    depth[r, c], prim[r, c] = t, j
    return depth, prim


def _some_views(seed: int, count: int) -> tuple[Scene, np.ndarray]:
    scan = SyntheticScan(seed, num_frames=count, width=32, height=24)
    return scan.scene, scan.true_poses


CAMERAS = {
    "scannet 20x15": scannet_intrinsics(20, 15),
    "single pixel": Intrinsics(1.0, 1.0, 0.0, 0.0, 1, 1),
    "wide, off-centre 13x7": Intrinsics(6.0, 9.0, 2.3, 4.1, 13, 7),
}


@pytest.mark.parametrize("camera", list(CAMERAS))
@pytest.mark.parametrize("seed", [0, 2, 4, 11])
def test_renderer_matches_brute_force(seed, camera):
    scene, poses = _some_views(seed, 2)
    k = CAMERAS[camera]
    for pose in poses:
        out = scene.render(k, pose)
        depth, prim = reference_cast(scene, k, pose)
        hit = np.isfinite(depth)
        assert np.array_equal(out.depth > 0, hit)
        np.testing.assert_allclose(out.depth[hit], depth[hit], rtol=1e-6)  # float32 depth
        same = out.primitive == prim
        # ties between coincident faces may pick either primitive, at the same depth
        assert same.mean() > 0.97
        tie = ~same & hit
        np.testing.assert_allclose(out.depth[tie], depth[tie], atol=1e-6)
        np.testing.assert_array_equal(out.label[same & hit], scene.arrays.label[prim[same & hit]])


def _single_box_scene(center, half, yaw=0.0, kind=BOX) -> Scene:
    prim = Primitive(kind, np.asarray(center, float), yaw_matrix(yaw), np.asarray(half, float),
                     NYU40["cabinet"], 1)
    return Scene("bedroom", np.array([4.0, 4.0, 3.0]), (prim,), np.array([0, 0, 1.0]), 0.4)


def test_box_face_depth_is_exact_and_labelled():
    scene = _single_box_scene((3.0, 0.0, 1.0), (0.5, 0.8, 0.6))
    pose = look_at(np.array([0.0, 0.0, 1.0]), np.array([3.0, 0.0, 1.0]))
    k = scannet_intrinsics(64, 48)
    out = scene.render(k, pose)
    centre = out.depth[20:28, 28:36]
    np.testing.assert_allclose(centre, 2.5, atol=1e-6)  # front face at x = 2.5
    assert np.all(out.label[20:28, 28:36] == NYU40["cabinet"])
    assert np.all(out.instance[20:28, 28:36] == 1)
    assert out.depth[0, 0] == 0 and out.label[0, 0] == 0  # nothing else in the scene
    np.testing.assert_allclose(out.normal[24, 32], [-1, 0, 0], atol=1e-6)  # world, faces us


def test_rotated_cylinder_silhouette_and_depth():
    scene = _single_box_scene((2.0, 0.0, 1.0), (0.3, 0.3, 0.5), kind=CYLINDER)
    pose = look_at(np.array([0.0, 0.0, 1.0]), np.array([2.0, 0.0, 1.0]))
    k = scannet_intrinsics(64, 48)
    out = scene.render(k, pose)
    assert out.depth[24, 32] == pytest.approx(1.7, abs=1e-3)  # nearest side point at x = 1.7
    row = out.depth[24] > 0
    cols = np.flatnonzero(row)
    # silhouette half width: tangent rays, sin(a) = r / dist
    half_angle = math.asin(0.3 / 2.0)
    expect = math.tan(half_angle) * k.fx
    assert abs((cols.max() - cols.min() + 1) / 2 - expect) <= 1.5


def test_camera_rays_reproject_to_their_pixels():
    k = Intrinsics(100.0, 90.0, 30.2, 20.7, 64, 40)
    rays = camera_rays(k)
    assert rays.shape == (40, 64, 3) and np.all(rays[..., 2] == 1)
    np.testing.assert_allclose(rays[..., 0] * k.fx + k.cx, np.arange(64)[None].repeat(40, 0))
    np.testing.assert_allclose(rays[..., 1] * k.fy + k.cy, np.arange(40)[:, None].repeat(64, 1))


def test_backprojected_ideal_depth_lies_on_the_surface_it_labels():
    scene, poses = _some_views(11, 3)
    k = scannet_intrinsics(80, 60)
    for pose in poses:
        out = scene.render(k, pose)
        pts = backproject(out.depth, k, pose)
        dist = np.abs(signed_distance(scene.arrays, pts.points.astype(np.float64)))
        prim = out.primitive[pts.rows, pts.cols]
        on_own = dist[np.arange(len(prim)), prim]
        assert on_own.max() < 2e-5  # float32 depth and points
        labels = scene.labels_at(pts.points)
        assert np.mean(labels == out.label[pts.rows, pts.cols]) > 0.995


def test_floor_pixels_backproject_to_floor_height():
    scene, poses = _some_views(12, 4)
    k = scannet_intrinsics(80, 60)
    floor_seen = 0
    for pose in poses:
        out = scene.render(k, pose)
        pts = backproject(out.depth, k, pose)
        floor = out.label[pts.rows, pts.cols] == NYU40["floor"]
        floor_seen += int(floor.sum())
        if floor.any():
            assert np.abs(pts.points[floor, 2]).max() < 1e-4
    assert floor_seen > 100


def test_labels_at_picks_the_nearest_surface():
    a = Primitive(BOX, np.array([0.0, 0, 0.5]), np.eye(3), np.array([0.5, 0.5, 0.5]), 7, 1)
    b = Primitive(CYLINDER, np.array([3.0, 0, 0.5]), np.eye(3), np.array([0.4, 0.4, 0.5]), 5, 2)
    scene = Scene("office", np.array([4.0, 4, 3]), (a, b), np.array([0, 0, 1.0]), 0.4)
    pts = np.array([[0.5, 0, 0.5], [0.2, 0.1, 1.0], [2.6, 0, 0.3], [3.0, 0, 1.0], [1.2, 0, 0.5]])
    q = scene.nearest_surface(pts)
    assert q.label.tolist() == [7, 7, 5, 5, 7]
    np.testing.assert_allclose(q.distance, [0, 0, 0, 0, 0.7], atol=1e-12)
    np.testing.assert_allclose(scene.bounds, [[-0.5, -0.5, 0], [3.4, 0.5, 1.0]])
    with pytest.raises(ValueError, match="points"):
        scene.labels_at(np.zeros((3, 2)))


def test_render_of_empty_view_has_no_hits():
    scene = make_scene(np.random.default_rng(1), "kitchen")
    inside = scene.size / 2
    pose = look_at(inside, inside + np.array([0.0, 0.0, -1.0]) + [1e-3, 0, 0])
    pose[:3, 3] = [-50.0, -50.0, 1.0]  # far outside, looking at nothing
    out = scene.render(scannet_intrinsics(16, 12), pose)
    assert not out.depth.any() and not out.label.any() and np.all(out.primitive == -1)


@pytest.mark.parametrize("seed", [3, 7])
def test_nearest_surface_matches_brute_force(seed):
    scan = SyntheticScan(seed, num_frames=2, width=40, height=30)
    rng = np.random.default_rng(seed)
    on_surfaces = [backproject(f.depth, f.intrinsics, f.pose).points for f in scan]
    inside = rng.uniform(0, scan.scene.size, (500, 3))
    outside = rng.uniform(-5, 10, (100, 3))  # far from everything: the fallback path
    pts = np.concatenate([*on_surfaces, inside, outside]).astype(np.float64)
    q = scan.scene.nearest_surface(pts)
    d = np.abs(signed_distance(scan.scene.arrays, pts))  # (P, N) brute force
    np.testing.assert_allclose(q.distance, d.min(axis=1), atol=1e-12)
    clear = np.sort(d, axis=1)[:, 1] - d.min(axis=1) > 1e-9  # no tie for nearest
    np.testing.assert_array_equal(q.primitive[clear], d.argmin(axis=1)[clear])
    np.testing.assert_array_equal(q.label, scan.scene.arrays.label[q.primitive])
    assert scan.scene.nearest_surface(np.zeros((0, 3))).label.shape == (0,)
