"""Coordinate conventions of camera poses, and the gravity-aligned frame a scan runs in.

Every pose the method takes is camera-to-world, metres. Its camera axes are OpenCV's
(x right, y down, z forward: ScanNet, TUM, ROS ``*_optical_frame``, Open3D, Azure Kinect
and RealSense SDKs) or OpenGL's (x right, y up, looking down -z: ARKit, ARCore,
RealityKit, WebXR, OpenGL/three.js cameras). The world may be any right-handed frame:
its up direction is given or estimated (``fapc.pipeline.world``).

Inside, a scan lives in its *internal* frame: z up (against gravity), the first fused
camera at the origin, that camera's heading along +x. It is the same for every world frame
a client may send the same scan in, so the map, its octants and its labels are too.
"""

from __future__ import annotations

from typing import Literal, NamedTuple

import numpy as np

CameraAxes = Literal["opencv", "opengl"]
CAMERA_AXES: tuple[CameraAxes, ...] = ("opencv", "opengl")
# OpenGL camera coordinates -> OpenCV's: y and z flip (x right stays)
_GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])
# the camera's heading is taken from its optical axis unless that is nearer vertical
# than this (a camera looking at the floor): then from its image "up" direction
_MIN_HEADING = 0.2


def opencv_pose(pose: np.ndarray, axes: CameraAxes) -> np.ndarray:
    """(4, 4) float64 camera-to-world pose with OpenCV camera axes.

    Args:
        pose: (4, 4) camera-to-world, camera axes ``axes``.
        axes: ``"opencv"`` (returned as is) or ``"opengl"`` (x right, y up, looking down
            -z: the camera's y and z columns are negated).
    """
    pose = np.asarray(pose, dtype=np.float64)
    if axes == "opencv":
        return pose
    if axes == "opengl":
        return pose @ _GL_TO_CV
    raise ValueError(f"camera_axes must be one of {CAMERA_AXES}, got {axes!r}")


def unit_up(up) -> np.ndarray:
    """(3,) float64 unit vector of a world up direction; ValueError naming ``world_up``
    when it is not 3 finite numbers or is (nearly) zero."""
    try:
        v = np.asarray(up, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ValueError(f"world_up must be 3 numbers, got {up!r}") from None
    if v.shape != (3,):
        raise ValueError(f"world_up must be 3 numbers, got {v.size}")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"world_up must be finite, got {v.tolist()}")
    norm = float(np.linalg.norm(v))
    if norm < 1e-9:
        raise ValueError(f"world_up must not be zero, got {v.tolist()}")
    return v / norm


def rotation_to_z(up: np.ndarray) -> np.ndarray:
    """(3, 3) float64 the smallest rotation taking unit vector ``up`` (3,) to +z."""
    u = np.asarray(up, dtype=np.float64)
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(u, z)
    s, c = float(np.linalg.norm(v)), float(u @ z)
    if s < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    vx = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + vx + vx @ vx * ((1.0 - c) / (s * s))


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle between two unit vectors (3,), degrees."""
    return float(np.degrees(np.arccos(np.clip(float(np.dot(a, b)), -1.0, 1.0))))


class WorldInfo(NamedTuple):
    """A scan's world up and floor, in the client's world frame (``SessionInfo.world``)."""

    up: tuple[float, float, float] | None  # unit vector; None before the first frame
    up_source: str  # "given" or "estimated"
    up_fixed: bool  # False while an estimate may still move (and move the map)
    floor_height: float | None  # metres along ``up`` from the world origin; None: no frame
    floor_source: str  # "given", "estimated" (a floor seen) or "prior" (none seen yet)


class Alignment(NamedTuple):
    """A client's world frame -> a scan's internal frame: ``p_int = rotation @ (p - origin)``."""

    rotation: np.ndarray  # (3, 3) float64, client world -> internal (world up -> +z)
    origin: np.ndarray  # (3,) float64 client world metres: the first camera's position

    def pose(self, pose: np.ndarray) -> np.ndarray:
        """(4, 4) float64 internal camera-to-world of a client ``pose`` (4, 4) (OpenCV axes)."""
        out = np.eye(4)
        out[:3, :3] = self.rotation @ pose[:3, :3]
        out[:3, 3] = self.rotation @ (pose[:3, 3] - self.origin)
        return out

    def to_client(self, points: np.ndarray) -> np.ndarray:
        """(P, 3) float32 client world metres of internal ``points`` (P, 3)."""
        from fapc.geometry.backproject import rotate

        return (rotate(points, self.rotation.T) + self.origin).astype(np.float32)

    def to_internal(self, points: np.ndarray) -> np.ndarray:
        """(P, 3) float64 internal coordinates of client world ``points`` (P, 3)."""
        from fapc.geometry.backproject import rotate

        return rotate(np.asarray(points, np.float64) - self.origin, self.rotation)

    def up(self) -> np.ndarray:
        """(3,) float64 the internal +z (world up) in client world coordinates."""
        return self.rotation[2].copy()

    def moved_to(self, other: Alignment) -> tuple[np.ndarray, np.ndarray]:
        """(rotation (3, 3), translation (3,)) taking this frame's internal coordinates to
        ``other``'s: ``p_other = rotation @ p + translation``."""
        rot = other.rotation @ self.rotation.T
        return rot, other.rotation @ (self.origin - other.origin)


def alignment(up: np.ndarray, first_pose: np.ndarray) -> Alignment:
    """The internal frame of a scan: ``up`` (3,) unit, client world, becomes +z; the first
    camera (``first_pose`` (4, 4) camera-to-world, OpenCV axes) is the origin, its heading
    (optical axis, or image up when it looks nearly straight down or up) is +x."""
    r_up = rotation_to_z(up)
    rot = r_up @ np.asarray(first_pose, np.float64)[:3, :3]
    heading = rot[:2, 2]  # the optical axis, horizontal part
    if np.linalg.norm(heading) < _MIN_HEADING:
        heading = -rot[:2, 1]  # image up
    yaw = float(np.arctan2(heading[1], heading[0]))
    c, s = np.cos(yaw), np.sin(yaw)
    r_yaw = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
    return Alignment(r_yaw @ r_up, np.asarray(first_pose, np.float64)[:3, 3].copy())
