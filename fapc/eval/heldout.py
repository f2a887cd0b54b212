"""Held-out check of ``fapc evaluate``: refuse synthetic scenes that trained the weights.

Training leaves records beside its weights (``<weights>.json``, a run folder's ``*.json``
and ``config.yaml``); every scene they name or imply is a training scene, and so is every
scene that trained the weights they were initialised from (``init_from``, followed to
that file's own records, and so on).
"""

from __future__ import annotations

import json
import logging
import os
import re
from pathlib import Path
from typing import Any

import yaml

log = logging.getLogger(__name__)

_SCENE_NAME = re.compile(r"scene(\d{4,})_\d\d")


def _read_record(path: Path) -> Any:
    """The parsed JSON or YAML of a record; ValueError naming the file if it cannot be."""
    try:
        text = path.read_text()
        return json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
    except (OSError, UnicodeDecodeError, ValueError, yaml.YAMLError) as err:
        raise ValueError(f"training record {path} cannot be read: "
                         f"{str(err).splitlines()[0]}") from None


def _is_report(record: Any) -> bool:
    """An evaluation report (``fapc evaluate --json``), not a record of training."""
    return isinstance(record, dict) and {"protocol", "variants"} <= set(record)


def training_records(weights: Path) -> list[Path]:
    """The files describing how ``weights`` were trained: ``<stem>.json`` beside it, else
    every ``*.json`` and ``config.yaml`` of its folder (``fapc train`` run folders).

    Evaluation reports are not records: a report saved as ``<stem>.json`` does not hide
    the folder's records, and the folder's reports are left out.
    """
    weights = Path(weights)
    paired = weights.with_suffix(".json")
    if paired.is_file() and not _is_report(_read_record(paired)):
        return [paired]
    folder = weights.parent
    found = sorted(folder.glob("*.json")) + sorted(folder.glob("config.yaml"))
    return [p for p in found if p.is_file() and not _is_report(_read_record(p))]


def training_seeds(weights: Path) -> set[int]:
    """Seeds of the synthetic scenes ``weights`` were trained on, from its records.

    Every ``sceneNNNN_00`` name in them, the scenes of every ``fapc data synth`` command
    they quote (``--seed S --scenes N``: scenes ``S*1000 .. S*1000+N-1``), every folder
    they name that exists here (the ``synthetic.json`` seed, else the ``sceneNNNN`` name,
    of each scan in it), and the training seeds of the weights they record as
    ``init_from`` (a fine-tune was trained on those scenes too), followed recursively.
    A relative path is looked up where its run trained (from ``config.yaml``'s ``out``),
    in the record's folder and in the current one; a relative training path, or an
    ``init_from``, found nowhere is logged as a warning: its scenes cannot be checked.
    Evaluation reports (``fapc evaluate --json``) in the same folder are not records.
    """
    return _seeds(Path(weights), set())


def _seeds(weights: Path, seen: set[str]) -> set[int]:
    key = os.path.realpath(weights)
    if key in seen:  # an init_from chain that loops back
        return set()
    seen.add(key)
    seeds: set[int] = set()
    for path in training_records(weights):
        record = _read_record(path)
        bases = _bases(path, record)
        for value in _strings(record):
            seeds |= {int(m) for m in _SCENE_NAME.findall(value)}
            seeds |= _synth_command_seeds(value)
            found = _locate(value, bases)
            if found is not None and found.is_dir():
                seeds |= _folder_seeds(found)
        settings = _settings(record)
        # a record that quotes the commands of its whole lineage (the shipped weights')
        # names every earlier training's scenes itself: its init_from, the file as it was
        # before it was replaced, need not be found
        lineage = isinstance(record, dict) and isinstance(record.get("commands"), list)
        for key_name, value in _recorded_paths(settings):
            # a missing absolute data folder (deleted) may still be named by its scenes;
            # a relative one may just be looked for in the wrong place; a missing
            # init_from hides a whole earlier training
            if lineage and key_name == "init_from":
                continue
            if _locate(value, bases) is None and (key_name == "init_from"
                                                  or not Path(value).is_absolute()):
                log.warning("%s records %s %r, which is not found on this machine: the "
                            "scenes it names or trained on are not checked", path, key_name,
                            value)
        init = settings.get("init_from")
        if isinstance(init, str) and init:
            target = _locate(init, bases)
            if target is not None and target.is_file():
                seeds |= _seeds(target, seen)
    return seeds


def _settings(record: Any) -> dict:
    """The training settings of a record: a ``config.yaml`` itself, or the ``config``
    of a JSON record (the shipped weights' one)."""
    if not isinstance(record, dict):
        return {}
    config = record.get("config")
    return config if isinstance(config, dict) else record


def _recorded_paths(settings: dict) -> list[tuple[str, str]]:
    """(setting, path) of the training data and init_from a record's settings name."""
    data = settings.get("data")
    data = data if isinstance(data, dict) else {}
    named = [("data.train", data.get("train")), ("data.val", data.get("val")),
             ("init_from", settings.get("init_from"))]
    return [(k, v) for k, v in named if isinstance(v, str) and v]


def _bases(record_path: Path, record: Any) -> list[Path]:
    """Folders a relative path in the record may be relative to, most likely first."""
    bases = [record_path.parent, Path.cwd()]
    out = _settings(record).get("out")
    if isinstance(out, str) and out:
        from fapc.train import trained_in

        where = trained_in(record_path.parent, out)
        if where is not None:
            bases.insert(0, where)
    return bases


def _locate(text: str, bases: list[Path]) -> Path | None:
    """The existing file or folder ``text`` names (a relative one under the first base
    holding it); None when it names none, or is not a path at all (prose)."""
    if not text or "\n" in text or len(text) > 4096:
        return None
    try:
        path = Path(text)
        candidates = [path] if path.is_absolute() else [base / path for base in bases]
        return next((c for c in candidates if c.exists()), None)
    except (OSError, ValueError):  # prose, not a path (a name over the filesystem's limit)
        return None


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


def _scans(folder: Path) -> list[Path]:
    from fapc.data.source import scan_paths

    try:
        return scan_paths(folder)
    except (OSError, ValueError):
        return []


def _synthetic_seed(scan: Path) -> int | None:
    """The seed in a scan's ``synthetic.json`` (written by ``fapc data synth``), or None."""
    record = scan / "synthetic.json"
    if not record.is_file():
        return None
    try:
        return int(json.loads(record.read_text())["seed"])
    except (OSError, ValueError, KeyError, TypeError):
        log.warning("%s: no readable seed", record)
        return None


def _folder_seeds(folder: Path) -> set[int]:
    seeds = set()
    for scan in _scans(folder):
        seed = _synthetic_seed(scan)
        if seed is not None:
            seeds.add(seed)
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


def check_data_held_out(paths: list[str], weights: Path) -> int:
    """Raise ``ValueError`` if a ``--data`` scan made by ``fapc data synth`` (its
    ``synthetic.json`` seed) was used to train ``weights``. Scans without that record
    (recorded datasets) are not checked.

    Returns:
        how many ``--data`` scans carried a seed to check.
    """
    seeded = {}
    for path in paths:
        for scan in _scans(Path(path)):
            seed = _synthetic_seed(scan)
            if seed is not None:
                seeded[seed] = scan
    if not seeded:
        return 0
    overlap = sorted(training_seeds(weights) & set(seeded))
    if overlap:
        names = [seeded[s].name for s in overlap[:5]]
        raise ValueError(f"--data: scans {names} (synthetic seeds {overlap[:5]}) were used "
                         f"in training ({weights}); evaluate on held-out scans")
    return len(seeded)


__all__ = ["check_data_held_out", "check_held_out", "training_records", "training_seeds"]
