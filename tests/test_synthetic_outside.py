"""Generator version 3: the version-2 rooms with objects outside the 20 classes added, and
version 2 rendering exactly what it rendered before (the shipped weights' training data)."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from fapc.cli import main as fapc_main
from fapc.data.labels import OUTSIDE_NYU40_IDS, is_outside
from fapc.data.synthetic import ROOM_TYPES, SyntheticScan, write_dataset
from fapc.data.synthetic.primitives import pack, signed_distance

# sha256 (first 16 hex digits) of colour, depth, label, instance and pose of frames 0..2 of
# SyntheticScan(seed, 3, 64, 48), taken before generator version 3 and the sensor's camera
# effects existed: version 2 with the default sensor must keep rendering exactly these
V2_DIGESTS = {0: "5a2e89e21b6d2964", 1: "a6257b03a118ddac", 2: "f43891cbc648161e",
              3: "64d013ab1417cd16", 4: "56a3f280d7418a4f"}


def scan_digest(scan: SyntheticScan) -> str:
    h = hashlib.sha256()
    for f in scan:
        for a in (f.color, f.depth, f.label, f.instance, f.pose):
            h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]


@pytest.mark.parametrize("seed", sorted(V2_DIGESTS))
def test_version_2_renders_what_it_rendered_before(seed):
    assert scan_digest(SyntheticScan(seed, 3, 64, 48)) == V2_DIGESTS[seed]
    assert scan_digest(SyntheticScan(seed, 3, 64, 48, generator_version=2)) == V2_DIGESTS[seed]


@pytest.mark.parametrize("room_type", ROOM_TYPES)
def test_version_3_adds_objects_outside_the_classes_to_the_version_2_room(room_type):
    added_any = 0
    for seed in range(4):
        v2 = SyntheticScan(seed, 2, 32, 24, room_type=room_type).scene
        v3 = SyntheticScan(seed, 2, 32, 24, room_type=room_type, generator_version=3).scene
        old, new = v2.primitives, v3.primitives
        assert len(new) >= len(old)
        for a, b in zip(old, new, strict=False):  # every primitive of version 2, unchanged
            assert a.label == b.label and a.instance == b.instance
            np.testing.assert_array_equal(a.center, b.center)
            np.testing.assert_array_equal(a.half, b.half)
        added = new[len(old):]
        added_any += len(added)
        assert all(p.label in OUTSIDE_NYU40_IDS for p in added)
        assert len({p.instance for p in added} & {p.instance for p in old}) == 0
        if added:
            # inside the room, and not inside any solid of the version-2 room (brute force
            # over its primitives at the centre of every added one)
            centres = np.array([p.center for p in added])
            assert np.all(centres > -0.01) and np.all(centres < v2.size + 0.01)
            assert signed_distance(pack(list(old)), centres).min(axis=1).min() > -1e-6
    if room_type != "bathroom":
        assert added_any >= 4


def test_version_3_frames_show_them_and_the_set_records_its_version(tmp_path, capsys):
    scan = SyntheticScan(10_001, 20, 80, 60, generator_version=3)  # an office
    outside = np.mean([is_outside(f.label, objects_only=True).mean() for f in scan])
    plain = np.mean([is_outside(f.label, objects_only=True).mean()
                     for f in SyntheticScan(10_001, 20, 80, 60)])
    assert outside > plain + 0.01
    out = tmp_path / "synth"
    assert fapc_main(["data", "synth", "--scenes", "1", "--frames", "1", "--width", "32",
                      "--height", "24", "--seed", "3", "--out", str(out), "--no-progress",
                      "--generator-version", "3", "--sensor", "harsh"]) == 0
    assert "generator version 3; sensor harsh" in capsys.readouterr().out
    meta = json.loads((out / "scene3000_00" / "synthetic.json").read_text())
    assert meta["generator_version"] == 3 and meta["sensor"]["disparity_fb"] == 43.5
    meta2 = write_dataset(tmp_path / "v2", 1, 1, 32, 24, seed=3)[0] / "synthetic.json"
    assert json.loads(meta2.read_text())["generator_version"] == 2


def test_unknown_versions_and_contradicting_flags_are_refused(tmp_path, capsys):
    with pytest.raises(ValueError, match="generator_version must be one of"):
        SyntheticScan(1, 2, 32, 24, generator_version=4)
    with pytest.raises(ValueError, match="generator_version must be one of"):
        write_dataset(tmp_path / "x", 1, 1, 32, 24, generator_version=1)
    assert not (tmp_path / "x").exists()
    assert fapc_main(["data", "synth", "--scenes", "1", "--out", str(tmp_path / "y"),
                      "--ideal-sensor", "--sensor", "harsh", "--no-progress"]) == 2
    assert "contradict" in capsys.readouterr().err
