"""Held-out check of ``fapc evaluate``: refuse synthetic scenes that trained the weights.

Training leaves records beside its weights (``<weights>.json``, a run folder's ``*.json``
and ``config.yaml``); every scene they name or imply is a training scene.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import yaml

_SCENE_NAME = re.compile(r"scene(\d{4,})_\d\d")


def training_records(weights: Path) -> list[Path]:
    """The files describing how ``weights`` were trained: ``<stem>.json`` beside it, else
    every ``*.json`` and ``config.yaml`` of its folder (``fapc train`` run folders)."""
    paired = weights.with_suffix(".json")
    if paired.is_file():
        return [paired]
    folder = weights.parent
    return sorted(folder.glob("*.json")) + sorted(folder.glob("config.yaml"))


def training_seeds(weights: Path) -> set[int]:
    """Seeds of the synthetic scenes ``weights`` were trained on, from its records.

    Every ``sceneNNNN_00`` name in them, the scenes of every ``fapc data synth`` command
    they quote (``--seed S --scenes N``: scenes ``S*1000 .. S*1000+N-1``), and every
    folder they name that exists here (the ``synthetic.json`` seed, else the
    ``sceneNNNN`` name, of each scan in it).
    Evaluation reports (``fapc evaluate --json``) in the same folder are not records.
    """
    seeds: set[int] = set()
    for path in training_records(weights):
        text = path.read_text()
        record = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
        if isinstance(record, dict) and {"protocol", "variants"} <= set(record):
            continue
        for value in _strings(record):
            seeds |= {int(m) for m in _SCENE_NAME.findall(value)}
            seeds |= _synth_command_seeds(value)
            seeds |= _folder_seeds(value)
    return seeds


def _strings(node: Any) -> list[str]:
    if isinstance(node, str):
        return [node]
    if isinstance(node, dict):
        node = list(node.values())
    if isinstance(node, list):
        return [s for item in node for s in _strings(item)]
    return []


def _synth_command_seeds(text: str) -> set[int]:
    from fapc.data.synthetic import scene_numbers

    seeds: set[int] = set()
    for command in re.split(r"&&|;|\n", text):
        if "data synth" not in command:
            continue
        flags = dict(re.findall(r"--(scenes|seed)[ =](\d+)", command))
        seeds |= set(scene_numbers(int(flags.get("scenes", 10)), int(flags.get("seed", 0))))
    return seeds


def _folder_seeds(text: str) -> set[int]:
    from fapc.data.source import scan_paths

    try:
        if "\n" in text or len(text) > 4096 or not Path(text).is_dir():
            return set()
    except OSError:  # prose, not a path (a name component over the filesystem's limit)
        return set()
    try:
        scans = scan_paths(text)
    except ValueError:
        return set()
    seeds = set()
    for scan in scans:
        record = scan / "synthetic.json"
        if record.is_file():
            seeds.add(int(json.loads(record.read_text())["seed"]))
        elif match := _SCENE_NAME.fullmatch(scan.name):
            seeds.add(int(match.group(1)))
    return seeds


def check_held_out(seed: int, count: int, weights: Path) -> int:
    """Raise ``ValueError`` if a synthetic evaluation seed was used to train ``weights``.

    Returns:
        how many training scene seeds the check knew of (0: it could not verify).
    """
    known = training_seeds(weights)
    overlap = sorted(known & set(range(seed, seed + count)))
    if overlap:
        raise ValueError(
            f"--seed {seed}: scenes {overlap[:5]} were used in training ({weights}); "
            "pick a held-out range"
        )
    return len(known)


__all__ = ["check_held_out", "training_records", "training_seeds"]
