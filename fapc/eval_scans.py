"""The scans ``fapc evaluate`` scores: held-out synthetic ones or recorded datasets.

Kept apart from :mod:`fapc.evaluate` so that module holds only the measuring loop.
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from fapc.data.frame import Frame

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Scan:
    """A scan to evaluate: its name, decoded frames and (synthetic only) its scene."""

    name: str
    frames: list[Frame]
    scene: object | None


def synthetic_scans(count: int, seed: int, frames: int, width: int, height: int) -> Iterable[Scan]:
    """Held-out synthetic scans with seeds ``seed .. seed + count - 1`` (lazily rendered)."""
    from fapc.data.synthetic import SyntheticScan

    for i in range(count):
        scan = SyntheticScan(seed + i, num_frames=frames, width=width, height=height)
        yield Scan(scan.name, list(scan), scan.scene)


def dataset_scans(paths: Sequence[str], max_frames: int | None) -> Iterable[Scan]:
    """Scans read from dataset paths; a folder of scans (``sceneXXXX_00/`` ...) is expanded."""
    from fapc.data import open_source, scan_paths

    for path in paths:
        for scan_path in scan_paths(path):
            source = open_source(scan_path)
            if not source.has_labels:
                raise ValueError(f"--data {path}: {source.name} has no label images to score")
            frames = []
            for frame in source:
                if max_frames is not None and len(frames) >= max_frames:
                    break
                frames.append(frame)
            yield Scan(source.name, frames, None)


def from_args(args: argparse.Namespace,
              extra_weights: Iterable[Path] = ()) -> tuple[Iterable[Scan], dict]:
    """The scans ``fapc evaluate``'s flags name and a description of them for the report;
    for synthetic scans, first checks they are held out from every weights file's training
    (``--weights``, ``--baseline-weights`` and ``extra_weights``, e.g. the ablation rows')."""
    from fapc import eval_heldout

    if args.data:
        described = {"data": list(args.data), "max_frames": args.max_frames}
        return dataset_scans(args.data, args.max_frames), described
    from fapc.model import DEFAULT_WEIGHTS

    weights = args.weights or DEFAULT_WEIGHTS
    checked = {}  # every row's training scenes must be held out, or that row is favoured
    for path in (weights, args.baseline_weights, *extra_weights):
        if path is not None:
            checked[path] = eval_heldout.check_held_out(args.seed, args.synthetic, path)
            if not checked[path]:
                log.warning("no training scenes recorded beside %s: held-out status unverified",
                            path)
    known = checked[weights]
    described = {
        "synthetic": args.synthetic, "seeds": [args.seed, args.seed + args.synthetic - 1],
        "frames": args.frames, "width": args.width, "height": args.height,
        "training_scenes_checked": known,
    }
    scans = synthetic_scans(args.synthetic, args.seed, args.frames, args.width, args.height)
    return scans, described
