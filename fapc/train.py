"""``fapc train``: train the networks on sequences of consecutive frames (paper section 3.3).

Each weight update sees ``scenes_per_batch`` scans x ``frames_per_sequence`` consecutive
frames; every scan keeps its own map from frame to frame (stored features detached),
the losses of the whole sequence are accumulated and the weights updated after it
(the paper: 8 scenes x 8 frames). Settings come from the dataclasses below, a YAML file
(``--config``) and flags, in that order; the run folder records all of them in
``config.yaml`` and holds ``checkpoint.pt`` (``--resume``), ``best.pt``, ``final.pt``
and ``log.jsonl``.
"""

from __future__ import annotations

import argparse
import copy
import os
import sys
from dataclasses import asdict, dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any

import yaml

# as fapc.pipeline.types and fapc.model.ModelConfig.preset (not imported: no torch)
NEIGHBOURHOODS = ("octree", "euclidean")
PRESETS = ("light", "paper")
PIXEL_SAMPLINGS = ("bilinear", "depth")


@dataclass
class DataConfig:
    train: str = ""  # a scan folder or a folder of scans (ScanNet export, .sens, TUM)
    val: str = ""  # held-out scans for the validation mIoU ("" = none)
    width: int = 160  # training frames are resized to width x height (0 = as stored)
    height: int = 120
    frame_step: int = 1  # keep every n-th frame of each scan
    # what ScanNet label images hold (train and val): scannetv2-labels.combined.tsv
    # (ScanNet ids, as ScanNet's own exports), "nyu40", or None to find out per scan
    # (fapc data synth scans are NYU40; others need that file in or up to 2 levels above)
    label_map: str | None = None


@dataclass
class ScheduleConfig:
    steps: int = 1200  # weight updates
    scenes_per_batch: int = 4  # scans per update (paper 8)
    frames_per_sequence: int = 8  # consecutive frames per scan per update (paper 8)
    max_stride: int = 3  # frames between sequence frames drawn in 1..max_stride
    # up to this many earlier frames (drawn in 0..history_frames per update, same stride)
    # are fused into each scan's map without a loss before the sequence, so the trained
    # frames meet maps as long-lived as at test time: points seen dozens of times, their
    # 2D features max-pooled over all those views. 0 = every sequence starts on an empty map
    history_frames: int = 0
    points_per_frame: int = 2048  # sampled pixels per training frame (paper 4096)
    lr: float = 2e-3  # AdamW peak learning rate (linear warm-up, cosine decay)
    warmup_steps: int = 30
    weight_decay: float = 1e-4
    aux_weight: float = 0.5  # weight of the per-pixel 2D loss on the encoder (0 = off)
    grad_clip: float = 5.0  # max gradient norm
    # class weights of both losses: (pixel frequency / median)^-class_balance, measured on
    # label_sample training frames, clipped to [0.1, 10]; 0 = unweighted
    class_balance: float = 0.5
    label_sample: int = 64
    # keep the 2D encoder (and its aux head) as initialised: only the point convolution
    # and the classifier train, on the encoder's features in eval mode
    freeze_encoder: bool = False
    # outlier exposure (Hendrycks et al. 2019) on things that are not the 20 classes: the
    # sampled pixels whose NYU40 id is outside them (fapc.data.labels.OUTSIDE_NYU40_IDS:
    # monitors, lamps, plants, boxes, bags, people, ceilings ...) get a cross-entropy to
    # the uniform distribution, this many times the point loss's weight (and the 2D
    # head's pixels, times aux_weight); 0 = off: they are ignored, as every label outside
    # the 20 classes always was
    outlier_weight: float = 0.0


@dataclass
class AugmentConfig:
    brightness: float = 0.25  # colour scaled by 1 +- this (per sequence)
    contrast: float = 0.25  # contrast about the mean scaled by 1 +- this
    channel_gain: float = 0.1  # per-channel gain 1 +- this
    noise_std: float = 3.0  # additive Gaussian colour noise, 0..255 units
    depth_noise: float = 0.005  # multiplicative depth noise (std, fraction)
    # share of the training sequences that get the harsh sensor's effects on top of their
    # frames (SensorConfig.harsh(): quantised depth, flying pixels, edge, dark, shiny and
    # grazing dropout, exposure, white balance, blur, shot noise, misregistration, JPEG;
    # fapc._train_data.harsh_frame); 0 = off
    harsh_sensor: float = 0.0


@dataclass
class ValConfig:
    every: int = 100  # validate every n updates (and at the end)
    frame_step: int = 4  # every n-th frame of each held-out scan
    max_frames: int = 40  # frames per held-out scan
    max_scans: int = 4
    points_per_frame: int = 4096


@dataclass
class TrainConfig:
    preset: str = "light"  # model preset: "light" or "paper"
    model: dict[str, Any] = field(default_factory=dict)  # ModelConfig overrides
    data: DataConfig = field(default_factory=DataConfig)
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    val: ValConfig = field(default_factory=ValConfig)
    out: str = "runs/light"  # run folder
    seed: int = 0  # batches, augmentation and initialisation are functions of it
    device: str = "auto"  # "auto", "cpu" or "cuda"
    # torch CPU threads (0 = torch's default); 1 because 2 threads ran 10x slower on the
    # shared, oversubscribed 2-core dev machine
    threads: int = 1
    checkpoint_every: int = 25  # updates between checkpoints
    # start from these weights (a weights file or a run's checkpoint.pt); parameters the
    # file lacks (a module added since) keep their initialisation
    init_from: str = ""
    # parameter-name prefixes that keep their fresh initialisation when loading init_from
    # (["point_conv", "classifier"]: a new 3D head on a trained encoder)
    init_skip: list[str] = field(default_factory=list)
    # neighbourhood of the point convolution while training and validating: "octree"
    # n-rings (the paper) or "euclidean" kNN (the paper trains that variant on its own)
    neighbourhood: str = "octree"
    # the two fusions while training and validating (SegmenterConfig switches): false trains
    # an ablation on its own, as the paper's table 3 compares them
    fusion_2d3d: bool = True
    fusion_f2f: bool = True
    # a sampled pixel's 2D feature while training and validating (SegmenterConfig's):
    # "depth" or "bilinear" (the shipped weights, trained before "depth" existed)
    pixel_sampling: str = "depth"
    # the run's resumes, appended by --resume: at update at_step, schedule.steps went from
    # from_steps to steps. Each update's learning rate follows the schedule length in force
    # when it was trained (a longer schedule restarts the cosine warm), and the old end
    # was validated, so a new run from this file retraces the resumed one
    resumed: list[dict[str, int]] = field(default_factory=list)

    def validate(self) -> None:
        """ValueError naming the first setting of a wrong type or out of its range."""
        from fapc import _train_checks as checks

        checks.check_types(self)
        checks.check_ranges(self)
        if not self.data.train:
            raise ValueError("data.train is required (--data)")
        if self.preset not in PRESETS:
            raise ValueError(f"preset must be one of {PRESETS}, got {self.preset!r}")
        if self.neighbourhood not in NEIGHBOURHOODS:
            raise ValueError(f"neighbourhood must be one of {NEIGHBOURHOODS}, "
                             f"got {self.neighbourhood!r}")
        if self.pixel_sampling not in PIXEL_SAMPLINGS:
            raise ValueError(f"pixel_sampling must be one of {PIXEL_SAMPLINGS}, "
                             f"got {self.pixel_sampling!r}")
        if self.init_skip and not self.init_from:
            raise ValueError("init_skip needs init_from")
        if (self.data.width == 0) != (self.data.height == 0):
            raise ValueError("data.width and data.height must both be 0 or both > 0")
        checks.check_resumed(self.resumed)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def config_from_dict(data: dict[str, Any]) -> TrainConfig:
    """A TrainConfig from nested dicts (a YAML file); unknown keys raise ValueError."""
    return _build(TrainConfig, data or {}, "train")


def _build(cls: type, data: dict[str, Any], where: str) -> Any:
    from fapc._train_checks import as_setting, setting_types

    if not isinstance(data, dict):
        raise ValueError(f"{where} must be a mapping of settings, got {data!r}")
    known = {f.name: f for f in fields(cls)}
    unknown = set(data) - set(known)
    if unknown:
        raise ValueError(f"unknown {where} setting(s): {sorted(unknown)}")
    default, kinds = cls(), setting_types(cls)
    values = {}
    for name, value in data.items():
        current = getattr(default, name)
        values[name] = (_build(type(current), value, f"{where}.{name}")
                        if is_dataclass(current) else as_setting(value, kinds[name]))
    return cls(**values)


# flag -> (section, field)
FLAGS: dict[str, tuple[str | None, str, type]] = {
    "data": ("data", "train", str), "val_data": ("data", "val", str),
    "label_map": ("data", "label_map", str),
    "width": ("data", "width", int), "height": ("data", "height", int),
    "steps": ("schedule", "steps", int), "scenes": ("schedule", "scenes_per_batch", int),
    "frames": ("schedule", "frames_per_sequence", int),
    "history": ("schedule", "history_frames", int),
    "points": ("schedule", "points_per_frame", int), "lr": ("schedule", "lr", float),
    "aux_weight": ("schedule", "aux_weight", float), "val_every": ("val", "every", int),
    "preset": (None, "preset", str), "out": (None, "out", str), "seed": (None, "seed", int),
    "device": (None, "device", str), "threads": (None, "threads", int),
    "init_from": (None, "init_from", str), "neighbourhood": (None, "neighbourhood", str),
    "pixel_sampling": (None, "pixel_sampling", str),
    "outlier_weight": ("schedule", "outlier_weight", float),
    "harsh_sensor": ("augment", "harsh_sensor", float),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, help="YAML file of settings (see fapc/train.py)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --out from its checkpoint.pt")
    parser.add_argument("--force", action="store_true",
                        help="start a new run in --out even though it holds one: that run's "
                        "config.yaml, checkpoint.pt, log.jsonl, best.pt and final.pt are "
                        "deleted (without it such a folder is refused)")
    parser.add_argument("--no-progress", action="store_true", help="no tqdm progress bar")
    for flag, (section, name, kind) in FLAGS.items():
        where = f"{section}.{name}" if section else name
        parser.add_argument(f"--{flag.replace('_', '-')}", dest=flag, type=kind, default=None,
                            help=f"sets {where}")


def given_settings(args: argparse.Namespace) -> dict[str, Any]:
    """The settings the command line gives, as nested dicts: the ``--config`` file's,
    then the flags over them (the defaults are not in it)."""
    data: dict[str, Any] = {}
    if args.config is not None:
        data = yaml.safe_load(args.config.read_text()) or {}
        if not isinstance(data, dict):
            raise ValueError(f"--config {args.config}: expected a mapping of settings, got "
                             f"a {type(data).__name__}")
    for flag, (section, name, _) in FLAGS.items():
        value = getattr(args, flag, None)
        if value is None:
            continue
        if section is None:
            data[name] = value
        else:
            data.setdefault(section, {})[name] = value
    return data


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    return config_from_dict(given_settings(args))


# what --resume may change: the length of the schedule, and where the run runs and writes
RESUMABLE = ("schedule.steps", "threads", "device", "out")
_MISSING = object()


def _leaves(data: dict[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    """("section.name", value) of every setting in nested dicts."""
    found = []
    for key, value in data.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            found += _leaves(value, name + ".")
        else:
            found.append((name, value))
    return found


def _recorded(config: TrainConfig, name: str) -> Any:
    node: Any = config
    for key in name.split("."):
        node = node.get(key, _MISSING) if isinstance(node, dict) else getattr(node, key,
                                                                              _MISSING)
        if node is _MISSING:
            break
    return node


def resume_changes(given: dict[str, Any], recorded: TrainConfig) -> list[str]:
    """The given settings that differ from a run's recorded ones, other than
    :data:`RESUMABLE`, as "name: given (recorded ...)" (paths compared absolute)."""
    paths = {name for _, _, name in _path_settings(recorded)}
    changes = []
    for name, value in _leaves(given):
        if name in RESUMABLE:
            continue
        if name in paths and _is_path(name, value):
            value = os.path.abspath(value)
        old = _recorded(recorded, name)
        if _plain_value(value) != _plain_value(old):
            shown = "not recorded" if old is _MISSING else f"recorded {old!r}"
            changes.append(f"{name}: {value!r} ({shown})")
    return changes


def _plain_value(value: Any) -> Any:
    if isinstance(value, list | tuple):
        return [_plain_value(v) for v in value]
    return value


def trained_in(run_folder: str | Path, out: str) -> Path | None:
    """The folder ``fapc train`` ran in, from a run folder and the ``out`` it recorded
    relative to that folder (``runs/a`` recorded by ``/work/runs/a``: ``/work``); None when
    ``out`` is absolute or is not how the run folder's path ends (a moved or copied run)."""
    rel = Path(os.path.normpath(out))
    if rel.is_absolute() or ".." in rel.parts:
        return None
    run = Path(os.path.abspath(run_folder))
    if not rel.parts:
        return run
    if run.parts[-len(rel.parts):] != rel.parts:
        return None
    return Path(*run.parts[: -len(rel.parts)])


def _path_settings(config: TrainConfig) -> list[tuple[Any, str, str]]:
    """(owner, attribute, setting name) of every setting that holds a file or folder."""
    return [(config.data, "train", "data.train"), (config.data, "val", "data.val"),
            (config.data, "label_map", "data.label_map"), (config, "init_from", "init_from"),
            (config, "out", "out")]


def _is_path(name: str, value: Any) -> bool:
    if not isinstance(value, str) or not value:
        return False
    return not (name == "data.label_map" and value.lower() == "nyu40")


def absolute_paths(config: TrainConfig) -> TrainConfig:
    """A copy whose paths (``data.train``, ``data.val``, a ``data.label_map`` file,
    ``init_from``, ``out``) are absolute, resolved against the current folder: the
    recorded config.yaml then names the same files wherever it is read from (``--resume``
    from another folder, the held-out check of ``fapc evaluate``)."""
    config = copy.deepcopy(config)
    for owner, attr, name in _path_settings(config):
        value = getattr(owner, attr)
        if _is_path(name, value):
            setattr(owner, attr, os.path.abspath(value))
    return config


def resolve_recorded(config: TrainConfig, config_file: Path) -> None:
    """Resolve, in place, the relative paths of a config.yaml that recorded them as typed
    (runs before paths were recorded absolute): relative to the folder the run trained in
    (:func:`trained_in`), else to the current folder, else to the run folder. ValueError
    naming the setting when a training path is found in none of them; a missing
    ``init_from`` (not needed to resume) stays as recorded."""
    run = config_file.parent
    base = trained_in(run, config.out) if isinstance(config.out, str) and config.out else None
    for owner, attr, name in _path_settings(config)[:4]:
        value = getattr(owner, attr)
        if not _is_path(name, value) or Path(value).is_absolute():
            continue
        tried = [b / value for b in (base, Path.cwd(), run) if b is not None]
        found = next((p for p in tried if p.exists()), None)
        if found is not None:
            setattr(owner, attr, os.path.abspath(found))
        elif name != "init_from":
            raise ValueError(f"{config_file} records {name} {value!r} relative to the folder "
                             f"the run was started in, and it is not at "
                             f"{', '.join(map(str, dict.fromkeys(tried)))}: write its "
                             "absolute path into config.yaml")


def run_config(args: argparse.Namespace) -> TrainConfig:
    """The settings of this run; for ``--resume``, the run folder's recorded ones.

    A resumed run keeps what it recorded, except the length of the schedule
    (``--steps``) and where it runs (``--threads``, ``--device``: execution settings that
    do not change what is trained); any other setting given (a flag or ``--config``) that
    differs from the recorded one is refused (ValueError), not silently dropped. It runs
    in the folder it was resumed from, whatever that folder's config recorded: a copied
    run folder continues as the copy, leaving the original's checkpoint and weights alone.
    A recorded config without ``pixel_sampling`` is from before that setting, when every
    run sampled bilinearly, and resumes so; one with relative paths is from before paths
    were recorded absolute (:func:`resolve_recorded`).
    """
    settings = given_settings(args)
    config = config_from_dict(settings)
    if args.resume:
        saved = Path(config.out) / "config.yaml"
        if not saved.exists():
            raise ValueError(f"--resume: {saved} does not exist")
        given = config
        recorded = yaml.safe_load(saved.read_text()) or {}
        # a run recorded before the setting existed sampled its pixels bilinearly
        recorded.setdefault("pixel_sampling", "bilinear")
        config = config_from_dict(recorded)
        resolve_recorded(config, saved)
        changes = resume_changes(settings, config)
        if changes:
            raise ValueError(
                f"--resume continues the run as {saved} records it, and these settings would "
                f"change what it trains: {'; '.join(changes)}. Only --steps, --threads and "
                "--device may change on --resume; train otherwise as a new run (another "
                "--out, --init-from its checkpoint.pt)")
        config.out = given.out  # the folder holding the checkpoint, not the one recorded
        if _given(settings, "schedule.steps"):
            config.schedule.steps = given.schedule.steps
        if _given(settings, "threads"):
            config.threads = given.threads
        if _given(settings, "device"):
            config.device = given.device
    config.validate()
    return config


def _given(settings: dict[str, Any], name: str) -> bool:
    return name in dict(_leaves(settings))


def run(args: argparse.Namespace) -> int:
    from fapc._training import Trainer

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
