"""``fapc-loadtest``: N concurrent sessions replaying a scan against a FAPC server.

    fapc-loadtest --embedded --synthetic --sessions 4 --frames 60 --warmup 10 \\
        --json run.json --plot run.png
    fapc-loadtest --target host:50051 --data scans/scene0000_00 --fps 15 --policy latest
    fapc-loadtest --target fapc.example:443 --tls-ca ca.pem --token-file token.txt
    fapc-loadtest --compare a.json b.json

Every session streams the same frames (read or rendered once, before the clock starts)
on its own channel, with index numbers 0..M-1; a source shorter than ``--frames`` is
replayed from its start again. Frames are encoded as they are sent, so the client's
encoding is part of the measured path. What the figures mean: :mod:`fapc.client._report`.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import os
import platform
import sys
import time
from collections.abc import AsyncIterator, Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import grpc
import numpy as np

from fapc.client import _cli
from fapc.client import _report as report_mod
from fapc.client import _report_view as view
from fapc.client._aio import AsyncClient
from fapc.client._codec import COLOR_ENCODINGS, DEPTH_ENCODINGS, FrameResult
from fapc.client._errors import DeadlineExceeded, FapcError
from fapc.client._loadconfig import (
    DEFAULT_IN_FLIGHT,
    DEFAULT_TIMEOUT_S,
    POLICIES,
    LoadConfig,
    Uint32,
    load_frames,
)
from fapc.client._report import Sample, SessionLog
from fapc.config import Positive, problem
from fapc.data.frame import Frame, resize_frame  # noqa: F401 (the load tester's API)

logger = logging.getLogger(__name__)

# ---------------------------------------------------------------- the run

@dataclass
class _Progress:
    """Live display: a tqdm bar on stderr with aggregate FPS and recent latency."""

    total: int
    enabled: bool

    def __post_init__(self) -> None:
        from tqdm import tqdm

        self._bar = tqdm(total=self.total, unit="frame", disable=not self.enabled,
                         file=sys.stderr, dynamic_ncols=True, desc="loadtest")
        self._recent: list[float] = []
        self._last = 0.0

    def update(self, sample: Sample, dropped: int) -> None:
        if sample.latency_ms is not None and sample.status == "processed":
            self._recent = [*self._recent[-49:], sample.latency_ms]
        self._bar.update(1)
        now = time.perf_counter()
        if now - self._last > 0.25 and self._recent:
            self._last = now
            self._bar.set_postfix(p50_ms=f"{np.median(self._recent):.0f}", dropped=dropped,
                                  refresh=False)

    def close(self) -> None:
        self._bar.close()


async def _window(frames: Sequence[Frame], log: SessionLog,
                  slots: asyncio.Semaphore | None) -> AsyncIterator[Frame]:
    """The frames, each waiting for a free in-flight slot (released per result)."""
    for frame in frames:
        if slots is not None:
            await slots.acquire()
        log.frames_sent += 1
        yield frame


async def _within(results: AsyncIterator[FrameResult], timeout: float
                  ) -> AsyncIterator[FrameResult]:
    """The results; ``DeadlineExceeded`` when the next one takes over ``timeout`` seconds
    (the wait is cancelled, and with it the call)."""
    while True:
        try:
            async with asyncio.timeout(timeout):
                result = await anext(results)
        except StopAsyncIteration:
            return
        except TimeoutError:
            raise DeadlineExceeded(f"no result for {timeout:g} s (--timeout)",
                                   grpc.StatusCode.DEADLINE_EXCEEDED) from None
        yield result


def _sample(log: SessionLog, result: FrameResult, t0: float, warmup: int) -> Sample:
    """The result as the report counts it; a paced frame's latency runs from its scheduled
    send time (the hand-off latency plus the send lag: no coordinated omission)."""
    code = result.error.code.name if result.error is not None and result.error.code else None
    if result.error is not None and code is None:
        code = "UNKNOWN"
    latency = result.latency_ms
    if latency is not None and result.send_lag_ms is not None:
        latency += result.send_lag_ms
    return Sample(
        session=log.number, index=result.frame_index, t_s=time.perf_counter() - t0,
        latency_ms=latency, status=result.status,
        warmup=len(log.samples) < warmup, timings_ms=result.timings_ms, error=code,
        error_message=result.error.details if result.error is not None else None,
        send_lag_ms=result.send_lag_ms,
    )


async def _run_session(target: str, config: LoadConfig, frames: Sequence[Frame],
                       log: SessionLog, t0: float, progress: _Progress,
                       options: Mapping[str, Any]) -> str:
    """One session on its own channel (``options``: AsyncClient's credentials): create,
    stream every frame, record each result, close.

    Returns the model the session ran (its effective config names it).
    """
    async with AsyncClient(target, timeout=config.timeout, **options) as client:
        try:
            session = await client.create_session(
                frames[0].intrinsics, backlog=config.policy, frame_errors="report",
                points_per_frame=config.points_per_frame, name=f"loadtest-{log.number}")
        except FapcError as e:
            log.stream_error(e.code.name if e.code else "UNKNOWN", e.details)
            return ""
        log.session_id = session.id
        log.started_s = time.perf_counter() - t0
        slots = asyncio.Semaphore(config.in_flight) if config.in_flight else None
        try:
            # reconnect=None: a load test reports a failing server, it does not hide it
            results = client.stream(session, _window(frames, log, slots), fps=config.fps,
                                    encoding=config.encoding,
                                    depth_encoding=config.depth_encoding, reconnect=None)
            async for result in _within(results, config.timeout):
                if slots is not None:
                    slots.release()
                log.samples.append(_sample(log, result, t0, config.warmup))
                log.frames_dropped = result.frames_dropped
                progress.update(log.samples[-1], log.frames_dropped)
        except FapcError as e:
            log.stream_error(e.code.name if e.code else "UNKNOWN", e.details)
        finally:
            with contextlib.suppress(FapcError):
                await client.close_session(session)
    return session.config.model


def _machine() -> dict[str, Any]:
    return {"cpu_count": os.cpu_count(), "platform": platform.platform(),
            "python": platform.python_version(), "load_average": list(os.getloadavg())}


async def _server_info(target: str, options: Mapping[str, Any], timeout: float
                       ) -> dict[str, Any]:
    async with AsyncClient(target, timeout=timeout, **options) as client:
        info = await client.server_info()
    return {"target": target, **_cli.describe(options), "version": info.version,
            "model": info.model,
            "device": info.device, "workers": info.workers,
            "torch_threads": info.torch_threads}


async def run_load(target: str, config: LoadConfig, frames: Sequence[Frame] | None = None,
                   client_options: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Run the load test against ``target`` and return its report (see :mod:`_report`).

    ``client_options``: keyword arguments of every channel's :class:`AsyncClient` (token,
    TLS PEMs: :func:`fapc.client._cli.connection_options`); the report's ``server``
    records whether TLS, a client certificate and a token were used, never the token.
    """
    frames = list(frames) if frames is not None else load_frames(config)
    if len(frames) != config.frames:
        raise ValueError(f"frames: expected {config.frames}, got {len(frames)}")
    options = dict(client_options or {})
    server = await _server_info(target, options, config.timeout)
    logs = [SessionLog(number=n, fps=config.fps, in_flight=config.in_flight,
                       frames_planned=config.frames) for n in range(config.sessions)]
    progress = _Progress(config.sessions * config.frames, config.progress)
    t0 = time.perf_counter()
    try:
        models = await asyncio.gather(*(_run_session(target, config, frames, log, t0, progress,
                                                     options) for log in logs))
    finally:
        progress.close()
    duration = time.perf_counter() - t0
    server["model"] = server["model"] or next((m for m in models if m), "")
    settings = {**asdict(config), "width": frames[0].intrinsics.width,
                "height": frames[0].intrinsics.height}
    return report_mod.build_report(logs, config=settings, server=server, machine=_machine(),
                                   duration_s=duration)


# ---------------------------------------------------------------- the command

def _number_arg(flag: str, read: type, kind: Any, what: str) -> Callable[[str], Any]:
    """An argparse type: a number (``read`` from the text) of settings type ``kind`` (its
    range: ``Positive``, ``Uint32``); the error names ``flag``."""
    def parse(value: str) -> Any:
        try:
            number = read(value)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{flag} takes {what}, got {value!r}") from None
        if (why := problem(number, kind)) is not None:
            raise argparse.ArgumentTypeError(f"{flag} {why}, got {value}")
        return number

    return parse


def _fps_arg(value: str) -> float | None:
    return None if value == "max" else _number_arg("--fps", float, Positive,
                                                   "a number or 'max'")(value)


def _size_arg(value: str) -> tuple[int, int]:
    try:
        return _cli.parse_size(value)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


class _Defaults(argparse.ArgumentDefaultsHelpFormatter):
    """Each option's default after its help, unless the help states it or there is none."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        if action.default is None or action.default is False or "default" in action.help:
            return action.help
        return super()._get_help_string(action)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="fapc-loadtest", formatter_class=_Defaults,
        description="Concurrent sessions replaying a scan against a FAPC server: FPS, "
                    "latency percentiles, server stage timings, drops and errors. By "
                    f"default each session is a closed loop: at most {DEFAULT_IN_FLIGHT} "
                    "frames in flight, the next sent when a result comes back.")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--target", metavar="HOST:PORT", help="the server to load")
    where.add_argument("--embedded", action="store_true",
                       help="start a server in a subprocess on a free port and load it")
    what = p.add_mutually_exclusive_group()
    what.add_argument("--data", metavar="PATH", help="ScanNet export or scannet_frames_25k "
                      "scene, .sens file or TUM folder")
    what.add_argument("--synthetic", action="store_true",
                      help="render a synthetic scan (the default when --data is not given)")
    p.add_argument("--seed", type=int, default=0, help="synthetic scan seed")
    p.add_argument("--size", type=_size_arg, default=None, metavar="WxH",
                   help="resize frames to WxH (default: the scan's own size; a synthetic "
                        "scan is rendered at 320x240)")
    p.add_argument("--sessions", type=int, default=1, help="concurrent sessions")
    p.add_argument("--fps", type=_fps_arg, default=None, metavar="F|max",
                   help="send F frames per second per session on a fixed schedule: an open "
                        "loop, latency measured from each frame's scheduled send time, how "
                        "far sends fell behind reported (default: max, as fast as "
                        "--in-flight lets)")
    p.add_argument("--frames", type=int, default=50, help="frames per session, warm-up included")
    p.add_argument("--warmup", type=int, default=5, help="first results per session not counted")
    p.add_argument("--policy", choices=POLICIES, default="all", help="backlog policy")
    p.add_argument("--encoding", choices=COLOR_ENCODINGS, default="jpeg", help="colour encoding")
    p.add_argument("--depth-encoding", choices=DEPTH_ENCODINGS, default="png",
                   help="depth encoding")
    p.add_argument("--points-per-frame", default=0,
                   type=_number_arg("--points-per-frame", int, Uint32, "a whole number"),
                   help="points sampled per frame; 0 = the server's default (default: 0)")
    p.add_argument("--in-flight", type=int, default=None, metavar="K",
                   help="at most K unanswered frames per session; 0 = no client limit, "
                        "every frame sent at once, so latency measures the queue in gRPC "
                        f"and the server (default: {DEFAULT_IN_FLIGHT}, a closed loop; 0 "
                        "when --fps is given, an open loop)")
    p.add_argument("--timeout", type=_number_arg("--timeout", float, Positive, "seconds"),
                   default=DEFAULT_TIMEOUT_S, metavar="SECONDS",
                   help="per frame: the longest a session waits for its next result (and "
                        "for each session call) before its stream ends as DEADLINE_EXCEEDED, "
                        f"counted in the errors; must exceed 1/--fps (default "
                        f"{DEFAULT_TIMEOUT_S:g})")
    p.add_argument("--json", metavar="OUT", help="write the report as JSON")
    p.add_argument("--plot", metavar="OUT.png", help="write latency/FPS plots as PNG")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--weights", default=None,
                   help="--embedded: weights file or 'untrained' (default: the shipped ones)")
    p.add_argument("--workers", type=_number_arg("--workers", int, Uint32, "a whole number"),
                   default=None, help="--embedded: worker pool size (default: the server's)")
    p.add_argument("--compare", nargs=2, metavar=("A.json", "B.json"),
                   help="print two reports side by side and exit")
    _cli.add_connection_arguments(p)
    return p


def config_from_args(args: argparse.Namespace) -> LoadConfig:
    width, height = args.size or (0, 0)
    return LoadConfig(
        sessions=args.sessions, frames=args.frames, warmup=args.warmup, fps=args.fps,
        policy=args.policy, encoding=args.encoding, depth_encoding=args.depth_encoding,
        in_flight=args.in_flight, points_per_frame=args.points_per_frame,
        timeout=args.timeout, data=args.data,
        seed=args.seed, width=width, height=height, progress=not args.quiet,
    )


def _compare(paths: Sequence[str]) -> int:
    try:
        a, b = (report_mod.read_json(p) for p in paths)
    except (OSError, ValueError) as e:  # missing file, bad JSON, not a report
        print(f"fapc-loadtest: {e}", file=sys.stderr)
        return 2
    print(f"A = {paths[0]}\nB = {paths[1]}\n")
    print(view.compare_text(a, b))
    return 0


def _run(args: argparse.Namespace, config: LoadConfig, options: dict[str, Any]
         ) -> dict[str, Any]:
    frames = load_frames(config)
    if args.target:
        return asyncio.run(run_load(args.target, config, frames, client_options=options))
    from fapc.cli import embedded_server

    with embedded_server(mode="process", weights=args.weights, workers=args.workers or 0,
                         max_sessions=max(16, config.sessions)) as server:
        return asyncio.run(run_load(server.target, config, frames))


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if args.compare:
        return _compare(args.compare)
    if not args.target and not args.embedded:
        parser.error("give --target HOST:PORT or --embedded (or --compare A.json B.json)")
    for flag, value in (("--weights", args.weights), ("--workers", args.workers)):
        if args.target and value is not None:
            parser.error(f"{flag}: for the embedded server only, not with --target (the "
                         f"server there has its own)")
    try:
        config = config_from_args(args)
        options = _cli.connection_options(args)
    except ValueError as e:
        parser.error(str(e))
    try:
        report = _run(args, config, options)
    except FapcError as e:  # nothing listening at --target, credentials refused, ...
        where = args.target or "embedded server"
        print(f"fapc-loadtest: {where}: {_cli.explain(e, options)}", file=sys.stderr)
        return 1
    except (OSError, ValueError) as e:  # the dataset could not be read
        print(f"fapc-loadtest: {e}", file=sys.stderr)
        return 2
    print(view.summary_text(report))
    if args.json:
        print(f"report: {report_mod.write_json(report, args.json)}")
    if args.plot:
        print(f"plot: {view.plot_report(report, args.plot)}")
    agg = report["aggregate"]
    return 0 if agg["processed"] > 0 and not agg["errors"] else 1


if __name__ == "__main__":
    sys.exit(main())
