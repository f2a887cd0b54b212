"""Training data: scans, random consecutive-frame sequences, augmentation."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import NamedTuple

import numpy as np

from fapc.data.frame import Frame
from fapc.data.readers import open_source
from fapc.data.source import FrameSource, detect_format, labels_reason, scan_paths


class Augment(NamedTuple):
    """One sequence's photometric augmentation (the same on all its frames)."""

    gain: np.ndarray  # (3,) per-channel colour gain
    contrast: float
    seed: int  # noise of frame t is drawn from (seed, t)


class Sequence(NamedTuple):
    scan: int  # scan number in the bank
    indices: list[int]  # frame positions in the scan, consecutive up to a stride
    augment: Augment


class ScanBank:
    """The scans under a path, opened lazily; frames decoded on demand.

    Args:
        path: one scan or a folder of scans with label images (ScanNet exports; the
            other formats ``fapc.data.open_source`` reads have none and are refused).
        frame_step: keep every n-th frame.
        label_map: what ScanNet label images hold (``ScanNetReader``'s ``label_map``:
            ``scannetv2-labels.combined.tsv``, ``"nyu40"``, or None to find out per scan).
    Raises:
        ValueError: a scan without usable labels, naming it and saying why.
    """

    def __init__(self, path: str, frame_step: int = 1, label_map: str | None = None):
        self.paths = scan_paths(path)
        self.sources = [open_labelled(p, frame_step, label_map) for p in self.paths]

    def __len__(self) -> int:
        return len(self.sources)

    def length(self, scan: int) -> int:
        return len(self.sources[scan])

    def frame(self, scan: int, index: int) -> Frame:
        return self.sources[scan][index]

    def sample(self, rng: np.random.Generator, scenes: int, frames: int,
               max_stride: int) -> list[Sequence]:
        """``scenes`` sequences of ``frames`` frames with valid poses, distinct scans if
        there are enough."""
        picks = rng.choice(len(self), scenes, replace=scenes > len(self))
        out = []
        for scan in picks:
            n = self.length(int(scan))
            stride = int(rng.integers(1, max_stride + 1))
            stride = max(1, min(stride, (n - 1) // max(frames - 1, 1)))
            start = int(rng.integers(0, max(1, n - (frames - 1) * stride)))
            indices = [min(start + t * stride, n - 1) for t in range(frames)]
            out.append(Sequence(int(scan), indices, _draw_augment(rng)))
        return out


def open_labelled(path: Path, frame_step: int, label_map: str | None) -> FrameSource:
    """The scan at ``path`` to train on; ValueError naming it when it has no usable labels."""
    # only ScanNet's reader takes frame_step: .sens and TUM sources have no label images,
    # so they are refused below whatever their step
    options = {"frame_step": frame_step} if detect_format(path) == "scannet" else {}
    source = open_source(path, label_map=label_map, **options)
    if not source.has_labels:
        raise ValueError(f"training data {path}: no labels to train on: "
                         f"{labels_reason(source)}")
    return source


def _draw_augment(rng: np.random.Generator) -> Augment:
    u = rng.uniform(-1.0, 1.0, 4)
    return Augment(gain=u[:3], contrast=float(u[3]), seed=int(rng.integers(2**31)))


def augment(frame: Frame, aug: Augment, config) -> Frame:
    """Colour gain/brightness/contrast, colour noise and depth noise (AugmentConfig), after
    the harsh sensor's effects on a share of the sequences (:func:`harsh_frame`)."""
    if config.harsh_sensor > 0:
        frame = harsh_frame(frame, aug, config.harsh_sensor)
    rng = np.random.default_rng([aug.seed, frame.index])
    color = frame.color.astype(np.float32)
    gain = (1.0 + config.channel_gain * aug.gain) * (1.0 + config.brightness * aug.gain.mean())
    mean = color.mean()
    color = (color - mean) * (1.0 + config.contrast * aug.contrast) + mean
    color = color * gain + rng.normal(0.0, config.noise_std, color.shape)
    depth = frame.depth
    if config.depth_noise > 0:
        noise = rng.normal(1.0, config.depth_noise, depth.shape).astype(np.float32)
        depth = np.where(depth > 0, depth * noise, 0.0).astype(np.float32)
    return dataclasses.replace(frame, color=np.clip(color, 0, 255).astype(np.uint8), depth=depth)


def harsh_frame(frame: Frame, aug: Augment, share: float) -> Frame:
    """The frame as the harsh sensor (``SensorConfig.harsh()``) would have recorded it, on
    ``share`` of the sequences (drawn per sequence from its augmentation seed, so every
    frame of a sequence gets it or none does); other frames as they are.

    A recorded frame's depth stands for the truth: it gets the harsh sensor's extra axial
    noise and its grazing (normals from the depth), edge, speckle, range, dark and shiny
    dropouts, flying pixels and disparity quantisation; its colour the exposure, white
    balance, blur along a random image motion, shot noise, misregistration and JPEG.
    """
    from fapc.data.synthetic import camera
    from fapc.data.synthetic.sensor import SensorConfig, noisy_depth

    seq = np.random.default_rng([aug.seed, 7])
    if not seq.random() < share:
        return frame
    harsh, base = SensorConfig.harsh(), SensorConfig()
    draw = camera.draw_scan(harsh, seq)
    rng = np.random.default_rng([aug.seed, 8, frame.index])
    extra = dataclasses.replace(  # the noise the harsh sensor has beyond the recorded one's
        harsh, depth_noise_a=float(np.sqrt(max(harsh.depth_noise_a**2 - base.depth_noise_a**2, 0))),
        depth_noise_b=float(np.sqrt(max(harsh.depth_noise_b**2 - base.depth_noise_b**2, 0))))
    cos = camera.incidence_from_depth(frame.depth, frame.intrinsics)
    depth = noisy_depth(frame.depth, cos, extra, rng)
    depth = camera.depth_effects(depth, frame.depth, frame.color, frame.label, harsh, rng)
    angle, pixels = rng.uniform(0, 2 * np.pi), abs(rng.normal(0.0, 8.0)) * frame.width / 320
    motion = (pixels * np.cos(angle), pixels * np.sin(angle))
    color = camera.optics(frame.color, harsh, draw, frame.index / 30.0, motion)
    color = camera.sensor_color(color, harsh, draw, rng)
    return dataclasses.replace(frame, color=color, depth=depth)
