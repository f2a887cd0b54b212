"""The load test report as a picture: latency over time per session, FPS per session."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from fapc.client._report_text import offered_text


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
