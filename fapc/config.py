"""One typed configuration system: mappings -> frozen dataclasses, every value checked.

A settings class is a frozen dataclass of typed, commented fields whose
``__post_init__`` calls :func:`check`: ``Literal`` choices, ranges in the type
(``PositiveInt``, ``Annotated[float, Between(0, 1)]``), finite numbers, ``X | None``,
tuples, nested settings. :func:`load` builds one from a nested mapping (a YAML or JSON
file, the environment with :func:`env_settings`, ``--set key=value`` with
:func:`parse_sets`, flags), merged first with :func:`merge` so rules across settings hold
for the result. An unknown key is refused and every error names the setting's dotted path
(``segmenter.render must be one of ('surface', 'splat'), got 'x'``). Values given as
:class:`Text` (the environment, ``--set``) are read as their field's type; values from a
file must already be of it (an integer is taken for a float).
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import json
import math
import numbers
import re
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields, is_dataclass
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar, get_args, get_origin

import yaml

T = TypeVar("T")


# ---------------------------------------------------------------- ranges in the type

@dataclass(frozen=True)
class Between:
    """A number in ``low..high`` (either end ``None``: open); ``above``: strictly above
    ``low``."""

    low: float | None = None
    high: float | None = None
    above: bool = False

    def holds(self, value: float) -> bool:
        if self.low is not None and (value <= self.low if self.above else value < self.low):
            return False
        return self.high is None or value <= self.high

    def text(self, numbers: bool = False) -> str:
        """The range in words: ``>= 1``, ``in 0..65535``; of ``numbers`` (floats): ``a
        finite number >= 0``, ``a number in [0, 1]``."""
        low, high = ("" if v is None else str(int(v)) if float(v).is_integer() else f"{v:g}"
                     for v in (self.low, self.high))
        if self.low is None:
            return f"at most {high}" if not numbers else f"a finite number at most {high}"
        if self.high is None:
            bound = f"{'>' if self.above else '>='} {low}"
            return f"a finite number {bound}" if numbers else bound
        return f"a number in [{low}, {high}]" if numbers else f"in {low}..{high}"


PositiveInt = Annotated[int, Between(1)]  # 1, 2, ...
Count = Annotated[int, Between(0)]  # 0, 1, 2, ...
Positive = Annotated[float, Between(0, above=True)]  # a finite number > 0
NonNegative = Annotated[float, Between(0)]  # a finite number >= 0
Fraction = Annotated[float, Between(0, 1)]
Port = Annotated[int, Between(0, 65535)]


choices = get_args  # the values of a Literal type: choices(Render) == ("surface", "splat")


# ---------------------------------------------------------------- checking values

@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls, include_extras=True)


def _is_int(value: Any) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def _strip(kind: Any) -> tuple[Any, tuple[Any, ...]]:
    """(the type, its constraints) of a possibly ``Annotated`` type."""
    if get_origin(kind) is Annotated:
        base, *extra = get_args(kind)
        return base, tuple(extra)
    return kind, ()


def _is_union(kind: Any) -> bool:
    return get_origin(kind) in (types.UnionType, typing.Union)


def describe(kind: Any) -> str:
    """What a value of ``kind`` must be, in words ("an integer", "one of ('a', 'b')");
    its range is :meth:`Between.text`'s."""
    kind = _strip(kind)[0]
    words = {float: "a number", int: "an integer", bool: "true or false", str: "a string",
             type(None): "null", Any: "anything"}
    if kind in words:
        return words[kind]
    origin = get_origin(kind)
    if origin is Literal:
        return f"one of {get_args(kind)!r}"
    if _is_union(kind):
        return " or ".join(describe(k) for k in get_args(kind))
    if origin in (list, tuple):
        args = [a for a in get_args(kind) if a is not Ellipsis]
        count = "" if Ellipsis in get_args(kind) or origin is list else f"{len(args)} "
        item = describe(args[0]) if args else "anything"
        for one, many in (("an integer", "integers"), ("a number", "numbers"),
                          ("a string", "strings")):
            item = item.replace(one, many, 1)
        return f"a list of {count}{item}"
    if origin is dict or kind is dict:
        return "a mapping"
    return getattr(kind, "__name__", str(kind))


def fits(value: Any, kind: Any) -> bool:
    """Whether ``value`` is of ``kind`` (a float finite, ranges included)."""
    kind, extra = _strip(kind)
    finite = kind is not float or (_is_number(value) and math.isfinite(value))
    return _fits_type(value, kind) and finite and all(c.holds(value) for c in _ranges(extra))


def _ranges(extra: tuple[Any, ...]) -> list[Between]:
    return [c for c in extra if isinstance(c, Between)]


_SCALARS = {Any: lambda v: True, float: _is_number, int: _is_int,
            bool: lambda v: isinstance(v, bool), type(None): lambda v: v is None}


def _fits_type(value: Any, kind: Any) -> bool:
    """Whether ``value`` is of the kind ``kind`` (a float: any number; no ranges)."""
    origin = get_origin(kind)
    if kind in _SCALARS:
        return _SCALARS[kind](value)
    if origin is Literal:
        return any(value == c and isinstance(value, type(c)) for c in get_args(kind))
    if _is_union(kind):
        return any(fits(value, k) for k in get_args(kind))
    if origin in (list, tuple):
        return isinstance(value, list | tuple) and _items_fit(value, get_args(kind))
    return isinstance(value, Mapping) if dict in (origin, kind) else isinstance(value, kind)


def _items_fit(value: Sequence[Any], args: tuple[Any, ...]) -> bool:
    if not args:
        return True
    if Ellipsis in args or len(args) == 1:
        return all(fits(v, args[0]) for v in value)
    return len(value) == len(args) and all(fits(v, k) for v, k in zip(value, args, strict=True))


def problem(value: Any, kind: Any) -> str | None:
    """What is wrong with ``value`` as a ``kind`` ("must be >= 1"), None when nothing."""
    base, extra = _strip(kind)
    if _is_union(base):
        others = [k for k in get_args(base) if k is not type(None)]
        if fits(value, base):
            return None
        if value is not None and len(others) == 1 and _fits_type(value, _strip(others[0])[0]):
            return problem(value, others[0])  # X | None given an X: X's own problem
        return f"must be {describe(base)}"
    if not _fits_type(value, base):
        return f"must be {describe(base)}"
    numbers = base is float
    if numbers and not math.isfinite(value):
        ranges = " and ".join(c.text(numbers) for c in _ranges(extra))
        return f"must be {ranges or 'a finite number'}"
    broken = next((c for c in _ranges(extra) if not c.holds(value)), None)
    return None if broken is None else f"must be {broken.text(numbers)}"


def check(obj: Any, where: str = "") -> None:
    """``ValueError`` naming the first field of settings dataclass ``obj`` whose value is not
    of its type: ``points_per_frame must be >= 1, got 0`` (``where`` before the name: the
    section a class always stands in). A float field must be finite (NaN passes every
    comparison; no setting has a use for infinity)."""
    hints = _hints(type(obj))
    for f in fields(obj):
        value = getattr(obj, f.name)
        why = problem(value, hints[f.name])
        if why is not None:
            raise ValueError(f"{where}{f.name} {why}, got {value!r}")


def sized(obj: Any, where: str, width: str = "width", height: str = "height") -> None:
    """``ValueError`` unless the two size fields of ``obj`` (0 = as the input is) are both 0
    or both > 0."""
    w, h = getattr(obj, width), getattr(obj, height)
    if (w == 0) != (h == 0):
        raise ValueError(f"{where}{width} and {where}{height} must both be 0 or both > 0, "
                         f"got {w}x{h}")


def _wants(kind: Any, number: type) -> bool:
    """Whether ``kind`` (a union: one of its types) is ``number`` (int or float)."""
    kind = _strip(kind)[0]
    return kind is number or (_is_union(kind) and any(_wants(k, number) for k in get_args(kind)))


# ---------------------------------------------------------------- loading mappings

class Text(str):
    """A value given as text (the environment, ``--set``): read as its setting's type."""


def load(base: T | type[T], data: Mapping[str, Any], where: str = "") -> T:
    """A settings object: ``base`` (a settings class: its defaults; or an instance) with
    the nested mapping ``data`` applied. ``ValueError`` naming the setting's dotted path
    (``where`` first) for an unknown key, a value not of its type or a broken rule."""
    if not isinstance(data, Mapping):
        raise ValueError(f"{where.rstrip('.') or 'settings'} must be a mapping of settings, "
                         f"got {data!r}")
    cls = base if isinstance(base, type) else type(base)
    known = {f.name: f for f in fields(cls) if f.init}
    values: dict[str, Any] = {}
    for key, value in data.items():
        path = f"{where}{key}"
        if key not in known:
            raise ValueError(f"unknown setting {path!r} (known: {', '.join(sorted(known))})")
        current = _default(known[key]) if isinstance(base, type) else getattr(base, key)
        values[key] = _value(value, _hints(cls)[key], current, path)
    missing = [n for n, f in known.items() if n not in values and isinstance(base, type)
               and f.default is f.default_factory is dataclasses.MISSING]
    if missing:
        raise ValueError(f"{where.rstrip('.') or cls.__name__}: needs {', '.join(missing)}")
    try:
        return cls(**values) if isinstance(base, type) else dataclasses.replace(base, **values)
    except ValueError as e:  # a rule of the section: its path before the names it gives
        raise ValueError(_within(where, str(e))) from None


def _within(where: str, message: str) -> str:
    """``message`` of the section at ``where``, whose names may already start with the
    section's own name or path (``model.`` + ``encoder.kind ...`` -> ``model.encoder...``)."""
    parts = where.rstrip(".").split(".") if where else []
    for k in range(len(parts)):
        if message.startswith(".".join(parts[k:]) + "."):
            return ".".join(parts[:k]) + ("." if k else "") + message
    return where + message


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    return f.default_factory() if f.default_factory is not dataclasses.MISSING else None


def _value(value: Any, kind: Any, current: Any, path: str) -> Any:
    """``value`` as the field's type: settings from a mapping, text parsed, an integer
    taken for a float; anything else is left for :func:`check` to judge."""
    kind = _strip(kind)[0]
    if value is None and not fits(None, kind):
        raise ValueError(f"{path}: no value given (write \"\" for an empty text)")
    if isinstance(value, Text):
        return _from_text(value, kind, path)
    if isinstance(value, str) and _wants(kind, float) and _YAML12_FLOAT.fullmatch(value):
        return float(value)  # a number PyYAML's YAML 1.1 reads as text (1e-3, 1.5e3)
    options = get_args(kind) if _is_union(kind) else (kind,)
    settings = [k for k in options if is_dataclass(k)]
    if settings and isinstance(value, Mapping):
        base = current if is_dataclass(current) else settings[0]
        return load(base, value, f"{path}.")
    if settings and len(options) == 1:
        raise ValueError(f"{path} must be a mapping of settings, got {value!r}")
    if _is_int(value) and _wants(kind, float) and not _wants(kind, int):
        return float(value)
    if isinstance(value, list) and any(get_origin(_strip(k)[0]) is tuple for k in options):
        return tuple(value)
    if _wants(kind, int) and isinstance(value, float) and value.is_integer():
        return int(value)
    return value


_TRUE, _FALSE = ("1", "true", "yes", "on"), ("0", "false", "no", "off")
_YAML12_FLOAT = re.compile(r"\s*[-+]?(\.[0-9]+|[0-9]+(\.[0-9]*)?)([eE][-+]?[0-9]+)?\s*")


def _from_text(text: str, kind: Any, path: str) -> Any:
    """A setting given as text, read as ``kind``; ``ValueError`` naming ``path``."""
    options = get_args(kind) if _is_union(kind) else (kind,)
    if type(None) in options and text.strip().lower() in ("", "null", "none", "~"):
        return None
    kind = _strip(next((k for k in options if k is not type(None)), str))[0]
    if get_origin(kind) in (list, tuple, dict) or is_dataclass(kind):
        try:
            value = yaml.safe_load(text)
        except yaml.YAMLError:
            raise ValueError(f"{path}: cannot read {str(text)!r} as {describe(kind)}") from None
        return _value(value, kind, None, path)
    word = text.strip().lower()
    try:
        if kind is bool:
            if word not in _TRUE + _FALSE:
                raise ValueError(text)
            return word in _TRUE
        if kind is int:
            number = float(text)
            if not number.is_integer():
                raise ValueError(text)
            return int(number)
        if kind is float:
            return float(text)
        return str(text)
    except (TypeError, ValueError):
        name = getattr(kind, "__name__", describe(kind))
        raise ValueError(f"{path}: cannot read {str(text)!r} as {name}") from None


def merge(base: Mapping[str, Any], over: Mapping[str, Any], where: str = "") -> dict[str, Any]:
    """``over``'s settings on top of ``base``'s, section by section."""
    out = dict(base)
    for key, value in over.items():
        old = out.get(key)
        if isinstance(old, Mapping) and isinstance(value, Mapping):
            out[key] = merge(old, value, f"{where}{key}.")
        elif key in out and isinstance(old, Mapping) != isinstance(value, Mapping):
            raise ValueError(f"{where}{key}: a section of settings in one source, a value "
                             f"in another")
        else:
            out[key] = value
    return out


def nest(dotted: Mapping[str, Any]) -> dict[str, Any]:
    """``{"limits.max_sessions": 8}`` -> ``{"limits": {"max_sessions": 8}}``; ``ValueError``
    when one key is both a value and a section (``limits=3`` and ``limits.max_sessions=8``)."""
    out: dict[str, Any] = {}
    for key, value in dotted.items():
        *parents, leaf = key.split(".")
        node = out
        for depth, p in enumerate(parents):
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise _section_and_value(".".join(parents[:depth + 1]), node)
        if isinstance(node.get(leaf), dict):
            raise _section_and_value(key, value)
        node[leaf] = value
    return out


def flatten(data: Mapping[str, Any], where: str = "") -> dict[str, Any]:
    """Nested settings -> dotted keys (the inverse of :func:`nest`)."""
    out: dict[str, Any] = {}
    for key, value in data.items():
        if isinstance(value, Mapping):
            out.update(flatten(value, f"{where}{key}."))
        else:
            out[f"{where}{key}"] = value
    return out


def _section_and_value(section: str, value: Any) -> ValueError:
    return ValueError(f"{section}: is set to {value!r} and also has fields set "
                      f"({section}.<field>=...); a section takes fields only")


def parse_sets(items: Sequence[str]) -> dict[str, Text]:
    """``["limits.max_sessions=8", ...]`` (``--set``) -> dotted keys; ``ValueError`` on a
    bad item."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--set expects section.field=value, got {item!r}")
        out[key.strip()] = Text(value)
    return out


def env_names(cls: type, prefix: str, where: str = "") -> dict[str, str]:
    """Every setting's environment variable -> its dotted key (``FAPC_LIMITS_MAX_SESSIONS``
    -> ``limits.max_sessions``), nested settings' fields included."""
    out = {}
    for f in fields(cls):
        kind, name = _strip(_hints(cls)[f.name])[0], f"{where}{f.name}"
        out |= (env_names(kind, prefix, name + ".") if is_dataclass(kind)
                else {prefix + name.replace(".", "_").upper(): name})
    return out


def env_settings(cls: type, env: Mapping[str, str], prefix: str) -> dict[str, Text]:
    """The variables of ``env`` that are settings of ``cls`` -> dotted keys and their text."""
    known = env_names(cls, prefix)
    return {known[k]: Text(v) for k, v in env.items() if k in known}


def unknown_env(cls: type, env: Mapping[str, str], prefix: str,
                ignore: Sequence[str] = ()) -> dict[str, str | None]:
    """The variables starting with ``prefix`` that are no setting (nor start with one of
    ``ignore``) -> the closest setting's variable, or ``None``."""
    known = env_names(cls, prefix)
    unknown = sorted(k for k in env if k.startswith(prefix) and k not in known
                     and not k.startswith(tuple(ignore)))
    bare = {k.removeprefix(prefix): k for k in known}  # the shared prefix matches always
    return {k: next((bare[m] for m in difflib.get_close_matches(
        k.removeprefix(prefix), bare, n=1, cutoff=0.7)), None) for k in unknown}


def _at(mark: yaml.Mark) -> str:
    return f"line {mark.line + 1}, column {mark.column + 1}"


def read_yaml(path: str | Path, what: str) -> Any:
    """The content of YAML file ``path``; ``ValueError`` starting with ``what`` (the flag
    or setting and the file) and, for a syntax error, its line and column."""
    try:
        text = Path(path).read_bytes()
    except OSError as e:
        raise ValueError(f"{what}: cannot read: {e.strerror or e}") from None
    try:
        return yaml.safe_load(text)
    except yaml.MarkedYAMLError as e:
        problem = e.problem or "syntax error"
        if e.problem_mark is not None:
            problem = f"{_at(e.problem_mark)}: {problem}"
        if e.context:  # e.g. "while parsing a flow sequence", where that began
            began = f" from {_at(e.context_mark)}" if e.context_mark is not None else ""
            problem += f" ({e.context}{began})"
        raise ValueError(f"{what}: not valid YAML: {problem}") from None
    except yaml.YAMLError as e:
        raise ValueError(f"{what}: not valid YAML: {e}") from None


def to_dict(obj: Any) -> dict[str, Any]:
    """A settings object as plain nested dicts and lists (what :func:`load` reads back)."""
    return json.loads(json.dumps(dataclasses.asdict(obj)))
