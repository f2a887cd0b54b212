"""``fapc view --save``: a session followed through a real server into an .rrd file, read
back with the installed Rerun's own reader (rerun-sdk is pinned: its reader API moves)."""

from __future__ import annotations

import os
import threading
import time

import pytest
from _servers import ThreadServer, make_config

from fapc.cli import main
from fapc.client import Client
from fapc.client.view import ENTITIES
from fapc.data.synthetic import SyntheticScan


def rerun():
    """Skip without rerun-sdk, except under CI, which installs it (fapc[view])."""
    try:
        import rerun
    except ImportError:
        if os.environ.get("CI") == "true":
            pytest.fail("rerun-sdk is not installed; CI installs '.[dev,runtimes,view]'")
        pytest.skip("rerun-sdk is not installed (pip install 'fapc[view]')")
    return rerun


def frames_logged(store, entity: str) -> list[int]:
    """The ``frame`` timeline values of an entity's rows."""
    out = []
    for chunk in store.stream().to_chunks():
        if chunk.entity_path == entity and "frame" in chunk.timeline_names:
            out += chunk.to_record_batch().column("frame").to_pylist()
    return sorted(out)


def test_fapc_view_saves_the_newest_session_to_an_rrd(model, tmp_path):
    rr = rerun()
    scan = SyntheticScan(7, num_frames=5, width=80, height=60)
    server = ThreadServer(model, make_config())
    target, path = f"127.0.0.1:{server.port}", tmp_path / "scan.rrd"
    try:
        with Client(target) as client:
            session = client.create_session(scan.intrinsics, points_per_frame=128,
                                            points=False, label_image=True)
            codes = []
            viewer = threading.Thread(target=lambda: codes.append(
                main(["view", "--target", target, "--save", str(path)])))
            viewer.start()
            for _ in range(400):  # a bound on a hang, not a timing
                if client.get_session(session).observers == 1:
                    break
                time.sleep(0.05)
            results = list(client.stream(session, scan, reconnect=None))
            client.close_session(session)  # the view ends with it
            viewer.join(60)
    finally:
        server.stop()
    assert codes == [0]
    assert [r.status for r in results] == ["processed"] * len(scan)
    store = rr.chunk.RrdReader(path).store()
    assert {f"/{e}" for e in ENTITIES} <= set(store.schema().entity_paths())
    indices = [r.frame_index for r in results]
    for entity in ("/world/camera", "/world/camera/image", "/world/camera/labels",
                   "/stats/latency_ms"):
        assert frames_logged(store, entity) == indices, entity


def test_fapc_demo_rerun_logs_the_demo_as_it_runs(tmp_path, capsys):
    rr = rerun()
    path = tmp_path / "demo.rrd"
    assert main(["demo", "--frames", "4", "--size", "80x60", "--weights", "untrained",
                 "--no-progress", "--out", str(tmp_path / "demo"), "--rerun", "--save",
                 str(path)]) == 0
    assert f"rerun    4 frames logged to {path}" in capsys.readouterr().out
    store = rr.chunk.RrdReader(path).store()
    assert frames_logged(store, "/world/camera/labels") == [0, 1, 2, 3]  # the demo asks them
    assert len(frames_logged(store, "/world/map")) >= 4  # the map so far, then each frame


def test_rerun_options_are_checked_before_anything_runs(capsys):
    assert main(["demo", "--save", "x.rrd", "--no-progress"]) == 2
    assert "--save, --spawn, --web: with --rerun" in capsys.readouterr().out
    assert main(["view", "--target", "127.0.0.1:1", "--save", "x.rrd", "--web"]) == 2
    assert "give one of --save PATH, --spawn, --web" in capsys.readouterr().out
