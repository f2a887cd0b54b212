"""A synthetic scan as a frame source, and writing sets of them as ScanNet folders."""

from __future__ import annotations

import json
import logging
import math
import shutil
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from fapc.data.frame import Frame, Intrinsics
from fapc.data.scannet import ScanNetWriter
from fapc.data.source import check_position
from fapc.data.synthetic import camera
from fapc.data.synthetic.rooms import ROOM_TYPES
from fapc.data.synthetic.scene import Scene, make_scene
from fapc.data.synthetic.sensor import SensorConfig, noisy_color, noisy_depth, noisy_pose
from fapc.data.synthetic.trajectory import TrajectoryConfig, scan_trajectory

logger = logging.getLogger(__name__)

FPS = 30.0  # frame rate the timestamps assume
SCENES_PER_SEED = 1000  # write_dataset: scene numbers seed * 1000 + i
# Bumped whenever the same seed would render different arrays; written to synthetic.json.
# Version 2 renders the shipped weights' training scans and the held-out sets, and stays
# the default; version 3 is the same rooms with objects outside the 20 classes added
# (plants, people, bags, boxes, floor lamps, monitors: fapc.data.synthetic.outliers).
GENERATOR_VERSION = 2
GENERATOR_VERSIONS = (2, 3)


def scannet_intrinsics(width: int, height: int) -> Intrinsics:
    """ScanNet's depth camera (577.87 px focal length at 640 x 480) at ``width`` x ``height``."""
    if width <= 0 or height <= 0:
        raise ValueError(f"width and height must be positive, got {width}x{height}")
    return Intrinsics(577.870605 * width / 640, 577.870605 * height / 480,
                      (width - 1) / 2, (height - 1) / 2, int(width), int(height))


class SyntheticScan:
    """One scan of a procedural room: frames rendered lazily, with labels and instances.

    Deterministic by ``seed``: the same arguments give identical arrays.

    Args:
        seed: picks the room, its furniture, the trajectory and the sensor noise.
        num_frames: frames in the scan.
        width, height: image size, pixels.
        room_type: one of :data:`ROOM_TYPES`; ``None`` takes ``ROOM_TYPES[seed % 5]``, so
            a scene number alone names a scene (``sceneNNNN_00`` of any written set).
        sensor: sensor realism; ``None`` = :class:`SensorConfig` defaults.
        trajectory: camera motion; ``None`` = :class:`TrajectoryConfig` defaults.
        generator_version: 2 (the default) or 3 (the room of version 2 with objects
            outside the 20 classes added, :data:`GENERATOR_VERSIONS`).

    Attributes:
        name: ``sceneNNNN_00`` with NNNN = seed.
        scene: the :class:`Scene` (geometry, ``labels_at`` for 3D ground truth).
        true_poses: (F, 4, 4) float64 camera-to-world poses the frames were rendered from
            (each frame's ``pose`` carries the sensor's pose noise on top).
    """

    has_labels = True
    # the poses' conventions (fapc.geometry.frames): OpenCV camera axes, world +z up
    camera_axes = "opencv"
    world_up = (0.0, 0.0, 1.0)

    def __init__(
        self,
        seed: int,
        num_frames: int = 50,
        width: int = 320,
        height: int = 240,
        room_type: str | None = None,
        sensor: SensorConfig | None = None,
        trajectory: TrajectoryConfig | None = None,
        generator_version: int = GENERATOR_VERSION,
    ) -> None:
        if not isinstance(seed, int | np.integer) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        if num_frames < 1:
            raise ValueError(f"num_frames must be >= 1, got {num_frames}")
        if room_type is not None and room_type not in ROOM_TYPES:
            raise ValueError(f"room_type must be one of {ROOM_TYPES}, got {room_type!r}")
        if generator_version not in GENERATOR_VERSIONS:
            raise ValueError(f"generator_version must be one of {GENERATOR_VERSIONS}, "
                             f"got {generator_version!r}")
        self.generator_version = int(generator_version)
        self.seed = int(seed)
        self.name = f"scene{self.seed:04d}_00"
        self.intrinsics = scannet_intrinsics(width, height)
        self.sensor = sensor or SensorConfig()
        rng = np.random.default_rng([self.seed, 0])
        if room_type is None:
            room_type = ROOM_TYPES[self.seed % len(ROOM_TYPES)]
        outside = np.random.default_rng([self.seed, 5]) if generator_version >= 3 else None
        self.scene: Scene = make_scene(rng, room_type, outside)
        self.true_poses = scan_trajectory(self.scene, int(num_frames), rng, trajectory)
        self._draw = camera.draw_scan(self.sensor, np.random.default_rng([self.seed, 4]))

    @property
    def room_type(self) -> str:
        return self.scene.room_type

    def __len__(self) -> int:
        return len(self.true_poses)

    def invalid_pose_indices(self) -> list[int]:
        """Every synthetic pose is valid."""
        return []

    def __getitem__(self, i: int) -> Frame:
        i = check_position(i, len(self), self.name)
        pose = self.true_poses[i]
        view = self.scene.render(self.intrinsics, pose)
        rng = np.random.default_rng([self.seed, 1, i])
        cfg, color = self.sensor, view.color
        if cfg.camera_effects:  # their own draws: those of rng stay what they were
            effects = np.random.default_rng([self.seed, 3, i])
            other = self.true_poses[min(abs(i - 1), len(self) - 1)]  # frame 0: frame 1
            motion = camera.image_motion(other, pose, self.intrinsics)
            color = camera.optics(color, cfg, self._draw, i / FPS, motion)
        color = noisy_color(color, cfg, rng)
        depth = noisy_depth(view.depth, view.cos_incidence, cfg, rng)
        if cfg.camera_effects:
            color = camera.sensor_color(color, cfg, self._draw, effects)
            depth = camera.depth_effects(depth, view.depth, view.color, view.label, cfg,
                                         effects)
        return Frame(
            color=color,
            depth=depth,
            intrinsics=self.intrinsics,
            pose=noisy_pose(pose, cfg, rng),
            timestamp=i / FPS,
            index=i,
            label=view.label,
            instance=view.instance,
        )

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]


def scene_numbers(scenes: int, seed: int) -> list[int]:
    """Scene numbers of a set: ``seed * 1000 + i``, so sets with different seeds never
    share a scene."""
    if not 1 <= scenes <= SCENES_PER_SEED:
        raise ValueError(f"scenes must be in 1..{SCENES_PER_SEED}, got {scenes}")
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    return [seed * SCENES_PER_SEED + i for i in range(scenes)]


def write_dataset(
    out_dir: str | Path,
    scenes: int,
    frames: int,
    width: int = 320,
    height: int = 240,
    seed: int = 0,
    *,
    sensor: SensorConfig | None = None,
    room_types: Sequence[str] | None = None,
    jpeg_quality: int = 95,
    progress: bool = False,
    force: bool = False,
    generator_version: int = GENERATOR_VERSION,
) -> list[Path]:
    """Render ``scenes`` scans of ``frames`` frames into ScanNet folders under ``out_dir``.

    Scene ``i`` is ``SyntheticScan(seed * 1000 + i, ...)`` written to
    ``out_dir/scene{seed * 1000 + i:04d}_00/``; its room type cycles through
    ``room_types`` (default ``None``: the scan's own, ``ROOM_TYPES[number % 5]``), so
    every set is balanced over room types.
    Each folder also gets ``synthetic.json`` describing how it was made
    (``generator_version``: :class:`SyntheticScan`'s).

    A scene folder that already holds files is refused (ValueError, before anything is
    written): frames of an earlier, longer or different scan would stay beside the new
    ones. ``force`` deletes such a folder before writing the scene again.

    Returns:
        The scene folders, in order.
    """
    for t in room_types or ():
        if t not in ROOM_TYPES:
            raise ValueError(f"room_types must be drawn from {ROOM_TYPES}, got {t!r}")
    if generator_version not in GENERATOR_VERSIONS:
        raise ValueError(f"generator_version must be one of {GENERATOR_VERSIONS}, "
                         f"got {generator_version!r}")
    types: list[str | None] = list(room_types) if room_types else [None]
    numbers = scene_numbers(scenes, seed)
    out_dir = Path(out_dir)
    taken = [out_dir / f"scene{n:04d}_00" for n in numbers]
    taken = [root for root in taken if root.is_dir() and any(root.iterdir())]
    if taken and not force:
        more = f" (and {len(taken) - 1} more of the {scenes})" if len(taken) > 1 else ""
        raise ValueError(f"{taken[0]} already holds files{more}: old frames would stay beside "
                         "the new ones; --force replaces such folders, or choose another --out")
    bar = _progress(scenes * frames, progress)
    paths = []
    for i, number in enumerate(numbers):
        scan = SyntheticScan(number, frames, width, height, types[i % len(types)], sensor,
                             generator_version=generator_version)
        root = out_dir / scan.name
        if root in taken:
            shutil.rmtree(root)
        writer = ScanNetWriter(root, scan.intrinsics, jpeg_quality=jpeg_quality)
        for frame in scan:
            writer.write(frame)
            bar.update(1)
        _write_meta(root, scan)
        logger.debug("wrote %s (%s, %d frames)", root, scan.room_type, len(scan))
        paths.append(root)
    bar.close()
    return paths


def _write_meta(root: Path, scan: SyntheticScan) -> None:
    meta = {
        "generator": "fapc.data.synthetic",
        "generator_version": scan.generator_version,
        "seed": scan.seed,
        "room_type": scan.room_type,
        "frames": len(scan),
        "width": scan.intrinsics.width,
        "height": scan.intrinsics.height,
        "room_size_m": [round(float(v), 4) for v in scan.scene.size],
        "primitives": len(scan.scene.primitives),
        "sensor": {k: None if v == math.inf else v for k, v in vars(scan.sensor).items()},
    }
    (root / "synthetic.json").write_text(json.dumps(meta, indent=2) + "\n")


class _NoBar:
    def update(self, n: int) -> None:
        pass

    def close(self) -> None:
        pass


def _progress(total: int, show: bool):
    if not show:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=total, unit="frame", desc="synth")
