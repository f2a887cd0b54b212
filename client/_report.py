"""What a load test measured: per-frame samples -> statistics and a JSON report (what a
person sees of it, text and picture: :mod:`fapc.client._report_view`). What each figure
means (sample, latency from the schedule, send lag, session and union windows, warm-up):
docs/loadtest.md, "What the figures mean".
"""

from __future__ import annotations

import json
import math
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

REPORT_FORMAT = 2  # bumped when the JSON layout changes (2: latency from the schedule)
STATUSES = ("processed", "dropped", "skipped", "rejected")
MESSAGE_CHARS = 500  # an error message is cut here in the report


def one_line(text: str, chars: int) -> str:
    """``text`` on one line, cut to at most ``chars`` characters (ending "...")."""
    text = " ".join(text.split())
    return text if len(text) <= chars else text[:chars - 3] + "..."


class Percentiles(NamedTuple):
    """Summary of a set of values (NaN figures when it is empty)."""

    count: int
    mean: float
    p50: float
    p90: float
    p99: float
    max: float


def percentiles(values: Iterable[float]) -> Percentiles:
    """Linear-interpolation percentiles (numpy's default) of finite ``values``.

    Args:
        values: any iterable of numbers; None and NaN entries are left out.
    """
    arr = np.array([v for v in values if v is not None], np.float64)
    arr = arr[np.isfinite(arr)]
    if arr.size == 0:
        nan = float("nan")
        return Percentiles(0, nan, nan, nan, nan, nan)
    p50, p90, p99 = np.percentile(arr, (50, 90, 99))
    return Percentiles(int(arr.size), float(arr.mean()), float(p50), float(p90), float(p99),
                       float(arr.max()))


@dataclass(frozen=True)
class Sample:
    """One result as the client read it."""

    session: int  # session number in the run, 0..N-1
    index: int  # the frame's index
    t_s: float  # when the result was read, seconds since the run started
    latency_ms: float | None  # the frame's origin -> result read: its scheduled send time
    #                           when paced, its hand-off to gRPC when not
    status: str  # processed, dropped, skipped, rejected
    warmup: bool  # among the session's first ``warmup`` results
    timings_ms: dict[str, float] = field(default_factory=dict)  # the server's stage times
    error: str | None = None  # status code name of a rejected frame
    error_message: str | None = None  # the server's message of a rejected frame
    send_lag_ms: float | None = None  # paced: handed to gRPC this late after it was due

    @property
    def latency_from_send_ms(self) -> float | None:
        """Hand-off to gRPC -> result read (the latency without the send lag)."""
        if self.latency_ms is None or self.send_lag_ms is None:
            return self.latency_ms
        return self.latency_ms - self.send_lag_ms


@dataclass
class SessionLog:
    """Everything one session of the run recorded."""

    number: int  # 0..N-1
    fps: float | None = None  # the offered rate, frames per second (paced); None = unpaced
    in_flight: int = 0  # frames sent but unanswered at most (the client's limit); 0 = none
    session_id: str = ""
    started_s: float = math.nan  # when its stream started, seconds since the run started
    frames_planned: int = 0  # frames it was to stream
    frames_sent: int = 0  # frames taken for sending (all but the last handed to gRPC)
    samples: list[Sample] = field(default_factory=list)
    stream_errors: Counter[str] = field(default_factory=Counter)  # code name -> calls ended
    stream_messages: Counter[tuple[str, str]] = field(default_factory=Counter)  # (code, the
    #                                                 server's message) -> calls ended
    frames_dropped: int = 0  # the server's count in the last result

    def stream_error(self, code: str, message: str) -> None:
        """A call of this session (create, stream) ended with status ``code``."""
        self.stream_errors[code] += 1
        self.stream_messages[code, message] += 1

    def measured(self) -> list[Sample]:
        return [s for s in self.samples if not s.warmup]

    def window(self) -> tuple[float, float] | None:
        """(start, end) seconds of the measured part; None without measured results."""
        measured = self.measured()
        if not measured:
            return None
        warm = [s.t_s for s in self.samples if s.warmup]
        start = max(warm) if warm else self.started_s
        return start, measured[-1].t_s


def _fps(frames: int, window: tuple[float, float] | None) -> float:
    if window is None or frames == 0:
        return 0.0
    span = window[1] - window[0]
    return frames / span if span > 0 else float("nan")


def _send_fps(log: SessionLog) -> float | None:
    """The rate a paced session's measured frames were handed to gRPC (None unpaced)."""
    if log.fps is None:
        return None
    timed = [(k, s.send_lag_ms) for k, s in enumerate(log.samples)
             if not s.warmup and s.send_lag_ms is not None]
    if len(timed) < 2:
        return float("nan")
    (k0, lag0), (k1, lag1) = timed[0], timed[-1]
    span = (k1 - k0) / log.fps + (lag1 - lag0) / 1000.0  # k-th frame due k/fps after the 1st
    return (k1 - k0) / span if span > 0 else float("nan")


def _latency(measured: Sequence[Sample], paced: bool) -> dict[str, Any]:
    """Latency percentiles (processed frames) from the origin and from the hand-off, and
    send lag percentiles (every measured frame)."""
    processed = [s for s in measured if s.status == "processed"]
    return {
        "latency_origin": "scheduled" if paced else "sent",
        "latency_ms": percentiles(s.latency_ms for s in processed)._asdict(),
        "latency_from_send_ms": percentiles(s.latency_from_send_ms for s in processed)._asdict(),
        "send_lag_ms": percentiles(s.send_lag_ms for s in measured)._asdict(),
    }


def _status_counts(samples: Sequence[Sample]) -> dict[str, int]:
    counts = Counter(s.status for s in samples)
    return {name: counts.get(name, 0) for name in STATUSES}


def _errors(samples: Sequence[Sample], stream_errors: Counter[str]) -> dict[str, int]:
    errors = Counter(s.error for s in samples if s.error)
    errors.update(stream_errors)
    return dict(sorted(errors.items()))


def _error_messages(logs: Sequence[SessionLog]) -> list[dict[str, Any]]:
    """Each distinct (code, message) of rejected frames and ended calls with its count,
    most frequent first; messages cut at ``MESSAGE_CHARS``."""
    counts: Counter[tuple[str, str]] = Counter()
    for log in logs:
        counts.update((s.error, s.error_message or "") for s in log.samples if s.error)
        counts.update(log.stream_messages)
    ranked = sorted(counts.items(), key=lambda kv: (-kv[1], kv[0]))
    return [{"code": code, "message": one_line(message, MESSAGE_CHARS), "count": n}
            for (code, message), n in ranked]


def stage_timings(samples: Sequence[Sample]) -> dict[str, dict[str, float]]:
    """Stage name -> percentiles (as a dict) over the processed samples that report it."""
    processed = [s for s in samples if s.status == "processed"]
    names = sorted({k for s in processed for k in s.timings_ms})
    return {name: percentiles(s.timings_ms.get(name) for s in processed)._asdict()
            for name in names}


def _unsent_unanswered(log: SessionLog) -> dict[str, int]:
    return {"not_sent": max(0, log.frames_planned - log.frames_sent),
            "unanswered": max(0, log.frames_sent - len(log.samples))}


def session_stats(log: SessionLog) -> dict[str, Any]:
    """One session's figures (JSON-ready)."""
    measured = log.measured()
    counts = _status_counts(measured)
    window = log.window()
    return {
        "number": log.number,
        "session_id": log.session_id,
        "frames_planned": log.frames_planned,
        "frames_sent": log.frames_sent,
        "results": len(log.samples),
        **_unsent_unanswered(log),
        "warmup": len(log.samples) - len(measured),
        "measured": len(measured),
        **counts,
        "frames_dropped_server": log.frames_dropped,
        "window_s": None if window is None else [window[0], window[1]],
        "fps": _fps(counts["processed"], window),
        "offered_fps": log.fps,
        "in_flight_limit": log.in_flight or None,
        "send_fps": _send_fps(log),
        **_latency(measured, log.fps is not None),
        "errors": _errors(log.samples, log.stream_errors),
        "error_messages": _error_messages([log]),
    }


def _finite_sum(values: Iterable[float | None]) -> float:
    """The sum of the sessions' rates that are defined: a session with fewer than two
    measured frames (one never opened, one ended early) has none (None or NaN) and must
    not turn the sum into NaN."""
    return float(sum(v for v in values if v is not None and math.isfinite(v)))


def aggregate_stats(logs: Sequence[SessionLog]) -> dict[str, Any]:
    """Figures over every session of the run (JSON-ready)."""
    measured = [s for log in logs for s in log.measured()]
    counts = _status_counts(measured)
    windows = [w for w in (log.window() for log in logs) if w is not None]
    union = (min(w[0] for w in windows), max(w[1] for w in windows)) if windows else None
    per_session = [session_stats(log) for log in logs]
    paced = any(log.fps is not None for log in logs)
    return {
        "sessions": len(logs),
        "frames_planned": sum(log.frames_planned for log in logs),
        "frames_sent": sum(log.frames_sent for log in logs),
        "results": sum(len(log.samples) for log in logs),
        "not_sent": sum(s["not_sent"] for s in per_session),
        "unanswered": sum(s["unanswered"] for s in per_session),
        "measured": len(measured),
        **counts,
        "window_s": None if union is None else [union[0], union[1]],
        "fps": _fps(counts["processed"], union),
        "fps_sum": _finite_sum(s["fps"] for s in per_session),
        "drop_fraction": counts["dropped"] / len(measured) if measured else 0.0,
        "offered_fps": sum(log.fps or 0.0 for log in logs) if paced else None,
        "in_flight_limit": max((log.in_flight for log in logs), default=0) or None,
        "send_fps": _finite_sum(s["send_fps"] for s in per_session) if paced else None,
        **_latency(measured, paced),
        "errors": _errors([s for log in logs for s in log.samples],
                          sum((log.stream_errors for log in logs), Counter())),
        "error_messages": _error_messages(logs),
    }


def _samples_columns(logs: Sequence[SessionLog]) -> dict[str, list[Any]]:
    rows = [s for log in logs for s in log.samples]
    return {
        "session": [s.session for s in rows],
        "index": [s.index for s in rows],
        "t_s": [round(s.t_s, 6) for s in rows],
        "latency_ms": [_rounded(s.latency_ms) for s in rows],
        "send_lag_ms": [_rounded(s.send_lag_ms) for s in rows],
        "status": [s.status for s in rows],
        "warmup": [s.warmup for s in rows],
        "pipeline_ms": [_rounded(s.timings_ms.get("total")) for s in rows],
        "server_total_ms": [_rounded(s.timings_ms.get("server_total")) for s in rows],
    }


def _rounded(value: float | None) -> float | None:
    return None if value is None else round(float(value), 3)


def build_report(
    logs: Sequence[SessionLog],
    *,
    config: dict[str, Any],
    server: dict[str, Any],
    machine: dict[str, Any],
    duration_s: float,
) -> dict[str, Any]:
    """The whole report: settings, figures, per-session figures and every sample."""
    measured = [s for log in logs for s in log.measured()]
    return {
        "format": REPORT_FORMAT,
        "config": config,
        "server": server,
        "machine": machine,
        "duration_s": duration_s,
        "aggregate": aggregate_stats(logs),
        "server_timings_ms": stage_timings(measured),
        "sessions": [session_stats(log) for log in logs],
        "samples": _samples_columns(logs),
    }


def _json_safe(value: Any) -> Any:
    """NaN/inf -> None (JSON has no NaN), recursively."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    return value


def write_json(report: dict[str, Any], path: str | Path) -> Path:
    """Write ``report`` as indented JSON (NaN written as null)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(_json_safe(report), indent=1) + "\n")
    return path


# what --compare reads of a report: the aggregate's figures, and the keys within them
_AGGREGATE = {"sessions": (), "processed": (), "dropped": (), "rejected": (),
              "unanswered": (), "not_sent": (), "fps": (), "send_fps": (),
              "latency_origin": (), "latency_ms": ("p50", "p90", "p99", "max"),
              "send_lag_ms": ("p99",), "errors": ()}


def read_json(path: str | Path) -> dict[str, Any]:
    """A report :func:`write_json` wrote; ``ValueError`` naming the file if it is not one,
    or is one with figures missing (cut short, or edited)."""
    data = json.loads(Path(path).read_text())
    if not isinstance(data, dict) or data.get("format") != REPORT_FORMAT:
        found = data.get("format") if isinstance(data, dict) else None
        raise ValueError(f"{path}: not a fapc-loadtest report of format {REPORT_FORMAT} "
                         f"(its format: {found})")
    missing = _missing(data.get("aggregate"), _AGGREGATE, "aggregate")
    if missing:
        raise ValueError(f"{path}: a fapc-loadtest report without {', '.join(missing)}")
    return data


def _missing(section: Any, keys: dict[str, tuple[str, ...]], name: str) -> list[str]:
    """The dotted names of ``keys`` (and their sub-keys) that ``section`` lacks."""
    if not isinstance(section, dict):
        return [name]
    out = []
    for key, subkeys in keys.items():
        if key not in section:
            out.append(f"{name}.{key}")
        elif subkeys:
            out += _missing(section[key], dict.fromkeys(subkeys, ()), f"{name}.{key}")
    return out
