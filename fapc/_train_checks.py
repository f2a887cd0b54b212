"""Checks of ``fapc train``'s settings (:meth:`fapc.train.TrainConfig.validate`): the type
of every setting, then its range, each error naming the setting (``schedule.lr``)."""

from __future__ import annotations

import math
import re
import types
import typing
from dataclasses import fields, is_dataclass
from typing import Any, get_args, get_origin, get_type_hints

# "auto", "cpu", "cuda" or "cuda:N" (fapc.model.resolve_device)
DEVICE = re.compile(r"auto|cpu|cuda(:\d+)?")
# a YAML 1.2 float: PyYAML reads the YAML 1.1 grammar, where 1e-3 (no dot) and 1.5e3 (no
# exponent sign) are strings; a float setting given so is the number a person meant
YAML12_FLOAT = re.compile(r"[-+]?(\.[0-9]+|[0-9]+(\.[0-9]*)?)([eE][-+]?[0-9]+)?")

# integer settings: the least value each may take
AT_LEAST: dict[str, int] = {
    "schedule.steps": 1, "schedule.scenes_per_batch": 1, "schedule.frames_per_sequence": 1,
    "schedule.max_stride": 1, "schedule.points_per_frame": 1, "schedule.history_frames": 0,
    "schedule.warmup_steps": 0, "schedule.label_sample": 0,
    "data.width": 0, "data.height": 0, "data.frame_step": 1,
    "val.every": 1, "val.frame_step": 1, "val.max_frames": 1, "val.max_scans": 1,
    "val.points_per_frame": 1,
    "seed": 0, "threads": 0, "checkpoint_every": 1,
}
POSITIVE = ("schedule.lr", "schedule.grad_clip")  # finite numbers > 0
NON_NEGATIVE = ("schedule.weight_decay", "schedule.aux_weight", "schedule.class_balance",
                "schedule.outlier_weight", "augment.brightness", "augment.contrast",
                "augment.channel_gain", "augment.noise_std",
                "augment.depth_noise")  # finite numbers >= 0
SHARES = ("augment.harsh_sensor",)  # numbers in [0, 1]


def as_setting(value: Any, kind: Any) -> Any:
    """``value`` read from YAML for a setting of type ``kind``: a float setting takes an
    integer or a YAML 1.2 float string as that number; anything else is left as it is."""
    if kind is float or (get_origin(kind) in (types.UnionType, typing.Union)
                         and float in get_args(kind)):
        if _is_int(value):
            return float(value)
        if isinstance(value, str) and YAML12_FLOAT.fullmatch(value.strip()):
            return float(value)
    return value


def setting_types(cls: type) -> dict[str, Any]:
    """{field name: type} of a settings dataclass."""
    return get_type_hints(cls)


def check_types(obj: Any, where: str = "") -> None:
    """ValueError naming the first setting of ``obj`` (a settings dataclass, nested ones
    included) whose value is not of its type."""
    hints = get_type_hints(type(obj))
    for f in fields(obj):
        value, name = getattr(obj, f.name), where + f.name
        if is_dataclass(value):
            check_types(value, name + ".")
        elif not _fits(value, hints[f.name]):
            raise ValueError(f"{name} must be {_describe(hints[f.name])}, got {value!r}")


def check_ranges(obj: Any) -> None:
    """ValueError naming the first number setting out of its range."""
    for name, least in AT_LEAST.items():
        value = _get(obj, name)
        if value < least:
            raise ValueError(f"{name} must be >= {least}, got {value}")
    for name in POSITIVE:
        value = _get(obj, name)
        if not (math.isfinite(value) and value > 0):
            raise ValueError(f"{name} must be a finite number > 0, got {value}")
    for name in NON_NEGATIVE:
        value = _get(obj, name)
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"{name} must be a finite number >= 0, got {value}")
    for name in SHARES:
        value = _get(obj, name)
        if not 0 <= value <= 1:
            raise ValueError(f"{name} must be a number in [0, 1], got {value}")
    if not DEVICE.fullmatch(obj.device):
        raise ValueError(f"device must be 'auto', 'cpu', 'cuda' or 'cuda:N', got {obj.device!r}")


def check_resumed(resumed: list) -> None:
    """ValueError unless ``resumed`` is a list of {at_step, from_steps, steps} of integers
    >= 0 in the order of their at_step."""
    last, keys = 0, ("at_step", "from_steps", "steps")
    for i, entry in enumerate(resumed):
        if (not isinstance(entry, dict) or sorted(entry) != sorted(keys)
                or not all(_is_int(entry[k]) and entry[k] >= 0 for k in keys)):
            raise ValueError(f"resumed[{i}] must hold integers >= 0 at_step, from_steps "
                             f"and steps, got {entry!r}")
        if entry["at_step"] < last:
            raise ValueError(f"resumed[{i}].at_step {entry['at_step']} is before the "
                             f"previous resume's ({last})")
        last = entry["at_step"]


def _get(obj: Any, name: str) -> Any:
    for key in name.split("."):
        obj = getattr(obj, key)
    return obj


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _fits(value: Any, kind: Any) -> bool:
    if kind is Any:
        return True
    if kind is float:
        return _is_int(value) or isinstance(value, float)
    if kind is int:
        return _is_int(value)
    if kind is type(None):
        return value is None
    origin = get_origin(kind)
    if origin in (types.UnionType, typing.Union):
        return any(_fits(value, k) for k in get_args(kind))
    if origin is list:
        return isinstance(value, list | tuple) and all(_fits(v, get_args(kind)[0])
                                                       for v in value)
    if origin is dict:
        return isinstance(value, dict)
    return isinstance(value, kind)


def _describe(kind: Any) -> str:
    words = {float: "a number", int: "an integer", bool: "true or false", str: "a string",
             type(None): "null"}
    if kind in words:
        return words[kind]
    origin = get_origin(kind)
    if origin in (types.UnionType, typing.Union):
        return " or ".join(_describe(k) for k in get_args(kind))
    if origin is list:
        return f"a list of {_describe(get_args(kind)[0]).removeprefix('a ')}s"
    if origin is dict:
        return "a mapping"
    return getattr(kind, "__name__", str(kind))
