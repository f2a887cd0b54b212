"""The world frame of a scan: up and floor, given or estimated, and labels that do not
depend on the client's world frame or camera axes."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from _segmenters import tiny_model

from fapc.data.frame import Frame, Intrinsics
from fapc.data.synthetic import SyntheticScan
from fapc.data.synthetic.trajectory import look_at
from fapc.geometry.frames import angle_deg
from fapc.pipeline import OnlineSegmenter, SegmenterConfig
from fapc.pipeline.world import WorldFrame, WorldSettings, estimate_up

GL = np.diag([1.0, -1.0, -1.0, 1.0])
TUM = Path(__file__).resolve().parents[2] / "shared/data/tum_rgbd_fr1_xyz"
K = Intrinsics(120.0, 120.0, 79.5, 59.5, 160, 120)


def rigid(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    out = np.eye(4)
    out[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                   [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                   [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]
    out[:3, 3] = rng.uniform(-10, 10, 3)
    return out


def plane_frame(height: float, half: float, index: int = 0, pitch_target=(2.0, 0.0)
                ) -> Frame:
    """A camera ``height`` m above a horizontal square (z = 0, |x|, |y| <= half) that
    it looks down at, nothing else in view (no reading off the square)."""
    eye = np.array([0.0, 0.0, height])
    pose = look_at(eye, np.array([pitch_target[0], pitch_target[1], 0.0]))
    rows, cols = np.mgrid[0:K.height, 0:K.width].astype(np.float64)
    rays = np.stack([(cols - K.cx) / K.fx, (rows - K.cy) / K.fy, np.ones_like(rows)], -1)
    world = rays @ pose[:3, :3].T  # (H, W, 3), z of the optical axis = 1
    t = np.where(world[..., 2] < -1e-6, -height / np.minimum(world[..., 2], -1e-6), 0.0)
    hit = eye + t[..., None] * world
    inside = (np.abs(hit[..., 0]) <= half) & (np.abs(hit[..., 1]) <= half) & (t > 0)
    depth = np.where(inside & (t < 8), t, 0.0).astype(np.float32)
    color = np.full((K.height, K.width, 3), 128, np.uint8)
    return Frame(color, depth, K, pose, index=index)


def scan_frames(n: int = 6) -> list[Frame]:
    return list(SyntheticScan(10_001, num_frames=n, width=160, height=120))


# ---------------------------------------------------------------- up


def test_estimate_up_finds_gravity_from_floor_and_walls_with_a_tilted_prior():
    rng = np.random.default_rng(0)
    up = np.array([0.2, -0.1, 0.97])
    up /= np.linalg.norm(up)
    wall1 = np.cross(up, [1.0, 0, 0])
    wall1 /= np.linalg.norm(wall1)
    wall2 = np.cross(up, wall1)
    normals = np.concatenate([np.tile(up, (300, 1)), np.tile(wall1, (500, 1)),
                              np.tile(-wall2, (400, 1)), rng.normal(size=(300, 3))])
    normals += rng.normal(0, 0.05, normals.shape)  # noise and clutter
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    prior = up + 0.6 * wall1  # a camera pitched 30 degrees
    prior /= np.linalg.norm(prior)
    got = estimate_up(normals.astype(np.float32), np.ones(len(normals)), prior)
    assert angle_deg(got, up) < 1.0


def test_estimate_up_with_one_wall_keeps_the_prior_made_perpendicular_to_it():
    wall = np.array([1.0, 0.0, 0.0])
    prior = np.array([0.3, 0.0, 0.954])
    prior /= np.linalg.norm(prior)
    got = estimate_up(np.tile(wall, (100, 1)), np.ones(100), prior)
    assert angle_deg(got, [0, 0, 1]) < 1e-6


def test_up_is_estimated_and_fixed_on_a_room_scan():
    seg = OnlineSegmenter(SegmenterConfig(points_per_frame=300), model=tiny_model())
    info = seg.world_info
    assert info.up is None and info.up_source == "estimated" and not info.up_fixed
    for frame in scan_frames(6):
        seg.step(frame)
    info = seg.world_info
    assert info.up_fixed and info.up_source == "estimated"
    assert angle_deg(np.array(info.up), [0, 0, 1]) < 2.0  # poses carry sensor noise
    assert info.floor_source == "estimated" and abs(info.floor_height) < 0.05


def test_a_given_up_is_used_as_given():
    seg = OnlineSegmenter(SegmenterConfig(points_per_frame=300, world_up=(0, 0, 5)),
                          model=tiny_model())
    seg.step(scan_frames(1)[0])
    info = seg.world_info
    assert info.up == (0.0, 0.0, 1.0) and info.up_source == "given" and info.up_fixed


@pytest.mark.parametrize("bad", [(0, 0, 0), (np.nan, 1, 0), (np.inf, 0, 0)])
def test_a_bad_world_up_is_refused_naming_it(bad):
    with pytest.raises(ValueError, match="world_up"):
        SegmenterConfig(world_up=bad)


def test_bad_camera_axes_and_floor_are_refused():
    with pytest.raises(ValueError, match="camera_axes"):
        SegmenterConfig(camera_axes="unity")
    with pytest.raises(ValueError, match="floor_height"):
        SegmenterConfig(floor_height=float("nan"))


# ---------------------------------------------------------------- floor


def settings(**kw) -> WorldSettings:
    base = {"camera_axes": "opencv", "world_up": (0.0, 0.0, 1.0), "floor_height": None,
            "camera_height_prior": 1.5}
    return WorldSettings(**{**base, **kw})


def observe(world: WorldFrame, frame: Frame):
    plan = world.plan(frame, 0.1, 10.0)
    world.commit(plan)
    return plan


@pytest.mark.parametrize("height", [1.2, 1.7])
def test_the_floor_is_found_below_a_hand_held_camera(height):
    world = WorldFrame(settings())
    observe(world, plane_frame(height, 3.0))
    info = world.info()
    assert info.floor_source == "estimated"
    assert abs(info.floor_height) < 0.01


def test_before_a_floor_is_seen_it_is_the_prior_below_the_first_camera():
    world = WorldFrame(settings())
    # a table top 0.7 m below the camera, 1 m x 1 m: too high and small to be a floor,
    # however many frames see it
    for i in range(10):
        plan = observe(world, plane_frame(0.7, 0.5, i, pitch_target=(0.6, 0.0)))
    assert world.state.floor_hist[:, 0].sum() > 2.0  # in m^2 seen, over the frames
    info = world.info()
    assert info.floor_source == "prior"
    assert info.floor_height == pytest.approx(0.7 - 1.5)
    assert plan.floor == pytest.approx(-1.5)  # internal: below the first camera


def test_a_desk_below_a_camera_that_moves_down_to_it_is_not_the_floor():
    """A camera looking down at a desk and lowering towards it (as the TUM desk sequence
    does): the desk is never 1 m below every camera, so the prior stays."""
    world = WorldFrame(settings())
    for i, h in enumerate((0.9, 0.8, 0.7, 0.6)):  # heights above the desk (z = 0)
        observe(world, plane_frame(h, 2.0, i, pitch_target=(0.8, 0.0)))
    assert world.info().floor_source == "prior"


def test_a_robots_low_camera_keeps_the_prior_unless_the_floor_is_given():
    world = WorldFrame(settings())
    observe(world, plane_frame(0.5, 4.0, pitch_target=(1.0, 0.0)))
    assert world.info().floor_source == "prior"
    given = WorldFrame(settings(floor_height=0.0))
    observe(given, plane_frame(0.5, 4.0, pitch_target=(1.0, 0.0)))
    assert given.info().floor_height == 0.0


@pytest.mark.skipif(not TUM.is_dir(), reason=f"TUM sample sequence absent at {TUM}")
def test_the_tum_desk_is_not_taken_for_the_floor():
    """The real TUM fr1/xyz camera looks down at a desk 0.78 m high and hardly sees the
    floor (its mocap frame's z = 0): the desk must not become the floor."""
    from fapc.data import open_source

    world = WorldFrame(settings())
    for frame in open_source(TUM):
        if frame.pose is not None:
            observe(world, frame)
    info = world.info()
    assert info.floor_source == "prior" or abs(info.floor_height) < 0.1
    assert abs(info.floor_height) < 0.3  # the prior, 1.5 m below the first camera at 1.66 m


def test_a_given_floor_is_kept():
    world = WorldFrame(settings(floor_height=-0.25))
    observe(world, plane_frame(1.4, 3.0))
    info = world.info()
    assert info.floor_source == "given" and info.floor_height == pytest.approx(-0.25)


def test_the_world_state_survives_a_round_trip_mid_estimation():
    frames = scan_frames(3)
    world = WorldFrame(settings(world_up=None))
    observe(world, frames[0])
    assert not world.state.up_fixed  # the sample of normals is still kept
    copy = WorldFrame.from_dict(world.settings, world.to_dict())
    np.testing.assert_array_equal(copy.state.floor_hist, world.state.floor_hist)
    np.testing.assert_array_equal(copy.state.normals, world.state.normals)
    a, b = world.plan(frames[1], 0.1, 10.0), copy.plan(frames[1], 0.1, 10.0)
    np.testing.assert_array_equal(a.pose, b.pose)
    assert a.floor == b.floor and world.info() == copy.info()


# ---------------------------------------------------------------- invariance


def run(frames, **config):
    seg = OnlineSegmenter(SegmenterConfig(points_per_frame=400, **config), model=tiny_model())
    outs = [seg.step(f) for f in frames]
    return seg, outs


@pytest.mark.parametrize("up_given", [True, False])
def test_labels_do_not_depend_on_the_world_frame_or_camera_axes(up_given):
    """The same scan streamed with every pose in a random rigid world frame and OpenGL
    camera axes (declared) labels the same points the same, and its map comes back in
    the client's frame."""
    frames = scan_frames(5)
    g = rigid(3)
    moved = [f.with_pose(g @ f.pose @ GL) for f in frames]
    ref, _ = run(frames, world_up=(0, 0, 1) if up_given else None)
    seg, out = run(moved, camera_axes="opengl",
                   world_up=tuple(g[:3, 2]) if up_given else None)
    a, b = ref.map_points(), seg.map_points()
    assert len(a.labels) == len(b.labels) > 1000
    assert np.mean(a.labels == b.labels) >= 0.99
    back = b.xyz.astype(np.float64) @ np.linalg.inv(g)[:3, :3].T + np.linalg.inv(g)[:3, 3]
    np.testing.assert_allclose(back, a.xyz, atol=1e-4)  # metres
    np.testing.assert_allclose(out[-1].xyz, b.xyz[out[-1].point_ids], atol=1e-6)
    np.testing.assert_allclose(np.array(seg.world_info.up), g[:3, :3] @ ref.world_info.up,
                               atol=1e-6)
    # the label images of the client's own poses agree too
    f, m = frames[-1], moved[-1]
    same = ref.render_labels(f.intrinsics, f.pose, f.depth) == \
        seg.render_labels(m.intrinsics, m.pose, m.depth)
    assert same.mean() >= 0.99


def test_an_undeclared_opengl_pose_is_a_different_scan():
    """The trap the setting closes: OpenGL poses sent as OpenCV mirror the geometry."""
    frames = scan_frames(3)
    ref, _ = run(frames, world_up=(0, 0, 1))
    wrong, _ = run([f.with_pose(f.pose @ GL) for f in frames], world_up=(0, 0, 1))
    a, b = ref.map_points().xyz, wrong.map_points().xyz
    assert len(a) != len(b) or np.abs(a - b).max() > 0.5


def test_a_snapshot_keeps_the_world_frame():
    frames = scan_frames(4)
    g = rigid(5)
    moved = [f.with_pose(g @ f.pose @ GL) for f in frames]
    seg, _ = run(moved[:2], camera_axes="opengl")
    copy = OnlineSegmenter.from_state_bytes(seg.state_bytes(), model=seg.model)
    assert copy.world_info == seg.world_info
    for f in moved[2:]:
        x, y = seg.step(f), copy.step(f)
        np.testing.assert_array_equal(x.labels, y.labels)
        np.testing.assert_array_equal(x.xyz, y.xyz)
