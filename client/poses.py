"""Camera poses from the conventions of common sources, as ``Frame.pose`` takes them.

Each helper returns a (4, 4) float64 camera-to-world matrix, row-major, metres; it says
which ``camera_axes`` and ``world_up`` the session needs (``session_config``). The
conventions and their formulas are in docs/frames.md.

======================  =================  ============  ===========================
source                  helper             camera_axes   world_up
======================  =================  ============  ===========================
ARKit / RealityKit      ``from_arkit``     "opengl"      (0, 1, 0)
ARCore, WebXR           ``from_column_major``  "opengl"  (0, 1, 0)
Unity AR Foundation     ``from_unity``     "opengl"      (0, 1, 0)
ROS geometry_msgs/Pose  ``from_ros``       "opencv"      (0, 0, 1)
Open3D extrinsic        ``from_extrinsic`` "opencv"      the scene's (often estimated)
======================  =================  ============  ===========================
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

# Unity is left-handed (x right, y up, z forward): mirroring z makes its world and its
# camera right-handed, the camera then OpenGL's (x right, y up, looking down -z)
_MIRROR_Z = np.diag([1.0, 1.0, -1.0, 1.0])
# a ROS camera body frame (REP 103: x forward, y left, z up) -> its optical frame
# (REP 103 `*_optical_frame`: x right, y down, z forward); columns: optical axes in body
_BODY_TO_OPTICAL = np.array([[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0],
                             [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])


def from_column_major(values: Sequence[float]) -> np.ndarray:
    """A 4x4 matrix stored column by column (ARKit's ``simd_float4x4.columns``, ARCore's
    ``Pose.toMatrix``, WebXR's ``XRRigidTransform.matrix``, OpenGL, three.js): (16,)
    floats -> (4, 4) float64 row-major."""
    m = np.asarray(values, dtype=np.float64).reshape(-1)
    if m.shape != (16,):
        raise ValueError(f"a 4x4 matrix has 16 values, got {m.size}")
    return m.reshape(4, 4).T.copy()


def from_arkit(transform: Sequence[float]) -> np.ndarray:
    """``ARFrame.camera.transform`` (``simd_float4x4``, 16 floats column by column) ->
    camera-to-world. ARKit's camera looks down its -z with y up (camera_axes "opengl"),
    in the sensor's landscape orientation whatever the device's; its world is y up
    (gravity), origin where the session started: ``world_up=(0, 1, 0)``."""
    return from_column_major(transform)


def quaternion_matrix(x: float, y: float, z: float, w: float) -> np.ndarray:
    """(3, 3) float64 rotation of the unit quaternion (x, y, z, w) (normalised here)."""
    q = np.array([x, y, z, w], dtype=np.float64)
    norm = np.linalg.norm(q)
    if not np.isfinite(norm) or norm < 1e-9:
        raise ValueError(f"quaternion must be finite and non-zero, got {q.tolist()}")
    x, y, z, w = q / norm
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def from_position_quaternion(position: Sequence[float], quaternion: Sequence[float]
                             ) -> np.ndarray:
    """Camera-to-world from a position (3,) and a rotation quaternion (x, y, z, w)."""
    out = np.eye(4)
    out[:3, :3] = quaternion_matrix(*quaternion)
    out[:3, 3] = np.asarray(position, dtype=np.float64).reshape(3)
    return out


def from_unity(position: Sequence[float], rotation: Sequence[float]) -> np.ndarray:
    """A Unity camera's ``transform.position`` (3,) and ``transform.rotation`` (x, y, z, w)
    (left-handed: x right, y up, z forward) -> a right-handed camera-to-world with z
    mirrored, world and camera: ``M @ T @ M``, M = diag(1, 1, -1, 1). Its camera axes are
    then OpenGL's, and AR Foundation's world is y up: camera_axes "opengl",
    ``world_up=(0, 1, 0)``."""
    return _MIRROR_Z @ from_position_quaternion(position, rotation) @ _MIRROR_Z


def from_ros(position: Sequence[float], orientation: Sequence[float],
             frame: str = "optical") -> np.ndarray:
    """A ``geometry_msgs/Pose`` of the camera in a z-up ROS world (REP 103): position
    (x, y, z) and orientation (x, y, z, w). ``frame``: "optical" when the pose is of the
    camera's ``*_optical_frame`` (x right, y down, z forward: as it is), "body" when it
    is of the camera body (``camera_link``: x forward, y left, z up; turned to the
    optical axes). camera_axes "opencv", ``world_up=(0, 0, 1)``."""
    pose = from_position_quaternion(position, orientation)
    if frame == "optical":
        return pose
    if frame == "body":
        return pose @ _BODY_TO_OPTICAL
    raise ValueError(f"frame must be 'optical' or 'body', got {frame!r}")


def from_extrinsic(extrinsic: np.ndarray) -> np.ndarray:
    """A world-to-camera extrinsic (Open3D's ``PinholeCameraParameters.extrinsic``,
    OpenCV's ``[R|t]`` from ``solvePnP``; OpenCV camera axes) -> camera-to-world."""
    e = np.asarray(extrinsic, dtype=np.float64)
    if e.shape == (3, 4):
        e = np.vstack([e, [0.0, 0.0, 0.0, 1.0]])
    if e.shape != (4, 4):
        raise ValueError(f"extrinsic must be (4, 4) or (3, 4), got {e.shape}")
    out = np.eye(4)
    out[:3, :3] = e[:3, :3].T
    out[:3, 3] = -e[:3, :3].T @ e[:3, 3]
    return out
