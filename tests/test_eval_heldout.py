"""The held-out check of fapc evaluate against real fapc train run folders (tiny scans)."""

from __future__ import annotations

import json
import logging
import os
import shutil
from pathlib import Path

import pytest
import yaml

from fapc import cli
from fapc.eval import heldout as eval_heldout

TINY = {"model": {"encoder": {"widths": [8, 8, 16, 16], "out_channels": 8, "input_width": 0,
                              "input_height": 0},
                  "pointconv": {"weight_out": 4, "fc": [16, 12]}},
        "device": "cpu", "data": {"width": 0, "height": 0},
        "schedule": {"steps": 1, "scenes_per_batch": 1, "frames_per_sequence": 2,
                     "points_per_frame": 64, "warmup_steps": 0, "label_sample": 2}}
# scoring flags of a tiny evaluation; the held-out check refuses before anything is scored
EVAL = ["--frames", "1", "--width", "32", "--height", "24", "--points", "64", "--device", "cpu"]


def synth(out: str, seed: int, scenes: int = 2) -> None:
    assert cli.main(["data", "synth", "--scenes", str(scenes), "--frames", "2", "--width", "32",
                     "--height", "24", "--seed", str(seed), "--out", out,
                     "--no-progress"]) == 0


def train(*flags: str) -> None:
    assert cli.main(["train", "--config", "tiny.yaml", "--no-progress", *flags]) == 0


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    """``data3`` (scenes 3000-3001) trained ``run`` and ``data4`` (scene 4000) fine-tuned
    it into ``ft`` (--init-from run/checkpoint.pt); every path typed relative, as a
    person types them, in the folder the runs were started in."""
    root = tmp_path_factory.mktemp("heldout")
    here = os.getcwd()
    os.chdir(root)
    try:
        Path("tiny.yaml").write_text(yaml.safe_dump(TINY))
        synth("data3", 3)
        synth("data4", 4, scenes=1)
        train("--data", "data3", "--out", "run")
        train("--data", "data4", "--out", "ft", "--init-from", "run/checkpoint.pt")
    finally:
        os.chdir(here)
    return root


def test_config_yaml_records_absolute_paths(root):
    recorded = yaml.safe_load((root / "ft" / "config.yaml").read_text())
    assert recorded["data"]["train"] == str(root / "data4")
    assert recorded["init_from"] == str(root / "run" / "checkpoint.pt")
    assert recorded["out"] == str(root / "ft")


def test_fine_tuned_weights_are_refused_on_the_scenes_their_init_from_trained(
        root, tmp_path, monkeypatch, capsys):
    """ft trained on scene 4000 only, but it started from run's weights: run's scenes
    3000-3001 trained it too. Checked from another folder than the runs were made in."""
    monkeypatch.chdir(tmp_path)
    assert eval_heldout.training_seeds(root / "ft" / "final.pt") == {3000, 3001, 4000}
    argv = ["evaluate", "--weights", str(root / "ft" / "final.pt"), "--synthetic", "1", *EVAL]
    assert cli.main([*argv, "--seed", "3001"]) == 2
    assert "scenes [3001] were used in training" in capsys.readouterr().err


def test_an_init_from_cycle_ends(root, tmp_path):
    """Runs that name each other (or themselves) as init_from are each read once."""
    a, b = tmp_path / "a", tmp_path / "b"
    shutil.copytree(root / "run", a)
    shutil.copytree(root / "ft", b)
    for folder, other in ((a, b), (b, a)):
        recorded = yaml.safe_load((folder / "config.yaml").read_text())
        recorded["init_from"] = str(other / "final.pt")
        (folder / "config.yaml").write_text(yaml.safe_dump(recorded))
    assert eval_heldout.training_seeds(a / "best.pt") == {3000, 3001, 4000}
    recorded = yaml.safe_load((a / "config.yaml").read_text())
    recorded["init_from"] = str(a / "best.pt")  # a's own weights
    (a / "config.yaml").write_text(yaml.safe_dump(recorded))
    assert eval_heldout.training_seeds(a / "final.pt") == {3000, 3001}


def test_a_missing_init_from_is_a_warning(root, tmp_path, caplog):
    run = tmp_path / "run"
    shutil.copytree(root / "ft", run)
    recorded = yaml.safe_load((run / "config.yaml").read_text())
    recorded["init_from"] = str(tmp_path / "gone" / "checkpoint.pt")
    (run / "config.yaml").write_text(yaml.safe_dump(recorded))
    with caplog.at_level(logging.WARNING, logger="fapc.eval.heldout"):
        assert eval_heldout.training_seeds(run / "final.pt") == {4000}
    assert f"init_from '{tmp_path / 'gone' / 'checkpoint.pt'}'" in caplog.text
    assert "not checked" in caplog.text


def test_a_report_saved_as_the_weights_json_does_not_hide_the_run(root, tmp_path, capsys):
    """An honest held-out evaluation saved as final.json beside final.pt must not turn
    the check of final.pt off: the folder's config.yaml still counts."""
    run = tmp_path / "run"
    shutil.copytree(root / "run", run)
    weights = run / "final.pt"
    argv = ["evaluate", "--weights", str(weights), "--synthetic", "1", *EVAL]
    assert cli.main([*argv, "--seed", "20000", "--json", str(run / "final.json")]) == 0
    assert {"protocol", "variants"} <= set(json.loads((run / "final.json").read_text()))
    assert eval_heldout.training_records(weights) == [run / "config.yaml"]
    capsys.readouterr()
    assert cli.main([*argv, "--seed", "3000"]) == 2
    assert "scenes [3000] were used in training" in capsys.readouterr().err


def test_a_run_recorded_with_relative_paths_is_checked_from_anywhere(root, tmp_path,
                                                                     monkeypatch, caplog):
    """Run folders written before paths were recorded absolute hold them as typed: they
    are looked up where the run was started (config.yaml's own relative out says where);
    where that cannot be told and the path is found nowhere, a warning says so."""
    old = tmp_path / "work"
    for name in ("data3", "data4"):
        shutil.copytree(root / name, old / name)
    for name, data, init in (("run", "data3", ""), ("ft", "data4", "run/checkpoint.pt")):
        shutil.copytree(root / name, old / "runs" / name)
        recorded = yaml.safe_load((old / "runs" / name / "config.yaml").read_text())
        recorded["data"]["train"], recorded["out"] = data, f"runs/{name}"
        recorded["init_from"] = init and f"runs/{init}"
        (old / "runs" / name / "config.yaml").write_text(yaml.safe_dump(recorded))
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    assert eval_heldout.training_seeds(old / "runs" / "ft" / "final.pt") == {3000, 3001, 4000}
    moved = tmp_path / "moved"  # out no longer says where it was started: data not found
    shutil.copytree(old / "runs" / "run", moved)
    with caplog.at_level(logging.WARNING, logger="fapc.eval.heldout"):
        assert eval_heldout.training_seeds(moved / "final.pt") == set()
    assert "data.train 'data3', which is not found" in caplog.text


def test_data_scans_that_trained_the_weights_are_refused(root, capsys):
    """--data on the training folder: its scans carry their synthetic.json seeds."""
    base = ["evaluate", "--weights", str(root / "ft" / "best.pt"), "--points", "64",
            "--device", "cpu", "--max-frames", "1"]
    assert cli.main([*base, "--data", str(root / "data3")]) == 2
    err = capsys.readouterr().err
    assert "--data: scans ['scene3000_00', 'scene3001_00'] (synthetic seeds [3000, 3001])" in err
    assert cli.main([*base, "--data", str(root / "data4" / "scene4000_00")]) == 2
    assert "scene4000_00" in capsys.readouterr().err
    assert eval_heldout.check_data_held_out([str(root / "data4")],
                                            root / "run" / "final.pt") == 1


def test_the_shipped_record_is_checked_without_its_init_from(tmp_path, caplog):
    """The shipped weights' JSON quotes the commands of every stage, and its init_from
    names the file as it was before it was replaced: on a machine without that path
    there is nothing to warn of, and every stage's scenes still count."""
    from fapc.model import DEFAULT_WEIGHTS

    shutil.copy(DEFAULT_WEIGHTS, tmp_path / "fapc_light.pt")
    record = json.loads(DEFAULT_WEIGHTS.with_suffix(".json").read_text())
    record["config"]["init_from"] = str(tmp_path / "gone" / "fapc_light.pt")
    (tmp_path / "fapc_light.json").write_text(json.dumps(record))
    caplog.set_level(logging.WARNING, logger="fapc.eval.heldout")
    seeds = eval_heldout.training_seeds(tmp_path / "fapc_light.pt")
    assert not caplog.records
    assert {1000, 1039, 3000, 7031} <= seeds and 10000 not in seeds
