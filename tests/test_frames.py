"""Pose conventions: camera axes, world up, the internal frame, and the client helpers that
bring AR, Unity, ROS and Open3D poses to the form the service takes (hand-computed cases)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fapc.client import poses
from fapc.geometry.frames import alignment, opencv_pose, rotation_to_z, unit_up

GL = np.diag([1.0, -1.0, -1.0, 1.0])


def random_rotation(seed: int) -> np.ndarray:
    q = np.random.default_rng(seed).normal(size=4)
    return poses.quaternion_matrix(*q)


def rigid(rot: np.ndarray, t) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = rot, t
    return out


# ---------------------------------------------------------------- camera axes and up


def test_an_opengl_camera_looks_down_its_minus_z():
    # an OpenGL camera at the origin whose camera axes equal the world's: it looks
    # along world -z with world +y up; its OpenCV pose looks along -z with y down
    cv = opencv_pose(np.eye(4), "opengl")
    np.testing.assert_array_equal(cv[:3, 2], [0, 0, -1])  # optical axis
    np.testing.assert_array_equal(cv[:3, 1], [0, -1, 0])  # image down
    np.testing.assert_array_equal(cv[:3, 0], [1, 0, 0])  # image right
    pose = rigid(random_rotation(1), [1, 2, 3])
    np.testing.assert_array_equal(opencv_pose(pose, "opencv"), pose)
    np.testing.assert_allclose(opencv_pose(opencv_pose(pose, "opengl"), "opengl"), pose)
    with pytest.raises(ValueError, match="camera_axes"):
        opencv_pose(pose, "unity")


@pytest.mark.parametrize("bad", [(0, 0, 0), (np.nan, 0, 1), (0, np.inf, 0), (1, 2),
                                 "up"])
def test_an_up_that_is_not_a_direction_is_refused(bad):
    with pytest.raises(ValueError, match="world_up"):
        unit_up(bad)


def test_up_is_normalised():
    np.testing.assert_allclose(unit_up((0, 3, 0)), [0, 1, 0])
    np.testing.assert_allclose(unit_up((1, 1, 0)), [math.sqrt(0.5), math.sqrt(0.5), 0])


@pytest.mark.parametrize("up", [(0, 0, 1), (0, 0, -1), (0, 1, 0), (1, 0, 0), (0.3, -0.2, 0.9),
                                (1e-13, 0, -1)])
def test_rotation_to_z_is_a_rotation_taking_up_to_z(up):
    u = unit_up(up)
    r = rotation_to_z(u)
    np.testing.assert_allclose(r @ u, [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)


def test_the_internal_frame_is_the_same_in_every_world():
    """The scan's internal frame comes from the world up and the first camera only: the
    same camera path in another rigid world frame gives the same internal poses."""
    cam = [rigid(random_rotation(s), np.random.default_rng(s).uniform(-2, 2, 3))
           for s in range(5)]
    base = alignment(np.array([0.0, 0.0, 1.0]), cam[0])
    g = rigid(random_rotation(9), [10, -4, 2])
    moved = alignment(g[:3, :3] @ [0.0, 0.0, 1.0], g @ cam[0])
    for c in cam:
        np.testing.assert_allclose(moved.pose(g @ c), base.pose(c), atol=1e-9)
    # the first camera is the origin, looking along +x, and the world up is +z
    first = base.pose(cam[0])
    np.testing.assert_allclose(first[:3, 3], 0, atol=1e-12)
    assert first[1, 2] == pytest.approx(0, abs=1e-12) and first[0, 2] > 0
    np.testing.assert_allclose(base.up(), [0, 0, 1], atol=1e-12)
    pts = np.random.default_rng(0).normal(size=(7, 3))
    np.testing.assert_allclose(base.to_client(base.to_internal(pts)), pts, atol=1e-6)


def test_a_camera_looking_straight_down_takes_its_heading_from_image_up():
    down = np.eye(4)
    down[:3, :3] = [[0, -1, 0], [-1, 0, 0], [0, 0, -1]]  # x right = -y, z forward = -z
    a = alignment(np.array([0.0, 0.0, 1.0]), down)
    image_up = a.pose(down)[:3, :3] @ [0, -1, 0]
    np.testing.assert_allclose(image_up, [1, 0, 0], atol=1e-12)


# ---------------------------------------------------------------- client helpers


def test_a_column_major_matrix_is_transposed():
    row_major = np.arange(16.0).reshape(4, 4)
    np.testing.assert_array_equal(poses.from_column_major(row_major.T.reshape(-1)), row_major)
    with pytest.raises(ValueError, match="16 values"):
        poses.from_column_major(range(12))


def test_arkit_transform_of_a_phone_held_upright_facing_north():
    # ARKit world: y up, -z north at start (worldAlignment .gravity). A phone 1.4 m up,
    # 2 m north of the origin, camera facing north (its -z), in landscape: its camera axes
    # equal the world's. simd_float4x4 columns: x, y, z axes, then the position.
    columns = [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 1.4, -2, 1]
    pose = poses.from_arkit(columns)
    np.testing.assert_array_equal(pose[:3, 3], [0, 1.4, -2])
    cv = opencv_pose(pose, "opengl")
    np.testing.assert_array_equal(cv[:3, 2], [0, 0, -1])  # looking north
    np.testing.assert_array_equal(cv[:3, 1], [0, -1, 0])  # image down is world down


def test_unity_pose_becomes_right_handed_with_opengl_camera_axes():
    # a Unity camera 1.6 m up at z = 3, turned 90 degrees about y (left-handed: from +z
    # forward to +x forward); Unity's rotation (x, y, z, w) of 90 deg about y
    s = math.sqrt(0.5)
    pose = poses.from_unity([0, 1.6, 3], [0, s, 0, s])
    assert np.linalg.det(pose[:3, :3]) == pytest.approx(1.0)
    np.testing.assert_allclose(pose[:3, 3], [0, 1.6, -3])  # z mirrored
    cv = opencv_pose(pose, "opengl")
    # forward was Unity +x: x is not mirrored, so it stays +x
    np.testing.assert_allclose(cv[:3, 2], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(cv[:3, 1], [0, -1, 0], atol=1e-12)  # image down = down


def test_ros_body_and_optical_frames():
    # camera_link 1 m up at the origin facing +x (REP 103: x forward, y left, z up)
    body = poses.from_ros([0, 0, 1], [0, 0, 0, 1], frame="body")
    np.testing.assert_allclose(body[:3, 2], [1, 0, 0])  # optical z = body x (forward)
    np.testing.assert_allclose(body[:3, 0], [0, -1, 0])  # image right = body -y
    np.testing.assert_allclose(body[:3, 1], [0, 0, -1])  # image down = world down
    optical = poses.from_ros([0, 0, 1], [-0.5, 0.5, -0.5, 0.5])  # the same camera
    np.testing.assert_allclose(optical, body, atol=1e-12)
    with pytest.raises(ValueError, match="frame"):
        poses.from_ros([0, 0, 0], [0, 0, 0, 1], frame="map")
    with pytest.raises(ValueError, match="quaternion"):
        poses.from_ros([0, 0, 0], [0, 0, 0, 0])


def test_an_extrinsic_is_inverted():
    pose = rigid(random_rotation(4), [0.5, -1, 2])
    np.testing.assert_allclose(poses.from_extrinsic(np.linalg.inv(pose)), pose, atol=1e-12)
    np.testing.assert_allclose(poses.from_extrinsic(np.linalg.inv(pose)[:3]), pose,
                               atol=1e-12)
