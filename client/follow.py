"""``fapc view``: follow a session on a server as it grows, in Rerun.

    fapc view --target HOST:PORT --save scan.rrd        # the newest session, headless
    fapc view --target HOST:PORT --session ID --spawn   # a native viewer
    fapc view --target HOST:PORT --web                  # the web viewer, served here
    fapc demo --rerun --save scan.rrd                   # the demo, logged as it runs

It watches the session (``WatchSession``: the map so far, then each frame's changes with
its pose and colour image) and logs every update to a :class:`~fapc.client.view.RerunView`
until the session closes. Rerun is an optional extra: ``pip install 'fapc[view]'``.
"""

from __future__ import annotations

import argparse
import threading
import time
from dataclasses import dataclass
from typing import Annotated, Any

from fapc.client import _cli
from fapc.client._client import Client
from fapc.client._codec import MapData, SessionInfo
from fapc.client._errors import FapcError, SessionNotFound
from fapc.config import Between, check
from fapc.v1 import types_pb2 as tpb
from fapc.wire import intrinsics_from_pb

AXES = {tpb.CAMERA_AXES_OPENGL: "opengl"}  # any other: OpenCV


@dataclass(frozen=True)
class RerunSink:
    """Where a recording goes: an .rrd file, a spawned native viewer, the web viewer."""

    save: str | None = None  # .rrd path (headless)
    spawn: bool = False  # start a native viewer and stream to it
    web: bool = False  # serve the web viewer from this process
    web_port: Annotated[int, Between(1, 65535)] = 9090  # its HTTP port (data: gRPC beside it)

    def __post_init__(self) -> None:
        check(self, "rerun ")
        if (self.save is not None) + self.spawn + self.web != 1:
            raise ValueError("Rerun: give one of --save PATH, --spawn, --web")

    def open(self, name: str) -> Any:
        """A ``rerun.RecordingStream`` writing to this sink (ImportError without rerun)."""
        from fapc.client.view import rerun_module

        rr = rerun_module()
        rec = rr.RecordingStream("fapc", recording_id=name)
        if self.save is not None:
            rec.save(self.save)
        elif self.spawn:
            rec.spawn()
        else:
            url = rec.serve_grpc()
            rr.serve_web_viewer(web_port=self.web_port, open_browser=False, connect_to=url)
            print(f"rerun    web viewer at http://localhost:{self.web_port} (data: {url})")
        return rec


def add_sink_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("rerun", "where the recording goes (pip install "
                                      "'fapc[view]')")
    group.add_argument("--save", metavar="PATH.rrd", help="write an .rrd file (headless)")
    group.add_argument("--spawn", action="store_true", help="start a native Rerun viewer")
    group.add_argument("--web", action="store_true", help="serve the Rerun web viewer")
    group.add_argument("--web-port", type=int, default=9090, help="--web: HTTP port")


def sink_from_args(args: argparse.Namespace) -> RerunSink:
    """The flags' sink; none of them: a native viewer (``--spawn``)."""
    spawn = args.spawn or (args.save is None and not args.web)
    return RerunSink(save=args.save, spawn=spawn, web=args.web, web_port=args.web_port)


def view_for(rec: Any, info: SessionInfo) -> Any:
    """A :class:`RerunView` of the session ``info`` describes (its camera, axes, up)."""
    from fapc.client.view import RerunView

    cfg = info.config
    up = info.world.up if info.world is not None else None
    if up is None and cfg.HasField("world_up"):
        up = (cfg.world_up.x, cfg.world_up.y, cfg.world_up.z)
    return RerunView(rec, intrinsics_from_pb(cfg.intrinsics, "intrinsics"),
                     AXES.get(cfg.camera_axes, "opencv"), up)


def follow(client: Client, session_id: str, rec: Any,
           attached: threading.Event | None = None) -> int:
    """Log the session to ``rec`` until it closes; the frame updates logged. ``attached``
    is set once the map so far arrived (later frames all reach the recording)."""
    view = view_for(rec, client.get_session(session_id))
    missed = 0
    try:
        for update in client.watch(session_id, color=True):
            if isinstance(update, MapData):
                view.log_map(update)
                if attached is not None:
                    attached.set()
            else:
                missed += update.missed
                view.log_frame(update.result, update.pose, update.color, missed)
    except SessionNotFound:  # closed: the end of the scan
        pass
    finally:
        if attached is not None:
            attached.set()
    return view.frames


class Follower:
    """:func:`follow` on a thread of its own (``fapc demo --rerun``): made once the
    observer is attached, so every frame streamed afterwards is logged."""

    def __init__(self, client: Client, session_id: str, sink: RerunSink):
        self.rec, self.sink = sink.open(session_id), sink
        self.frames, self.error = 0, None
        attached = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(client, session_id, attached),
                                        name="fapc-rerun", daemon=True)
        self._thread.start()
        attached.wait()

    def _run(self, client: Client, session_id: str, attached: threading.Event) -> None:
        try:
            self.frames = follow(client, session_id, self.rec, attached)
        except Exception as e:  # reported by join(), in the demo's thread
            self.error = e

    def join(self) -> str:
        """After the session closed: the recording flushed; what was logged, as a line."""
        self._thread.join()
        self.rec.disconnect()
        if self.error is not None:
            return f"rerun    failed: {type(self.error).__name__}: {self.error}"
        where = f" to {self.sink.save}" if self.sink.save else ""
        return f"rerun    {self.frames} frames logged{where}"


def newest_session(client: Client) -> str:
    """The id of the session created last on the server (ListSessions)."""
    sessions = client.list_sessions()
    if not sessions:
        raise FapcError(f"no open session on {client.target} (give --session ID once one is)")
    return max(sessions, key=lambda s: s.created_unix).id


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--target", required=True, metavar="HOST:PORT", help="the server")
    parser.add_argument("--session", metavar="ID",
                        help="the session to follow (default: the newest on the server)")
    add_sink_arguments(parser)
    _cli.add_connection_arguments(parser)


def run(args: argparse.Namespace) -> int:
    try:
        sink, options = sink_from_args(args), _cli.connection_options(args)
    except ValueError as e:
        print(f"fapc view: {e}")
        return 2
    try:
        with Client(args.target, **options) as client:
            sid = args.session or newest_session(client)
            rec = sink.open(sid)
            print(f"watching session {sid} on {args.target}", flush=True)
            frames = follow(client, sid, rec)
    except ImportError as e:
        print(f"fapc view: {e}")
        return 2
    except FapcError as e:
        print(f"fapc view: {args.target}: {_cli.explain(e, options)}")
        return 1
    print(f"session  {sid} closed: {frames} frames logged"
          + (f" to {sink.save}" if sink.save else ""), flush=True)
    if sink.web:  # the viewer reads from this process: keep serving it
        print("serving the web viewer until Ctrl-C", flush=True)
        try:
            while True:
                time.sleep(3600)
        except KeyboardInterrupt:
            pass
    rec.disconnect()  # flushes the file or the viewer's connection
    return 0
