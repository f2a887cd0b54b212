"""Labelled indoor RGB-D scans that the project renders itself.

``SyntheticScan(seed)`` is a frame source over a procedural room (floor, walls, doors,
windows, furniture of the 20 ScanNet classes built from oriented boxes and cylinders),
rendered by a vectorised CPU ray caster with sensor noise; ``write_dataset`` writes sets
of scans as ScanNet exported folders (``fapc data synth``).
"""

from fapc.data.synthetic.rooms import ROOM_TYPES, Room, build_room
from fapc.data.synthetic.scan import (
    SyntheticScan,
    scannet_intrinsics,
    scene_numbers,
    write_dataset,
)
from fapc.data.synthetic.scene import Scene, SurfaceQuery, make_scene
from fapc.data.synthetic.sensor import SensorConfig
from fapc.data.synthetic.trajectory import TrajectoryConfig, scan_trajectory

__all__ = [
    "ROOM_TYPES",
    "Room",
    "Scene",
    "SensorConfig",
    "SurfaceQuery",
    "SyntheticScan",
    "TrajectoryConfig",
    "build_room",
    "make_scene",
    "scan_trajectory",
    "scannet_intrinsics",
    "scene_numbers",
    "write_dataset",
]
