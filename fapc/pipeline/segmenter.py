"""OnlineSegmenter: one scan's map and feature memory, and its per-frame step."""

from __future__ import annotations

import time
from typing import NamedTuple

import numpy as np
import torch

from fapc.data.frame import Frame, Intrinsics
from fapc.geometry import PixelPoints, backproject, valid_pixels
from fapc.geometry.frames import WorldInfo, opencv_pose
from fapc.gltree import GLTree, GLTreeConfig, Neighbourhood
from fapc.model import (
    FAPCNet,
    load_default_model,
    resolve_device,
    sample_pixel_features,
    sample_pixel_features_by_depth,
)
from fapc.model.fapc_net import uncertainty
from fapc.pipeline import memory
from fapc.pipeline.checks import check_frame
from fapc.pipeline.fusion import f2f_fuse, fuse_2d3d, scatter_max
from fapc.pipeline.gather import RowScratch, gather_neighbourhood
from fapc.pipeline.render import render_labels
from fapc.pipeline.types import FrameError, FrameOutput, MapPoints, SegmenterConfig, empty_points
from fapc.pipeline.world import WorldFrame, WorldPlan, WorldSettings


class _Step(NamedTuple):
    """Internal result of the point stage for one frame."""

    ids: np.ndarray  # (U,) int64 unique touched ids, ascending
    inverse: np.ndarray  # (P',) int64 row in ids of each kept sampled pixel
    kept: np.ndarray  # (P',) int64 index into the sampled pixels (budget-refused dropped)
    logits: torch.Tensor  # (U, classes)
    labels: np.ndarray  # (U,) uint8 argmax class
    confidence: np.ndarray  # (U,) float32 softmax probability of the label
    uncertainty: np.ndarray  # (U,) float32


class TrainStep(NamedTuple):
    """What a training step needs from one frame."""

    logits: torch.Tensor  # (P', classes) per kept sampled pixel, differentiable
    rows: np.ndarray  # (P',) int64 pixel rows of those pixels
    cols: np.ndarray  # (P',) int64 pixel columns


class OnlineSegmenter:
    """Online semantic segmentation of one scan (paper section 3, Algorithm of Fig. 3).

    ``step(frame)`` fuses one RGB-D frame into the map: the pose brought to the scan's
    gravity-aligned internal frame (``world``), 2D encoder, sampling of valid depth pixels,
    GLTree update, 2D-3D fusion, n-ring neighbourhoods, fusion-aware point convolution,
    frame-to-frame fusion, classification and memory update. Poses in and coordinates out
    are in the client's world frame and camera axes (``SegmenterConfig.camera_axes``,
    ``world_up``, ``floor_height``). The model may be shared between segmenters (it holds
    no per-scan state).
    """

    def __init__(self, config: SegmenterConfig | None = None, model: FAPCNet | None = None):
        self.config = config if config is not None else SegmenterConfig()
        self.device = resolve_device(self.config.device)
        self.model = model if model is not None else load_default_model(self.device)
        if model is not None and self.config.device == "auto":
            self.device = self.model.device
        if self.model.device != self.device:
            raise ValueError(f"device is {self.device} but the model is on {self.model.device}")
        self.tree = GLTree(self._tree_config())
        memory.add_slots(self.tree, self.model.feature_2d_dim, self.model.feature_dim,
                         self.config.feature_dtype)
        self.intrinsics: Intrinsics | None = self.config.intrinsics
        self.frames_seen = 0
        self._rows = RowScratch()  # the neighbour gather's id -> row table, kept between frames
        c = self.config
        self.world = WorldFrame(WorldSettings(c.camera_axes, c.world_up, c.floor_height,
                                              c.camera_height_prior))

    def _tree_config(self) -> GLTreeConfig:
        c = self.config
        return GLTreeConfig(
            interval_half_size=c.interval_half_size, fuse_threshold=c.fuse_threshold,
            octant_threshold=c.octant_threshold, max_points=c.max_points,
            initial_capacity=max(4 * c.points_per_frame, 1024),
        )

    @property
    def num_points(self) -> int:
        return self.tree.num_points

    # ---- the step ----------------------------------------------------------------------
    def step(self, frame: Frame, label_image: bool = False,
             logits: bool = False) -> FrameOutput:
        """Fuse one frame; raise :class:`FrameError` (map unchanged) for a bad frame.
        ``logits``: also return the touched points' logits (``FrameOutput.logits``)."""
        timings: dict[str, float] = {}
        t0 = time.perf_counter()
        check_frame(frame, self.intrinsics, self.config)
        timings["decode"] = _ms(t0)
        t = time.perf_counter()
        plan = self.world.plan(frame, self.config.min_depth, self.config.max_depth)
        timings["world"] = _ms(t)
        t = time.perf_counter()
        inner, pix = self._sample(frame, plan)
        timings["sampling"] = _ms(t)
        with torch.inference_mode():
            t = time.perf_counter()
            fmap = self.model.encode_frame(inner.color, inner.depth, inner.intrinsics,
                                           inner.pose, plan.floor)
            timings["encoder2d"] = _ms(t, fmap.device)
            out = self._point_stage(inner, pix, fmap, timings)
        self._finish(frame, plan)
        image = None
        if label_image:
            t = time.perf_counter()
            image = self.render_labels(frame.intrinsics, frame.pose, frame.depth)
            timings["label_image"] = _ms(t)
        timings["total"] = _ms(t0)
        return FrameOutput(
            frame_index=int(frame.index), point_ids=out.ids,
            xyz=self.world.alignment.to_client(self.tree.xyz[out.ids]),
            labels=out.labels, confidence=out.confidence, uncertainty=out.uncertainty,
            timings_ms=timings,
            map_points=self.num_points, label_image=image,
            logits=out.logits.float().cpu().numpy() if logits else None,
        )

    def encoder_view(self, frame: Frame) -> tuple[np.ndarray, float]:
        """What the 2D encoder takes of ``frame`` besides its images: its (4, 4)
        camera-to-internal pose and the floor's internal z (for training, which encodes a
        batch of frames before stepping them). Changes nothing."""
        check_frame(frame, self.intrinsics, self.config)
        plan = self.world.plan(frame, self.config.min_depth, self.config.max_depth)
        return plan.pose, plan.floor

    def train_step(self, frame: Frame, features: torch.Tensor) -> TrainStep:
        """The step with gradients, for training: ``features`` (C2d, h, w) from the encoder.

        The map memory is updated with detached values, as in :meth:`step`.
        """
        check_frame(frame, self.intrinsics, self.config)
        plan = self.world.plan(frame, self.config.min_depth, self.config.max_depth)
        inner, pix = self._sample(frame, plan)
        out = self._point_stage(inner, pix, features, None)
        self._finish(frame, plan)
        inv = torch.from_numpy(out.inverse).to(out.logits.device)
        return TrainStep(out.logits[inv], pix.rows[out.kept], pix.cols[out.kept])

    def _sample(self, frame: Frame, plan: WorldPlan) -> tuple[Frame, PixelPoints]:
        """The frame with its internal pose, and up to ``points_per_frame`` of its
        valid-depth pixels lifted to the internal frame, a function of (seed, frames seen);
        :class:`FrameError` when the map could not take their points. When the plan moves
        the map to a new internal frame, ``self.tree`` is the moved map afterwards."""
        c = self.config
        inner = frame.with_pose(plan.pose)
        flat = valid_pixels(frame.depth, c.min_depth, c.max_depth)
        if flat.size > c.points_per_frame:
            rng = np.random.default_rng([c.seed, self.frames_seen])
            flat = flat[np.sort(rng.choice(flat.size, c.points_per_frame, replace=False))]
        pix = backproject(frame.depth, frame.intrinsics, plan.pose, flat)
        try:
            tree = self.tree if plan.move is None else self.tree.transformed(*plan.move)
            tree.check_points(pix.points)
        except ValueError as e:  # a finite, rigid pose can still be absurdly far
            raise FrameError(f"frame {frame.index}: the pose puts the frame's points out of "
                             f"the map's reach: {e}") from None
        self.tree = tree
        return inner, pix

    def _point_stage(
        self, frame: Frame, pix: PixelPoints, fmap: torch.Tensor,
        timings: dict[str, float] | None,
    ) -> _Step:
        c, tree, device = self.config, self.tree, fmap.device
        # training (timings None) skips the CUDA synchronisations that time each stage
        sync = device if timings is not None else None
        timings = {} if timings is None else timings
        t = time.perf_counter()
        res = tree.update(pix.points, int(frame.index))
        kept = np.flatnonzero(res.ids >= 0)
        ids, inverse = np.unique(res.ids[kept], return_inverse=True)
        tree.slot(memory.COLOR)[res.ids[kept]] = frame.color[pix.rows[kept], pix.cols[kept]]
        timings["tree_update"] = _ms(t)
        t = time.perf_counter()
        fused2d = self._fuse_2d3d(frame, pix.rows[kept], pix.cols[kept], fmap, ids, inverse)
        nb = self.neighbourhood(ids)
        gathered = gather_neighbourhood(ids, fused2d, nb.index, nb.valid, tree.xyz,
                                        tree.slot(memory.F2D), self._rows)
        timings["neighbours"] = _ms(t, sync)
        t = time.perf_counter()
        conv = self.model.point_features(*gathered)  # (U, D)
        has_best = torch.from_numpy(np.isfinite(tree.slot(memory.BEST_UNC)[ids])).to(device)
        best = memory.read_features(tree, memory.BEST, ids, device)
        logits = self.model.classify(f2f_fuse(conv, best, has_best, c.fusion_f2f))
        timings["point_conv"] = _ms(t, sync)
        t = time.perf_counter()
        labels, confidence, unc = self._record(ids, conv, logits)
        timings["memory_update"] = _ms(t)
        return _Step(ids, inverse.astype(np.int64), kept, logits, labels, confidence, unc)

    def _fuse_2d3d(
        self, frame: Frame, rows: np.ndarray, cols: np.ndarray, fmap: torch.Tensor,
        ids: np.ndarray, inverse: np.ndarray,
    ) -> torch.Tensor:
        """2D-3D fusion of the U points ``ids`` that the frame's kept pixels (``rows``,
        ``cols``: (P',) int64; ``inverse`` (P',) their row in ``ids``) observed: the max of
        the pixels' features per point and of the stored max, written back to the map.
        Returns (U, C2d) float32 on the device of ``fmap`` (with its gradients)."""
        c, tree = self.config, self.tree
        if c.pixel_sampling == "depth":
            pixel_feats = sample_pixel_features_by_depth(fmap, rows, cols, frame.depth)
        else:
            pixel_feats = sample_pixel_features(fmap, rows, cols, frame.height, frame.width)
        current = scatter_max(pixel_feats, inverse, ids.size)  # (U, C2d)
        fused2d = fuse_2d3d(current, memory.read_features(tree, memory.F2D, ids, fmap.device),
                            c.fusion_2d3d)
        memory.write_features(tree, memory.F2D, ids, fused2d)
        return fused2d

    def _record(
        self, ids: np.ndarray, conv: torch.Tensor, logits: torch.Tensor,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Memory update of the U points ``ids`` from their (U, D) conv features and
        (U, classes) output logits. Returns labels (U,) uint8, confidence (U,) float32 and
        the output's uncertainty (U,) float32."""
        c, mc = self.config, self.model.config
        with torch.no_grad():
            unc = uncertainty(logits, mc.uncertainty).cpu().numpy()
            # the reported confidence is calibrated (model.temperature); labels and the
            # uncertainties that steer the fusion come from the logits as they are
            confidence, labels = self.model.confidence(logits)
            # the uncertainty that decides whether conv replaces the stored best feature
            own = unc if mc.f2f_uncertainty == "fused" or not c.fusion_f2f else \
                uncertainty(self.model.classify(conv), mc.uncertainty).cpu().numpy()
        labels = labels.cpu().numpy().astype(np.uint8)
        confidence = memory.stored_confidence(self.tree, confidence.cpu().numpy())  # as stored
        memory.record_predictions(self.tree, ids, conv, own, labels, confidence, c.fusion_f2f)
        return labels, confidence, unc.astype(np.float32)

    def neighbourhood(self, ids: np.ndarray) -> Neighbourhood:
        """The point convolution's neighbourhoods of map points ``ids`` (U,): column 0 the
        point itself, then the model's K neighbours by ``config.neighbourhood``;
        ``index`` (U, K + 1) int64, ``valid`` (U, K + 1) bool."""
        k = self.model.config.pointconv.neighbours + 1
        if self.config.neighbourhood == "octree":
            return self.tree.ring_neighbours(ids, k)
        return self.tree.knn(ids, k)

    def _finish(self, frame: Frame, plan: WorldPlan) -> None:
        if self.intrinsics is None:
            self.intrinsics = frame.intrinsics
        self.world.commit(plan)
        self.frames_seen += 1

    @property
    def world_info(self) -> WorldInfo:
        """The scan's world up and floor in the client's world frame, given or estimated."""
        return self.world.info()

    # ---- the map -----------------------------------------------------------------------
    def map_points(self) -> MapPoints:
        """Copies of every map point's position, colour, label, confidence, observation and
        frame counts."""
        if self.num_points == 0:
            return empty_points()
        t = self.tree
        return MapPoints(
            self.world.alignment.to_client(t.xyz), t.slot(memory.COLOR).copy(),
            t.slot(memory.LABEL).copy(), t.slot(memory.CONF).astype(np.float32),
            t.observations.astype(np.int32), t.slot(memory.FRAMES).copy(),
        )

    def render_labels(
        self, intrinsics: Intrinsics, pose: np.ndarray, depth: np.ndarray | None = None,
        method: str | None = None,
    ) -> np.ndarray:
        """(H, W) uint8 projection of the map's labels (255 = none).

        Args:
            pose: (4, 4) camera-to-world, the client's world frame and camera axes (as
                the frames'). depth: optional (H, W) float32 metres of the frame, to drop
                occluded points and label only pixels with a reading; without it the
                render is always "splat".
            method: "surface" or "splat"; None = ``config.render``.
        """
        c = self.config
        pose = opencv_pose(pose, c.camera_axes)
        if self.world.alignment is not None:
            pose = self.world.alignment.pose(pose)
        return render_labels(self.tree.xyz, self.tree.slot(memory.LABEL), intrinsics, pose,
                             depth, c.splat_size_m, c.occlusion_tolerance_m,
                             method=method or c.render, neighbours=c.render_neighbours,
                             radius_m=c.render_radius_m, tree=self.tree)

    def bytes_per_point(self) -> float:
        """Allocated map bytes per point (tree, reserve and feature memory included)."""
        return float(self.tree.nbytes_per_point(include_slots=True))

    # ---- snapshots ---------------------------------------------------------------------
    def state_bytes(self) -> bytes:
        """Exact snapshot of the scan state (not the model): see :mod:`.serialise`."""
        from fapc.pipeline.serialise import dump_state

        return dump_state(self)

    @classmethod
    def from_state_bytes(cls, data: bytes, model: FAPCNet | None = None) -> OnlineSegmenter:
        """A segmenter continuing exactly where the snapshotted one stopped."""
        from fapc.pipeline.serialise import load_state

        return load_state(cls, data, model)


def _ms(t0: float, device: torch.device | None = None) -> float:
    """Milliseconds since ``t0``; on CUDA after the stage's queued kernels have finished,
    so each stage is charged its own GPU time rather than the next one that waits."""
    if device is not None and device.type == "cuda":
        torch.cuda.synchronize(device)
    return (time.perf_counter() - t0) * 1000.0
