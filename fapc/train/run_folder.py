"""The files of a ``fapc train`` run folder, apart from the training loop
(:mod:`fapc.train.trainer`): reading torch files with one-line errors, refusing a folder that
holds a run, the resume history and the log a resume rewrites."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import torch
import yaml

log = logging.getLogger(__name__)

RUN_FILES = ("config.yaml", "checkpoint.pt", "log.jsonl", "best.pt", "final.pt")


def previous_run(out: Path, force: bool) -> list[Path]:
    """The files of a run already in ``out`` (with their ``.tmp`` leftovers), for
    ``force`` to delete; ValueError when there are some and not ``force``."""
    found = [out / name for name in RUN_FILES if (out / name).exists()]
    if found and not force:
        raise ValueError(f"{out} holds a run ({', '.join(p.name for p in found)}): --resume "
                         "continues it, --force deletes it and starts a new one there; or "
                         "choose another --out")
    return found + [out / f"{name}.tmp" for name in RUN_FILES]


def first_line(err: BaseException) -> str:
    """The first sentence of an error that says something (torch's run on for lines)."""
    lines = [line.strip() for line in str(err).splitlines() if line.strip()]
    said = [line for line in lines if not line.endswith(":")] or lines
    return said[0].split(". ")[0] if said else type(err).__name__


def read_blob(path: Path, what: str, device: torch.device) -> dict:
    """The dict a torch file holds; ValueError in one line, starting with ``what``,
    saying what is wrong with it (missing, truncated, not a dict)."""
    if not path.is_file():
        raise ValueError(f"{what} {path} does not exist")
    try:
        blob = torch.load(path, map_location=device, weights_only=True)
    except Exception as err:  # torch raises many kinds for a damaged file
        raise ValueError(f"{what} {path} cannot be read: truncated, or not a file torch.save "
                         f"wrote ({type(err).__name__}: {first_line(err)})") from None
    if not isinstance(blob, dict):
        raise ValueError(f"{what} {path} holds a {type(blob).__name__}, not the dict of a "
                         "weights file or checkpoint")
    return blob


def resume_history(out: Path, at_step: int, steps: int,
                   known: list[dict[str, int]]) -> list[dict[str, int]]:
    """The run's resumes with this one (at update ``at_step``, to ``steps``) appended,
    after the history ``out/config.yaml`` records (``known`` when it records none)."""
    saved = out / "config.yaml"
    recorded: Any = yaml.safe_load(saved.read_text()) if saved.exists() else None
    recorded = recorded if isinstance(recorded, dict) else {}
    before = (recorded.get("schedule") or {}).get("steps", steps)
    history = list(recorded.get("resumed", known))
    history.append({"at_step": at_step, "from_steps": int(before), "steps": steps})
    return history


def truncate_log(path: Path, step: int) -> None:
    """Drop the log's entries after update ``step`` (the checkpoint's): a run killed after
    its last checkpoint had logged updates (and maybe a line cut short) that the resumed
    run trains and logs again."""
    if not path.exists():
        return
    kept, dropped = [], 0
    for line in path.read_text().splitlines():
        try:
            record = json.loads(line)
            at = record.get("step", record.get("resumed_at", 0))
        except (ValueError, AttributeError):
            at = None
        if not isinstance(at, int) or at > step:
            dropped += 1
            continue
        kept.append(line + "\n")
    if dropped:
        log.info("%s: dropped %d entries after update %d, the checkpoint's", path, dropped,
                 step)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text("".join(kept))
        tmp.replace(path)
