"""Calibration: ECE and confident mistakes against hand-computed and brute-force figures,
the temperature fit, and the temperature's reach (the confidence only, never a label)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from _segmenters import make_seg, room_frame, tiny_model

from fapc import cli
from fapc.eval.calibration import (
    HIST_BINS,
    ConfidenceHistogram,
    Reliability,
    fit_temperature,
    nll,
    reliability,
)
from fapc.model import load_weights, save_weights, weights_digest, weights_meta


def brute_ece(conf: np.ndarray, correct: np.ndarray, bins: int = 15) -> float:
    """ECE by its definition: for each bin [k/B, (k+1)/B) (the last closed), |acc - conf|
    weighted by the bin's share of the points."""
    total = 0.0
    for k in range(bins):
        lo, hi = k / bins, (k + 1) / bins
        inside = [i for i, c in enumerate(conf) if lo <= c < hi or (k == bins - 1 and c == 1.0)]
        if inside:
            acc = sum(bool(correct[i]) for i in inside) / len(inside)
            mean = sum(float(conf[i]) for i in inside) / len(inside)
            total += len(inside) / len(conf) * abs(acc - mean)
    return total


def test_ece_of_a_hand_computed_case():
    # bin 14 [0.933, 1]: 4 points at 0.95, 3 right -> |0.75 - 0.95| = 0.2, weight 4/6;
    # bin 8 [0.533, 0.6): 2 points at 0.55, 1 right -> |0.5 - 0.55| = 0.05, weight 2/6
    conf = np.array([0.95, 0.95, 0.95, 0.95, 0.55, 0.55])
    correct = np.array([1, 1, 1, 0, 1, 0], bool)
    rel = reliability(conf, correct)
    assert rel.ece == pytest.approx(0.2 * 4 / 6 + 0.05 * 2 / 6)
    assert rel.points == 6 and rel.accuracy == pytest.approx(4 / 6)
    assert rel.mean_confidence == pytest.approx(np.mean(conf))
    assert rel.wrong_high == 1 and rel.wrong_high_share == pytest.approx(0.5)
    assert rel.count[14] == 4 and rel.count[8] == 2 and rel.count.sum() == 6
    assert rel.bin_accuracy[14] == pytest.approx(0.75) and np.isnan(rel.bin_accuracy[0])


@pytest.mark.parametrize("n", [0, 1, 7, 500])
def test_ece_matches_brute_force_edges_included(n):
    rng = np.random.default_rng(n)
    conf = rng.uniform(0.05, 1.0, n)
    if n:
        conf[: min(n, 4)] = [1.0, 14 / 15, 0.5, 1 / 15][: min(n, 4)]  # bin edges, and 1
    correct = rng.random(n) < conf
    rel = reliability(conf, correct)
    if n == 0:
        assert math.isnan(rel.ece) and math.isnan(rel.wrong_high_share)
        return
    assert rel.ece == pytest.approx(brute_ece(conf, correct), abs=1e-12)
    wrong = ~correct
    want = ((conf >= 0.9) & wrong).sum() / wrong.sum() if wrong.any() else math.nan
    assert rel.wrong_high_share == pytest.approx(want, nan_ok=True)


def test_reliability_of_scans_adds_up_to_the_pooled_points():
    rng = np.random.default_rng(1)
    conf, correct = rng.uniform(0, 1, 300), rng.random(300) < 0.7
    parts = reliability(conf[:100], correct[:100]) + reliability(conf[100:], correct[100:])
    whole = reliability(conf, correct)
    assert parts.ece == pytest.approx(whole.ece) and parts.wrong_high == whole.wrong_high
    assert np.array_equal(parts.count, whole.count)
    assert np.array_equal((Reliability.empty() + whole).correct, whole.correct)
    with pytest.raises(ValueError, match="differ"):
        reliability(conf, correct[:5])


def near_median(value: float, points: np.ndarray) -> bool:
    """Within a histogram bin of the middle point(s) of ``points``."""
    s = np.sort(points)
    return s[(len(s) - 1) // 2] - 1 / HIST_BINS <= value <= s[len(s) // 2] + 1 / HIST_BINS


def test_histogram_median_matches_numpy_within_a_bin():
    rng = np.random.default_rng(2)
    ids = np.array([29, 35, 40])
    nyu = rng.choice([5, 29, 35, 40], 2001)  # 5 (chair) is not counted
    conf = rng.beta(5, 2, 2001)
    hist = ConfidenceHistogram.empty(ids).add(nyu[:900], conf[:900]) + \
        ConfidenceHistogram.empty(ids).add(nyu[900:], conf[900:])
    counted = nyu != 5
    assert hist.points() == counted.sum()
    assert near_median(hist.median(), conf[counted])
    lamp = nyu == 35
    assert hist.points([35]) == lamp.sum()
    assert near_median(hist.median([35]), conf[lamp])
    assert math.isnan(ConfidenceHistogram.empty(ids).median())


def test_fit_temperature_recovers_the_temperature_labels_were_drawn_with():
    rng = np.random.default_rng(3)
    logits = rng.normal(0, 3, (20000, 6))
    z = logits / 2.5
    p = np.exp(z - z.max(1, keepdims=True))
    p /= p.sum(1, keepdims=True)
    targets = (p.cumsum(1) > rng.random((len(p), 1))).argmax(1)
    t = fit_temperature(logits, targets)
    assert t == pytest.approx(2.5, rel=0.05)
    grid = np.exp(np.linspace(np.log(0.5), np.log(10), 400))
    best = grid[np.argmin([nll(logits, targets, g) for g in grid])]
    assert t == pytest.approx(best, rel=0.01)  # the minimum a brute-force grid finds
    assert nll(logits, targets, t) <= nll(logits, targets, 1.0)
    with pytest.raises(ValueError, match="targets"):
        fit_temperature(logits, targets + 6)
    with pytest.raises(ValueError, match="N >= 1"):
        fit_temperature(np.zeros((0, 6)), np.zeros(0, int))


def test_temperature_changes_the_confidence_only_never_labels_or_uncertainty():
    model = tiny_model(3)
    runs = {}
    for t in (1.0, 2.5):
        model.temperature = t
        seg = make_seg(model)
        runs[t] = [seg.step(room_frame(i), logits=True) for i in range(4)], seg
    (plain, seg1), (warm, seg2) = runs[1.0], runs[2.5]
    for a, b in zip(plain, warm, strict=True):
        assert np.array_equal(a.point_ids, b.point_ids) and np.array_equal(a.labels, b.labels)
        assert np.array_equal(a.uncertainty, b.uncertainty)
        assert np.array_equal(a.logits, b.logits)
        for out, t in ((a, 1.0), (b, 2.5)):
            p = torch.softmax(torch.from_numpy(out.logits) / t, -1)
            assert np.array_equal(out.labels, p.argmax(-1).numpy())
            assert np.allclose(out.confidence, p.max(-1).values.numpy(), atol=1e-6)
    assert not np.allclose(plain[-1].confidence, warm[-1].confidence)
    # the stored features and uncertainties that steer frame-to-frame fusion are the same
    from fapc.pipeline import memory

    for slot in (memory.BEST, memory.BEST_UNC, memory.F2D, memory.LABEL):
        assert np.array_equal(seg1.tree.slot(slot), seg2.tree.slot(slot)), slot
    assert np.array_equal(seg1.map_points().labels, seg2.map_points().labels)
    assert plain[0].logits.shape == (len(plain[0].point_ids), 20)
    assert make_seg(model).step(room_frame(0)).logits is None


def test_weights_keep_their_temperature_and_old_files_load_at_one(tmp_path):
    model = tiny_model(4)
    digest_plain = weights_digest(model)
    model.temperature = 1.7
    assert weights_digest(model) != digest_plain  # stored confidences depend on it
    path = tmp_path / "w.pt"
    save_weights(model, path, {"train_steps": 3})
    loaded = load_weights(path, "cpu")
    assert loaded.temperature == 1.7 and weights_meta(path)["temperature"] == 1.7
    blob = torch.load(path, weights_only=True)
    del blob["temperature"]  # a file from before temperatures
    torch.save(blob, tmp_path / "old.pt")
    old = load_weights(tmp_path / "old.pt", "cpu")
    assert old.temperature == 1.0 and weights_digest(old) == digest_plain
    for bad in (0.0, -1.0, float("nan"), "warm"):
        blob["temperature"] = bad
        torch.save(blob, tmp_path / "bad.pt")
        with pytest.raises(ValueError, match="temperature must be a finite number > 0"):
            load_weights(tmp_path / "bad.pt", "cpu")


@pytest.fixture(scope="module")
def tiny_weights(tmp_path_factory):
    path = tmp_path_factory.mktemp("cal") / "tiny.pt"
    save_weights(tiny_model(5), path, {"train_steps": 7, "pixel_sampling": "depth"})
    return path


SCANS = ["--synthetic", "2", "--seed", "30000", "--frames", "3", "--width", "64", "--height",
         "48", "--points", "300", "--device", "cpu"]


def test_fapc_calibrate_fits_records_and_evaluate_refuses_its_scans(tmp_path, tiny_weights,
                                                                     capsys):
    out = tmp_path / "tiny_cal.pt"
    assert cli.main(["calibrate", "--weights", str(tiny_weights), *SCANS, "--out",
                     str(out)]) == 0
    printed = capsys.readouterr().out
    assert "temperature" in printed and "NLL" in printed
    meta = weights_meta(out)
    t = load_weights(out, "cpu").temperature
    assert t == meta["temperature"] != 1.0
    assert meta["train_steps"] == 7 and meta["pixel_sampling"] == "depth"  # kept
    record = json.loads(out.with_suffix(".json").read_text())
    cal = record["calibration"]
    assert cal["temperature"] == pytest.approx(t, abs=1e-6)
    assert cal["scans"] == ["scene30000_00", "scene30001_00"]
    assert cal["nll"]["after"] <= cal["nll"]["before"]
    assert record["init_from"] == str(tiny_weights.resolve())
    # the fit is that of the logits as streamed (the fit itself is tested above; an
    # untrained model's best temperature is the search's upper bound)
    from fapc.eval.calibrate import stream_logits
    from fapc.eval.scans import synthetic_specs

    specs = synthetic_specs(2, 30000, 3, 64, 48)
    streamed = stream_logits([s.load() for s in specs], load_weights(tiny_weights, "cpu"), 300,
                             device="cpu")
    assert t == pytest.approx(fit_temperature(streamed.logits, streamed.targets), rel=1e-9)
    assert streamed.frames == 6 and cal["points"] == len(streamed.targets)
    # the calibration scans count as used: evaluating the new weights on them is refused
    assert cli.main(["evaluate", "--weights", str(out), *SCANS]) == 2
    assert "were used in training" in capsys.readouterr().err


@pytest.mark.parametrize("extra, said", [
    (["--out", "SAME"], "--out must differ from --weights"),
    (["--out", "x.pt", "--keep", "0"], "--keep must be >= 1"),
    (["--out", "x.pt", "--data", "somewhere"], "--data scores the scans it names"),
])
def test_fapc_calibrate_refuses_bad_settings(tmp_path, tiny_weights, capsys, extra, said):
    extra = [str(tiny_weights) if e == "SAME" else str(tmp_path / e) if e == "x.pt" else e
             for e in extra]
    assert cli.main(["calibrate", "--weights", str(tiny_weights), *SCANS, *extra]) == 2
    assert said in capsys.readouterr().err
    assert not (tmp_path / "x.pt").exists()


def test_fapc_calibrate_refuses_training_scenes(tmp_path, capsys):
    # scenes 1000.. trained the shipped weights
    argv = ["calibrate", "--synthetic", "1", "--seed", "1000", "--out", str(tmp_path / "c.pt")]
    assert cli.main(argv) == 2
    assert "were used in training" in capsys.readouterr().err


def test_fapc_calibrate_without_a_seed_never_takes_the_held_out_scenes(tmp_path, tiny_weights):
    out = tmp_path / "c.pt"
    argv = ["calibrate", "--weights", str(tiny_weights), "--synthetic", "1", "--frames", "1",
            "--width", "48", "--height", "36", "--points", "200", "--device", "cpu", "--out",
            str(out)]
    assert cli.main(argv) == 0
    record = json.loads(out.with_suffix(".json").read_text())
    assert record["calibration"]["scans"] == ["scene30000_00"]  # not 10000, evaluation's
