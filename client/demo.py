"""``fapc demo``: one scan through an embedded server over the real gRPC path.

    fapc demo                          # a small synthetic scan, about a minute on 2 cores
    fapc demo --data scans/scene0000_00 --out demo-scannet
    fapc demo --target fapc.example:50051 --tls-ca ca.pem --token-file token.txt

It starts a server in a thread of this process (or uses the one at ``--target``),
streams the scan, prints FPS, latency and the 2D mIoU (:mod:`fapc.client._demo_report`)
and writes ``map.ply``, ``topview.png`` and ``demo.json`` into ``--out``: what each
figure means, docs/loadtest.md, "``fapc demo``".
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Annotated, Any

from fapc.client import _cli
from fapc.client._client import Client
from fapc.client._codec import COLOR_ENCODINGS, ColorEncoding, MapData, Session
from fapc.client._demo_report import StreamStats, figures, miou_lines, summary_lines
from fapc.client._errors import FapcError
from fapc.client._stream import ReconnectPolicy
from fapc.client._topview import ground_truth_points, write_picture
from fapc.client.follow import Follower, RerunSink, add_sink_arguments, sink_from_args
from fapc.client.replay import open_scan
from fapc.config import Between, Count, Positive, PositiveInt, check
from fapc.data.frame import Frame

DEFAULT_OUT = "fapc-demo"


@dataclass(frozen=True)
class DemoConfig:
    """What the demo streams and where it writes."""

    data: str | None = None  # ScanNet export, .sens or TUM folder; None = synthetic scan
    # what a ScanNet export's label images hold: scannetv2-labels.combined.tsv, "nyu40",
    # or None to find out from the scan (fapc.data.scannet_labels)
    label_map: str | None = None
    frames: PositiveInt = 60  # frames streamed at most (synthetic: frames rendered)
    stride: PositiveInt = 1  # --data: every stride-th frame
    width: Annotated[int, Between(8)] = 320  # synthetic render size; --data: resized to it
    height: Annotated[int, Between(8)] = 240  # when `resize`
    resize: bool = False  # --data: resize frames to width x height
    seed: int = 0  # synthetic scan seed
    fps: Positive | None = None  # target FPS; None = as fast as the server answers
    in_flight: Count = 2  # frames sent but unanswered at most (0 = no client limit)
    encoding: ColorEncoding = "jpeg"  # colour on the wire
    points_per_frame: Count = 0  # 0 = the server's default
    weights: str | None = None  # None = the shipped weights (untrained if missing)
    target: str | None = None  # HOST:PORT of a running server; None = start an embedded one
    out: str = DEFAULT_OUT  # output folder
    cut_height: float = 1.8  # top view: points higher than this above the floor are cut
    progress: bool = True
    rerun: RerunSink | None = None  # also log the scan to Rerun, as an observer (fapc view)

    def __post_init__(self) -> None:
        check(self)
        if self.target is not None and self.weights is not None:
            raise ValueError("weights: for the embedded server only, not with a target")


# ---------------------------------------------------------------- the scan

def open_demo_source(config: DemoConfig) -> Any:
    """The frame source: the dataset at ``config.data`` or a synthetic scan."""
    return open_scan(config.data, config.seed, config.frames, config.width, config.height,
                     config.label_map)


def load_frames(source: Any, config: DemoConfig) -> list[Frame]:
    """The frames to stream, read or rendered up front so the FPS is the service's."""
    from tqdm import tqdm

    from fapc.data.frame import resize_frame

    positions = range(0, len(source), config.stride)[: config.frames]
    frames = []
    for i in tqdm(positions, desc="reading scan" if config.data else "rendering scan",
                  unit="frame", disable=not config.progress, leave=False):
        frame = source[i]
        if config.resize:
            frame = resize_frame(frame, config.width, config.height)
        frames.append(frame)
    if not frames:
        raise ValueError(f"{config.data or 'the synthetic scan'} has no frames")
    return frames


# ---------------------------------------------------------------- streaming

def stream_scan(client: Client, session: Session, frames: Sequence[Frame],
                config: DemoConfig) -> StreamStats:
    """Stream ``frames`` on ``session`` (a label image with each) and score them."""
    from tqdm import tqdm

    by_index = {f.index: f for f in frames}
    stats = StreamStats()
    bar = tqdm(total=len(frames), desc="streaming", unit="frame", disable=not config.progress)
    # at most in_flight frames sent and unanswered: the stream's window of unacknowledged
    # frames; attempts=0: a demo shows failures, it does not reconnect past them
    bounded = ReconnectPolicy(attempts=0, window_frames=config.in_flight)
    t0 = time.perf_counter()
    try:
        for result in client.stream(session, frames, fps=config.fps, encoding=config.encoding,
                                    want_label_image=True,
                                    reconnect=bounded if config.in_flight else None):
            stats.add(result, by_index.get(result.frame_index))
            bar.update(1)
            if result.latency_ms is not None:
                bar.set_postfix(latency_ms=f"{result.latency_ms:.0f}",
                                points=result.map_points, refresh=False)
    except FapcError as e:
        stats.error = str(e)
    finally:
        bar.close()
    stats.seconds = time.perf_counter() - t0
    return stats


# ---------------------------------------------------------------- the command

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", metavar="PATH",
                        help="ScanNet export or scannet_frames_25k scene, .sens file or TUM "
                        "folder (default: a synthetic scan)")
    parser.add_argument("--label-map", default=None, metavar="PATH|nyu40",
                        help="--data ScanNet export: what its label images hold, "
                        "scannetv2-labels.combined.tsv (ScanNet ids) or 'nyu40' (default: "
                        "found out from the scan; without it there is no mIoU)")
    parser.add_argument("--frames", type=int, default=60, help="frames to stream at most")
    parser.add_argument("--stride", type=int, default=1, help="--data: every N-th frame")
    parser.add_argument("--size", default=None, metavar="WxH",
                        help="synthetic render size (default 320x240); with --data: resize")
    parser.add_argument("--seed", type=int, default=0, help="synthetic scan seed")
    parser.add_argument("--fps", type=float, default=None, help="target FPS (default: max)")
    parser.add_argument("--in-flight", type=int, default=2, metavar="K",
                        help="at most K unanswered frames (0 = no client limit; default 2)")
    parser.add_argument("--encoding", choices=COLOR_ENCODINGS, default="jpeg")
    parser.add_argument("--points-per-frame", type=int, default=0,
                        help="points sampled per frame (0 = the server's default)")
    parser.add_argument("--weights", default=None,
                        help="weights file or 'untrained' (default: the shipped weights)")
    parser.add_argument("--out", default=None, help="output folder; an earlier demo's files "
                        "in it are replaced (default: ./fapc-demo, or the first free of "
                        "./fapc-demo-2, -3, ...: a run never replaces an earlier one)")
    parser.add_argument("--cut-height", type=float, default=1.8,
                        help="top view: leave out points this far above the floor (0 = none)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--target", metavar="HOST:PORT",
                        help="a running server (default: start an embedded one)")
    parser.add_argument("--rerun", action="store_true",
                        help="also log the scan to Rerun as it runs (the options below)")
    add_sink_arguments(parser)
    _cli.add_connection_arguments(parser)


def config_from_args(args: argparse.Namespace) -> DemoConfig:
    width, height, resize = 320, 240, False
    if not args.rerun and (args.save or args.spawn or args.web):
        raise ValueError("--save, --spawn, --web: with --rerun")
    if args.size:
        (width, height), resize = _cli.parse_size(args.size), args.data is not None
    return DemoConfig(
        data=args.data, label_map=args.label_map, frames=args.frames, stride=args.stride,
        width=width, height=height, resize=resize, seed=args.seed, fps=args.fps,
        in_flight=args.in_flight, encoding=args.encoding,
        points_per_frame=args.points_per_frame, weights=args.weights,
        out=args.out or unused_folder(DEFAULT_OUT),
        cut_height=args.cut_height, progress=not args.no_progress, target=args.target,
        rerun=sink_from_args(args) if args.rerun else None,
    )


def _describe(source: Any, frames: Sequence[Frame], config: DemoConfig) -> str:
    k = frames[0].intrinsics
    kind = f"synthetic, seed {config.seed}" if config.data is None else config.data
    return f"{getattr(source, 'name', 'scan')} ({kind}), {len(frames)} frames {k.width}x{k.height}"


@dataclass
class Served:
    """What the server answered for the scan."""

    stats: StreamStats
    map_data: MapData
    server: dict[str, Any]  # model, device, workers, torch threads, start-up times


WARMUP_FRAMES = 2  # streamed on a session of their own before the scan is timed


def warm_up(client: Client, frames: Sequence[Frame], config: DemoConfig) -> float:
    """Seconds to stream the scan's first frames with a pose (and their label images) on a
    session of their own. A fresh server's one-time costs (numba kernels compiled, or read
    from numba's cache; torch's first calls) land here, not in the scan's figures."""
    t0 = time.perf_counter()
    posed = [f for f in frames if f.pose is not None][:WARMUP_FRAMES]
    session = client.create_session(frames[0].intrinsics, frame_errors="report",
                                    points_per_frame=config.points_per_frame,
                                    name="fapc-demo-warm-up")
    try:
        list(client.stream(session, posed, encoding=config.encoding, want_label_image=True,
                           reconnect=None))
    finally:
        client.close_session(session)
    return time.perf_counter() - t0


def kernels_compiled() -> int:
    """Numba kernels of fapc this process compiled (not read from numba's cache)."""
    from numba.core.registry import CPUDispatcher

    return sum(sum(obj.stats.cache_misses.values())
               for name, module in list(sys.modules.items()) if name.startswith("fapc.")
               for obj in vars(module).values() if isinstance(obj, CPUDispatcher))


def _startup(start_s: float | None, warm_s: float, compiled: int | None) -> str:
    """The start-up line: server start (embedded) and warm-up, and why they took long."""
    server = "" if start_s is None else f"server {start_s:.1f} s, "
    why = ("" if compiled is None else f"; first run: {compiled} numba kernels compiled and "
           "cached" if compiled else "; no numba kernel to compile: cached")
    return (f"start-up {(start_s or 0.0) + warm_s:.1f} s ({server}{WARMUP_FRAMES} warm-up "
            f"frames {warm_s:.1f} s{why}), not in the figures below")


def _stream_on(client: Client, frames: Sequence[Frame], config: DemoConfig,
               start_s: float | None = None, kernels_before: int = 0) -> Served:
    """Warm the server up, create a session, stream the scan, fetch the map, close.

    ``start_s``: the embedded server's start, None for a target; ``kernels_before``:
    :func:`kernels_compiled` before it started (it runs in this process).
    """
    warm_s = warm_up(client, frames, config)
    compiled = None if start_s is None else kernels_compiled() - kernels_before
    print(_startup(start_s, warm_s, compiled))
    session = client.create_session(frames[0].intrinsics, frame_errors="report",
                                    points_per_frame=config.points_per_frame, name="fapc-demo")
    info = client.server_info()
    model = session.config.model  # the effective config names the server's model
    warning = " (UNTRAINED: labels are meaningless)" if model == "untrained" else ""
    print(f"server   {client.target}: model {model}{warning} on {info.device}, "
          f"{info.workers} workers x {info.torch_threads} torch threads")
    follower = Follower(client, session.id, config.rerun) if config.rerun else None
    stats = stream_scan(client, session, frames, config)
    map_data = client.get_map(session)
    client.close_session(session)
    if follower is not None:  # its watch ended with the close
        print(follower.join())
    return Served(stats, map_data, {"model": model, "device": info.device, "workers": info.workers,
                                    "torch_threads": info.torch_threads, "start_s": start_s,
                                    "warmup_s": warm_s, "kernels_compiled": compiled})


def serve_and_stream(frames: Sequence[Frame], config: DemoConfig,
                     client_options: dict[str, Any] | None = None) -> Served:
    """Stream the scan and fetch its map on ``config.target`` (``client_options``: the
    Client's credentials) or on an embedded server started and stopped here."""
    options = client_options or {}
    if config.target is not None:
        print(f"start-up {WARMUP_FRAMES} warm-up frames on a session of their own ...",
              flush=True)
        with Client(config.target, **options) as client:
            served = _stream_on(client, frames, config)
        served.server.update(target=config.target, **_cli.describe(options))
        return served
    from fapc.cli import embedded_server

    print(f"start-up starting the server, then {WARMUP_FRAMES} warm-up frames (a first run "
          "compiles the numba kernels here, ~15-30 s, once: they are cached) ...", flush=True)
    before = kernels_compiled()
    local = embedded_server(weights=config.weights, max_sessions=4)
    with local as server, Client(server.target) as client:
        return _stream_on(client, frames, config, server.start_s, before)


def run_demo(config: DemoConfig, source: Any = None, frames: Sequence[Frame] | None = None,
             t_start: float | None = None, client_options: dict[str, Any] | None = None
             ) -> dict[str, Any]:
    """The whole demo; prints as it goes and returns what it wrote into ``demo.json``.

    ``source`` and ``frames`` are opened from ``config`` unless given; ``client_options``
    are the credentials for ``config.target`` (:func:`fapc.client._cli.connection_options`).
    """
    t_start = time.perf_counter() if t_start is None else t_start
    out = Path(config.out)
    if source is None:
        source = open_demo_source(config)
    if frames is None:
        frames = load_frames(source, config)
    scan = _describe(source, frames, config)
    print(f"scan     {scan}")
    if config.data is not None:
        from fapc.data import labels_reason

        print(f"labels   {'yes' if source.has_labels else 'no'}: {labels_reason(source)}")
    served = serve_and_stream(frames, config, client_options)
    truth = ground_truth_points(source, frames, served.map_data.xyz)
    truth_3d = truth.classes if truth is not None and truth.of_map_points else None
    fig = figures(served.stats, served.map_data, truth_3d)
    for line in summary_lines(fig):
        print(line)
    ply = served.map_data.write_ply(out / "map.ply")
    score = miou_lines(fig["iou_2d"])  # the picture says what the summary says
    title = f"{scan}\n" + ("2D mIoU " + "\n".join(score) if fig["iou_2d"] else score[0])
    png = write_picture(out / "topview.png", served.map_data, truth, config.cut_height, title)
    record = {"scan": scan, "config": asdict(config), "server": served.server, **fig,
              "total_s": time.perf_counter() - t_start}
    (out / "demo.json").write_text(json.dumps(record, indent=1) + "\n")
    print(f"wrote    {ply}, {png}, {out / 'demo.json'} ({record['total_s']:.0f} s in all)")
    return record


def unused_folder(base: str) -> str:
    """``base``, or the first of ``base-2``, ``base-3``, ... that does not exist."""
    name, n = base, 1
    while Path(name).exists():
        n += 1
        name = f"{base}-{n}"
    return name


def check_output_folder(out: Path) -> None:
    """Make ``out`` (parents included) and write a probe file in it; ``OSError`` when it
    is a file, or cannot be made or written in."""
    out.mkdir(parents=True, exist_ok=True)
    probe = out / f".fapc-demo-{os.getpid()}.probe"
    probe.write_bytes(b"")
    probe.unlink()


def run(args: argparse.Namespace) -> int:
    try:
        config = config_from_args(args)
        options = _cli.connection_options(args)
    except ValueError as e:
        print(f"fapc demo: {e}")
        return 2
    if config.rerun is not None:
        from fapc.client.view import rerun_module
        try:
            rerun_module()
        except ImportError as e:  # found out before the scan streams
            print(f"fapc demo: --rerun: {e}")
            return 2
    try:
        check_output_folder(Path(config.out))
    except OSError as e:  # found out before the scan streams, not after
        print(f"fapc demo: --out {config.out}: {e.strerror or e}")
        return 2
    if (Path(config.out) / "demo.json").exists():  # only a folder --out named
        print(f"out      {config.out}: replacing the demo written there before")
    t_start = time.perf_counter()
    try:
        source = open_demo_source(config)
        frames = load_frames(source, config)
    except (OSError, ValueError) as e:  # --data is not a readable scan (DatasetError too)
        print(f"fapc demo: {e}")
        return 2
    try:
        record = run_demo(config, source, frames, t_start, options)
    except FapcError as e:  # --target: nothing listening, credentials refused, ...
        print(f"fapc demo: {config.target}: {_cli.explain(e, options)}")
        return 1
    return 0 if record["processed"] > 0 and record["error"] is None else 1

