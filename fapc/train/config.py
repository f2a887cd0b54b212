"""The settings of ``fapc train`` (:class:`TrainConfig`) and how a run folder records them.

Each weight update sees ``scenes_per_batch`` scans x ``frames_per_sequence`` consecutive
frames (paper section 3.3). Settings come from these dataclasses' defaults, a YAML file
(``--config``), ``--set key=value`` and flags, in that order, read by the one settings
loader (:mod:`fapc.config`); the run folder records all of them in ``config.yaml``, with
its paths absolute, and ``--resume`` reads them back (:func:`resume_changes`).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from fapc.config import (
    Count,
    Fraction,
    NonNegative,
    Positive,
    PositiveInt,
    check,
    choices,
    flatten,
    load,
    nest,
    sized,
    to_dict,
)
from fapc.pipeline.types import NEIGHBOURHOODS, PIXEL_SAMPLINGS, Neighbourhood, PixelSampling

Preset = Literal["light", "paper"]  # fapc.model.ModelConfig.preset's names
PRESETS = choices(Preset)
DEVICE = re.compile(r"auto|cpu|cuda(:\d+)?")  # as fapc.model.resolve_device reads it
__all__ = ["NEIGHBOURHOODS", "PIXEL_SAMPLINGS", "PRESETS", "TrainConfig"]


@dataclass(frozen=True)
class DataConfig:
    train: str = ""  # a scan folder or a folder of scans (ScanNet export, .sens, TUM)
    val: str = ""  # held-out scans for the validation mIoU ("" = none)
    width: Count = 160  # training frames are resized to width x height (0 = as stored)
    height: Count = 120
    frame_step: PositiveInt = 1  # keep every n-th frame of each scan
    # what ScanNet label images hold (train and val): scannetv2-labels.combined.tsv
    # (ScanNet ids, as ScanNet's own exports), "nyu40", or None to find out per scan
    # (fapc data synth scans are NYU40; others need that file in or up to 2 levels above)
    label_map: str | None = None

    def __post_init__(self) -> None:
        check(self, "data.")
        sized(self, "data.")


@dataclass(frozen=True)
class ScheduleConfig:
    steps: PositiveInt = 1200  # weight updates
    scenes_per_batch: PositiveInt = 4  # scans per update (paper 8)
    frames_per_sequence: PositiveInt = 8  # consecutive frames per scan per update (paper 8)
    max_stride: PositiveInt = 3  # frames between sequence frames drawn in 1..max_stride
    # up to this many earlier frames (drawn in 0..history_frames per update, same stride)
    # are fused into each scan's map without a loss before the sequence, so the trained
    # frames meet maps as long-lived as at test time: points seen dozens of times, their
    # 2D features max-pooled over all those views. 0 = every sequence starts on an empty map
    history_frames: Count = 0
    points_per_frame: PositiveInt = 2048  # sampled pixels per training frame (paper 4096)
    lr: Positive = 2e-3  # AdamW peak learning rate (linear warm-up, cosine decay)
    warmup_steps: Count = 30
    weight_decay: NonNegative = 1e-4
    aux_weight: NonNegative = 0.5  # weight of the per-pixel 2D loss on the encoder (0 = off)
    grad_clip: Positive = 5.0  # max gradient norm
    # class weights of both losses: (pixel frequency / median)^-class_balance, measured on
    # label_sample training frames, clipped to [0.1, 10]; 0 = unweighted
    class_balance: NonNegative = 0.5
    label_sample: Count = 64
    # keep the 2D encoder (and its aux head) as initialised: only the point convolution
    # and the classifier train, on the encoder's features in eval mode
    freeze_encoder: bool = False
    # outlier exposure (Hendrycks et al. 2019) on things that are not the 20 classes: the
    # sampled pixels whose NYU40 id is outside them (fapc.data.labels.OUTSIDE_NYU40_IDS:
    # monitors, lamps, plants, boxes, bags, people, ceilings ...) get a cross-entropy to
    # the uniform distribution, this many times the point loss's weight (and the 2D
    # head's pixels, times aux_weight); 0 = off: they are ignored, as every label outside
    # the 20 classes always was
    outlier_weight: NonNegative = 0.0

    def __post_init__(self) -> None:
        check(self, "schedule.")


@dataclass(frozen=True)
class AugmentConfig:
    brightness: NonNegative = 0.25  # colour scaled by 1 +- this (per sequence)
    contrast: NonNegative = 0.25  # contrast about the mean scaled by 1 +- this
    channel_gain: NonNegative = 0.1  # per-channel gain 1 +- this
    noise_std: NonNegative = 3.0  # additive Gaussian colour noise, 0..255 units
    depth_noise: NonNegative = 0.005  # multiplicative depth noise (std, fraction)
    # share of the training sequences that get the harsh sensor's effects on top of their
    # frames (SensorConfig.harsh(): quantised depth, flying pixels, edge, dark, shiny and
    # grazing dropout, exposure, white balance, blur, shot noise, misregistration, JPEG;
    # fapc.train.data.harsh_frame); 0 = off
    harsh_sensor: Fraction = 0.0

    def __post_init__(self) -> None:
        check(self, "augment.")


@dataclass(frozen=True)
class ValConfig:
    every: PositiveInt = 100  # validate every n updates (and at the end)
    frame_step: PositiveInt = 4  # every n-th frame of each held-out scan
    max_frames: PositiveInt = 40  # frames per held-out scan
    max_scans: PositiveInt = 4
    points_per_frame: PositiveInt = 4096

    def __post_init__(self) -> None:
        check(self, "val.")


@dataclass(frozen=True)
class TrainConfig:
    preset: Preset = "light"  # model preset: "light" or "paper"
    model: dict[str, Any] = field(default_factory=dict)  # ModelConfig overrides
    data: DataConfig = field(default_factory=DataConfig)
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    val: ValConfig = field(default_factory=ValConfig)
    out: str = "runs/light"  # run folder
    seed: Count = 0  # batches, augmentation and initialisation are functions of it
    device: str = "auto"  # "auto", "cpu" or "cuda"
    # torch CPU threads (0 = torch's default); 1 because 2 threads ran 10x slower on the
    # shared, oversubscribed 2-core dev machine
    threads: Count = 1
    checkpoint_every: PositiveInt = 25  # updates between checkpoints
    # start from these weights (a weights file or a run's checkpoint.pt); parameters the
    # file lacks (a module added since) keep their initialisation
    init_from: str = ""
    # parameter-name prefixes that keep their fresh initialisation when loading init_from
    # (["point_conv", "classifier"]: a new 3D head on a trained encoder)
    init_skip: list[str] = field(default_factory=list)
    # neighbourhood of the point convolution while training and validating: "octree"
    # n-rings (the paper) or "euclidean" kNN (the paper trains that variant on its own)
    neighbourhood: Neighbourhood = "octree"
    # the two fusions while training and validating (SegmenterConfig switches): false trains
    # an ablation on its own, as the paper's table 3 compares them
    fusion_2d3d: bool = True
    fusion_f2f: bool = True
    # a sampled pixel's 2D feature while training and validating (SegmenterConfig's):
    # "depth" or "bilinear" (the shipped weights, trained before "depth" existed)
    pixel_sampling: PixelSampling = "depth"
    # the run's resumes, appended by --resume: at update at_step, schedule.steps went from
    # from_steps to steps. Each update's learning rate follows the schedule length in force
    # when it was trained (a longer schedule restarts the cosine warm), and the old end
    # was validated, so a new run from this file retraces the resumed one
    resumed: list[dict[str, int]] = field(default_factory=list)

    def __post_init__(self) -> None:
        check(self)
        if not DEVICE.fullmatch(self.device):
            raise ValueError(f"device must be 'auto', 'cpu', 'cuda' or 'cuda:N', got "
                             f"{self.device!r}")
        if self.init_skip and not self.init_from:
            raise ValueError("init_skip needs init_from")
        _check_resumed(self.resumed)

    def validate(self) -> None:
        """What a run needs beyond well-formed settings: scans to train on."""
        if not self.data.train:
            raise ValueError("data.train is required (--data)")


def _check_resumed(resumed: list) -> None:
    """ValueError unless ``resumed`` is a list of {at_step, from_steps, steps} of integers
    >= 0 in the order of their at_step."""
    last, keys = 0, ("at_step", "from_steps", "steps")
    for i, entry in enumerate(resumed):
        if (not isinstance(entry, dict) or sorted(entry) != sorted(keys)
                or not all(type(entry[k]) is int and entry[k] >= 0 for k in keys)):
            raise ValueError(f"resumed[{i}] must hold integers >= 0 at_step, from_steps "
                             f"and steps, got {entry!r}")
        if entry["at_step"] < last:
            raise ValueError(f"resumed[{i}].at_step {entry['at_step']} is before the "
                             f"previous resume's ({last})")
        last = entry["at_step"]


def config_from_dict(data: dict[str, Any]) -> TrainConfig:
    """A TrainConfig from nested dicts (a YAML file); ValueError naming the setting for an
    unknown key or a bad value."""
    return load(TrainConfig, data or {})


# what --resume may change: the length of the schedule, and where the run runs and writes
RESUMABLE = ("schedule.steps", "threads", "device", "out")


def resume_changes(given: dict[str, Any], recorded: TrainConfig) -> list[str]:
    """The given settings that differ from a run's recorded ones, other than
    :data:`RESUMABLE`, as "name: given (recorded ...)" (each read as its type; paths
    compared absolute)."""
    typed, old = (flatten(to_dict(c)) for c in (config_from_dict(given), recorded))
    changes = []
    for name, value in flatten(given).items():
        value = typed.get(name, value)  # read as its type
        if name in PATHS and _is_path(name, value):
            value = os.path.abspath(value)
        if name not in RESUMABLE and value != old.get(name, _MISSING):
            shown = f"recorded {old[name]!r}" if name in old else "not recorded"
            changes.append(f"{name}: {value!r} ({shown})")
    return changes


_MISSING = object()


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


PATHS = ("data.train", "data.val", "data.label_map", "init_from", "out")  # files, folders


def _is_path(name: str, value: Any) -> bool:
    if not isinstance(value, str) or not value:
        return False
    return not (name == "data.label_map" and value.lower() == "nyu40")


def absolute_paths(config: TrainConfig) -> TrainConfig:
    """A copy whose paths (``data.train``, ``data.val``, a ``data.label_map`` file,
    ``init_from``, ``out``) are absolute, resolved against the current folder: the
    recorded config.yaml then names the same files wherever it is read from (``--resume``
    from another folder, the held-out check of ``fapc evaluate``)."""
    values = flatten(to_dict(config))
    return load(config, nest({name: os.path.abspath(values[name]) for name in PATHS
                              if _is_path(name, values[name])}))


def resolve_recorded(config: TrainConfig, config_file: Path) -> TrainConfig:
    """``config`` with the relative paths of a config.yaml that recorded them as typed
    (runs before paths were recorded absolute) resolved: relative to the folder the run
    trained in (:func:`trained_in`), else to the current folder, else to the run folder.
    ValueError naming the setting when a training path is found in none of them; a
    missing ``init_from`` (not needed to resume) stays as recorded."""
    run, values = config_file.parent, flatten(to_dict(config))
    base = trained_in(run, config.out) if config.out else None
    found_at = {}
    for name in PATHS[:4]:
        value = values[name]
        if not _is_path(name, value) or Path(value).is_absolute():
            continue
        tried = [b / value for b in (base, Path.cwd(), run) if b is not None]
        found = next((p for p in tried if p.exists()), None)
        if found is not None:
            found_at[name] = os.path.abspath(found)
        elif name != "init_from":
            raise ValueError(f"{config_file} records {name} {value!r} relative to the folder "
                             f"the run was started in, and it is not at "
                             f"{', '.join(map(str, dict.fromkeys(tried)))}: write its "
                             "absolute path into config.yaml")
    return load(config, nest(found_at))
