"""``fapc train``: the command line (``--config``, ``--set``, named flags, ``--resume``)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from fapc import config as settings
from fapc.train.config import TrainConfig, config_from_dict, resolve_recorded, resume_changes

# flag -> the setting it sets (its value read as that setting's type)
FLAGS = {
    "data": "data.train", "val_data": "data.val", "label_map": "data.label_map",
    "width": "data.width", "height": "data.height", "steps": "schedule.steps",
    "scenes": "schedule.scenes_per_batch", "frames": "schedule.frames_per_sequence",
    "history": "schedule.history_frames", "points": "schedule.points_per_frame",
    "lr": "schedule.lr", "aux_weight": "schedule.aux_weight", "val_every": "val.every",
    "preset": "preset", "out": "out", "seed": "seed", "device": "device",
    "threads": "threads", "init_from": "init_from", "neighbourhood": "neighbourhood",
    "pixel_sampling": "pixel_sampling", "outlier_weight": "schedule.outlier_weight",
    "harsh_sensor": "augment.harsh_sensor",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path,
                        help="YAML file of settings (see fapc/train/config.py)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="any setting, e.g. schedule.warmup_steps=10 (repeatable)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --out from its checkpoint.pt")
    parser.add_argument("--force", action="store_true",
                        help="start a new run in --out even though it holds one: that run's "
                        "config.yaml, checkpoint.pt, log.jsonl, best.pt and final.pt are "
                        "deleted (without it such a folder is refused)")
    parser.add_argument("--no-progress", action="store_true", help="no tqdm progress bar")
    for flag, name in FLAGS.items():
        parser.add_argument(f"--{flag.replace('_', '-')}", dest=flag, default=None,
                            help=f"sets {name}")


def given_settings(args: argparse.Namespace) -> dict[str, Any]:
    """The settings the command line gives, as nested dicts: the ``--config`` file's,
    then ``--set``'s, then the named flags over them (the defaults are not in it)."""
    data: Any = {}
    if args.config is not None:
        data = settings.read_yaml(args.config, f"--config {args.config}") or {}
        if not isinstance(data, dict):
            raise ValueError(f"--config {args.config}: expected a mapping of settings, got "
                             f"a {type(data).__name__}")
    flags = {name: settings.Text(getattr(args, flag)) for flag, name in FLAGS.items()
             if getattr(args, flag, None) is not None}
    data = settings.merge(data, settings.nest(settings.parse_sets(getattr(args, "set", []))))
    return settings.merge(data, settings.nest(flags))


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    return config_from_dict(given_settings(args))


def run_config(args: argparse.Namespace) -> TrainConfig:
    """The settings of this run; for ``--resume``, the run folder's recorded ones.

    A resumed run keeps what it recorded, except the length of the schedule
    (``--steps``) and where it runs (``--threads``, ``--device``: execution settings that
    do not change what is trained); any other setting given (a flag, ``--set`` or
    ``--config``) that differs from the recorded one is refused (ValueError), not silently
    dropped. It runs in the folder it was resumed from, whatever that folder's config
    recorded: a copied run folder continues as the copy, leaving the original's checkpoint
    and weights alone. A recorded config without ``pixel_sampling`` is from before that
    setting, when every run sampled bilinearly, and resumes so; one with relative paths is
    from before paths were recorded absolute (:func:`resolve_recorded`).
    """
    given_data = given_settings(args)
    config = config_from_dict(given_data)
    if args.resume:
        saved = Path(config.out) / "config.yaml"
        if not saved.exists():
            raise ValueError(f"--resume: {saved} does not exist")
        recorded = settings.read_yaml(saved, f"--resume: {saved}") or {}
        # a run recorded before the setting existed sampled its pixels bilinearly
        recorded.setdefault("pixel_sampling", "bilinear")
        recorded = resolve_recorded(config_from_dict(recorded), saved)
        changes = resume_changes(given_data, recorded)
        if changes:
            raise ValueError(
                f"--resume continues the run as {saved} records it, and these settings would "
                f"change what it trains: {'; '.join(changes)}. Only --steps, --threads and "
                "--device may change on --resume; train otherwise as a new run (another "
                "--out, --init-from its checkpoint.pt)")
        # the folder holding the checkpoint, not the one recorded; the length and where
        kept = {"out": config.out} | {name: value for name, value in
                                      settings.flatten(given_data).items()
                                      if name in ("schedule.steps", "threads", "device")}
        config = settings.load(recorded, settings.nest(kept))
    config.validate()
    return config


def run(args: argparse.Namespace) -> int:
    from fapc.train.trainer import Trainer

    try:
        if args.resume and args.force:
            raise ValueError("--resume continues the run in --out and --force deletes it: "
                             "give one of them")
        config = run_config(args)
        trainer = Trainer(config, resume=args.resume, progress=not args.no_progress,
                          force=args.force)
    except ValueError as err:  # settings; the data: a scan without usable labels, a corrupt file
        print(f"fapc train: error: {err}", file=sys.stderr)
        return 2
    result = trainer.fit()
    print(f"trained {result.steps} updates in {result.seconds:.0f} s; "
          f"final loss {result.final_loss:.4f}; best validation mIoU {result.best_miou:.4f}")
    print(f"weights: {result.best_path} (best), {result.final_path} (final)")
    return 0
