"""fapc train on real files (synthetic scans in the ScanNet layout), tiny sizes."""

from __future__ import annotations

import argparse
import copy
import itertools
import json
import shutil
from dataclasses import replace

import numpy as np
import pytest
import torch
import yaml

from fapc.config import to_dict
from fapc.data.synthetic import write_dataset
from fapc.model import load_weights
from fapc.train import add_arguments, config_from_args, config_from_dict, run_config
from fapc.train.trainer import Trainer

TINY_MODEL = {"encoder": {"widths": [8, 8, 16, 16], "out_channels": 8, "input_width": 0,
                          "input_height": 0},
              "pointconv": {"weight_out": 4, "fc": [16, 12]}}


@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    write_dataset(root / "train", scenes=2, frames=8, width=64, height=48, seed=11)
    write_dataset(root / "val", scenes=1, frames=6, width=64, height=48, seed=12)
    return root


def tiny_config(scans, out, **schedule):
    sched = {"steps": 4, "scenes_per_batch": 2, "frames_per_sequence": 3,
             "points_per_frame": 300, "warmup_steps": 0, "lr": 3e-3, **schedule}
    return config_from_dict({
        "model": copy.deepcopy(TINY_MODEL), "out": str(out), "device": "cpu", "checkpoint_every": 2,
        "data": {"train": str(scans / "train"), "val": str(scans / "val"), "width": 0,
                 "height": 0},
        "schedule": sched,
        "val": {"every": 2, "frame_step": 2, "max_frames": 3, "points_per_frame": 300},
    })


def test_overfits_a_fixed_batch(scans, tmp_path):
    trainer = Trainer(tiny_config(scans, tmp_path / "run"), progress=False)
    first = trainer.train_step(0)
    for _ in range(25):
        last = trainer.train_step(0)  # the same step index = the same sequences
    assert last.point < 0.6 * first.point and last.aux < 0.6 * first.aux
    assert last.point_acc > first.point_acc


def test_run_writes_config_log_weights_and_validates(scans, tmp_path):
    config = tiny_config(scans, tmp_path / "run")
    result = Trainer(config, progress=False).fit()
    assert result.steps == 4 and 0.0 <= result.best_miou <= 1.0
    saved = config_from_dict(yaml.safe_load((tmp_path / "run" / "config.yaml").read_text()))
    assert saved == config  # every setting recorded
    records = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").open()]
    assert [r["step"] for r in records if "loss" in r] == [1, 2, 3, 4]
    assert sum("val_miou" in r for r in records) == 2
    model = load_weights(result.final_path, "cpu")
    assert model.config.encoder.out_channels == 8


def test_resume_continues_exactly(scans, tmp_path):
    straight = Trainer(tiny_config(scans, tmp_path / "a"), progress=False)
    straight.fit()
    Trainer(tiny_config(scans, tmp_path / "b"), progress=False).fit(stop_after=2)
    resumed = Trainer(tiny_config(scans, tmp_path / "b"), resume=True, progress=False)
    assert resumed.step == 2
    resumed.fit()
    for (name, a), (_, b) in zip(straight.model.state_dict().items(),
                                 resumed.model.state_dict().items(), strict=True):
        torch.testing.assert_close(a, b, msg=name)


def test_init_from_keeps_loaded_weights_and_fresh_modules(scans, tmp_path):
    config = tiny_config(scans, tmp_path / "a", steps=1)
    config.model["pointconv"] = {**TINY_MODEL["pointconv"], "center_skip": False}
    result = Trainer(config, progress=False).fit()
    grown = tiny_config(scans, tmp_path / "b", steps=1)
    grown.model["pointconv"] = {**TINY_MODEL["pointconv"], "center_skip": True}
    grown = replace(grown, init_from=str(result.final_path))
    trainer = Trainer(grown, progress=False)
    before = load_weights(result.final_path).state_dict()
    fresh = {n for n in trainer.model.state_dict() if n.startswith("point_conv.skip")}
    assert fresh and not fresh & set(before)  # the module the loaded weights lack
    for name, value in trainer.model.state_dict().items():
        if name.startswith("point_conv.skip"):
            assert torch.all(value == 0)
        else:
            torch.testing.assert_close(value, before[name], msg=name)


def test_a_fresh_head_on_a_frozen_encoder(scans, tmp_path):
    """init_skip re-initialises the 3D head, freeze_encoder keeps the encoder bit-exact
    (BatchNorm statistics included) while the head learns."""
    source = Trainer(tiny_config(scans, tmp_path / "a", steps=2), progress=False).fit()
    loaded = load_weights(source.final_path).state_dict()
    config = tiny_config(scans, tmp_path / "b", steps=3, freeze_encoder=True)
    config = replace(config, init_from=str(source.final_path),
                     init_skip=["point_conv", "classifier"])
    trainer = Trainer(config, progress=False)
    start = {k: v.clone() for k, v in trainer.model.state_dict().items()}
    for name, value in start.items():
        if not name.startswith(("point_conv.", "classifier.")):
            assert torch.equal(value, loaded[name]), name  # loaded
    for name in ("classifier.weight", "point_conv.fc.0.weight"):
        assert not torch.equal(start[name], loaded[name]), name  # fresh
    trainer.fit()
    end = trainer.model.state_dict()
    for name, value in end.items():
        if name.startswith(("encoder.", "aux_head.")):
            assert torch.equal(value, loaded[name]), name
    assert not torch.equal(end["classifier.weight"], start["classifier.weight"])
    assert not torch.equal(end["point_conv.fc.0.weight"], start["point_conv.fc.0.weight"])


def test_init_skip_is_checked(scans, tmp_path):
    with pytest.raises(ValueError, match="init_skip needs init_from"):
        config_from_dict({"data": {"train": "x"}, "init_skip": ["classifier"]}).validate()
    source = Trainer(tiny_config(scans, tmp_path / "a", steps=1), progress=False).fit()
    config = tiny_config(scans, tmp_path / "b", steps=1)
    for skip in (["no_such_module"], ["point_co"]):  # a module name, not a text prefix
        config = replace(config, init_from=str(source.final_path), init_skip=skip)
        with pytest.raises(ValueError, match="matches no parameter"):
            Trainer(config, progress=False)


def segmenter_configs(monkeypatch) -> list:
    """The SegmenterConfig of every OnlineSegmenter made from now on, in order."""
    from fapc.pipeline import OnlineSegmenter

    seen = []
    real_init = OnlineSegmenter.__init__

    def spy(self, config=None, model=None):
        seen.append(config)
        real_init(self, config, model)

    monkeypatch.setattr(OnlineSegmenter, "__init__", spy)
    return seen


def test_the_euclidean_variant_trains_and_is_recorded(scans, tmp_path, monkeypatch):
    """neighbourhood: euclidean reaches the segmenters of training and validation, and
    every weights file records the neighbourhood it was trained with."""
    from fapc.model import weights_meta

    seen = segmenter_configs(monkeypatch)
    config = tiny_config(scans, tmp_path / "e", steps=2)
    config = replace(config, neighbourhood="euclidean")
    result = Trainer(config, progress=False).fit()
    assert seen and {c.neighbourhood for c in seen} == {"euclidean"}
    for path in (result.final_path, result.best_path):
        assert weights_meta(path)["neighbourhood"] == "euclidean"
    assert weights_meta(result.final_path)["train_steps"] == 2
    with pytest.raises(ValueError, match="neighbourhood must be one of"):
        config_from_dict({"data": {"train": "x"}, "neighbourhood": "geodesic"}).validate()


def test_an_ablation_trains_with_its_fusion_off_and_is_recorded(scans, tmp_path, monkeypatch):
    """fusion_2d3d / fusion_f2f: false reach the segmenters of training and validation,
    and the weights record them; the default records both on."""
    from fapc.model import weights_meta

    seen = segmenter_configs(monkeypatch)
    config = tiny_config(scans, tmp_path / "no2d3d", steps=2)
    config = replace(config, fusion_2d3d=False)
    result = Trainer(config, progress=False).fit()
    assert seen and {(c.fusion_2d3d, c.fusion_f2f) for c in seen} == {(False, True)}
    for path in (result.final_path, result.best_path):
        meta = weights_meta(path)
        assert (meta["fusion_2d3d"], meta["fusion_f2f"]) == (False, True)
    default = Trainer(tiny_config(scans, tmp_path / "full", steps=1), progress=False).fit()
    meta = weights_meta(default.final_path)
    assert (meta["fusion_2d3d"], meta["fusion_f2f"]) == (True, True)
    with pytest.raises(ValueError, match="fusion_f2f must be true or false"):
        config_from_dict({"data": {"train": "x"}, "fusion_f2f": "no"}).validate()


def test_setting_names_match_the_segmenter():
    from fapc import train
    from fapc.pipeline import types

    assert train.NEIGHBOURHOODS == types.NEIGHBOURHOODS
    assert train.PIXEL_SAMPLINGS == types.PIXEL_SAMPLINGS
    from fapc.model import ModelConfig

    for name in train.PRESETS:
        ModelConfig.preset(name)
    with pytest.raises(ValueError, match="light"):
        ModelConfig.preset("huge")


def test_pixel_sampling_reaches_the_segmenters_and_is_recorded(scans, tmp_path, monkeypatch):
    """pixel_sampling reaches the segmenters of training and validation and every weights
    file records it; the default is the segmenter's; an unknown value is refused."""
    from fapc.model import weights_meta
    from fapc.pipeline import SegmenterConfig

    seen = segmenter_configs(monkeypatch)
    config = tiny_config(scans, tmp_path / "bilinear", steps=2)
    config = replace(config, pixel_sampling="bilinear")
    result = Trainer(config, progress=False).fit()
    assert seen and {c.pixel_sampling for c in seen} == {"bilinear"}
    for path in (result.final_path, result.best_path):
        assert weights_meta(path)["pixel_sampling"] == "bilinear"
    seen.clear()
    default = Trainer(tiny_config(scans, tmp_path / "default", steps=1), progress=False).fit()
    assert {c.pixel_sampling for c in seen} == {SegmenterConfig.pixel_sampling} == {"depth"}
    assert weights_meta(default.final_path)["pixel_sampling"] == "depth"
    with pytest.raises(ValueError, match="pixel_sampling must be one of"):
        config_from_dict({"data": {"train": "x"}, "pixel_sampling": "nearest"}).validate()


def test_paper_config_trains(scans, tmp_path):
    config = config_from_dict({
        "preset": "paper", "out": str(tmp_path / "paper"), "device": "cpu",
        "model": {"encoder": {"width_mult": 1 / 16, "out_channels": 16},
                  "pointconv": {"fc": [64, 32, 16]}},
        "data": {"train": str(scans / "train"), "width": 0, "height": 0},
        "schedule": {"steps": 2, "scenes_per_batch": 1, "frames_per_sequence": 2,
                     "points_per_frame": 200},
    })
    result = Trainer(config, progress=False).fit()
    assert result.steps == 2 and torch.isfinite(torch.tensor(result.final_loss))
    assert load_weights(result.final_path).config.encoder.kind == "fusenet"


def test_flags_override_the_yaml_file(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump({"schedule": {"steps": 7, "lr": 0.01},
                                    "data": {"train": "x"}}))
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    config = config_from_args(parser.parse_args(["--config", str(path), "--steps", "9",
                                                 "--neighbourhood", "euclidean"]))
    assert config.schedule.steps == 9 and config.schedule.lr == 0.01
    assert config.neighbourhood == "euclidean"
    assert config.data.train == "x"
    with pytest.raises(ValueError, match="bogus"):
        config_from_dict({"schedule": {"bogus": 1}})


def _as_scannet_ships_it(scan, dest):
    """The scan copied with ScanNet category ids (100 + NYU40 id) and no fapc files."""
    import cv2
    import numpy as np

    shutil.copytree(scan, dest)
    (dest / "synthetic.json").unlink()
    (dest / "fapc-labels.json").unlink()
    for png in (dest / "label-filt").iterdir():
        label = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(png), np.where(label > 0, label + 100, 0).astype(np.uint16))


def test_label_map_flag_reads_scannet_ids_and_is_recorded(scans, tmp_path):
    import numpy as np

    for name in ("train", "val"):
        for scan in sorted((scans / name).iterdir()):
            _as_scannet_ships_it(scan, tmp_path / name / scan.name)
    tsv = tmp_path / "labels.tsv"
    tsv.write_text("id\tnyu40id\n" + "".join(f"{100 + n}\t{n}\n" for n in range(1, 41)))
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    out = tmp_path / "run"
    config = config_from_args(parser.parse_args([
        "--data", str(tmp_path / "train"), "--val-data", str(tmp_path / "val"),
        "--label-map", str(tsv), "--out", str(out)]))
    assert config.data.label_map == str(tsv)
    config = replace(config, model=copy.deepcopy(TINY_MODEL), device="cpu",
                     val=replace(config.val, frame_step=2))  # as tiny_config
    trainer = Trainer(config, progress=False)
    recorded = yaml.safe_load((out / "config.yaml").read_text())
    assert recorded["data"]["label_map"] == str(tsv)
    original = Trainer(tiny_config(scans, tmp_path / "original"), progress=False)
    for bank, want in ((trainer.train_bank, original.train_bank),
                       (trainer.val_bank, original.val_bank)):
        np.testing.assert_array_equal(bank.frame(0, 1).label, want.frame(0, 1).label)


def _tum_folder(root):
    """A TUM RGB-D sequence folder as downloaded, two frames."""
    import cv2
    import numpy as np

    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    for t in ("1.000000", "1.033333"):
        cv2.imwrite(str(root / f"rgb/{t}.png"), np.zeros((480, 640, 3), np.uint8))
        cv2.imwrite(str(root / f"depth/{t}.png"), np.full((480, 640), 5000, np.uint16))
    (root / "rgb.txt").write_text("1.000000 rgb/1.000000.png\n1.033333 rgb/1.033333.png\n")
    (root / "depth.txt").write_text("1.000000 depth/1.000000.png\n1.033333 depth/1.033333.png\n")


def test_scan_bank_refuses_sources_without_labels_naming_them(scans, tmp_path, capsys):
    """.sens and TUM sources (no label images) and a ScanNet export whose ids cannot be
    told are refused with the path and the reason, not a TypeError from an option their
    reader does not take; ScanNet exports still get frame_step."""
    from fapc.cli import main
    from fapc.data.sens import write_sens
    from fapc.data.synthetic import SyntheticScan
    from fapc.train.data import ScanBank

    sens = tmp_path / "scan.sens"
    write_sens(sens, SyntheticScan(seed=3, num_frames=2, width=32, height=24))
    tum = tmp_path / "rgbd_dataset_freiburg1_xyz"
    _tum_folder(tum)
    bare = tmp_path / "scans" / "scene0000_00"
    _as_scannet_ships_it(next((scans / "train").iterdir()), bare)
    for path, why in ((sens, "a .sens file holds no label images"),
                      (tum, "TUM RGB-D sequences have no label images"),
                      (bare, "label-filt/ holds ScanNet category ids")):
        with pytest.raises(ValueError, match="no labels to train on") as err:
            ScanBank(str(path), frame_step=2)
        assert f"training data {path}: " in str(err.value) and why in str(err.value)
    assert main(["train", "--data", str(sens), "--out", str(tmp_path / "run")]) == 2
    assert f"fapc train: error: training data {sens}: no labels" in capsys.readouterr().err
    bank = ScanBank(str(scans / "train"), frame_step=2)
    assert [bank.length(i) for i in range(len(bank))] == [4, 4]  # 8 frames each


def test_resume_keeps_the_recorded_settings_but_steps_threads_and_device(tmp_path):
    recorded = config_from_dict({"data": {"train": str(tmp_path / "x")}, "out": str(tmp_path),
                                 "schedule": {"steps": 7, "lr": 0.01}, "threads": 1})
    (tmp_path / "config.yaml").write_text(yaml.safe_dump(to_dict(recorded)))
    parser = argparse.ArgumentParser()
    add_arguments(parser)

    def resumed(*flags):
        return run_config(parser.parse_args(["--out", str(tmp_path), "--resume", *flags]))

    assert resumed() == recorded
    changed = resumed("--steps", "9", "--threads", "2", "--device", "cpu")
    assert (changed.schedule.steps, changed.threads, changed.device) == (9, 2, "cpu")
    assert resumed("--lr", "0.01", "--data", str(tmp_path / "x")) == recorded  # as recorded
    with pytest.raises(ValueError, match=r"schedule\.lr: 0\.5 \(recorded 0\.01\)"):
        resumed("--steps", "9", "--lr", "0.5")  # what is trained is not silently kept
    with pytest.raises(ValueError, match="does not exist"):
        run_config(parser.parse_args(["--out", str(tmp_path / "none"), "--resume"]))


def test_a_run_recorded_before_pixel_sampling_resumes_bilinear(tmp_path):
    """Runs recorded before the setting existed sampled bilinearly; resuming one must not
    switch it to the new default halfway through its schedule."""
    old = to_dict(config_from_dict({"data": {"train": str(tmp_path / "x")},
                                   "out": str(tmp_path)}))
    del old["pixel_sampling"]
    (tmp_path / "config.yaml").write_text(yaml.safe_dump(old))
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--out", str(tmp_path), "--resume"])
    assert run_config(args).pixel_sampling == "bilinear"
    assert config_from_dict(old).pixel_sampling == "depth"  # a new run takes the default


def test_a_copied_run_folder_resumes_as_the_copy(scans, tmp_path):
    """Branching a run (copy its folder, resume the copy with a longer schedule) must
    not write into the original, whose recorded config names the original's folder."""
    original, copy_ = tmp_path / "original", tmp_path / "branch"
    Trainer(tiny_config(scans, original, steps=2), progress=False).fit()
    shutil.copytree(original, copy_)
    before = {p.name: p.read_bytes() for p in original.iterdir()}
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    config = run_config(parser.parse_args(["--out", str(copy_), "--resume", "--steps", "4"]))
    assert config.out == str(copy_)
    Trainer(config, resume=True, progress=False).fit()
    assert {p.name: p.read_bytes() for p in original.iterdir()} == before
    blob = torch.load(copy_ / "checkpoint.pt", map_location="cpu", weights_only=True)
    assert blob["step"] == 4
    assert yaml.safe_load((copy_ / "config.yaml").read_text())["out"] == str(copy_)


def test_history_frames_are_fused_without_a_loss_before_the_sequence(scans, tmp_path,
                                                                      monkeypatch):
    """schedule.history_frames: each update first fuses 0..H earlier frames of the same
    scans (no gradients), then the loss frames continue on those maps."""
    from fapc.pipeline import OnlineSegmenter

    calls = []
    real = OnlineSegmenter.train_step

    def spy(self, frame, features):
        calls.append((id(self), int(frame.index), torch.is_grad_enabled(), self.num_points))
        return real(self, frame, features)

    monkeypatch.setattr(OnlineSegmenter, "train_step", spy)
    trainer = Trainer(tiny_config(scans, tmp_path / "h", history_frames=3), progress=False)
    histories = []
    for step in range(8):
        calls.clear()
        trainer.optimizer.zero_grad(set_to_none=True)
        trainer.train_step(step)
        for seg in dict.fromkeys(c[0] for c in calls):
            mine = [c for c in calls if c[0] == seg]
            grads = [c[2] for c in mine]
            h = grads.index(True)
            assert grads == [False] * h + [True] * 3  # history first, then the sequence
            steps = {b[1] - a[1] for a, b in itertools.pairwise(mine)}
            assert len(steps) == 1 and steps.pop() >= 1  # one scan, one stride throughout
            if h:
                assert mine[h][3] > 0  # the first loss frame meets a map already built
            histories.append(h)
    assert set(histories) <= {0, 1, 2, 3} and max(histories) > 0
    assert min(histories) < 3  # drawn per update, not always the maximum


def test_history_frames_leave_no_gradients(scans, tmp_path):
    from fapc.pipeline import OnlineSegmenter, SegmenterConfig

    trainer = Trainer(tiny_config(scans, tmp_path / "g"), progress=False)
    trainer.optimizer.zero_grad(set_to_none=True)
    seg = OnlineSegmenter(SegmenterConfig(points_per_frame=300, device="cpu"),
                          model=trainer.model)
    frame = trainer.train_bank.frame(0, 0)
    trainer._fuse_history([seg], [frame])
    assert seg.num_points > 0 and seg.frames_seen == 1
    assert all(p.grad is None for p in trainer.model.parameters())
    with pytest.raises(ValueError, match="history_frames must be >= 0"):
        config_from_dict({"data": {"train": "x"},
                          "schedule": {"history_frames": -1}}).validate()


def test_an_old_run_recorded_with_relative_paths_resumes_from_another_folder(scans, tmp_path,
                                                                            monkeypatch):
    """Run folders written before paths were recorded absolute hold them as typed, relative
    to where the run was started: --resume from anywhere else finds them there (the
    recorded relative out says where), and names the setting when it cannot."""
    started = tmp_path / "work"
    shutil.copytree(scans, started / "synth")
    monkeypatch.chdir(started)
    config = tiny_config(scans, "runs/a", steps=3)
    config = replace(config, data=replace(config.data, train="synth/train", val="synth/val"))
    Trainer(config, progress=False).fit(stop_after=2)  # checkpoint at 2
    recorded = yaml.safe_load((started / "runs/a/config.yaml").read_text())
    assert recorded["data"]["train"] == str(started / "synth/train")  # recorded absolute now
    recorded["data"]["train"], recorded["data"]["val"] = "synth/train", "synth/val"
    recorded["out"] = "runs/a"  # as fapc train recorded it before
    (started / "runs/a/config.yaml").write_text(yaml.safe_dump(recorded))
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--out", str(started / "runs/a"), "--resume", "--no-progress"])
    resumed = run_config(args)
    assert resumed.data.train == str(started / "synth/train")
    assert resumed.data.val == str(started / "synth/val")
    assert Trainer(resumed, resume=True, progress=False).fit().steps == 3
    moved = tmp_path / "moved"  # out no longer tells where it started
    shutil.copytree(started / "runs/a", moved)
    (moved / "config.yaml").write_text(yaml.safe_dump(recorded))
    args = parser.parse_args(["--out", str(moved), "--resume"])
    with pytest.raises(ValueError, match=r"records data\.train 'synth/train' relative"):
        run_config(args)


def _errors(capsys) -> list[str]:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return [line for line in err.splitlines() if line.startswith("fapc train: error:")]


def test_a_damaged_checkpoint_or_init_from_is_a_one_line_error(scans, tmp_path, capsys):
    """--resume from a truncated, missing or foreign checkpoint.pt, or --init-from a file
    that is missing, damaged or of another model: exit 2 with one line saying which file
    and what is wrong, no traceback."""
    from fapc.cli import main

    run = tmp_path / "run"
    Trainer(tiny_config(scans, run, steps=3), progress=False).fit(stop_after=2)
    good = (run / "checkpoint.pt").read_bytes()
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(2)}, foreign)
    cases = {"truncated": (good[:3000], "cannot be read: truncated"),
             "garbage": (b"hello\n", "cannot be read: truncated"),
             "missing": (None, "does not exist"),
             "foreign": (foreign.read_bytes(), "is not a checkpoint of fapc train")}
    for name, (content, why) in cases.items():
        folder = tmp_path / name
        shutil.copytree(run, folder)
        if content is None:
            (folder / "checkpoint.pt").unlink()
        else:
            (folder / "checkpoint.pt").write_bytes(content)
        capsys.readouterr()
        assert main(["train", "--out", str(folder), "--resume", "--no-progress"]) == 2, name
        (line,) = _errors(capsys)
        assert line.startswith(f"fapc train: error: --resume: {folder / 'checkpoint.pt'} ")
        assert why in line, line
    tiny = tmp_path / "tiny.yaml"
    tiny.write_text(yaml.safe_dump({"model": TINY_MODEL, "device": "cpu",
                                    "schedule": {"steps": 1}}))
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes((run / "final.pt").read_bytes()[:2000])
    base = ["train", "--data", str(scans / "train"), "--no-progress", "--init-from"]
    for i, (init, config, why) in enumerate((
            (tmp_path / "none.pt", tiny, "does not exist"),
            (truncated, tiny, "cannot be read: truncated"),
            (run / "final.pt", None, "its parameters do not fit this run's model (size "))):
        extra = [] if config is None else ["--config", str(config)]
        assert main([*base, str(init), "--out", str(tmp_path / f"i{i}"), *extra]) == 2
        (line,) = _errors(capsys)
        assert line.startswith(f"fapc train: error: init_from {init}") and why in line, line


def test_without_validation_best_is_the_last_weights_after_a_resume(scans, tmp_path):
    """Without data.val there is nothing to choose by: best.pt is the final weights, also
    when --resume extends a finished run (it stayed at the first run's last update)."""
    from fapc.model import weights_meta

    config = tiny_config(scans, tmp_path / "run", steps=2)
    config = replace(config, data=replace(config.data, val=""))
    Trainer(config, progress=False).fit()
    config = replace(config, schedule=replace(config.schedule, steps=4))
    result = Trainer(config, resume=True, progress=False).fit()
    assert weights_meta(result.best_path)["train_steps"] == 4
    best, final = (load_weights(p, "cpu").state_dict() for p in (result.best_path,
                                                                result.final_path))
    assert all(torch.equal(best[k], final[k]) for k in final)


def test_a_folder_holding_a_run_is_refused_unless_resumed_or_forced(scans, tmp_path, capsys):
    """A new run into a run folder would truncate its log, overwrite its checkpoint and
    (without validation) leave the old best.pt: refused, the folder untouched; --force
    deletes the old run's files and starts over; --force with --resume is refused."""
    from fapc.cli import main
    from fapc.model import weights_meta

    run = tmp_path / "run"
    config = tiny_config(scans, run, steps=3)
    config = replace(config, data=replace(config.data, val=""))
    Trainer(config, progress=False).fit()
    before = {p.name: p.read_bytes() for p in run.iterdir()}
    again = tiny_config(scans, run, steps=1)
    with pytest.raises(ValueError, match=r"holds a run .*--resume continues it, --force"):
        Trainer(again, progress=False)
    tiny = tmp_path / "tiny.yaml"
    tiny.write_text(yaml.safe_dump({"model": TINY_MODEL, "device": "cpu"}))
    base = ["train", "--config", str(tiny), "--data", str(scans / "train"), "--out", str(run),
            "--steps", "1", "--no-progress"]
    capsys.readouterr()
    assert main(base) == 2
    (line,) = _errors(capsys)
    assert f"{run} holds a run (config.yaml, checkpoint.pt, log.jsonl, best.pt" in line
    assert {p.name: p.read_bytes() for p in run.iterdir()} == before
    assert main([*base, "--force", "--resume"]) == 2
    assert "give one of them" in _errors(capsys)[0]
    assert main([*base, "--force"]) == 0
    for name in ("best.pt", "final.pt"):
        assert weights_meta(run / name)["train_steps"] == 1
    records = [json.loads(line) for line in (run / "log.jsonl").open()]
    assert [r["step"] for r in records] == [1]
    assert torch.load(run / "checkpoint.pt", weights_only=True)["step"] == 1


def test_resume_refuses_settings_that_change_what_is_trained(scans, tmp_path, capsys):
    """--lr, --val-data, --points, --pixel-sampling or a --config file that differ from
    the recorded run were silently dropped on --resume: refused, naming each one; so is a
    --steps short of the checkpoint's update."""
    from fapc.cli import main

    run = tmp_path / "run"
    Trainer(tiny_config(scans, run, steps=2), progress=False).fit()
    before = {p.name: p.read_bytes() for p in run.iterdir()}
    other = tmp_path / "other.yaml"
    other.write_text(yaml.safe_dump({"schedule": {"aux_weight": 0.1}, "seed": 3}))
    base = ["train", "--out", str(run), "--resume", "--steps", "4", "--no-progress"]
    capsys.readouterr()
    assert main([*base, "--lr", "0.5", "--val-data", str(scans / "train"), "--points", "999",
                 "--pixel-sampling", "bilinear"]) == 2
    (line,) = _errors(capsys)
    for change in ("schedule.lr: 0.5 (recorded 0.003)",
                   f"data.val: '{scans / 'train'}' (recorded '{scans / 'val'}')",
                   "schedule.points_per_frame: 999 (recorded 300)",
                   "pixel_sampling: 'bilinear' (recorded 'depth')"):
        assert change in line, line
    assert "Only --steps, --threads and --device may change on --resume" in line
    assert main([*base, "--config", str(other)]) == 2
    (line,) = _errors(capsys)
    assert "schedule.aux_weight: 0.1 (recorded 0.5); seed: 3 (recorded 0)" in line
    assert main(["train", "--out", str(run), "--resume", "--steps", "1", "--no-progress"]) == 2
    assert "--steps 1: the checkpoint in" in _errors(capsys)[0]
    assert {p.name: p.read_bytes() for p in run.iterdir()} == before
    recorded = run / "config.yaml"  # the recorded config itself changes nothing
    assert main([*base, "--config", str(recorded), "--threads", "1"]) == 0
    assert yaml.safe_load(recorded.read_text())["schedule"]["steps"] == 4


def test_a_resume_after_a_kill_logs_each_update_once(scans, tmp_path):
    """Killed after update 3 (checkpoint at 2) and resumed: updates 3-4 are trained
    again, so the log's entries after the checkpoint (and a line cut short by the kill)
    are dropped, and the log is the uninterrupted run's plus the resume record."""
    straight = tmp_path / "straight"
    Trainer(tiny_config(scans, straight), progress=False).fit()
    run = tmp_path / "run"
    Trainer(tiny_config(scans, run), progress=False).fit(stop_after=3)
    with (run / "log.jsonl").open("a") as f:
        f.write('{"step": 4, "lr": 0.0')  # killed mid-line
    Trainer(tiny_config(scans, run), resume=True, progress=False).fit()
    want = [json.loads(line) for line in (straight / "log.jsonl").open()]
    got = [json.loads(line) for line in (run / "log.jsonl").open()]
    assert {"resumed_at": 2, "steps": 4} in got
    got = [r for r in got if "resumed_at" not in r]
    assert [r["step"] for r in got if "loss" in r] == [1, 2, 3, 4]
    assert [r["step"] for r in got] == [r["step"] for r in want]
    for a, b in zip(got, want, strict=True):
        assert a.keys() == b.keys()
        for key in a:
            assert a[key] == pytest.approx(b[key], rel=1e-5), key


def test_a_resumed_runs_config_yaml_retraces_it(scans, tmp_path):
    """2 updates, then --resume --steps 4: the cosine restarts warm over the longer
    schedule. config.yaml records the resume, and a new run from it retraces the run:
    the same learning rate each update, the same validations, the same weights."""
    from fapc.cli import main

    run, replay = tmp_path / "run", tmp_path / "replay"
    config = tiny_config(scans, run, steps=2)
    # the first run validated at its end (2), the resumed at 3 and 4
    config = replace(config, val=replace(config.val, every=3))
    Trainer(config, progress=False).fit()
    assert main(["train", "--out", str(run), "--resume", "--steps", "4", "--no-progress"]) == 0
    recorded = yaml.safe_load((run / "config.yaml").read_text())
    assert recorded["resumed"] == [{"at_step": 2, "from_steps": 2, "steps": 4}]
    assert recorded["schedule"]["steps"] == 4
    assert main(["train", "--config", str(run / "config.yaml"), "--out", str(replay),
                 "--no-progress"]) == 0
    logs = [[json.loads(line) for line in (folder / "log.jsonl").open()]
            for folder in (run, replay)]
    ran, replayed = ([r for r in log if "resumed_at" not in r] for log in logs)
    lrs = [r["lr"] for r in ran if "lr" in r]
    assert lrs == [r["lr"] for r in replayed if "lr" in r]
    # a cosine over 2 updates (lr 3e-3, no warm-up), then over 4 from update 2 on
    assert lrs == pytest.approx([3e-3, 1.5e-3, 1.5e-3, 1.5e-3 * (1 - 2**-0.5)])
    assert [r["step"] for r in ran if "val_miou" in r] == [2, 3, 4]
    assert [r["step"] for r in replayed if "val_miou" in r] == [2, 3, 4]
    for name in ("final.pt", "best.pt"):
        a, b = (load_weights(folder / name, "cpu").state_dict() for folder in (run, replay))
        assert all(torch.equal(a[k], b[k]) for k in a), name
    with pytest.raises(ValueError, match=r"resumed\[0\] must hold integers"):
        config_from_dict({"data": {"train": "x"}, "resumed": [{"at_step": 2}]}).validate()


@pytest.mark.parametrize(("settings", "message"), [
    ({"schedule": {"lr": float("inf")}}, "schedule.lr must be a finite number > 0, got inf"),
    ({"schedule": {"lr": float("nan")}}, "schedule.lr must be a finite number > 0, got nan"),
    ({"schedule": {"aux_weight": float("nan")}}, "schedule.aux_weight must be a finite number"),
    ({"schedule": {"aux_weight": -1.0}}, "schedule.aux_weight must be a finite number >= 0"),
    ({"schedule": {"grad_clip": -1.0}}, "schedule.grad_clip must be a finite number > 0"),
    ({"val": {"every": 0}}, "val.every must be >= 1, got 0"),
    ({"checkpoint_every": 0}, "checkpoint_every must be >= 1, got 0"),
    ({"data": {"width": -80, "height": -60}}, "data.width must be >= 0, got -80"),
    ({"data": {"frame_step": 0}}, "data.frame_step must be >= 1, got 0"),
    ({"device": "tpu"}, "device must be 'auto', 'cpu', 'cuda' or 'cuda:N', got 'tpu'"),
    ({"preset": "huge"}, "preset must be one of ('light', 'paper'), got 'huge'"),
    ({"augment": {"noise_std": -3}}, "augment.noise_std must be a finite number >= 0"),
    ({"seed": "7"}, "seed must be an integer, got '7'"),
    ({"seed": -1}, "seed must be >= 0, got -1"),
    ({"threads": -4}, "threads must be >= 0, got -4"),
    ({"schedule": {"steps": 2.5}}, "schedule.steps must be an integer, got 2.5"),
    ({"schedule": {"steps": True}}, "schedule.steps must be an integer, got True"),
    ({"schedule": {"lr": "fast"}}, "schedule.lr must be a number, got 'fast'"),
    ({"init_skip": "classifier", "init_from": "w.pt"}, "init_skip must be a list of strings"),
    ({"data": {"label_map": 3}}, "data.label_map must be a string or null, got 3"),
    ({"schedule": 5}, "schedule must be a mapping of settings, got 5"),
])
def test_settings_out_of_type_or_range_are_refused_by_name(settings, message):
    with pytest.raises(ValueError) as err:
        config_from_dict({"data": {"train": "x", **settings.pop("data", {})},
                          **settings}).validate()
    assert message in str(err.value)


def test_yaml_floats_without_a_dot_are_numbers(tmp_path):
    """PyYAML reads 1e-3 (YAML 1.1: no dot) as a string; as YAML 1.2 would, a number
    setting takes it as the number, and an integer one given for a float is a float."""
    path = tmp_path / "c.yaml"
    path.write_text("schedule:\n  lr: 1e-3\n  weight_decay: 5E-4\n  grad_clip: 1\n"
                    "augment:\n  noise_std: +2.5e1\ndata:\n  train: x\n")
    assert yaml.safe_load(path.read_text())["schedule"]["lr"] == "1e-3"
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    config = config_from_args(parser.parse_args(["--config", str(path)]))
    config.validate()
    assert (config.schedule.lr, config.schedule.weight_decay) == (1e-3, 5e-4)
    assert config.schedule.grad_clip == 1.0 and isinstance(config.schedule.grad_clip, float)
    assert config.augment.noise_std == 25.0


def test_bad_flags_are_one_line_errors(scans, tmp_path, capsys):
    from fapc.cli import main

    tiny = tmp_path / "tiny.yaml"  # were a flag let through, the run would stay short
    tiny.write_text(yaml.safe_dump({"model": TINY_MODEL, "schedule": {"steps": 1}}))
    base = ["train", "--config", str(tiny), "--data", str(scans / "train"), "--no-progress"]
    for flags, message in ((["--lr", "inf"], "schedule.lr must be a finite number > 0"),
                           (["--seed", "-1"], "seed must be >= 0"),
                           (["--device", "tpu"], "device must be"),
                           (["--val-every", "0"], "val.every must be >= 1")):
        out = tmp_path / "run"
        assert main([*base, "--out", str(out), *flags]) == 2
        (line,) = _errors(capsys)
        assert message in line, line
        assert not out.exists()  # refused before anything is written


def test_uniform_ce_is_the_cross_entropy_to_the_uniform_distribution():
    from fapc.train.trainer import uniform_ce

    logits = torch.randn(7, 20) * 3
    brute = -(torch.log_softmax(logits, -1) * (1 / 20)).sum(-1).mean()
    assert torch.allclose(uniform_ce(logits), brute)
    assert torch.allclose(uniform_ce(torch.zeros(3, 20)), torch.tensor(float(np.log(20))))


@pytest.fixture(scope="module")
def outside_scans(tmp_path_factory):
    """Scans of generator version 3: objects outside the 20 classes in view."""
    root = tmp_path_factory.mktemp("synth3")
    write_dataset(root / "train", scenes=2, frames=8, width=64, height=48, seed=13,
                  generator_version=3, room_types=["office", "bedroom"])
    write_dataset(root / "val", scenes=1, frames=6, width=64, height=48, seed=12)
    return root


def test_outlier_exposure_makes_points_outside_the_classes_unsure(outside_scans, tmp_path):
    from fapc.data.labels import is_outside

    runs = {}
    for weight in (0.0, 1.0):
        trainer = Trainer(tiny_config(outside_scans, tmp_path / f"w{weight}",
                                      outlier_weight=weight), progress=False)
        first = trainer.train_step(0)
        for _ in range(25):
            last = trainer.train_step(0)
        runs[weight] = trainer, first, last
    _, off_first, off_last = runs[0.0]
    trainer, first, last = runs[1.0]
    assert off_first.outlier == off_last.outlier == 0.0  # off: not even measured
    floor = float(np.log(20))  # its least value, at the uniform distribution
    assert first.outlier > floor and last.outlier - floor < 0.5 * (first.outlier - floor)
    # the confidence the two models stream for the outside points of a scan
    from fapc.eval.scoring import point_nyu40
    from fapc.pipeline import OnlineSegmenter, SegmenterConfig

    conf = {}
    for weight, (t, _, _) in runs.items():
        seg = OnlineSegmenter(SegmenterConfig(points_per_frame=300, device="cpu"),
                              model=t.model.eval())
        seen = []
        for i in range(4):
            frame = t.train_bank.frame(0, i)
            out = seg.step(frame)
            seen.append(out.confidence[is_outside(point_nyu40(frame, out.xyz, None))])
        conf[weight] = np.concatenate(seen)
    assert len(conf[1.0]) > 20
    assert np.median(conf[1.0]) < np.median(conf[0.0])


def test_harsh_sensor_share_degrades_whole_sequences_only(scans, tmp_path):
    from fapc.train.data import Augment, harsh_frame

    trainer = Trainer(tiny_config(scans, tmp_path / "run"), progress=False)
    frames = [trainer.train_bank.frame(0, i) for i in range(3)]
    changed = []
    for seed in range(40):
        aug = Augment(np.zeros(3), 0.0, seed)
        outs = [harsh_frame(f, aug, 0.5) for f in frames]
        hit = [not np.array_equal(o.depth, f.depth) for o, f in zip(outs, frames, strict=True)]
        assert len(set(hit)) == 1  # a sequence gets it on every frame or on none
        if hit[0]:
            o, f = outs[0], frames[0]
            assert (o.depth > 0).sum() < (f.depth > 0).sum()  # more dropout
            assert not np.array_equal(o.color, f.color)
            again = harsh_frame(f, aug, 0.5)
            assert np.array_equal(again.depth, o.depth) and np.array_equal(again.color, o.color)
        changed.append(hit[0])
    assert 10 < sum(changed) < 30
    aug = Augment(np.zeros(3), 0.0, 0)
    assert harsh_frame(frames[0], aug, 0.0) is frames[0]
    # the option reaches the training frames
    config = tiny_config(scans, tmp_path / "harsh")
    config = replace(config, augment=replace(config.augment, harsh_sensor=1.0))
    harsh = Trainer(config, progress=False)
    seq = harsh.train_bank.sample(np.random.default_rng(0), 1, 2, 1)[0]
    plain_frame, harsh_frame_ = trainer._frame(seq, 0), harsh._frame(seq, 0)
    assert (harsh_frame_.depth > 0).sum() < (plain_frame.depth > 0).sum()


@pytest.mark.parametrize(("settings", "message"), [
    ({"schedule": {"outlier_weight": -1.0}}, "schedule.outlier_weight must be a finite number"),
    ({"augment": {"harsh_sensor": 1.5}}, "augment.harsh_sensor must be a number in [0, 1]"),
    ({"augment": {"harsh_sensor": float("nan")}}, "augment.harsh_sensor must be a number in"),
])
def test_the_new_training_options_are_checked(settings, message):
    with pytest.raises(ValueError) as err:
        config_from_dict({"data": {"train": "x"}, **settings}).validate()
    assert message in str(err.value)
