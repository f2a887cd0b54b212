"""The training loop behind ``fapc train`` (settings: :mod:`fapc.train.config`)."""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np
import torch
import torch.nn.functional as F
import yaml

from fapc.config import to_dict
from fapc.data.frame import resize_frame
from fapc.data.labels import IGNORE, NUM_CLASSES, is_outside, nyu40_to_class
from fapc.data.source import pose_conventions
from fapc.metrics import Confusion, confusion_matrix, scores
from fapc.model import FAPCNet, ModelConfig, prepare_inputs, resolve_device, save_weights
from fapc.model.widen import widen_state, widens
from fapc.pipeline import FrameError, OnlineSegmenter, SegmenterConfig
from fapc.train.config import TrainConfig, absolute_paths
from fapc.train.data import ScanBank, Sequence, augment
from fapc.train.run_folder import (
    first_line,
    previous_run,
    read_blob,
    resume_history,
    truncate_log,
)

log = logging.getLogger(__name__)


class FitResult(NamedTuple):
    steps: int
    seconds: float
    final_loss: float
    best_miou: float
    best_path: Path
    final_path: Path


class StepLoss(NamedTuple):
    loss: float  # total loss of the update
    point: float  # cross-entropy of the point labels (+ outlier_weight x outlier, when on)
    aux: float  # cross-entropy of the per-pixel 2D head
    point_acc: float  # accuracy of the point labels
    outlier: float = 0.0  # outlier exposure: CE to uniform of the points outside the classes


class Validation(NamedTuple):
    miou: float  # 2D mIoU of projected map labels vs ground truth (20 classes)
    accuracy: float
    coverage: float  # labelled pixels that received a prediction
    frames: int


class Trainer:
    """One training run in ``config.out``."""

    def __init__(self, config: TrainConfig, resume: bool = False, progress: bool = True,
                 force: bool = False):
        """``resume``: continue the run in ``config.out`` from its checkpoint; otherwise a
        folder that holds a run is refused (ValueError), unless ``force``: then that run's
        files are deleted once the new run's settings, data and init_from have loaded."""
        # recorded absolute in config.yaml, so the run reads the same files from anywhere
        config = absolute_paths(config)
        self.config, self.progress = config, progress
        self.out = Path(config.out)
        previous = [] if resume else previous_run(self.out, force)
        self.out.mkdir(parents=True, exist_ok=True)
        if config.threads > 0:
            torch.set_num_threads(config.threads)
        self.device = resolve_device(config.device)
        torch.manual_seed(config.seed)
        self.model_config = ModelConfig.preset(config.preset, config.model)
        self.model = FAPCNet(self.model_config).to(self.device)
        if config.schedule.freeze_encoder:
            frozen = [self.model.encoder, self.model.aux_head]
            for p in (p for m in frozen if m is not None for p in m.parameters()):
                p.requires_grad_(False)
        self.optimizer = torch.optim.AdamW(
            [p for p in self.model.parameters() if p.requires_grad], lr=config.schedule.lr,
            weight_decay=config.schedule.weight_decay)
        d = config.data
        self.train_bank = ScanBank(d.train, d.frame_step, d.label_map)
        self.val_bank = ScanBank(d.val, config.val.frame_step, d.label_map) if d.val else None
        self.class_weights = self._class_weights()
        self.step, self.best_miou, self.last_loss = 0, float("nan"), float("nan")
        if resume:
            self._load_checkpoint()
            if config.schedule.steps < self.step:
                raise ValueError(f"--steps {config.schedule.steps}: the checkpoint in "
                                 f"{self.out} is at update {self.step} already")
            truncate_log(self.out / "log.jsonl", self.step)
            # recorded in config.yaml: which schedule each update was trained under
            self.config = config = dataclasses.replace(config, resumed=resume_history(
                self.out, self.step, config.schedule.steps, config.resumed))
            self._log({"resumed_at": self.step, "steps": config.schedule.steps})
        else:
            if config.init_from:
                self._init_from(config.init_from)
            for path in previous:  # --force: nothing of the old run survives into the new
                path.unlink(missing_ok=True)
            (self.out / "log.jsonl").write_text("")
        # the settings in force (a resume may have changed schedule.steps)
        (self.out / "config.yaml").write_text(yaml.safe_dump(to_dict(config), sort_keys=False))

    def _class_weights(self) -> torch.Tensor | None:
        """(classes,) float32 loss weights from the label frequencies of sampled frames."""
        s = self.config.schedule
        if s.class_balance <= 0:
            return None
        rng = np.random.default_rng([self.config.seed, 2**31 - 1])
        counts = np.zeros(NUM_CLASSES, np.int64)
        for _ in range(s.label_sample):
            scan = int(rng.integers(len(self.train_bank)))
            frame = self.train_bank.frame(scan, int(rng.integers(self.train_bank.length(scan))))
            if frame.label is not None:
                counts += np.bincount(nyu40_to_class(frame.label).reshape(-1),
                                      minlength=256)[:NUM_CLASSES]
        present = counts > 0
        weights = np.ones(NUM_CLASSES)
        if present.any():
            freq = counts[present] / counts.sum()
            weights[present] = np.clip((freq / np.median(freq)) ** -s.class_balance, 0.1, 10)
        log.info("class weights: %s", np.round(weights, 2).tolist())
        return torch.tensor(weights, dtype=torch.float32, device=self.device)

    # ---- schedule ----------------------------------------------------------------------
    def steps_at(self, step: int) -> int:
        """The schedule length in force when update ``step`` (0-based) was trained: before
        a resume that changed it (``config.resumed``), the length before it."""
        steps = self.config.schedule.steps
        for entry in reversed(self.config.resumed):
            if step < entry["at_step"]:
                steps = entry["from_steps"]
        return steps

    def lr_at(self, step: int) -> float:
        s = self.config.schedule
        if step < s.warmup_steps:
            return s.lr * (step + 1) / s.warmup_steps
        t = (step - s.warmup_steps) / max(1, self.steps_at(step) - s.warmup_steps)
        return s.lr * 0.5 * (1.0 + math.cos(math.pi * min(t, 1.0)))

    def _ends(self) -> set[int]:
        """Updates a schedule ended at: the run's, and each earlier one it reached before
        a resume extended it (validated and checkpointed there, as the run was)."""
        return {self.config.schedule.steps} | {
            e["from_steps"] for e in self.config.resumed if e["at_step"] >= e["from_steps"]}

    def fit(self, stop_after: int | None = None) -> FitResult:
        """Train to ``schedule.steps`` (or stop after ``stop_after`` updates of this call,
        as an interrupted run would, leaving its checkpoint)."""
        s, start, ends = self.config.schedule, time.perf_counter(), self._ends()
        bar = _progress(self.progress, s.steps, self.step)
        end = s.steps if stop_after is None else min(s.steps, self.step + stop_after)
        while self.step < end:
            loss = self.train_step(self.step)
            self.step += 1
            self.last_loss = loss.loss
            self._log({"step": self.step, "lr": self.lr_at(self.step - 1), **loss._asdict()})
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{loss.loss:.3f}", acc=f"{loss.point_acc:.2f}",
                                val=f"{self.best_miou:.3f}")
            if self.val_bank is not None and (self.step % self.config.val.every == 0
                                              or self.step in ends):
                self._validate_and_keep_best()
            if self.step % self.config.checkpoint_every == 0 or self.step in ends:
                self._save_checkpoint()
        if bar is not None:
            bar.close()
        final = self.out / "final.pt"
        save_weights(self.model, final, self._meta())
        best = self.out / "best.pt"
        if self.val_bank is None or not best.exists():
            # nothing to choose by: the best weights are the last (a resumed run's too)
            save_weights(self.model, best, self._meta())
        return FitResult(self.step, time.perf_counter() - start, self.last_loss,
                         self.best_miou, best, final)

    # ---- one update ----------------------------------------------------------------------
    def train_step(self, step: int) -> StepLoss:
        """Forward ``scenes_per_batch`` sequences frame by frame, then update the weights."""
        c, s = self.config, self.config.schedule
        rng = np.random.default_rng([c.seed, step])
        history = int(rng.integers(0, s.history_frames + 1)) if s.history_frames else 0
        sequences = self.train_bank.sample(rng, s.scenes_per_batch,
                                           history + s.frames_per_sequence, s.max_stride)
        for group in self.optimizer.param_groups:
            group["lr"] = self.lr_at(step)
        self.model.train()
        if s.freeze_encoder:  # BatchNorm statistics stay as initialised too
            self.model.encoder.eval()
        self.optimizer.zero_grad(set_to_none=True)
        # every other sequence leaves the world up to the estimator, so the model learns
        # with its small errors (and the map moves of an unfixed estimate) as well
        segs = [OnlineSegmenter(self._segmenter_config(
            s.points_per_frame, c.seed + step, self.train_bank.sources[seq.scan],
            estimate_up=b % 2 == 1), model=self.model) for b, seq in enumerate(sequences)]
        for t in range(history):
            self._fuse_history(segs, [self._frame(seq, t) for seq in sequences])
        totals = np.zeros(5)
        for t in range(history, history + s.frames_per_sequence):
            frames = [self._frame(seq, t) for seq in sequences]
            totals += self._frame_losses(segs, frames) / s.frames_per_sequence
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), s.grad_clip)
        self.optimizer.step()
        return StepLoss(*(float(v) for v in totals))

    def _frame(self, seq: Sequence, t: int):
        d = self.config.data
        frame = self.train_bank.frame(seq.scan, seq.indices[t])
        frame = resize_frame(frame, d.width, d.height) if d.width else frame
        return augment(frame, seq.augment, self.config.augment)

    def _encode(self, segs: list[OnlineSegmenter], frames: list) -> torch.Tensor:
        """(S, C, h, w) encoder features of one time step's frames, as one batch, each
        seen in its scan's internal frame as the segmenter will step it."""
        enc = self.model_config.encoder
        inputs = [prepare_inputs(f.color, f.depth, enc, self.device, f.intrinsics,
                                 *_encoder_view(seg, f))
                  for seg, f in zip(segs, frames, strict=True)]
        return self.model.encode(torch.cat([i[0] for i in inputs]),
                                 torch.cat([i[1] for i in inputs]))

    @torch.no_grad()
    def _fuse_history(self, segs: list[OnlineSegmenter], frames: list) -> None:
        """One time step of every sequence's history: fused into its map, no loss.

        The encoder runs in the mode the loss frames see (training mode), so the stored
        features come from the same network as theirs; the map holds detached values
        either way, so this is a loss frame without the loss.
        """
        fmap = self._encode(segs, frames)
        for b, (seg, frame) in enumerate(zip(segs, frames, strict=True)):
            try:
                seg.train_step(frame, fmap[b])
            except FrameError as exc:
                log.debug("skipping a history frame: %s", exc)

    def _frame_losses(self, segs: list[OnlineSegmenter], frames: list) -> np.ndarray:
        """Backward of one time step of every sequence; (loss, point, aux, acc) floats."""
        frozen = self.config.schedule.freeze_encoder
        with torch.set_grad_enabled(not frozen):
            fmap = self._encode(segs, frames)
        point_loss, aux_loss, outlier_loss, correct, counted = 0.0, 0.0, 0.0, 0, 0
        for b, (seg, frame) in enumerate(zip(segs, frames, strict=True)):
            if frame.label is None:
                raise ValueError(f"training frame {frame.index} has no label image")
            gt = torch.from_numpy(nyu40_to_class(frame.label).astype(np.int64)).to(self.device)
            outside = self._outside(frame)
            try:
                out = seg.train_step(frame, fmap[b])
            except FrameError as exc:  # e.g. a frame without a valid pose: skipped
                log.debug("skipping a training frame: %s", exc)
                continue
            rows, cols = torch.from_numpy(out.rows), torch.from_numpy(out.cols)
            target = gt[rows, cols]
            if outside is not None and outside[rows, cols].any():
                outlier_loss = outlier_loss + uniform_ce(out.logits[outside[rows, cols]])
            if (target != IGNORE).any():
                point_loss = point_loss + F.cross_entropy(
                    out.logits, target, weight=self.class_weights, ignore_index=IGNORE)
                keep = target != IGNORE
                correct += int((out.logits.argmax(-1)[keep] == target[keep]).sum())
                counted += int(keep.sum())
            if not frozen and self.config.schedule.aux_weight > 0 and (
                    (gt != IGNORE).any() or (outside is not None and outside.any())):
                aux = self.model.aux_logits(fmap[b: b + 1])
                aux = F.interpolate(aux, size=gt.shape, mode="bilinear", align_corners=False)
                if (gt != IGNORE).any():
                    aux_loss = aux_loss + F.cross_entropy(
                        aux, gt[None], weight=self.class_weights, ignore_index=IGNORE)
                if outside is not None and outside.any():
                    aux_loss = aux_loss + self.config.schedule.outlier_weight * uniform_ce(
                        aux[0].permute(1, 2, 0)[outside])
        n, s = len(frames), self.config.schedule
        if s.outlier_weight > 0:
            point_loss = point_loss + s.outlier_weight * outlier_loss
        loss = (point_loss + s.aux_weight * aux_loss) / n
        scale = 1.0 / s.frames_per_sequence
        if torch.is_tensor(loss):
            (loss * scale).backward()
        return np.array([_f(loss), _f(point_loss) / n, _f(aux_loss) / n,
                         correct / max(counted, 1), _f(outlier_loss) / n])

    def _outside(self, frame) -> torch.Tensor | None:
        """(H, W) bool: the frame's pixels whose NYU40 id lies outside the 20 classes, the
        targets of outlier exposure; None when it is off."""
        if self.config.schedule.outlier_weight <= 0:
            return None
        return torch.from_numpy(is_outside(frame.label)).to(self.device)

    # ---- validation ----------------------------------------------------------------------
    @torch.no_grad()
    def validate(self) -> Validation:
        """2D mIoU of the map's labels projected into held-out frames (as evaluation does)."""
        v = self.config.val
        self.model.eval()
        total, frames = Confusion.empty(NUM_CLASSES), 0
        for scan in range(min(v.max_scans, len(self.val_bank))):
            seg = OnlineSegmenter(self._segmenter_config(
                v.points_per_frame, self.config.seed, self.val_bank.sources[scan]),
                model=self.model)
            for i in range(min(v.max_frames, self.val_bank.length(scan))):
                frame = self.val_bank.frame(scan, i)
                if frame.pose is None or frame.label is None:
                    continue
                out = seg.step(frame, label_image=True)
                gt = nyu40_to_class(_label_at(frame))
                total = total + confusion_matrix(gt, out.label_image, NUM_CLASSES)
                frames += 1
        sc = scores(total)
        return Validation(float(sc.mean_iou), float(sc.accuracy), float(sc.coverage), frames)

    def _validate_and_keep_best(self) -> None:
        val = self.validate()
        self._log({"step": self.step, **{f"val_{k}": x for k, x in val._asdict().items()}})
        log.info("step %d: validation mIoU %.4f acc %.4f coverage %.3f", self.step, val.miou,
                 val.accuracy, val.coverage)
        if not val.miou <= self.best_miou:  # also when best is NaN
            self.best_miou = val.miou
            save_weights(self.model, self.out / "best.pt", self._meta(val_miou=val.miou))

    def _segmenter_config(self, points_per_frame: int, seed: int, source,
                          estimate_up: bool = False) -> SegmenterConfig:
        """The segmenter of training and validation, with the run's switches and the pose
        conventions ``source`` declares (its world up left to estimate if ``estimate_up``)."""
        c = self.config
        conventions = pose_conventions(source)
        if estimate_up:
            conventions.pop("world_up", None)
        return SegmenterConfig(points_per_frame=points_per_frame, seed=seed,
                               neighbourhood=c.neighbourhood, device="auto",
                               fusion_2d3d=c.fusion_2d3d, fusion_f2f=c.fusion_f2f,
                               pixel_sampling=c.pixel_sampling, **conventions)

    # ---- files -----------------------------------------------------------------------------
    def _meta(self, **extra) -> dict:
        """What a weights file records of its training besides the model config."""
        c = self.config
        return {"train_steps": self.step, "neighbourhood": c.neighbourhood,
                "fusion_2d3d": c.fusion_2d3d, "fusion_f2f": c.fusion_f2f,
                "pixel_sampling": c.pixel_sampling, **extra}

    def _log(self, record: dict) -> None:
        with (self.out / "log.jsonl").open("a") as f:
            f.write(json.dumps(record) + "\n")

    def _save_checkpoint(self) -> None:
        blob = {"step": self.step, "best_miou": self.best_miou,
                "model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(),
                "model_config": self.model_config.to_dict()}
        tmp = self.out / "checkpoint.pt.tmp"
        torch.save(blob, tmp)
        tmp.replace(self.out / "checkpoint.pt")

    def _init_from(self, path: str) -> None:
        blob = read_blob(Path(path), "init_from", self.device)
        state = blob.get("model", blob.get("state_dict"))
        if not isinstance(state, dict):
            raise ValueError(f"init_from {path}: neither a checkpoint nor a weights file")
        recorded = blob.get("model_config")
        try:
            trained = None if recorded is None else ModelConfig.from_dict(recorded)
        except (TypeError, ValueError) as err:
            raise ValueError(f"init_from {path}: its model config cannot be read: {err}") from None
        if trained is not None and widens(trained, self.model_config):
            state = widen_state(state, self.model.state_dict())
            log.info("%s: widening the encoder %s -> %s (function-preserving start)", path,
                     list(trained.encoder.widths), list(self.model_config.encoder.widths))
        skip = self.config.init_skip

        def skipped(name: str) -> bool:  # the module itself or anything inside it
            return any(name == m or name.startswith(m + ".") for m in skip)

        if skip and not any(skipped(k) for k in state):
            raise ValueError(f"{path}: init_skip {list(skip)} matches no parameter")
        state = {k: v for k, v in state.items() if not skipped(k)}
        try:
            missing, unexpected = self.model.load_state_dict(state, strict=False)
        except RuntimeError as err:  # shapes of another model
            raise ValueError(f"init_from {path}: its parameters do not fit this run's model "
                             f"({first_line(err)})") from None
        if unexpected:
            raise ValueError(f"{path}: parameters this model does not have: {unexpected}")
        log.info("initialised from %s; kept fresh: %s", path, missing)

    def _load_checkpoint(self) -> None:
        path = self.out / "checkpoint.pt"
        blob = read_blob(path, "--resume:", self.device)
        if not {"model", "optimizer", "step", "best_miou"} <= set(blob):
            raise ValueError(f"--resume: {path} is not a checkpoint of fapc train (it holds "
                             f"{sorted(map(str, blob))[:6]})")
        try:
            self.model.load_state_dict(blob["model"])
            self.optimizer.load_state_dict(blob["optimizer"])
            self.step, self.best_miou = int(blob["step"]), float(blob["best_miou"])
        except (RuntimeError, ValueError, TypeError, KeyError) as err:
            raise ValueError(f"--resume: {path} does not fit this run's model and settings "
                             f"({first_line(err)})") from None
        log.info("resumed %s at step %d", path, self.step)


def _encoder_view(seg: OnlineSegmenter, frame) -> tuple[np.ndarray | None, float]:
    """The frame's internal pose and floor (``OnlineSegmenter.encoder_view``); a frame the
    segmenter will refuse (skipped by the caller) is encoded as it is."""
    try:
        return seg.encoder_view(frame)
    except FrameError:
        return frame.pose, 0.0


def uniform_ce(logits: torch.Tensor) -> torch.Tensor:
    """Mean cross-entropy of softmax(logits) to the uniform distribution (outlier exposure,
    Hendrycks et al. 2019): logsumexp(z) - mean(z), minimal (log C) when all are equal.

    Args:
        logits: (N, classes), N >= 1.
    Returns:
        () scalar.
    """
    return (torch.logsumexp(logits, dim=-1) - logits.mean(dim=-1)).mean()


def _label_at(frame) -> np.ndarray:
    """The frame's label image at the frame's resolution (ScanNet's may be larger)."""
    if frame.label.shape == frame.depth.shape:
        return frame.label
    return cv2.resize(frame.label, (frame.width, frame.height), interpolation=cv2.INTER_NEAREST)


def _progress(enabled: bool, total: int, initial: int):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc="train", unit="upd", dynamic_ncols=True)


__all__ = ["FitResult", "StepLoss", "Trainer", "Validation"]


def _f(value) -> float:
    return float(value.detach()) if torch.is_tensor(value) else float(value)
