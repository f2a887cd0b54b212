"""The held-out scans re-expressed in other clients' world frames and camera axes.

``fapc evaluate --world-frames`` runs the full model on the same scans with every pose
given as another client would send it: the images, depth, labels and intrinsics are
untouched, so the scene and the views are identical and only the conventions change.
Each view is scored with its world up given (as the client's ``SessionConfig.world_up``)
and, with ``--world-up estimated`` or ``both``, left for the segmenter to estimate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fapc.geometry.frames import opencv_pose

_GL = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenCV <-> OpenGL camera axes (its own inverse)


def _rigid(rotation: np.ndarray, translation) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = rotation, translation
    return out


def _yaw(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0, 0, 1.0]])


# canonical (z up) -> y up: x stays, z becomes y, y becomes -z (right-handed)
_Z_TO_Y = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def _random_rigid(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    rot = np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])
    return _rigid(rot, rng.uniform(-20.0, 20.0, 3))


@dataclass(frozen=True, eq=False)
class WorldView:
    """One client's conventions: ``transform`` takes the canonical world (z up, floor at
    z = 0) to the client's world; the client's camera axes are ``camera_axes``."""

    key: str
    what: str  # a line for the report
    transform: np.ndarray  # (4, 4) float64 rigid, canonical world -> client world
    camera_axes: str = "opencv"

    def pose(self, pose: np.ndarray | None) -> np.ndarray | None:
        """(4, 4) the client's camera-to-world pose of a canonical OpenCV ``pose``; None
        (a frame without a pose) stays None."""
        if pose is None:
            return None
        client = self.transform @ np.asarray(pose, np.float64)
        return client @ _GL if self.camera_axes == "opengl" else client

    def canonical(self, xyz: np.ndarray) -> np.ndarray:
        """(P, 3) float32 canonical coordinates of the client-world points ``xyz`` (P, 3)."""
        inv = np.linalg.inv(self.transform)
        return (np.asarray(xyz, np.float64) @ inv[:3, :3].T + inv[:3, 3]).astype(np.float32)

    def settings(self, canonical_up: tuple[float, float, float] | None,
                 up_given: bool) -> dict:
        """SegmenterConfig keywords a client in this world sends."""
        up = None
        if up_given and canonical_up is not None:
            up = tuple(float(v) for v in self.transform[:3, :3] @ np.asarray(canonical_up))
        return {"camera_axes": self.camera_axes, "world_up": up}

    def check(self) -> None:
        """The view is a rigid change of world and a known camera convention."""
        opencv_pose(np.eye(4), self.camera_axes)
        r = self.transform[:3, :3]
        if not np.allclose(r.T @ r, np.eye(3), atol=1e-9) or np.linalg.det(r) < 0:
            raise ValueError(f"world view {self.key}: not a rigid transform")


WORLD_VIEWS: dict[str, WorldView] = {v.key: v for v in (
    WorldView("canonical", "as rendered: z up, floor at z = 0, OpenCV camera axes",
              np.eye(4)),
    WorldView("yaw", "yawed 37 degrees about the up axis", _rigid(_yaw(37.0), [0, 0, 0])),
    WorldView("offset", "origin moved (3.2, -2.5, 1.4) m: the floor at z = -1.4 m, as a "
              "phone's start position", _rigid(np.eye(3), [-3.2, 2.5, -1.4])),
    WorldView("y-up", "y up, origin 1.4 m above the floor (ARKit, ARCore, WebXR worlds)",
              _rigid(_Z_TO_Y @ _yaw(-20.0), [0.7, -1.4, -2.1])),
    WorldView("opengl", "OpenGL camera axes (x right, y up, looking down -z)", np.eye(4),
              "opengl"),
    WorldView("arkit", "y up, origin 1.4 m above the floor and OpenGL camera axes (ARKit)",
              _rigid(_Z_TO_Y @ _yaw(-20.0), [0.7, -1.4, -2.1]), "opengl"),
    WorldView("random", "a random rigid world frame (seed 7), 20 m from the scene",
              _random_rigid(7)),
)}
UP_CHOICES = ("given", "estimated", "both")
