"""fapc-loadtest: statistics against hand computations, and real runs against a real server."""

from __future__ import annotations

import asyncio
import json
import math
import re
import threading
from collections import Counter
from concurrent import futures
from dataclasses import replace
from itertools import pairwise
from pathlib import Path

import grpc
import numpy as np
import pytest

from fapc.client._report import (
    MESSAGE_CHARS,
    Sample,
    SessionLog,
    aggregate_stats,
    build_report,
    percentiles,
    read_json,
    session_stats,
)
from fapc.client._report_view import report_figure, summary_text
from fapc.client.loadtest import (
    LoadConfig,
    build_parser,
    config_from_args,
    load_frames,
    main,
    resize_frame,
    run_load,
)
from fapc.data import open_source
from fapc.data.synthetic import SyntheticScan
from fapc.server.config import physical_memory_bytes
from fapc.server.embedded import EMBEDDED_BYTES_PER_POINT, EmbeddedServer, embedded_config
from fapc.v1 import service_pb2 as pb
from fapc.v1 import service_pb2_grpc as pb_grpc

SIZE = ["--size", "80x60"]
TUM = Path(__file__).resolve().parents[2] / "shared/data/tum_rgbd_fr1_xyz"


def reference_percentile(values: list[float], q: float) -> float:
    """Linear interpolation between closest ranks, written out by hand."""
    s = sorted(values)
    pos = (len(s) - 1) * q / 100.0
    lo = math.floor(pos)
    hi = min(lo + 1, len(s) - 1)
    return s[lo] + (s[hi] - s[lo]) * (pos - lo)


@pytest.mark.parametrize("n", [1, 2, 3, 10, 101])
def test_percentiles_match_a_hand_written_reference(n: int) -> None:
    rng = np.random.default_rng(n)
    values = list(rng.exponential(20.0, n))
    got = percentiles([*values, None, float("nan")])  # None and NaN are left out
    assert got.count == n
    for q, value in ((50, got.p50), (90, got.p90), (99, got.p99)):
        assert value == pytest.approx(reference_percentile(values, q))
    assert got.max == max(values)
    assert got.mean == pytest.approx(sum(values) / n)
    assert got.p50 <= got.p90 <= got.p99 <= got.max


def test_percentiles_of_nothing_are_nan() -> None:
    got = percentiles([])
    assert got.count == 0 and all(math.isnan(v) for v in got[1:])


def _log(number: int, started: float, times: list[float], warmup: int,
         statuses: list[str] | None = None) -> SessionLog:
    log = SessionLog(number=number, started_s=started, frames_sent=len(times))
    statuses = statuses or ["processed"] * len(times)
    for i, (t, status) in enumerate(zip(times, statuses, strict=True)):
        log.samples.append(Sample(number, i, t, 10.0 * (i + 1), status, i < warmup,
                                  {"total": 5.0}, "INVALID_ARGUMENT" if status == "rejected"
                                  else None))
    return log


def test_fps_counts_processed_frames_after_warmup_over_the_window() -> None:
    # warm-up ends at t=1.0; 4 measured results up to t=3.0, one of them dropped
    log = _log(0, 0.2, [0.5, 1.0, 1.5, 2.0, 2.5, 3.0], warmup=2,
               statuses=["processed", "processed", "processed", "dropped", "processed",
                         "rejected"])
    stats = session_stats(log)
    assert stats["window_s"] == [1.0, 3.0]
    assert (stats["processed"], stats["dropped"], stats["rejected"]) == (2, 1, 1)
    assert stats["fps"] == pytest.approx(2 / 2.0)
    # latencies of processed measured frames only: frames 2 and 4 -> 30 and 50 ms
    assert stats["latency_ms"]["count"] == 2
    assert stats["latency_ms"]["max"] == 50.0
    assert stats["errors"] == {"INVALID_ARGUMENT": 1}


def test_without_warmup_the_window_starts_with_the_stream() -> None:
    stats = session_stats(_log(0, 0.5, [1.0, 1.5, 2.5], warmup=0))
    assert stats["window_s"] == [0.5, 2.5]
    assert stats["fps"] == pytest.approx(3 / 2.0)


def test_aggregate_fps_uses_the_union_window() -> None:
    a = _log(0, 0.0, [1.0, 2.0, 3.0], warmup=1)  # window 1..3, 2 frames
    b = _log(1, 0.0, [2.0, 4.0, 5.0], warmup=1)  # window 2..5, 2 frames
    b.stream_errors["UNAVAILABLE"] += 1
    agg = aggregate_stats([a, b])
    assert agg["window_s"] == [1.0, 5.0]
    assert agg["fps"] == pytest.approx(4 / 4.0)
    assert agg["fps_sum"] == pytest.approx(2 / 2.0 + 2 / 3.0)
    assert agg["errors"] == {"UNAVAILABLE": 1}


def test_paced_latency_runs_from_the_schedule_and_the_send_lag_is_reported() -> None:
    """fps 10: frame k due at k * 100 ms. Frames 0-1 on time, 2-3 sent 50 and 150 ms late;
    the samples' latency is from the schedule (hand-off latency 20 ms + lag)."""
    log = SessionLog(number=0, fps=10.0, started_s=0.0, frames_sent=4)
    for k, lag in enumerate([0.0, 0.0, 50.0, 150.0]):
        log.samples.append(Sample(0, k, 0.1 * k + (lag + 20.0) / 1000, 20.0 + lag, "processed",
                                  False, {}, None, send_lag_ms=lag))
    stats = session_stats(log)
    assert stats["latency_origin"] == "scheduled"
    assert stats["latency_ms"]["max"] == 170.0 and stats["latency_ms"]["p50"] == 45.0
    assert stats["latency_from_send_ms"]["max"] == stats["latency_from_send_ms"]["p50"] == 20.0
    assert stats["send_lag_ms"]["max"] == 150.0 and stats["send_lag_ms"]["p50"] == 25.0
    # 3 frame intervals sent over 0.3 s of schedule + 0.15 s of lag
    assert stats["offered_fps"] == 10.0 and stats["send_fps"] == pytest.approx(3 / 0.45)
    agg = aggregate_stats([log, replace(log, number=1)])
    assert agg["latency_origin"] == "scheduled" and agg["offered_fps"] == 20.0
    assert agg["send_fps"] == pytest.approx(2 * 3 / 0.45)
    unpaced = session_stats(_log(0, 0.0, [1.0, 2.0], warmup=0))
    assert unpaced["latency_origin"] == "sent" and unpaced["send_fps"] is None
    assert unpaced["latency_from_send_ms"] == unpaced["latency_ms"]
    assert unpaced["send_lag_ms"]["count"] == 0


def test_error_messages_are_kept_with_their_counts_and_cut_in_the_summary() -> None:
    log = SessionLog(number=0, started_s=0.0, frames_sent=3)
    for i, message in enumerate(["frame 0: depth has no valid pixel",
                                 "frame 1: depth has no valid pixel", "x" * 900]):
        log.samples.append(Sample(0, i, 1.0 + i, None, "rejected", False, {},
                                  "INVALID_ARGUMENT", error_message=message))
    log.stream_error("RESOURCE_EXHAUSTED", "max_sessions: 1 sessions are open")
    other = SessionLog(number=1, started_s=0.0)
    other.stream_error("RESOURCE_EXHAUSTED", "max_sessions: 1 sessions are open")
    agg = aggregate_stats([log, other])
    assert agg["errors"] == {"INVALID_ARGUMENT": 3, "RESOURCE_EXHAUSTED": 2}
    first, *rest = agg["error_messages"]
    assert first == {"code": "RESOURCE_EXHAUSTED", "message": "max_sessions: 1 sessions are open",
                     "count": 2}
    assert [m["count"] for m in rest] == [1, 1, 1]
    assert {m["message"] for m in rest} >= {"frame 0: depth has no valid pixel",
                                           "frame 1: depth has no valid pixel"}
    long = next(m["message"] for m in rest if m["message"].startswith("x"))
    assert len(long) == MESSAGE_CHARS and long.endswith("...")
    assert session_stats(other)["error_messages"] == [{**first, "count": 1}]
    report = {"aggregate": agg, "sessions": [session_stats(log), session_stats(other)]}
    text = summary_text(report)
    assert "  2x RESOURCE_EXHAUSTED: max_sessions: 1 sessions are open" in text
    assert max(len(line) for line in text.splitlines()) < 160  # the long one is cut
    for n in range(6):  # more distinct messages than the summary shows
        other.stream_error("UNAVAILABLE", f"replica {n} went away")
    text = summary_text({"aggregate": aggregate_stats([log, other]),
                         "sessions": [session_stats(log), session_stats(other)]})
    assert "... 5 more distinct messages in the JSON report" in text


def test_frames_not_sent_and_sent_but_unanswered_are_counted() -> None:
    a = _log(0, 0.0, [1.0, 2.0], warmup=0)  # 2 results ...
    a.frames_planned, a.frames_sent = 5, 3  # ... of 3 frames sent out of 5
    b = SessionLog(number=1, frames_planned=5)  # never opened
    b.stream_error("RESOURCE_EXHAUSTED", "max_sessions")
    sa, sb = session_stats(a), session_stats(b)
    assert (sa["not_sent"], sa["unanswered"]) == (2, 1)
    assert (sb["not_sent"], sb["unanswered"]) == (5, 0)
    agg = aggregate_stats([a, b])
    assert (agg["frames_planned"], agg["not_sent"], agg["unanswered"]) == (10, 7, 1)
    assert agg["frames_planned"] == agg["results"] + agg["unanswered"] + agg["not_sent"]
    text = summary_text({"aggregate": agg, "sessions": [sa, sb]})
    assert "frames planned 10: answered 2, sent but unanswered 1, not sent 7" in text


def test_config_names_the_bad_field() -> None:
    for kwargs, field in (({"sessions": 0}, "sessions"), ({"warmup": 5, "frames": 5}, "warmup"),
                          ({"policy": "newest"}, "policy"), ({"fps": 0.0}, "fps"),
                          ({"encoding": "webp"}, "encoding"), ({"width": 80}, "width"),
                          ({"in_flight": -1}, "in_flight"), ({"timeout": 0.0}, "timeout"),
                          ({"timeout": float("inf")}, "timeout"),
                          ({"fps": 2.0, "timeout": 0.5}, "timeout")):
        with pytest.raises(ValueError, match=field):
            LoadConfig(**kwargs)


def test_synthetic_frames_are_the_scan_s_frames() -> None:
    scan = SyntheticScan(seed=3, num_frames=3, width=64, height=48)
    frames = load_frames(LoadConfig(frames=3, warmup=0, seed=3, width=64, height=48))
    assert [f.index for f in frames] == [0, 1, 2]
    for got, want in zip(frames, scan, strict=True):
        np.testing.assert_array_equal(got.color, want.color)
        np.testing.assert_array_equal(got.depth, want.depth)


@pytest.mark.skipif(not TUM.is_dir(), reason=f"TUM sample sequence absent at {TUM}")
def test_a_short_source_is_replayed_renumbered_and_resized() -> None:
    n = len(open_source(TUM))
    frames = load_frames(LoadConfig(frames=n + 2, warmup=0, data=str(TUM), width=80, height=60))
    assert [f.index for f in frames] == list(range(n + 2))
    assert all(b.timestamp > a.timestamp for a, b in pairwise(frames))
    np.testing.assert_array_equal(frames[n].color, frames[0].color)  # second pass
    assert frames[0].color.shape == (60, 80, 3) and frames[0].depth.shape == (60, 80)
    assert frames[0].intrinsics.width == 80 and frames[0].intrinsics.fx == pytest.approx(
        open_source(TUM).intrinsics.fx / 8)


def test_resize_takes_nearest_labels_and_scales_intrinsics() -> None:
    frame = SyntheticScan(seed=2, num_frames=1, width=64, height=48)[0]
    small = resize_frame(frame, 32, 24)
    assert small.color.shape == (24, 32, 3) and small.depth.shape == (24, 32)
    assert small.intrinsics.fx == pytest.approx(frame.intrinsics.fx / 2)
    assert set(np.unique(small.label)) <= set(np.unique(frame.label))  # no blended ids
    assert set(np.unique(small.depth)) <= set(np.unique(frame.depth))


# ---------------------------------------------------------------- real server

@pytest.fixture(scope="module")
def server():
    with EmbeddedServer(embedded_config(weights="untrained"), mode="thread") as s:
        yield s


def _consistent(report: dict, sessions: int, frames: int, warmup: int) -> None:
    agg = report["aggregate"]
    assert agg["sessions"] == sessions == len(report["sessions"])
    assert agg["frames_planned"] == agg["frames_sent"] == agg["results"] == sessions * frames
    assert agg["not_sent"] == agg["unanswered"] == 0
    assert agg["measured"] == sessions * (frames - warmup)
    parts = agg["processed"] + agg["dropped"] + agg["skipped"] + agg["rejected"]
    assert parts == agg["measured"]
    for key in ("processed", "dropped", "measured"):
        assert sum(s[key] for s in report["sessions"]) == agg[key]
    lat = agg["latency_ms"]
    assert lat["count"] == agg["processed"]
    assert 0 < lat["p50"] <= lat["p90"] <= lat["p99"] <= lat["max"]
    assert agg["fps"] > 0
    assert len(report["samples"]["index"]) == agg["results"]
    stages = report["server_timings_ms"]
    assert {"total", "encoder2d", "tree_update"} <= set(stages)
    assert stages["total"]["count"] == agg["processed"]


async def test_open_loop_latency_includes_the_wait_for_an_in_flight_slot(server) -> None:
    """--fps far above what the server sustains with one frame in flight: frame k cannot
    leave before result k-1 is read, so from its scheduled time (k/fps after the first)
    it waited at least every earlier round trip. Latency measured from the actual send
    (coordinated omission) would be one round trip only."""
    fps = 1000.0
    config = LoadConfig(frames=6, warmup=0, fps=fps, in_flight=1, width=80, height=60,
                        progress=False)
    report = await run_load(server.target, config)
    cols = report["samples"]
    lag = np.array(cols["send_lag_ms"])
    latency = np.array(cols["latency_ms"])
    round_trips = latency - lag
    for k in range(1, len(latency)):
        assert latency[k] >= round_trips[:k + 1].sum() - 1000.0 * k / fps - 0.01
    agg = report["aggregate"]
    assert agg["latency_origin"] == "scheduled" and agg["offered_fps"] == fps
    assert agg["send_lag_ms"]["max"] == pytest.approx(lag.max(), abs=1e-3)
    assert agg["latency_ms"]["max"] > agg["latency_from_send_ms"]["max"]
    assert agg["send_fps"] < fps
    closed = await run_load(server.target, replace(config, fps=None))
    assert closed["aggregate"]["latency_origin"] == "sent"
    assert set(closed["samples"]["send_lag_ms"]) == {None}


def test_cli_two_sessions_json_and_plot(server, tmp_path, capsys) -> None:
    out, png = tmp_path / "run.json", tmp_path / "run.png"
    rc = main(["--target", server.target, "--synthetic", *SIZE, "--sessions", "2",
               "--frames", "5", "--warmup", "1", "--json", str(out), "--plot", str(png),
               "--quiet"])
    assert rc == 0
    report = read_json(out)
    _consistent(report, sessions=2, frames=5, warmup=1)
    assert report["aggregate"]["errors"] == {} and report["aggregate"]["processed"] == 8
    # the defaults: a closed loop of 2 frames in flight, said in the JSON and the text
    assert report["config"]["in_flight"] == 2 and report["config"]["fps"] is None
    assert report["aggregate"]["in_flight_limit"] == 2
    assert report["config"]["width"] == 80 and report["server"]["model"] == "untrained"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    import matplotlib.image

    assert matplotlib.image.imread(png).shape[1] > 600
    text = capsys.readouterr().out
    assert "aggregate FPS" in text and "server_total" in text
    assert "offered: closed loop, at most 2 frames in flight per session\n" in text
    assert f"achieved: aggregate FPS {report['aggregate']['fps']:.1f}" in text


async def test_rejected_frames_are_counted_by_status_code(server) -> None:
    config = LoadConfig(sessions=2, frames=4, warmup=0, seed=1, width=80, height=60,
                        in_flight=1, progress=False)
    frames = load_frames(config)
    frames[2] = replace(frames[2], depth=np.zeros_like(frames[2].depth))  # nothing to fuse
    report = await run_load(server.target, config, frames)
    _consistent(report, sessions=2, frames=4, warmup=0)
    agg = report["aggregate"]
    assert agg["rejected"] == 2 and agg["processed"] == 6
    assert agg["errors"] == {"INVALID_ARGUMENT": 2}
    assert all(s["errors"] == {"INVALID_ARGUMENT": 1} for s in report["sessions"])
    (message,) = agg["error_messages"]  # the server's words, not just the code
    assert message["code"] == "INVALID_ARGUMENT" and message["count"] == 2
    assert "depth" in message["message"]
    status = Counter(report["samples"]["status"])
    assert status == Counter({"processed": 6, "rejected": 2})


async def test_a_stream_ended_by_an_error_counts_what_it_left_unsent_and_unanswered() -> None:
    """A message over the server's limit ends even a frame_errors=report stream: with one
    frame in flight, frames 0-3 are answered, the fifth is sent and never answered, five
    are never sent."""
    base = embedded_config(weights="untrained")
    small = replace(base, limits=replace(base.limits, max_message_bytes=256 * 1024))
    config = LoadConfig(frames=10, warmup=0, width=80, height=60, in_flight=1,
                        progress=False)
    frames = load_frames(config)
    noise = np.random.default_rng(0).integers(0, 256, (960, 1280, 3), dtype=np.uint8)
    frames[4] = replace(frames[4], color=noise,  # about 1 MB as JPEG
                        depth=np.ones((960, 1280), np.float32),
                        intrinsics=replace(frames[4].intrinsics, width=1280, height=960))
    with EmbeddedServer(small, mode="thread") as server:
        report = await run_load(server.target, config, frames)
    agg = report["aggregate"]
    assert (agg["results"], agg["unanswered"], agg["not_sent"]) == (4, 1, 5)
    assert report["sessions"][0]["unanswered"] == 1 and report["sessions"][0]["not_sent"] == 5
    (error,) = agg["error_messages"]
    assert error["code"] == "RESOURCE_EXHAUSTED" and "larger than max" in error["message"]
    text = summary_text(report)
    assert "frames planned 10: answered 4, sent but unanswered 1, not sent 5" in text


async def test_a_session_that_never_opened_leaves_the_paced_send_rate_of_the_others() -> None:
    """max_sessions 1, two paced sessions: one streams, the other is refused. The
    aggregate send rate is the streaming session's (the refused one sent nothing), not
    NaN, and the summary prints it."""
    config = LoadConfig(sessions=2, frames=6, warmup=1, fps=20, width=80, height=60,
                        in_flight=1, progress=False)
    with EmbeddedServer(embedded_config(weights="untrained", max_sessions=1),
                        mode="thread") as server:
        report = await run_load(server.target, config)
    agg, (ran, refused) = report["aggregate"], sorted(report["sessions"],
                                                      key=lambda s: -s["processed"])
    assert ran["processed"] == 5 and refused["processed"] == 0
    assert agg["errors"] == {"RESOURCE_EXHAUSTED": 1}
    assert math.isfinite(ran["send_fps"]) and agg["send_fps"] == ran["send_fps"]
    assert f"sent at {agg['send_fps']:.1f} FPS" in summary_text(report)


def test_compare_prints_both_reports(server, tmp_path, capsys) -> None:
    paths = []
    for policy in ("all", "latest"):
        path = tmp_path / f"{policy}.json"
        assert main(["--target", server.target, *SIZE, "--frames", "4", "--warmup", "1",
                     "--policy", policy, "--fps", "20", "--json", str(path), "--quiet"]) == 0
        paths.append(path)
    capsys.readouterr()
    assert main(["--compare", str(paths[0]), str(paths[1])]) == 0
    text = capsys.readouterr().out
    assert str(paths[0]) in text and str(paths[1]) in text
    policy_row = next(line for line in text.splitlines() if line.startswith("policy"))
    assert policy_row.split()[1:] == ["all", "latest"]
    fps_row = next(line for line in text.splitlines() if line.startswith("aggregate FPS"))
    values = [json.loads(path.read_text())["aggregate"]["fps"] for path in paths]
    assert fps_row.split()[2:4] == [f"{v:.2f}" for v in values]


def test_compare_refuses_a_file_that_is_not_a_report(tmp_path, capsys) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text('{"hello": 1}')
    assert main(["--compare", str(bad), str(bad)]) == 2
    assert "not a fapc-loadtest report" in capsys.readouterr().err
    assert main(["--compare", str(tmp_path / "missing.json"), str(bad)]) == 2
    assert "missing.json" in capsys.readouterr().err


def test_compare_refuses_a_report_with_figures_missing(server, tmp_path, capsys) -> None:
    """A report cut short or edited by hand ended --compare with a KeyError traceback."""
    path = tmp_path / "full.json"
    assert main(["--target", server.target, *SIZE, "--frames", "3", "--warmup", "0",
                 "--json", str(path), "--quiet"]) == 0
    report = json.loads(path.read_text())
    del report["aggregate"]["fps"], report["aggregate"]["latency_ms"]["p99"]
    cut = tmp_path / "cut.json"
    cut.write_text(json.dumps(report))
    capsys.readouterr()
    assert main(["--compare", str(path), str(cut)]) == 2
    err = capsys.readouterr().err
    assert err == (f"fapc-loadtest: {cut}: a fapc-loadtest report without aggregate.fps, "
                   "aggregate.latency_ms.p99\n")
    del report["aggregate"]
    cut.write_text(json.dumps(report))
    assert main(["--compare", str(cut), str(path)]) == 2
    assert capsys.readouterr().err.endswith("a fapc-loadtest report without aggregate\n")


def test_embedded_subprocess_server(tmp_path) -> None:
    out = tmp_path / "embedded.json"
    rc = main(["--embedded", "--weights", "untrained", *SIZE, "--frames", "3", "--warmup", "0",
               "--in-flight", "1", "--json", str(out), "--quiet"])
    assert rc == 0
    report = read_json(out)
    _consistent(report, sessions=1, frames=3, warmup=0)
    assert report["server"]["target"].startswith("127.0.0.1:")


async def test_latest_policy_drops_are_counted_as_the_server_counts_them(server) -> None:
    # every frame sent at once: the server drops the ones not yet started (how many
    # depends on timing; the counts must agree whatever it is)
    config = LoadConfig(sessions=2, frames=8, warmup=2, policy="latest", seed=2, width=80,
                        height=60, in_flight=0, progress=False)
    report = await run_load(server.target, config)
    _consistent(report, sessions=2, frames=8, warmup=2)  # the last frame is always processed
    cols = report["samples"]
    for s in report["sessions"]:
        statuses = [st for n, st in zip(cols["session"], cols["status"], strict=True)
                    if n == s["number"]]
        assert statuses.count("dropped") == s["frames_dropped_server"]
        assert statuses.count("processed") + statuses.count("dropped") == 8
        assert statuses[-1] == "processed"  # the newest frame is never dropped
    agg = report["aggregate"]
    assert agg["drop_fraction"] == pytest.approx(agg["dropped"] / agg["measured"])


def test_unreachable_target_and_missing_data_are_one_line_errors(tmp_path, capsys) -> None:
    import socket

    with socket.socket() as sock:  # a port nothing listens on
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    assert main(["--target", f"127.0.0.1:{port}", *SIZE, "--frames", "2", "--warmup", "0",
                 "--quiet"]) == 1
    assert "UNAVAILABLE" in capsys.readouterr().err
    assert main(["--target", f"127.0.0.1:{port}", "--data", str(tmp_path / "nothing"),
                 "--frames", "2", "--warmup", "0", "--quiet"]) == 2
    assert "nothing" in capsys.readouterr().err


class _Silent(pb_grpc.SegmentationServiceServicer):
    """Opens sessions, then takes every frame and never answers one (a stalled server)."""

    def GetServerInfo(self, request, context):
        return pb.ServerInfo(version="silent")

    def CreateSession(self, request, context):
        return pb.Session(session_id="silent", config=request)

    def CloseSession(self, request, context):
        return pb.SessionInfo(session_id=request.session_id)

    def StreamFrames(self, request_iterator, context):
        ended = threading.Event()
        context.add_callback(ended.set)  # the client gave up: free the thread
        for _ in request_iterator:
            pass
        ended.wait(60)
        return iter(())


@pytest.fixture
def silent_server():
    server = grpc.server(futures.ThreadPoolExecutor(8))
    pb_grpc.add_SegmentationServiceServicer_to_server(_Silent(), server)
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    yield f"127.0.0.1:{port}"
    server.stop(0)


async def test_a_server_that_never_answers_ends_the_run_as_deadline_exceeded(silent_server):
    config = LoadConfig(sessions=2, frames=3, warmup=0, width=80, height=60, timeout=0.5,
                        progress=False)
    # wait_for: without a deadline of its own the run would wait forever
    report = await asyncio.wait_for(run_load(silent_server, config), 30)
    agg = report["aggregate"]
    assert agg["errors"] == {"DEADLINE_EXCEEDED": 2} and agg["results"] == 0
    assert agg["frames_sent"] == 4  # 2 in flight each (the default); the third waits
    assert agg["error_messages"] == [{"code": "DEADLINE_EXCEEDED", "count": 2,
                                      "message": "no result for 0.5 s (--timeout)"}]


def test_cli_timeout_flag(silent_server, capsys) -> None:
    assert main(["--target", silent_server, *SIZE, "--frames", "2", "--warmup", "0",
                 "--timeout", "0.5", "--quiet"]) == 1
    assert "DEADLINE_EXCEEDED 1" in capsys.readouterr().out
    for bad in ("0", "-1", "nan", "inf", "soon"):
        with pytest.raises(SystemExit) as e:
            main(["--target", silent_server, "--timeout", bad])
        # not just "--timeout": the usage line printed with any error names it too
        assert e.value.code == 2 and "argument --timeout: --timeout " in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--target", silent_server, "--fps", "1", "--timeout", "0.5"])
    assert "timeout must be longer than a frame interval" in capsys.readouterr().err


@pytest.mark.parametrize(("argv", "message"), [
    (["--fps", "nan"], "--fps must be a finite number > 0"),
    (["--fps", "inf"], "--fps must be a finite number > 0"),
    (["--fps", "0"], "--fps must be a finite number > 0"),
    (["--points-per-frame", "-5"], "--points-per-frame must be in 0.."),
    (["--points-per-frame", "many"], "--points-per-frame takes a whole number"),
    (["--weights", "untrained"], "--weights: for the embedded server only"),
    (["--workers", "2"], "--workers: for the embedded server only"),
    (["--workers", "0"], "--workers: for the embedded server only"),
])
def test_bad_flags_are_usage_errors_naming_the_flag(argv, message, capsys) -> None:
    with pytest.raises(SystemExit) as e:
        main(["--target", "127.0.0.1:1", *argv])
    assert e.value.code == 2 and message in capsys.readouterr().err


def test_config_refuses_what_the_flags_refuse() -> None:
    for kwargs, field in (({"fps": float("nan")}, "fps"), ({"fps": float("inf")}, "fps"),
                          ({"points_per_frame": -5}, "points_per_frame"),
                          ({"points_per_frame": 2**32}, "points_per_frame")):
        with pytest.raises(ValueError, match=field):
            LoadConfig(**kwargs)


@pytest.mark.parametrize("mode", ["thread", "process"])
def test_an_embedded_server_that_cannot_start_says_why(tmp_path, mode: str) -> None:
    missing = tmp_path / "no-such-weights.pt"
    server = EmbeddedServer(embedded_config(weights=str(missing)), mode=mode)
    with pytest.raises(RuntimeError, match=r"no-such-weights\.pt"):
        server.start()
    server.stop()  # nothing left running; stopping again is harmless


def test_the_embedded_servers_maps_fit_in_half_the_machines_memory(caplog) -> None:
    """The embedded server shares the machine with its client: its limits bound all its
    maps together, and it does not warn that they could outgrow the memory."""
    memory = physical_memory_bytes()
    config = embedded_config(weights="untrained", max_sessions=8)
    lim = config.limits
    assert 0 < lim.max_points_total * EMBEDDED_BYTES_PER_POINT <= memory // 2
    assert lim.max_points_per_session * lim.max_sessions <= lim.max_points_total
    caplog.set_level("WARNING", logger="fapc.server.sessions")
    with EmbeddedServer(config, mode="thread"):
        pass
    assert not [r for r in caplog.records if "outgrow" in r.getMessage()]


def test_the_default_load_is_a_closed_loop_and_every_default_is_in_the_help() -> None:
    """With no flags every frame was sent at once (no in-flight bound): latency grew
    with the queue, and --help did not say so."""
    def parsed(*argv: str) -> LoadConfig:
        return config_from_args(build_parser().parse_args(["--embedded", *argv]))

    assert parsed().in_flight == 2 and parsed().fps is None
    assert parsed("--fps", "10").in_flight == 0  # a rate: open loop, the server sees it
    assert parsed("--fps", "10", "--in-flight", "3").in_flight == 3
    assert parsed("--in-flight", "0").in_flight == 0
    assert LoadConfig().in_flight == 2 and LoadConfig(fps=5.0).in_flight == 0
    parser = build_parser()
    text = parser.format_help()
    blocks = re.split(r"\n(?=  -)", text.split("options:", 1)[1])
    for action in parser._actions:
        if action.default is None or action.default is False or not action.help:
            continue
        if action.dest == "help":
            continue
        block = next(b for b in blocks if b.lstrip().startswith(action.option_strings[0]))
        assert "default" in block, block


def _report(fps: float | None, sessions: int) -> dict:
    logs = []
    for n in range(sessions):
        log = _log(n, 0.0, [0.5, 1.0, 1.5, 2.0], warmup=1)
        log.fps, log.in_flight = fps, 0 if fps else 2
        logs.append(log)
    return build_report(logs, config={}, server={}, machine={}, duration_s=2.0)


@pytest.mark.parametrize(("fps", "origin"), [(None, "actual"), (4.0, "scheduled")])
def test_the_plot_names_its_latency_origin_and_keeps_the_legend_off_the_data(fps, origin
                                                                              ) -> None:
    """The axis read "latency from sent send", and the legend sat on the points."""
    import matplotlib.pyplot as plt

    report = _report(fps, sessions=3)
    fig = report_figure(report)
    try:
        fig.canvas.draw()
        ax = fig.axes[0]
        assert ax.get_ylabel() == f"end-to-end latency from {origin} send (ms)"
        legend = ax.get_legend()
        assert [t.get_text() for t in legend.get_texts()] == ["session 0", "session 1",
                                                              "session 2"]
        assert not legend.get_window_extent().overlaps(ax.get_window_extent())
        offered = ("open loop, 4.0 FPS per session (12.0 in all), no in-flight limit" if fps
                   else "closed loop, at most 2 frames in flight per session")
        assert fig.get_suptitle() == f"offered: {offered}"
        assert f"offered: {offered}\n" in summary_text(report)
    finally:
        plt.close(fig)
