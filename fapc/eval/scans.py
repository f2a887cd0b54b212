"""The scans ``fapc evaluate`` scores: held-out synthetic ones or recorded datasets.

Kept apart from :mod:`fapc.eval.evaluate` so that module holds only the measuring loop.
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fapc.data.frame import Frame

log = logging.getLogger(__name__)

HELD_OUT_SEED = 10_000  # first seed of the default held-out synthetic set (training uses < 10k)
# the synthetic set of fapc evaluate without --data (flags left unset)
SYNTHETIC_DEFAULTS = {"synthetic": 5, "seed": HELD_OUT_SEED, "frames": 40, "width": 320,
                      "height": 240, "sensor": "default", "generator_version": 2}


@dataclass(frozen=True)
class Scan:
    """A scan to evaluate: its name, decoded frames and (synthetic only) its scene."""

    name: str
    frames: list[Frame]
    scene: object | None
    # the world up its poses are in, as its reader declares it (every reader: +z)
    world_up: tuple[float, float, float] | None = (0.0, 0.0, 1.0)


@dataclass(frozen=True)
class SyntheticSpec:
    """A held-out synthetic scan by its seed: small to send to a worker process, which
    renders it (:meth:`load`) exactly as the parent would."""

    seed: int
    frames: int
    width: int
    height: int
    sensor: str = "default"  # SensorConfig.preset name: "default", "harsh" or "ideal"
    generator_version: int = 2  # SyntheticScan's: 3 adds objects outside the 20 classes

    def load(self) -> Scan:
        from fapc.data.synthetic import SensorConfig, SyntheticScan

        scan = SyntheticScan(self.seed, num_frames=self.frames, width=self.width,
                             height=self.height, sensor=SensorConfig.preset(self.sensor),
                             generator_version=self.generator_version)
        return Scan(scan.name, list(scan), scan.scene, scan.world_up)


@dataclass(frozen=True)
class DatasetSpec:
    """One recorded scan with label images, by its path."""

    path: str
    max_frames: int | None
    # what a ScanNet export's label images hold: a scannetv2-labels.combined.tsv path,
    # "nyu40", or None to find out from the scan (fapc.data.scannet_labels)
    label_map: str | None = None

    def load(self) -> Scan:
        from fapc.data import open_source

        source = open_source(self.path, label_map=self.label_map)
        frames = []
        for frame in source:
            if self.max_frames is not None and len(frames) >= self.max_frames:
                break
            frames.append(frame)
        return Scan(source.name, frames, None, getattr(source, "world_up", None))


ScanSpec = SyntheticSpec | DatasetSpec


def add_render_arguments(group: Any) -> None:
    """The synthetic scans' size, sensor and generator flags on ``group`` (an argparse
    parser or argument group), shared by ``fapc evaluate`` and ``fapc calibrate``
    (None = :data:`SYNTHETIC_DEFAULTS`' value)."""
    d = SYNTHETIC_DEFAULTS
    group.add_argument("--width", type=int, default=None, help=f"default {d['width']}")
    group.add_argument("--height", type=int, default=None, help=f"default {d['height']}")
    group.add_argument("--sensor", default=None, choices=("default", "harsh", "ideal"),
                       help="the synthetic scans' sensor (fapc.data.synthetic.SensorConfig): "
                       "'harsh' adds what real RGB-D cameras do (default: 'default')")
    group.add_argument("--generator-version", type=int, default=None, choices=(2, 3),
                       help="synthetic generator version: 3 adds objects outside the 20 "
                       "classes (default 2, the held-out sets' own)")


def synthetic_specs(count: int, seed: int, frames: int, width: int, height: int,
                    sensor: str = "default", generator_version: int = 2) -> list[SyntheticSpec]:
    """Held-out synthetic scans with seeds ``seed .. seed + count - 1``."""
    return [SyntheticSpec(seed + i, frames, width, height, sensor, generator_version)
            for i in range(count)]


def dataset_specs(paths: Sequence[str], max_frames: int | None,
                  label_map: str | None = None) -> list[DatasetSpec]:
    """Scans at dataset paths; a folder of scans (``sceneXXXX_00/`` ...) is expanded.
    ValueError for a scan without usable labels (none, or ScanNet ids with no
    ``label_map`` to read them by), saying why, before any scan is scored."""
    from fapc.data import labels_reason, open_source, scan_paths

    specs = []
    for path in paths:
        for scan_path in scan_paths(path):
            source = open_source(scan_path, label_map=label_map)
            if not source.has_labels:
                raise ValueError(f"--data {path}: {source.name} has no labels to score: "
                                 f"{labels_reason(source)}")
            specs.append(DatasetSpec(str(scan_path), max_frames, label_map))
    return specs


def load_scans(specs: Iterable[ScanSpec]) -> Iterable[Scan]:
    """The scans, each decoded when it is reached."""
    return (spec.load() for spec in specs)


def check_source_flags(args: argparse.Namespace) -> None:
    """ValueError for flags of the other source (``--data`` with ``--synthetic``, ``--seed``
    ...: they would be ignored) or out of range; fills the synthetic set's unset flags
    with :data:`SYNTHETIC_DEFAULTS`."""
    synthetic = [f"--{k.replace('_', '-')}" for k in SYNTHETIC_DEFAULTS
                 if getattr(args, k) is not None]
    if args.data:
        if synthetic:
            raise ValueError(f"--data scores the scans it names: {', '.join(synthetic)} "
                             "describe(s) a synthetic set and would be ignored")
        if args.max_frames is not None and args.max_frames < 1:
            raise ValueError(f"--max-frames must be >= 1 (leave it out for every frame), "
                             f"got {args.max_frames}")
        return
    for flag, value in (("--max-frames", args.max_frames), ("--label-map", args.label_map)):
        if value is not None:
            raise ValueError(f"{flag} applies to --data scans, and no --data is given")
    for key, default in SYNTHETIC_DEFAULTS.items():
        if getattr(args, key) is None:
            setattr(args, key, default)
    for key, least in (("synthetic", 1), ("frames", 1), ("width", 1), ("height", 1),
                       ("seed", 0)):
        if getattr(args, key) < least:
            raise ValueError(f"--{key} must be >= {least}, got {getattr(args, key)}")


def from_args(args: argparse.Namespace,
              extra_weights: Iterable[Path] = ()) -> tuple[list[ScanSpec], dict]:
    """The scans ``fapc evaluate``'s flags name and a description of them for the report;
    first checks that synthetic scans (``--synthetic``, and ``--data`` scans whose
    ``synthetic.json`` gives their seed) are held out from every weights file's training
    (``--weights``, ``--baseline-weights`` and ``extra_weights``, e.g. the ablation rows')."""
    from fapc.eval import heldout
    from fapc.model import DEFAULT_WEIGHTS

    check_source_flags(args)

    weights = args.weights or DEFAULT_WEIGHTS
    rows = dict.fromkeys(p for p in (weights, args.baseline_weights, *extra_weights)
                         if p is not None)
    if args.data:
        for path in rows:  # scans made by fapc data synth carry their seed
            heldout.check_data_held_out(list(args.data), path)
        described = {"data": list(args.data), "max_frames": args.max_frames,
                     "label_map": args.label_map}
        return dataset_specs(args.data, args.max_frames, args.label_map), described
    checked = {}  # every row's training scenes must be held out, or that row is favoured
    for path in rows:
        checked[path] = heldout.check_held_out(args.seed, args.synthetic, path)
        if not checked[path]:
            log.warning("no training scenes recorded beside %s: held-out status unverified",
                        path)
    known = checked[weights]
    described = {
        "synthetic": args.synthetic, "seeds": [args.seed, args.seed + args.synthetic - 1],
        "frames": args.frames, "width": args.width, "height": args.height,
        "sensor": args.sensor, "generator_version": args.generator_version,
        "training_scenes_checked": known,
    }
    return synthetic_specs(args.synthetic, args.seed, args.frames, args.width, args.height,
                           args.sensor, args.generator_version), described
