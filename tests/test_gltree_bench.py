"""The tree benchmark's ``--points`` contract (issue #3): a stream from an .npz in, the
agreed JSON keys out. A run on a few tiny frames; no timing is asserted."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np

from fapc.gltree import GLTree
from fapc.gltree.stream import HallStreamConfig, hall_stream

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_gltree.py"


def _bench_module():
    spec = importlib.util.spec_from_file_location("bench_gltree", BENCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_points_file_gives_the_agreed_json(tmp_path, capsys):
    cfg = HallStreamConfig(points_per_frame=300, width=64, height=48)
    frames = np.stack(list(hall_stream(4, cfg)))  # (4, 300, 3) float32
    np.savez(tmp_path / "stream.npz", points=frames)
    out = tmp_path / "result.json"
    rc = _bench_module().main(["--points", str(tmp_path / "stream.npz"), "--json", str(out),
                               "--replays", "1"])
    assert rc == 0
    result = json.loads(out.read_text())
    for key in ("update_median_ms", "update_p95_ms", "gather_median_ms", "map_points",
                "bytes_per_point", "baseline_median_ms"):
        assert key in result
    assert result["frames"] == 4 and result["points_per_frame"] == 300
    tree = GLTree()
    for i, f in enumerate(frames):
        tree.update(f, i)
    assert result["map_points"] == tree.num_points
    assert "speedup" in capsys.readouterr().out
