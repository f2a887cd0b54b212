"""``fapc calibrate``: fit the temperature of a weights file's confidences (Guo et al. 2017).

The scans (``--data`` with label images, or ``--synthetic N`` rendered ones) are streamed
through the segmenter as ``fapc evaluate`` streams them; every frame's touched points give
their logits, as streamed, and their ground-truth class. One temperature T > 0 minimises
the negative log-likelihood of those classes under softmax(logits / T)
(:func:`fapc.eval.calibration.fit_temperature`). The new weights file is the old one with T
recorded (``temperature``), and the JSON beside it records the fit and the scans it used,
so ``fapc evaluate`` refuses to score the calibrated weights on them.

T divides the logits for the reported confidence only: the labels (argmax) and the
uncertainties that steer the frame-to-frame fusion are computed from the logits as they
are, so every label and map is the same with and without it.
"""

from __future__ import annotations

import argparse
import json
import logging
import shlex
import sys
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from fapc.data.labels import IGNORE

log = logging.getLogger(__name__)


CALIBRATION_SEED = 30_000  # first synthetic scene of --synthetic without --seed


class Streamed(NamedTuple):
    """Per-point logits as streamed, with their ground truth."""

    logits: np.ndarray  # (N, classes) float32, before any temperature
    targets: np.ndarray  # (N,) int64 true class
    frames: int  # frames streamed
    scans: list[str]  # scan names


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from fapc.eval.scans import HELD_OUT_SEED, SYNTHETIC_DEFAULTS, add_render_arguments

    src = parser.add_argument_group("scans to fit on (never the held-out evaluation set)")
    src.add_argument("--data", nargs="+", metavar="PATH",
                     help="labelled scan(s) or folder(s) of scans (e.g. validation scans)")
    src.add_argument("--max-frames", type=int, default=None, help="frames per --data scan")
    src.add_argument("--label-map", default=None, metavar="PATH|nyu40",
                     help="what --data label images hold (as fapc evaluate --label-map)")
    d = SYNTHETIC_DEFAULTS
    src.add_argument("--synthetic", type=int, default=None, metavar="N",
                     help="render N synthetic scans instead of --data")
    src.add_argument("--seed", type=int, default=None,
                     help=f"first synthetic scene (default {CALIBRATION_SEED}: neither "
                     f"training nor evaluation's held-out set, which starts at {HELD_OUT_SEED})")
    src.add_argument("--frames", type=int, default=None, help=f"default {d['frames']}")
    add_render_arguments(src)
    parser.add_argument("--weights", type=Path, default=None,
                        help="weights to calibrate (default: the shipped light weights)")
    parser.add_argument("--out", type=Path, required=True,
                        help="the calibrated weights file to write (a JSON record beside it)")
    parser.add_argument("--points", type=int, default=4096, help="points sampled per frame")
    parser.add_argument("--keep", type=int, default=1024,
                        help="touched points kept per frame for the fit (a seeded draw)")
    parser.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"))
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: default)")
    # what fapc evaluate's flags would say: the held-out check reads them
    parser.set_defaults(baseline_weights=None)


def stream_logits(scans, model, points_per_frame: int = 4096, keep: int = 1024,
                  device: str = "auto", seed: int = 0) -> Streamed:
    """Stream each scan through a fresh segmenter; keep up to ``keep`` touched points per
    frame (a draw from ``default_rng([seed, frame number])``) with a ground truth.

    Args:
        scans: :class:`fapc.eval.scans.Scan` objects.
    """
    from fapc.eval.evaluate import FULL, EvalConfig, segmenter_config
    from fapc.eval.scoring import SceneTruth, point_ground_truth
    from fapc.pipeline import FrameError, OnlineSegmenter

    config = EvalConfig(points_per_frame=points_per_frame, device=device)
    logits, targets, frames, names = [], [], 0, []
    for scan in scans:
        names.append(scan.name)
        truth = None if scan.scene is None else SceneTruth(scan.scene)
        # the segmenter fapc evaluate runs, the scan's world up given as its reader says
        seg = OnlineSegmenter(segmenter_config(FULL, config, scan.world_up), model=model)
        for frame in scan.frames:
            try:
                out = seg.step(frame, logits=True)
            except FrameError as err:
                log.info("%s: skipped frame %s: %s", scan.name, frame.index, err)
                continue
            gt = truth.labels(out.point_ids, out.xyz) if truth is not None else \
                point_ground_truth(frame, out.xyz, None)
            rows = np.flatnonzero(gt != IGNORE)
            if len(rows) > keep:
                rng = np.random.default_rng([seed, frames])
                rows = np.sort(rng.choice(rows, keep, replace=False))
            logits.append(out.logits[rows])
            targets.append(gt[rows].astype(np.int64))
            frames += 1
    if not logits or not sum(len(t) for t in targets):
        raise ValueError("no point with a ground-truth class was streamed: nothing to fit")
    return Streamed(np.concatenate(logits), np.concatenate(targets), frames, names)


def _fit_record(streamed: Streamed, temperature: float) -> dict[str, Any]:
    """What the fit found: NLL and ECE of the fitted points at T = 1 and at T."""
    from fapc.eval.calibration import nll, reliability

    def ece(t: float) -> float:
        z = streamed.logits.astype(np.float64) / t
        p = np.exp(z - z.max(axis=1, keepdims=True))
        p /= p.sum(axis=1, keepdims=True)
        label = streamed.logits.argmax(axis=1)
        return reliability(p[np.arange(len(p)), label], label == streamed.targets).ece

    return {"temperature": round(temperature, 6), "points": len(streamed.targets),
            "frames": streamed.frames, "scans": streamed.scans,
            "nll": {"before": round(nll(streamed.logits, streamed.targets), 6),
                    "after": round(nll(streamed.logits, streamed.targets, temperature), 6)},
            "ece_of_fitted_points": {"before": round(ece(1.0), 6),
                                     "after": round(ece(temperature), 6)}}


def _command(args: argparse.Namespace) -> str:
    words = ["fapc", "calibrate"]
    for flag in ("weights", "synthetic", "seed", "frames", "width", "height", "sensor",
                 "generator_version", "max_frames", "label_map", "points", "keep", "out"):
        value = getattr(args, flag)
        if value is not None:
            words += [f"--{flag.replace('_', '-')}", str(value)]
    if args.data:
        words += ["--data", *map(str, args.data)]
    return shlex.join(words)


def write_record(source: Path, out: Path, fit: dict[str, Any], described: dict,
                 command: str) -> Path:
    """``out``'s JSON beside it: the source's own record (when it has one) with the fit
    added, else a record that names the source as ``init_from`` (the held-out check
    follows it to the source's training records)."""
    from fapc.eval import heldout

    calibration = {**fit, "from_weights": str(source.resolve()), "data": described,
                   "command": command}
    paired = source.with_suffix(".json")
    record: dict[str, Any]
    if paired.is_file() and heldout.training_records(source) == [paired]:
        record = json.loads(paired.read_text())
        record["weights"] = out.name
        if isinstance(record.get("commands"), list):
            record["commands"] = [*record["commands"], command]
    else:
        record = {"weights": out.name, "init_from": str(source.resolve())}
    record["calibration"] = calibration
    path = out.with_suffix(".json")
    path.write_text(json.dumps(record, indent=1) + "\n")
    return path


def run(args: argparse.Namespace) -> int:
    import torch

    from fapc.eval.calibration import fit_temperature
    from fapc.eval.evaluate import load_model
    from fapc.eval.scans import from_args, load_scans
    from fapc.model import DEFAULT_WEIGHTS, save_weights, weights_meta

    source = args.weights or DEFAULT_WEIGHTS
    try:
        if not Path(source).is_file():
            raise ValueError(f"--weights {source}: no such file")
        if args.out.resolve() == Path(source).resolve():
            raise ValueError("--out must differ from --weights: the uncalibrated file stays")
        for flag, value, least in (("--points", args.points, 1), ("--keep", args.keep, 1)):
            if value < least:
                raise ValueError(f"{flag} must be >= {least}, got {value}")
        meta = weights_meta(source)
        if not args.data and args.seed is None:  # never evaluation's default scenes
            args.seed = CALIBRATION_SEED
        # the scans must not be training scans: the same check fapc evaluate makes
        specs, described = from_args(args)
    except ValueError as err:
        print(f"fapc calibrate: error: {err}", file=sys.stderr)
        return 2
    model = load_model(args.weights, args.device, args.threads)
    previous = model.temperature
    streamed = stream_logits(load_scans(specs), model, args.points, args.keep,
                             args.device)
    temperature = fit_temperature(streamed.logits, streamed.targets)
    fit = {**_fit_record(streamed, temperature), "previous_temperature": previous}
    model.temperature = temperature
    extra = {k: v for k, v in meta.items() if k != "temperature"}
    save_weights(model, args.out, {**extra, "calibration": {
        k: fit[k] for k in ("temperature", "points", "frames", "scans", "nll")}})
    record = write_record(Path(source), args.out, fit, described, _command(args))
    print(f"temperature {temperature:.4f} (was {previous:g}) fitted on {fit['points']} points "
          f"of {streamed.frames} frames, {len(streamed.scans)} scans; NLL "
          f"{fit['nll']['before']:.4f} -> {fit['nll']['after']:.4f}, ECE of those points "
          f"{fit['ece_of_fitted_points']['before']:.4f} -> "
          f"{fit['ece_of_fitted_points']['after']:.4f}")
    print(f"wrote {args.out} and {record} (torch threads {torch.get_num_threads()})")
    return 0


__all__ = ["Streamed", "stream_logits", "write_record"]
