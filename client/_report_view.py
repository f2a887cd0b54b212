"""What a person sees of a load test report: the summary printed after a run, two reports
side by side (``fapc-loadtest --compare``) and the picture (``--plot``). The figures are
:mod:`fapc.client._report`'s."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from fapc.client._report import one_line

SUMMARY_MESSAGES, SUMMARY_CHARS = 5, 120  # the summary shows this many messages, this long


def _num(value: Any, digits: int = 1) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    if isinstance(value, int):
        return str(value)
    return f"{value:.{digits}f}"


def _errors_text(errors: dict[str, int]) -> str:
    return ", ".join(f"{k} {v}" for k, v in errors.items()) or "none"


def _pcts(p: dict[str, Any], keys: Sequence[str] = ("p50", "p90", "p99", "max")) -> str:
    return "  ".join(f"{k} {_num(p[k])}" for k in keys)


def offered_text(agg: dict[str, Any]) -> str:
    """What the run offered the server: a rate per session, a bound on frames in flight."""
    limit = agg.get("in_flight_limit")
    bound = f"at most {limit} frames in flight per session" if limit else "no in-flight limit"
    if agg["latency_origin"] == "scheduled":
        per_session = agg["offered_fps"] / max(agg["sessions"], 1)
        return (f"open loop, {_num(per_session)} FPS per session ({_num(agg['offered_fps'])} "
                f"in all), {bound}")
    if limit:
        return f"closed loop, {bound}"
    return f"unpaced, {bound}: every frame sent at once, latency is the queue's"


def _load_lines(agg: dict[str, Any]) -> list[str]:
    """Offered and achieved; latency from its origin, in a paced run also from the
    hand-off, and the send lag."""
    sent = (f"sent at {_num(agg['send_fps'])} FPS, " if agg["latency_origin"] == "scheduled"
            else "")
    lines = [f"offered: {offered_text(agg)}",
             f"achieved: {sent}aggregate FPS {_num(agg['fps'])} (sum of sessions "
             f"{_num(agg['fps_sum'])})"]
    if agg["latency_origin"] != "scheduled":
        return [*lines, f"latency ms from actual send  {_pcts(agg['latency_ms'])}"]
    return [
        *lines,
        f"latency ms from scheduled send  {_pcts(agg['latency_ms'])}",
        f"latency ms from actual send     {_pcts(agg['latency_from_send_ms'])}",
        f"send lag ms (behind schedule)   {_pcts(agg['send_lag_ms'], ('p50', 'p99', 'max'))}",
    ]


def _messages_lines(messages: list[dict[str, Any]]) -> list[str]:
    """The most frequent distinct error messages, one line each."""
    lines = [f"  {m['count']}x {m['code']}: {one_line(m['message'], SUMMARY_CHARS)}"
             for m in messages[:SUMMARY_MESSAGES]]
    if len(messages) > SUMMARY_MESSAGES:
        lines.append(f"  ... {len(messages) - SUMMARY_MESSAGES} more distinct messages in the "
                     f"JSON report")
    return lines


def _session_lines(report: dict[str, Any]) -> list[str]:
    paced = report["aggregate"]["latency_origin"] == "scheduled"
    extra = f" {'sent fps':>8} {'lag p99':>8}" if paced else ""
    lines = [f"{'session':>7} {'processed':>9} {'dropped':>7} {'not sent':>8} "
             f"{'unanswered':>10} {'fps':>7} {'p50 ms':>8} {'p99 ms':>8}{extra} errors"]
    for s in report["sessions"]:
        sl = s["latency_ms"]
        extra = (f" {_num(s['send_fps']):>8} {_num(s['send_lag_ms']['p99']):>8}"
                 if paced else "")
        lines.append(f"{s['number']:>7} {s['processed']:>9} {s['dropped']:>7} "
                     f"{s['not_sent']:>8} {s['unanswered']:>10} "
                     f"{_num(s['fps']):>7} {_num(sl['p50']):>8} {_num(sl['p99']):>8}{extra} "
                     f"{_errors_text(s['errors'])}")
    return lines


def summary_text(report: dict[str, Any]) -> str:
    """What a person reads after a run: aggregate, per session, server stages."""
    agg = report["aggregate"]
    lines = [
        f"sessions {agg['sessions']}  frames measured {agg['measured']} "
        f"(processed {agg['processed']}, dropped {agg['dropped']}, skipped {agg['skipped']}, "
        f"rejected {agg['rejected']})",
        f"frames planned {agg['frames_planned']}: answered {agg['results']}, sent but "
        f"unanswered {agg['unanswered']}, not sent {agg['not_sent']}",
        *_load_lines(agg),
        f"errors: {_errors_text(agg['errors'])}",
        *_messages_lines(agg.get("error_messages") or []),
        "",
        *_session_lines(report),
    ]
    stages = report.get("server_timings_ms") or {}
    if stages:
        lines += ["", f"{'server stage':<14} {'mean ms':>8} {'p50 ms':>8} {'p99 ms':>8}"]
        for name, t in stages.items():
            lines.append(f"{name:<14} {_num(t['mean'], 2):>8} {_num(t['p50'], 2):>8} "
                         f"{_num(t['p99'], 2):>8}")
    return "\n".join(lines)


def _compare_rows(report: dict[str, Any]) -> dict[str, Any]:
    agg, cfg = report["aggregate"], report.get("config", {})
    rows: dict[str, Any] = {
        "sessions": agg["sessions"],
        "policy": cfg.get("policy"),
        "encoding": cfg.get("encoding"),
        "target fps / session": cfg.get("fps"),
        "in flight / session (limit)": cfg.get("in_flight"),
        "frames processed": agg["processed"],
        "frames dropped": agg["dropped"],
        "frames rejected": agg["rejected"],
        "frames unanswered": agg["unanswered"],
        "frames not sent": agg["not_sent"],
        "aggregate FPS": agg["fps"],
        "frames sent at FPS": agg["send_fps"],
        "latency from": ("scheduled send" if agg["latency_origin"] == "scheduled"
                         else "actual send"),
    }
    for key in ("p50", "p90", "p99", "max"):
        rows[f"latency {key} ms"] = agg["latency_ms"][key]
    rows["send lag p99 ms"] = agg["send_lag_ms"]["p99"]
    for name, t in (report.get("server_timings_ms") or {}).items():
        rows[f"server {name} ms (mean)"] = t["mean"]
    rows["errors"] = _errors_text(agg["errors"])
    return rows


def _cell(value: Any) -> str:
    number = isinstance(value, int | float) and not isinstance(value, bool)
    return _num(value, 2) if number or value is None else str(value)


def compare_text(a: dict[str, Any], b: dict[str, Any], names: tuple[str, str] = ("A", "B")
                 ) -> str:
    """Two reports side by side, with B / A for the numeric rows."""
    ra, rb = _compare_rows(a), _compare_rows(b)
    keys = list(ra) + [k for k in rb if k not in ra]
    width = max(len(k) for k in keys)
    col = max(12, *(len(n) for n in names))
    lines = [f"{'':<{width}}  {names[0]:>{col}}  {names[1]:>{col}}  {'B/A':>7}"]
    for key in keys:
        va, vb = ra.get(key), rb.get(key)
        ratio = ""
        numeric = all(isinstance(v, int | float) and not isinstance(v, bool) for v in (va, vb))
        if numeric and va and math.isfinite(va) and math.isfinite(vb):
            ratio = f"{vb / va:.2f}"
        fa, fb = _cell(va), _cell(vb)
        lines.append(f"{key:<{width}}  {fa:>{col}}  {fb:>{col}}  {ratio:>7}")
    return "\n".join(lines)


# ---------------------------------------------------------------- the picture

def plot_report(report: dict[str, Any], path: str | Path) -> Path:
    """PNG: latency over time per session (left), FPS per session (right)."""
    import matplotlib.pyplot as plt

    fig = report_figure(report)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def report_figure(report: dict[str, Any]) -> Any:
    """The matplotlib figure of :func:`plot_report` (the caller closes it)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = report["samples"]
    session = np.asarray(cols["session"], np.int64)
    t = np.asarray(cols["t_s"], np.float64)
    latency = np.array([np.nan if v is None else v for v in cols["latency_ms"]], np.float64)
    status = np.asarray(cols["status"], dtype=object)
    warm = np.asarray(cols["warmup"], bool)
    agg = report["aggregate"]
    fig, (ax_lat, ax_fps) = plt.subplots(1, 2, figsize=(12, 4.5), layout="constrained",
                                         gridspec_kw={"width_ratios": [2.2, 1]})
    for n in range(agg["sessions"]):
        ok = (session == n) & (status == "processed")
        line, = ax_lat.plot(t[ok & ~warm], latency[ok & ~warm], ".-", ms=3, lw=0.6,
                            label=f"session {n}")
        ax_lat.plot(t[ok & warm], latency[ok & warm], ".", ms=3, color=line.get_color(),
                    alpha=0.3)
        dropped = (session == n) & (status == "dropped")
        if dropped.any():
            ax_lat.plot(t[dropped], np.zeros(int(dropped.sum())), "x", ms=4,
                        color=line.get_color())
    ax_lat.set_xlabel("time since start (s)")
    origin = "scheduled" if agg["latency_origin"] == "scheduled" else "actual"
    ax_lat.set_ylabel(f"end-to-end latency from {origin} send (ms)")
    ax_lat.set_title("latency over time (faint: warm-up, x: dropped)")
    if agg["sessions"] <= 10:  # beside the axes, never over the points
        ax_lat.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0),
                      borderaxespad=0.0)
    fps = [s["fps"] or 0.0 for s in report["sessions"]]
    ax_fps.bar([str(s["number"]) for s in report["sessions"]], fps, color="tab:blue")
    ax_fps.set_title(f"FPS per session (aggregate {agg['fps'] or 0.0:.1f})")
    ax_fps.set_xlabel("session")
    ax_fps.set_ylabel("processed frames / s")
    fig.suptitle(f"offered: {offered_text(agg)}", fontsize=10)
    return fig
