"""The ``fapc evaluate`` command: its flags, their checks, and the run that prints the report.

The measuring loop is :mod:`fapc.eval.evaluate`; the scans come from :mod:`fapc.eval.scans`,
the tables and JSON from :mod:`fapc.eval.report`.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from fapc.eval.evaluate import (
    ABLATIONS,
    BASELINE,
    FULL,
    TRAINED_ABLATIONS,
    EvalConfig,
    Variant,
    WeightFiles,
    ablation_key,
    evaluate_models,
    neighbourhood_sweep,
    world_variants,
)
from fapc.eval.scans import HELD_OUT_SEED, SYNTHETIC_DEFAULTS, add_render_arguments
from fapc.eval.worlds import UP_CHOICES, WORLD_VIEWS
from fapc.pipeline.types import PIXEL_SAMPLINGS, RENDERS

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    src = parser.add_argument_group("data (default: a held-out synthetic set)")
    src.add_argument("--data", nargs="+", metavar="PATH",
                     help="labelled dataset(s): ScanNet export or scannet_frames_25k scene, "
                     ".sens, or a folder of scenes")
    src.add_argument("--max-frames", type=int, default=None,
                     help="frames per --data scan (default: all)")
    src.add_argument("--label-map", default=None, metavar="PATH|nyu40",
                     help="what --data ScanNet label images hold: scannetv2-labels.combined.tsv "
                     "(ScanNet ids, as ScanNet's own exports) or 'nyu40' (NYU40 ids); default: "
                     "synthetic scans are NYU40, others use that file when it lies in the "
                     "scan folder or up to two levels above it, else they are refused")
    d = SYNTHETIC_DEFAULTS  # None here: --data refuses them when given
    src.add_argument("--synthetic", type=int, default=None, metavar="N",
                     help=f"synthetic scans (default {d['synthetic']}: one of each room type)")
    src.add_argument("--seed", type=int, default=None,
                     help=f"first synthetic seed (default {HELD_OUT_SEED}: not used in training)")
    src.add_argument("--frames", type=int, default=None,
                     help=f"frames per synthetic scan (default {d['frames']})")
    add_render_arguments(src)
    parser.add_argument("--weights", type=Path, default=None,
                        help="weights file (default: the shipped light weights)")
    parser.add_argument("--ablation-weights", nargs="+", default=[], metavar="KEY=PATH",
                        help="separately trained weights for ablation rows, as the paper "
                        f"trains each variant; KEY one of {', '.join(TRAINED_ABLATIONS)}: "
                        "weights trained with that row's switches (fapc train "
                        "fusion_2d3d/fusion_f2f/neighbourhood); rows without run --weights")
    parser.add_argument("--euclidean-weights", type=Path, default=None, metavar="PATH",
                        help="the same as --ablation-weights euclidean=PATH: weights "
                        "trained with Euclidean kNN for every Euclidean row")
    parser.add_argument("--baseline-weights", type=Path, default=None, metavar="PATH",
                        help="also run the full model with these weights (e.g. the shipped "
                        "ones against a new run) and compare, with a 95%% interval")
    parser.add_argument("--points", type=int, default=EvalConfig.points_per_frame,
                        help="points sampled per frame")
    parser.add_argument("--boundary-px", type=int, default=EvalConfig.boundary_px,
                        help="width of the band along ground-truth class boundaries that "
                        "the boundary figure scores")
    parser.add_argument("--render", choices=RENDERS, default=EvalConfig.render,
                        help="how the map's labels become a frame's label image: 'surface' "
                        "(each pixel lifted to 3D takes the vote of its nearest map points) "
                        "or 'splat' (z-buffer and fill in the image, the renders before "
                        "2026-12-13)")
    parser.add_argument("--pixel-sampling", choices=PIXEL_SAMPLINGS,
                        default=EvalConfig.pixel_sampling,
                        help="how a sampled pixel's 2D feature is read from the encoder's "
                        "lower-resolution map: 'bilinear' (as the weights were trained) or "
                        "'depth' (bilinear weighted by depth agreement)")
    parser.add_argument("--max-fusions", type=int, default=EvalConfig.max_fusions,
                        help="bins of the accuracy-by-fusions table")
    parser.add_argument("--cohort", type=int, default=EvalConfig.cohort_fusions,
                        help="follow the points observed at least this many times")
    parser.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"))
    parser.add_argument("--threads", type=int, default=0,
                        help="torch CPU threads (0 = torch's default; on a busy machine 1 "
                        "avoids oversubscription, which slowed the encoder 20x on 2 cores)")
    parser.add_argument("--jobs", type=int, default=1, metavar="N",
                        help="score the scans in N worker processes (the figures are the "
                        "same; ms per frame is not, as the workers share the cores). "
                        "--threads then sets each worker's torch threads (0: cores / N)")
    parser.add_argument("--ablations", nargs="*", default=None, metavar="KEY",
                        choices=tuple(TRAINED_ABLATIONS),
                        help="also run the ablations and print full vs each: all of them, "
                        f"or the rows named ({', '.join(TRAINED_ABLATIONS)})")
    parser.add_argument("--neighbourhood-sizes", type=int, nargs="+", default=(), metavar="K",
                        help="also compare octree and Euclidean neighbourhoods of these sizes")
    parser.add_argument("--world-frames", nargs="*", default=None, metavar="KEY",
                        choices=tuple(WORLD_VIEWS),
                        help="also run the full model on the scans re-expressed in other "
                        "clients' world frames and camera axes (images untouched): all of "
                        f"them, or those named ({', '.join(WORLD_VIEWS)})")
    parser.add_argument("--world-up", choices=UP_CHOICES, default="both",
                        help="--world-frames rows with the world up given to the segmenter "
                        "(as a client that knows gravity), estimated from the frames, or "
                        "both (default)")
    parser.add_argument("--json", type=Path, default=None, metavar="OUT",
                        help="write every figure as JSON")
    parser.add_argument("--plot", type=Path, default=None, metavar="OUT.png",
                        help="PNG plot of accuracy by number of fusions")
    geo = parser.add_argument_group("a recorded sequence without labels (--geometry)")
    geo.add_argument("--geometry", action="store_true",
                     help="score one --data sequence from geometry alone: floor, wall and "
                     "desk planes against their labels, label flips, confidence in --regions")
    geo.add_argument("--up", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                     help="the world's up direction for the planes (default: the segmenter's, "
                     "as the source declares it, +z for TUM's mocap frame, or estimated)")
    geo.add_argument("--floor-height", type=float, default=None, metavar="M",
                     help="give the segmenter the floor's height along its up, metres "
                     "(SegmenterConfig.floor_height; default: estimated)")
    geo.add_argument("--regions", type=Path, default=None, metavar="JSON",
                     help="image rectangles per frame to report the confidence in "
                     "(docs/tum_fr1_xyz_monitors.json: the monitors of the TUM desk)")
    geo.add_argument("--picture", type=Path, default=None, metavar="OUT.png",
                     help="the finished map's labels projected into frames beside their colour")
    geo.add_argument("--picture-frames", type=int, nargs="+", default=None, metavar="I",
                     help="frames of the picture (default: the regions' frames, else first "
                     "and last)")
    parser.add_argument("--reliability", type=Path, default=None, metavar="OUT.png",
                        help="PNG reliability diagrams (accuracy against confidence) of the "
                        "per-frame and the final map confidences")


def ablation_weights(args: argparse.Namespace) -> dict[str, Path]:
    """``--ablation-weights KEY=PATH ...`` and ``--euclidean-weights`` as {key: path};
    ValueError for an unknown key, a key given twice or a missing file."""
    pairs = list(args.ablation_weights)
    if args.euclidean_weights is not None:
        pairs.append(f"euclidean={args.euclidean_weights}")
    paths: dict[str, Path] = {}
    for pair in pairs:
        key, sep, path = pair.partition("=")
        if not sep or not path:
            raise ValueError(f"--ablation-weights {pair!r}: expected KEY=PATH")
        if key not in TRAINED_ABLATIONS:
            raise ValueError(f"--ablation-weights {pair!r}: KEY must be one of "
                             f"{', '.join(TRAINED_ABLATIONS)}")
        if key in paths:
            raise ValueError(f"--ablation-weights: {key} given twice")
        paths[key] = Path(path)
        if not paths[key].is_file():
            raise ValueError(f"--ablation-weights {key}={path}: no such file")
    return paths


def trained_switches(path: Path) -> dict[str, Any]:
    """The switches a weights file records it was trained with. Files written before the
    fusion switches existed were trained with both fusions on, and those written before
    ``pixel_sampling`` sampled bilinearly; the neighbourhood stays None when not recorded."""
    from fapc.model import weights_meta

    meta = weights_meta(path)
    return {"neighbourhood": meta.get("neighbourhood"),
            "fusion_2d3d": bool(meta.get("fusion_2d3d", True)),
            "fusion_f2f": bool(meta.get("fusion_f2f", True)),
            "pixel_sampling": meta.get("pixel_sampling", "bilinear")}


def check_trained(key: str, path: Path, trained: Mapping[str, Any]) -> None:
    """ValueError when weights given for ablation ``key`` record other training switches."""
    want_2d3d, want_f2f, want_nb = TRAINED_ABLATIONS[key]
    words = {True: "on", False: "off"}
    if trained["fusion_2d3d"] != want_2d3d:
        raise ValueError(f"{key} weights {path} were trained with 2D-3D fusion "
                         f"{words[trained['fusion_2d3d']]}")
    if trained["fusion_f2f"] != want_f2f:
        raise ValueError(f"{key} weights {path} were trained with frame-to-frame fusion "
                         f"{words[trained['fusion_f2f']]}")
    if trained["neighbourhood"] not in (None, want_nb):
        raise ValueError(f"{key} weights {path} were trained with "
                         f"{trained['neighbourhood']} neighbourhoods")


def chosen_ablations(keys: Sequence[str] | None) -> tuple[Variant, ...]:
    """The ablation rows ``--ablations`` asks for: none (None), every one ([]), or those of
    the :data:`TRAINED_ABLATIONS` keys named, in the table's order."""
    if keys is None:
        return ()
    return tuple(v for v in ABLATIONS[1:] if not keys or ablation_key(v) in keys)


def run(args: argparse.Namespace) -> int:
    import torch

    from fapc.eval import parallel, plot, reliability, scans
    from fapc.eval.report import build_report, format_report, write_json
    from fapc.model import DEFAULT_WEIGHTS

    if args.geometry:
        from fapc.eval import geometry

        return geometry.run(args)

    try:
        for flag, path in (("--weights", args.weights),
                           ("--baseline-weights", args.baseline_weights)):
            if path is not None and not path.is_file():
                raise ValueError(f"{flag} {path}: no such file")
        own = ablation_weights(args)
        trained = {"weights": trained_switches(args.weights or DEFAULT_WEIGHTS)}
        if args.baseline_weights is not None:
            trained_switches(args.baseline_weights)  # a weights file, not a checkpoint
        for key, path in own.items():
            trained[f"{key}_weights"] = trained_switches(path)
            check_trained(key, path, trained[f"{key}_weights"])
        main = trained["weights"]
        if not (main["fusion_2d3d"] and main["fusion_f2f"]):
            log.warning("--weights were trained with 2D-3D fusion %s and frame-to-frame "
                        "fusion %s; the full row runs them with both on",
                        *("on" if main[k] else "off" for k in ("fusion_2d3d", "fusion_f2f")))
        config = EvalConfig(points_per_frame=args.points, max_fusions=args.max_fusions,
                            cohort_fusions=args.cohort, device=args.device,
                            boundary_px=args.boundary_px, render=args.render,
                            pixel_sampling=args.pixel_sampling)
        sweep = neighbourhood_sweep(args.neighbourhood_sizes)
        baseline = (BASELINE,) if args.baseline_weights is not None else ()
        worlds = () if args.world_frames is None else \
            world_variants(args.world_frames or tuple(WORLD_VIEWS), args.world_up)
        variants = (FULL, *baseline, *chosen_ablations(args.ablations), *sweep, *worlds)
        unused = set(own) - {ablation_key(v) for v in variants}
        if unused:
            raise ValueError(f"--ablation-weights {', '.join(sorted(unused))}: no row runs "
                             "them (add --ablations, naming their rows if it names any, or "
                             "--neighbourhood-sizes for euclidean)")
        if args.jobs < 1:
            raise ValueError(f"--jobs must be >= 1, got {args.jobs}")
        specs, described = scans.from_args(args, extra_weights=own.values())
    except ValueError as err:  # bad settings or a seed range used in training
        print(f"fapc evaluate: error: {err}", file=sys.stderr)
        return 2
    threads = args.threads
    if args.jobs > 1 and threads == 0:  # the workers share the cores
        threads = max(1, (os.cpu_count() or 1) // args.jobs)
    files = WeightFiles(args.weights, own, args.baseline_weights, args.device, threads)
    if args.jobs > 1:
        results = parallel.evaluate_parallel(specs, variants, config, files, args.jobs)
    else:
        results = evaluate_models(scans.load_scans(specs), variants, config,
                                  files.models(variants))
    report = build_report(results, variants, config, described, args.weights,
                                      own, trained, args.baseline_weights)
    report["torch_threads"] = threads if args.jobs > 1 else torch.get_num_threads()
    report["jobs"] = args.jobs
    print(format_report(report))
    write_json(report, args.json)
    if args.plot is not None:
        plot.plot_fusion_curves(results, variants, args.plot)
        print(f"wrote {args.plot}")
    if args.reliability is not None:
        reliability.plot_reliability(report, args.reliability)
        print(f"wrote {args.reliability}")
    return 0
