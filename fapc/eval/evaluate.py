"""``fapc evaluate``: score a model on held-out scans, as the paper measures, plus ablations.

What is measured (``docs/evaluation.md`` has the details):

- **2D, online** (the paper's protocol): after each frame is fused, the labels of the
  map points are projected into that frame (:meth:`OnlineSegmenter.render_labels`: each
  pixel with depth takes the vote of its nearest map points in 3D) and compared per pixel
  with the frame's ground-truth label image (NYU40 -> 20 classes): pixel accuracy,
  per-class IoU, mean IoU.
- **2D, final**: the same with the finished map projected into every frame of the scan.
- **3D**: the labels of the finished map's points against the synthetic scene's ground
  truth (``scene.labels_at``); only for sources that carry a scene.
- **accuracy by number of fusions**: every point a frame touches is scored with the
  number of frames that have observed it so far (the paper's temporal study).
- **ablations**: the same model with 2D-3D fusion, frame-to-frame fusion or both switched
  off, and Euclidean kNN instead of octree neighbourhoods (SegmenterConfig switches).
- **weights against weights** (``--baseline-weights``): the full model with other weights
  on the same scans, e.g. a new training run against the shipped one; the difference gets
  the same paired bootstrap interval over the scans as the ablations.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from fapc.data.frame import Frame
from fapc.data.labels import IGNORE, OUTSIDE_NYU40_IDS, nyu40_to_class
from fapc.eval.calibration import ConfidenceHistogram, Reliability, reliability
from fapc.eval.scans import Scan
from fapc.eval.scoring import (
    FusionCounter,
    Reach,
    SceneTruth,
    boundary_confusion,
    frame_confusion,
    neighbourhood_extent,
    point_nyu40,
)
from fapc.eval.worlds import UP_CHOICES, WORLD_VIEWS, WorldView
from fapc.metrics import (
    Confusion,
    FusionCohort,
    FusionCurve,
    accuracy_by_fusions,
    confusion_matrix,
)
from fapc.pipeline.types import PIXEL_SAMPLINGS, RENDERS

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Variant:
    """One configuration of the segmenter to score (a row of the ablation table)."""

    name: str  # row label
    short: str  # column label of the fusion table
    fusion_2d3d: bool = True  # max over all observations of a point's 2D features
    fusion_f2f: bool = True  # max with the stored lowest-uncertainty feature
    neighbourhood: str = "octree"  # "octree" n-ring or "euclidean" kNN
    neighbours: int | None = None  # K neighbours of the convolution (None: the model's own)
    baseline: bool = False  # runs the --baseline-weights instead of --weights
    # the scans re-expressed in another client's world frame and camera axes (None: as the
    # reader gives them), with the world up given to the segmenter or left to estimate
    world: WorldView | None = None
    up_given: bool = True


FULL = Variant("full", "full")
ABLATIONS: tuple[Variant, ...] = (
    FULL,
    Variant("no 2D-3D fusion", "-2D3D", fusion_2d3d=False),
    Variant("no frame-to-frame fusion", "-f2f", fusion_f2f=False),
    Variant("no fusion (vanilla)", "vanilla", fusion_2d3d=False, fusion_f2f=False),
    Variant("euclidean kNN", "euclidean", neighbourhood="euclidean"),
)
BASELINE = Variant("baseline weights", "base", baseline=True)  # full switches, other weights


def world_variants(keys: Sequence[str], up: str) -> tuple[Variant, ...]:
    """The full model in each world view of ``keys`` (:data:`WORLD_VIEWS`), with the up
    given, estimated or ``both``: the rows of ``--world-frames``."""
    if up not in UP_CHOICES:
        raise ValueError(f"--world-up must be one of {UP_CHOICES}, got {up!r}")
    modes = {"given": (True,), "estimated": (False,), "both": (True, False)}[up]
    out = []
    for key in keys:
        if key not in WORLD_VIEWS:
            raise ValueError(f"--world-frames: {key!r} is not one of {', '.join(WORLD_VIEWS)}")
        for given in modes:
            if key == "canonical" and given:
                continue  # the full row itself
            word = "up given" if given else "up estimated"
            out.append(Variant(f"world {key}, {word}", f"{key}{'' if given else '~'}",
                               world=WORLD_VIEWS[key], up_given=given))
    return tuple(out)


def neighbourhood_sweep(sizes: Sequence[int]) -> tuple[Variant, ...]:
    """Octree vs Euclidean neighbourhoods at each size K (the paper's octree-vs-Euclidean
    figure, receptive field growing with K)."""
    variants = []
    for k in sizes:
        if k < 1:
            raise ValueError(f"--neighbourhood-sizes must be >= 1, got {k}")
        variants.append(Variant(f"octree K={k}", f"oct{k}", neighbours=k))
        variants.append(Variant(f"euclidean K={k}", f"euc{k}", neighbourhood="euclidean",
                                neighbours=k))
    return tuple(variants)


# Separately trained weights for the ablation rows (the paper trains each variant): the
# key of ``--ablation-weights KEY=PATH`` and the training switches such a file must record,
# (fusion_2d3d, fusion_f2f, neighbourhood).
TRAINED_ABLATIONS: dict[str, tuple[bool, bool, str]] = {
    "no-2d3d": (False, True, "octree"),
    "no-f2f": (True, False, "octree"),
    "vanilla": (False, False, "octree"),
    "euclidean": (True, True, "euclidean"),
}


def ablation_key(variant: Variant) -> str | None:
    """The :data:`TRAINED_ABLATIONS` key whose weights ``variant`` runs when given
    (every Euclidean row, the sweep's included); None for the full model's switches."""
    if variant.baseline:
        return None
    switches = (variant.fusion_2d3d, variant.fusion_f2f, variant.neighbourhood)
    for key, trained in TRAINED_ABLATIONS.items():
        if switches == trained:
            return key
    return None


def variant_model(variant: Variant, model, ablation_models: Mapping[str, Any] | None = None,
                  baseline_model=None):
    """The weights a variant runs: ``baseline_model`` for the baseline row, the
    ``ablation_models`` entry of its :func:`ablation_key` when there is one, else ``model``."""
    if variant.baseline:
        if baseline_model is None:
            raise ValueError(f"variant {variant.name!r} needs baseline weights")
        return baseline_model
    key = ablation_key(variant)
    if ablation_models and key in ablation_models:
        return ablation_models[key]
    return model


def with_neighbours(model, k: int | None):
    """The same weights convolving over ``k`` neighbours (``None``: the model itself).

    The point convolution's parameters do not depend on K (it averages the weighted
    features of the valid neighbours), so the state dict loads unchanged.
    """
    from fapc.model import FAPCNet

    pc = model.config.pointconv
    if k is None or k == pc.neighbours:
        return model
    config = replace(model.config, pointconv=replace(pc, neighbours=int(k)))
    copy = FAPCNet(config)
    copy.load_state_dict(model.state_dict())
    copy.temperature = model.temperature
    return copy.to(model.device).eval()


@dataclass(frozen=True)
class EvalConfig:
    """Settings shared by every variant of one evaluation."""

    points_per_frame: int = 4096  # pixels sampled per frame (the target setting)
    max_fusions: int = 10  # bins of the fusion curve; the last bin holds ">= max_fusions"
    cohort_fusions: int = 4  # the cohort: points observed at least this many times
    depth_tolerance: float = 0.05  # metres: a point projected onto a pixel of another depth
    # has no ground truth in that frame (used when the source has no 3D scene)
    device: str = "auto"  # "auto" | "cpu" | "cuda"
    seed: int = 0  # segmenter sampling seed
    # the boundary figure: 2D online pixels within this many pixels of another
    # ground-truth class, where a neighbourhood can straddle two objects
    boundary_px: int = 4
    # how map labels become a label image (SegmenterConfig.render): "surface" lifts each
    # pixel to 3D and takes its nearest map points' vote; "splat" fills in the image
    render: str = "surface"
    # a sampled pixel's 2D feature (SegmenterConfig.pixel_sampling): "depth" or "bilinear"
    pixel_sampling: str = "depth"

    def __post_init__(self) -> None:
        if self.points_per_frame < 1:
            raise ValueError(f"points_per_frame must be >= 1, got {self.points_per_frame}")
        if self.max_fusions < 1:
            raise ValueError(f"max_fusions must be >= 1, got {self.max_fusions}")
        if self.cohort_fusions < 1:
            raise ValueError(f"cohort_fusions must be >= 1, got {self.cohort_fusions}")
        if self.depth_tolerance <= 0:
            raise ValueError(f"depth_tolerance must be > 0, got {self.depth_tolerance}")
        if self.boundary_px < 1:
            raise ValueError(f"boundary_px must be >= 1, got {self.boundary_px}")
        if self.render not in RENDERS:
            raise ValueError(f"render must be one of {RENDERS}, got {self.render!r}")
        if self.pixel_sampling not in PIXEL_SAMPLINGS:
            raise ValueError(f"pixel_sampling must be one of {PIXEL_SAMPLINGS}, "
                             f"got {self.pixel_sampling!r}")


@dataclass
class ScanResult:
    """Everything measured on one scan with one variant."""

    name: str  # the source's name
    online: Confusion  # pixels: map after frame i projected into frame i
    final: Confusion  # pixels: finished map projected into every frame
    points: Confusion | None  # finished map points vs the scene's 3D ground truth
    fusion: FusionCurve  # touched points by the number of frames that observed them
    frames: int = 0  # frames fused
    skipped: list[str] = field(default_factory=list)  # "index: reason" of rejected frames
    total_ms: float = 0.0  # sum of the segmenter's per-frame "total" timings
    stage_ms: dict[str, float] = field(default_factory=dict)  # sums of every timing key
    map_points: int = 0  # map size at the end
    cohort: FusionCohort | None = None  # the same points through their first observations
    # the online pixels near a ground-truth class boundary (EvalConfig.boundary_px)
    boundary: Confusion = field(default_factory=Confusion.empty)
    reach: Reach | None = None  # how far the neighbourhoods reach on the finished map
    # confidence against correctness (fapc.eval.calibration): of the points each frame
    # touched, as streamed; and of the finished map's points (synthetic scans only)
    frame_calibration: Reliability = field(default_factory=Reliability.empty)
    map_calibration: Reliability | None = None
    # confidences of points whose truth is an NYU40 id outside the 20 classes, by id
    frame_outside: ConfidenceHistogram = field(
        default_factory=lambda: ConfidenceHistogram.empty(OUTSIDE_NYU40_IDS))
    map_outside: ConfidenceHistogram | None = None


# --- running the segmenter ---------------------------------------------------------------


def segmenter_config(variant: Variant, config: EvalConfig,
                     world_up: tuple[float, float, float] | None = (0.0, 0.0, 1.0)):
    """The SegmenterConfig of a variant on scans whose poses have ``world_up``."""
    from fapc.pipeline import SegmenterConfig

    view = variant.world or WORLD_VIEWS["canonical"]
    return SegmenterConfig(
        **view.settings(world_up, variant.up_given),
        points_per_frame=config.points_per_frame,
        fusion_2d3d=variant.fusion_2d3d,
        fusion_f2f=variant.fusion_f2f,
        neighbourhood=variant.neighbourhood,
        device=config.device,
        seed=config.seed,
        render=config.render,
        pixel_sampling=config.pixel_sampling,
    )


def _online_step(seg, frame: Frame, view: WorldView, result: ScanResult,
                 counter: FusionCounter, truth: SceneTruth | None, config: EvalConfig) -> None:
    pose = view.pose(frame.pose)  # the client's; the scoring below stays canonical
    out = seg.step(frame.with_pose(pose))
    result.frames += 1
    result.total_ms += float(out.timings_ms.get("total", 0.0))
    for stage, ms in out.timings_ms.items():
        result.stage_ms[stage] = result.stage_ms.get(stage, 0.0) + float(ms)
    predicted = seg.render_labels(frame.intrinsics, pose, frame.depth)
    result.online += frame_confusion(frame, predicted)
    result.boundary += boundary_confusion(frame, predicted, config.boundary_px)
    fusions = counter.observe(out.point_ids)
    xyz = view.canonical(out.xyz)
    if truth is not None:
        nyu40 = truth.nyu40(out.point_ids, xyz)
    else:
        nyu40 = point_nyu40(frame, xyz, None, config.depth_tolerance)
    gt = nyu40_to_class(nyu40)
    result.fusion += accuracy_by_fusions(fusions, gt, out.labels, config.max_fusions)
    counter.record(out.point_ids, fusions, gt, out.labels)
    known = gt != IGNORE
    result.frame_calibration += reliability(out.confidence[known],
                                            out.labels[known] == gt[known])
    result.frame_outside = result.frame_outside.add(nyu40, out.confidence)


def evaluate_scan(
    name: str,
    frames: Sequence[Frame],
    variant: Variant,
    config: EvalConfig,
    model,
    truth: SceneTruth | None = None,
    world_up: tuple[float, float, float] | None = (0.0, 0.0, 1.0),
) -> ScanResult:
    """Run one variant over one scan's frames and score it.

    ``truth``: the scan's synthetic scene (3D ground truth), or None for dataset scans.
    ``world_up``: the up of the frames' world, as their reader declares it.
    """
    from fapc.pipeline import FrameError, OnlineSegmenter

    view = variant.world or WORLD_VIEWS["canonical"]
    seg = OnlineSegmenter(segmenter_config(variant, config, world_up), model=model)
    result = ScanResult(
        name, Confusion.empty(), Confusion.empty(), None, FusionCurve.empty(config.max_fusions)
    )
    counter = FusionCounter(config.cohort_fusions)
    for frame in frames:
        try:
            _online_step(seg, frame, view, result, counter, truth, config)
        except FrameError as err:
            result.skipped.append(f"{frame.index}: {err}")
    _score_finished_map(seg, frames, view, result, truth)
    result.reach = neighbourhood_extent(seg)
    result.cohort = counter.cohort()
    return result


def _score_finished_map(seg, frames: Sequence[Frame], view: WorldView, result: ScanResult,
                        truth: SceneTruth | None) -> None:
    for frame in frames:
        if frame.has_valid_pose and frame.label is not None:
            predicted = seg.render_labels(frame.intrinsics, view.pose(frame.pose), frame.depth)
            result.final += frame_confusion(frame, predicted)
    mp = seg.map_points()
    result.map_points = len(mp.xyz)
    if truth is not None:
        ids = np.arange(len(mp.xyz))  # map arrays are indexed by point id
        nyu40 = truth.nyu40(ids, view.canonical(mp.xyz))
        gt = nyu40_to_class(nyu40)
        result.points = confusion_matrix(gt, mp.labels)
        known, labelled = gt != IGNORE, mp.labels != IGNORE
        scored = known & labelled
        result.map_calibration = reliability(mp.confidence[scored],
                                             mp.labels[scored] == gt[scored])
        result.map_outside = ConfidenceHistogram.empty(OUTSIDE_NYU40_IDS).add(
            nyu40[labelled], mp.confidence[labelled])


def warm_up(frame: Frame, variants: Sequence[Variant], config: EvalConfig, models) -> None:
    """One throwaway step per variant, so compiled kernels and lazy initialisation do not
    land in the first measured variant's timings."""
    from fapc.pipeline import FrameError, OnlineSegmenter

    for variant in variants:
        seg = OnlineSegmenter(segmenter_config(variant, config), model=models[variant.name])
        try:
            seg.step(frame.with_pose((variant.world or WORLD_VIEWS["canonical"]).pose(
                frame.pose)))
        except FrameError:
            return


def variant_models(variants: Sequence[Variant], model,
                   ablation_models: Mapping[str, Any] | None = None,
                   baseline_model=None) -> dict[str, Any]:
    """The model each variant runs, by variant name (:func:`variant_model`, at its K)."""
    return {v.name: with_neighbours(variant_model(v, model, ablation_models, baseline_model),
                                    v.neighbours)
            for v in variants}


def score_scan(scan: Scan, variants: Sequence[Variant], config: EvalConfig,
               models: Mapping[str, Any], warm: bool = False) -> dict[str, ScanResult]:
    """Every variant on one scan, by variant name; ``warm``: first a throwaway step per
    variant (:func:`warm_up`), for the first scan a process scores."""
    truth = None if scan.scene is None else SceneTruth(scan.scene)
    if warm and scan.frames:
        warm_up(scan.frames[0], variants, config, models)
    out = {}
    for variant in variants:
        t0 = time.perf_counter()
        out[variant.name] = res = evaluate_scan(scan.name, scan.frames, variant, config,
                                                models[variant.name], truth, scan.world_up)
        log.info("%s / %s: %d frames in %.1f s", scan.name, variant.name, res.frames,
                 time.perf_counter() - t0)
    return out


def evaluate(
    scans: Iterable[Scan], variants: Sequence[Variant], config: EvalConfig, model,
    ablation_models: Mapping[str, Any] | None = None, baseline_model=None,
) -> dict[str, list[ScanResult]]:
    """Every variant on every scan; scans are decoded once and shared by the variants.

    ``ablation_models``: separately trained weights by :data:`TRAINED_ABLATIONS` key (e.g.
    ``{"euclidean": ...}`` runs every Euclidean row on weights trained with Euclidean kNN,
    as the paper trains each variant); a row without an entry runs ``model``.
    ``baseline_model``: the weights of the :data:`BASELINE` row, if it is one.
    """
    models = variant_models(variants, model, ablation_models, baseline_model)
    return evaluate_models(scans, variants, config, models)


def evaluate_models(scans: Iterable[Scan], variants: Sequence[Variant], config: EvalConfig,
                    models: Mapping[str, Any]) -> dict[str, list[ScanResult]]:
    """:func:`evaluate` with each variant's model given, by variant name."""
    results: dict[str, list[ScanResult]] = {v.name: [] for v in variants}
    for i, scan in enumerate(scans):
        for name, res in score_scan(scan, variants, config, models, warm=i == 0).items():
            results[name].append(res)
    return results


@dataclass(frozen=True)
class WeightFiles:
    """Every weights file an evaluation runs and where: enough for a worker process to
    load the same models (``weights`` None: the shipped weights)."""

    weights: Path | None = None
    ablations: Mapping[str, Path] = field(default_factory=dict)  # TRAINED_ABLATIONS keys
    baseline: Path | None = None
    device: str = "auto"
    threads: int = 0  # torch CPU threads; 0: torch's default

    def models(self, variants: Sequence[Variant]) -> dict[str, Any]:
        """The model each variant runs, by variant name, loaded from the files."""
        model = load_model(self.weights, self.device, self.threads)
        ablation = {key: load_model(path, self.device, self.threads)
                    for key, path in self.ablations.items()}
        baseline = None
        if self.baseline is not None:
            baseline = load_model(self.baseline, self.device, self.threads)
        return variant_models(variants, model, ablation, baseline)


def load_model(weights: Path | None, device: str, threads: int):
    import torch

    from fapc.model import load_default_model, load_weights

    if threads > 0:
        torch.set_num_threads(threads)

    dev = None if device == "auto" else device
    return load_default_model(device=dev) if weights is None else load_weights(weights, dev)
