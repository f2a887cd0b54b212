"""FAPCNet: the 2D encoder, the fusion-aware point convolution and the classifier.

The network holds parameters only; the scan state (fused features, best features,
uncertainties) lives in :class:`fapc.pipeline.OnlineSegmenter`, which calls the pieces
in order: :meth:`FAPCNet.encode` per frame, :meth:`FAPCNet.point_features` on the
gathered neighbourhoods, max with the stored best feature (frame-to-frame fusion),
then :meth:`FAPCNet.classify` and :func:`uncertainty`.
"""

from __future__ import annotations

import hashlib
import logging
import math
from pathlib import Path

import numpy as np
import torch
from torch import nn

from fapc.data.frame import Intrinsics
from fapc.model.batching import EncoderBatcher
from fapc.model.config import ModelConfig
from fapc.model.encoder2d import build_encoder, prepare_inputs
from fapc.model.pointconv import FusionAwarePointConv
from fapc.model.runtime import EncoderRun, RuntimeUnavailable, build_encoder_run, runtime_order

log = logging.getLogger(__name__)


class FAPCNet(nn.Module):
    """The whole network of one configuration.

    Shapes:
        encode: rgb (B, 3, h, w), depth (B, 1, h, w) -> (B, C2d, h', w').
        aux_logits: (B, C2d, h', w') -> (B, classes, h', w').
        point_features: rel_xyz (N, K, 3), features (N, K, C2d), valid (N, K) -> (N, D).
        classify: (N, D) -> (N, classes) logits.
        confidence: (N, classes) logits -> (N,) float32 confidence, (N,) int64 label.

    ``temperature`` (a float, not a parameter: 1.0 unless the weights file records a
    fitted one, :mod:`fapc.eval.calibrate`) divides the logits for the reported confidence
    only; labels, uncertainty and so the frame-to-frame fusion never see it.
    """

    temperature: float = 1.0

    def __init__(self, config: ModelConfig | None = None) -> None:
        super().__init__()
        self.config = config or ModelConfig.light()
        enc, pc = self.config.encoder, self.config.pointconv
        self.encoder = build_encoder(enc)
        self.aux_head = nn.Conv2d(enc.out_channels, self.config.num_classes, 1) \
            if self.config.aux_head else None
        self.point_conv = FusionAwarePointConv(
            enc.out_channels, tuple(pc.weight_hidden), pc.weight_out, tuple(pc.fc),
            pc.coord_scale_m, pc.center_skip,
        )
        self.classifier = nn.Linear(pc.feature_dim, self.config.num_classes)
        self.runtime = "torch"  # where encode_frame runs the encoder: see use_runtime
        self._encoder_run: EncoderRun | None = None
        self.batcher: EncoderBatcher | None = None  # see use_batching

    @property
    def feature_2d_dim(self) -> int:
        return self.config.encoder.out_channels

    @property
    def feature_dim(self) -> int:
        return self.config.pointconv.feature_dim

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def encode(self, rgb: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        return self.encoder(rgb, depth)

    def encode_frame(
        self, color: np.ndarray, depth: np.ndarray, intrinsics: Intrinsics | None = None,
        pose: np.ndarray | None = None, floor: float = 0.0,
    ) -> torch.Tensor:
        """One frame -> (C2d, h', w') feature map on the model's device.

        Args:
            color: (H, W, 3) uint8 RGB; depth: (H, W) float32 metres.
            intrinsics, pose: the frame's camera and (4, 4) camera-to-world pose, world +z
                up (needed by the HHA depth input); floor: the floor's world z, metres.
        """
        rgb, d = prepare_inputs(color, depth, self.config.encoder, self.device, intrinsics,
                                pose, floor)
        if self.training or torch.is_grad_enabled():
            return self.encode(rgb, d)[0]
        return (self.batcher or self._infer)(rgb, d)[0]

    def _infer(self, rgb: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        """The encoder without gradients, on the runtime of :meth:`use_runtime`."""
        run = self._encoder_run if rgb.device.type == "cpu" else None
        return (run or self.encode)(rgb, depth)

    def use_batching(self, max_batch: int, wait_ms: float) -> None:
        """From now on, :meth:`encode_frame` calls made at once from several threads (the
        server's workers, one session each) run as one batch of up to ``max_batch``
        frames of the same size that waited at most ``wait_ms`` for each other
        (:mod:`fapc.model.batching`); ``max_batch`` 1 turns it off."""
        self.batcher = EncoderBatcher(self._infer, max_batch, wait_ms / 1000) \
            if max_batch > 1 else None

    def use_runtime(self, name: str = "auto", cache: Path | None = None) -> str:
        """Run :meth:`encode_frame`'s encoder on runtime ``name`` from now on ("auto",
        "torch", "onnxruntime", "openvino"; ``fapc.model.runtime``) and return the one in
        use: torch where the one asked for cannot run this encoder here (logged, with
        why). ``cache``: folder of the ONNX exports (default ``runtime.cache_dir()``).
        The runtime runs the weights of this call: call it again after changing them.
        Training and anything with gradients always run the torch module."""
        self._encoder_run, self.runtime = None, "torch"
        enc, why = self.config.encoder, []
        for chosen in runtime_order(name, enc.kind, self.device):
            try:
                if self.device.type != "cpu":
                    raise RuntimeUnavailable(f"the model is on {self.device}, {chosen} "
                                             "runs on the CPU")
                run = build_encoder_run(self.encoder, chosen, _probe(self.config),
                                        weights_digest(self.encoder), torch.get_num_threads(),
                                        cache)
            except RuntimeUnavailable as err:
                why.append(f"{chosen}: {err}")
                continue
            self._encoder_run, self.runtime = run, chosen
            return chosen
        if why:
            (log.info if name == "auto" else log.warning)(
                "model.runtime %s: the encoder runs on torch (%s)", name, "; ".join(why))
        return "torch"

    def aux_logits(self, features: torch.Tensor) -> torch.Tensor:
        if self.aux_head is None:
            raise ValueError("this model has no aux_head (config.aux_head is False)")
        return self.aux_head(features)

    def point_features(
        self, rel_xyz: torch.Tensor, features: torch.Tensor, valid: torch.Tensor
    ) -> torch.Tensor:
        return self.point_conv(rel_xyz, features, valid)

    def classify(self, features: torch.Tensor) -> torch.Tensor:
        return self.classifier(features)

    def confidence(self, logits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The label and its calibrated confidence: softmax(logits / temperature) at the
        argmax of the logits (the same argmax for any temperature).

        Args:
            logits: (N, classes).
        Returns:
            (N,) float32 confidence in [1 / classes, 1], (N,) int64 label.
        """
        labels = logits.argmax(dim=-1)
        probs = torch.softmax(logits.float() / float(self.temperature), dim=-1)
        return probs.gather(-1, labels.unsqueeze(-1)).squeeze(-1), labels


def _probe(config: ModelConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Random (1, 3, h, w) RGB and (1, D, h, w) depth of the encoder's input size, the
    input a runtime's features are checked on; RuntimeUnavailable when the size follows
    the frame (``input_width`` 0)."""
    enc = config.encoder
    if not enc.input_width:
        raise RuntimeUnavailable("the encoder's input size follows the frame's "
                                 "(encoder.input_width 0)")
    g = torch.Generator().manual_seed(0)
    size = (enc.input_height, enc.input_width)
    channels = 3 if enc.depth_input == "hha" else 1
    return torch.randn(1, 3, *size, generator=g), torch.randn(1, channels, *size, generator=g)


def uncertainty(logits: torch.Tensor, kind: str = "entropy") -> torch.Tensor:
    """Per-point segmentation uncertainty; lower = more certain.

    ``entropy``: softmax entropy divided by log(classes), in [0, 1].
    ``top2_ratio``: log p1 / log p2 of the two most likely classes (the public code's
    measure), in [0, 1]; 0 when p1 = 1, 1 when p1 = p2.

    Args:
        logits: (N, classes) float32.
    Returns:
        (N,) float32.
    """
    logp = torch.log_softmax(logits.float(), dim=-1)
    if kind == "entropy":
        ent = -(logp.exp() * logp).sum(dim=-1)
        return ent / math.log(logits.shape[-1])
    if kind == "top2_ratio":
        top = logp.topk(2, dim=-1).values  # (N, 2), top[:, 0] >= top[:, 1]
        return top[:, 0] / top[:, 1].clamp(max=-1e-12)
    raise ValueError(f"uncertainty kind must be 'entropy' or 'top2_ratio', got {kind!r}")


def weights_digest(model: torch.nn.Module) -> str:
    """SHA-256 (hex) of a model's parameters and buffers: names, dtypes, shapes and
    values, wherever they live. Equal digests compute the same network; the service
    records it in session snapshots, so a replica with other weights under the same name
    refuses to continue a map whose stored features came from this one. A temperature
    other than 1 (the map's stored confidences depend on it) is part of the digest; at 1
    the digest is what it was before temperatures existed."""
    digest = hashlib.sha256()
    for name, tensor in sorted(model.state_dict().items()):
        flat = tensor.detach().to("cpu").contiguous().reshape(-1)
        digest.update(f"{name}|{flat.dtype}|{tuple(tensor.shape)}|".encode())
        digest.update(flat.view(torch.uint8).numpy().tobytes())
    temperature = float(getattr(model, "temperature", 1.0))
    if temperature != 1.0:
        digest.update(f"temperature|{temperature!r}".encode())
    return digest.hexdigest()
