"""Typed configuration of the networks: the paper's sizes and a light CPU variant.

``ModelConfig.paper()`` follows the paper and its supplement (FuseNet with two VGG16
encoders, 128-d per-pixel features, weight net 3->8->16->16->32, FC 1024->256->128).
``ModelConfig.light()`` keeps the same structure with smaller sizes so one frame runs
in a few milliseconds on a 2-core CPU.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Annotated, Any, Literal

from fapc.config import Between, Count, Positive, PositiveInt, check, choices, load, sized
from fapc.data.labels import NUM_CLASSES

EncoderKind = Literal["fusenet", "light"]
DepthInput = Literal["depth", "hha"]
Uncertainty = Literal["entropy", "top2_ratio"]
F2fUncertainty = Literal["conv", "fused"]
ENCODER_KINDS, DEPTH_INPUTS = choices(EncoderKind), choices(DepthInput)
UNCERTAINTIES, F2F_UNCERTAINTIES = choices(Uncertainty), choices(F2fUncertainty)
Sizes = tuple[PositiveInt, ...]  # layer widths


@dataclass(frozen=True)
class EncoderConfig:
    """The 2D RGB-D encoder producing per-pixel features."""

    kind: EncoderKind = "light"  # "fusenet" (paper: two VGG16 encoders, decoder) or "light"
    out_channels: PositiveInt = 32  # per-pixel feature size C2d (paper: 128)
    input_width: Count = 160  # frames are resized to this before encoding (paper: native)
    input_height: Count = 120  # 0 for input_width/input_height = keep the frame's size
    width_mult: Positive = 1.0  # fusenet only: scales every VGG channel count (1.0 = paper)
    # light only: channels of the 4 stages
    widths: tuple[PositiveInt, PositiveInt, PositiveInt, PositiveInt] = (24, 48, 96, 128)
    depth_scale_m: Positive = 4.0  # depth is divided by this before entering the network
    # depth branch input: "depth" (FuseNet's, metres / depth_scale_m) or "hha" (disparity,
    # world height, normal-up cosine: needs the pose; world +z must be up)
    depth_input: DepthInput = "hha"

    def __post_init__(self) -> None:
        check(self, "encoder.")
        sized(self, "encoder.", "input_width", "input_height")


@dataclass(frozen=True)
class PointConvConfig:
    """The fusion-aware point convolution and the per-point head."""

    neighbours: PositiveInt = 8  # K neighbours per point (the point itself is a K+1-th)
    weight_hidden: Sizes = (8, 16, 16)  # weight-net MLP on relative xyz (paper)
    weight_out: PositiveInt = 8  # Cmid: weight-net output per neighbour (paper: 32)
    fc: Sizes = (128, 64)  # FC after (C x K)(K x Cmid); last = point feature D
    coord_scale_m: Positive = 0.1  # relative coordinates are divided by this
    # add a linear map of the point's own fused 2D feature to the conv output (not in the
    # paper: the point head lagged the 2D head by 0.06 mIoU after 200 CPU updates)
    center_skip: bool = False

    def __post_init__(self) -> None:
        check(self, "pointconv.")
        if not self.fc:
            raise ValueError("pointconv.fc must hold at least one size, got ()")

    @property
    def feature_dim(self) -> int:
        return int(self.fc[-1])


@dataclass(frozen=True)
class ModelConfig:
    """Everything that fixes the network's parameters (saved with the weights)."""

    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    pointconv: PointConvConfig = field(default_factory=PointConvConfig)
    num_classes: Annotated[int, Between(2)] = NUM_CLASSES  # classifier outputs (20 ScanNet's)
    uncertainty: Uncertainty = "entropy"  # "entropy" (of the softmax) or "top2_ratio" (public)
    aux_head: bool = True  # per-pixel 2D classifier on the encoder (training loss only)
    # which prediction's uncertainty decides whether this frame's conv feature replaces
    # the stored best one (frame-to-frame fusion): "conv" = the classifier on the conv
    # feature alone, the paper's U(p, i) "given by the convoluted feature"; "fused" = the
    # frame's output after the max with the stored feature (the rule of every weights
    # file saved before this setting existed: see from_dict)
    f2f_uncertainty: F2fUncertainty = "conv"

    def __post_init__(self) -> None:
        check(self)

    @classmethod
    def light(cls) -> ModelConfig:
        """Real time on a 2-core CPU: small encoder at 160x120 with HHA depth input, 32-d
        pixels, 64-d points, centre skip."""
        return cls(pointconv=PointConvConfig(center_skip=True))

    @classmethod
    def paper(cls) -> ModelConfig:
        """The paper's sizes: FuseNet (VGG16 x2) at native resolution, 128-d, 3-8-16-16-32."""
        return cls(
            encoder=EncoderConfig(kind="fusenet", out_channels=128, input_width=0,
                                  input_height=0, depth_input="depth"),
            pointconv=PointConvConfig(weight_out=32, fc=(1024, 256, 128)),
        )

    @classmethod
    def preset(cls, name: str, overrides: dict[str, Any] | None = None) -> ModelConfig:
        """``"light"`` or ``"paper"``, with nested ``overrides`` (as in a YAML file) applied."""
        presets = {"light": cls.light, "paper": cls.paper}
        if name not in presets:
            raise ValueError(f"model preset must be one of {sorted(presets)}, got {name!r}")
        return load(presets[name](), overrides or {}, "model.")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise ``ValueError`` naming them.

        A saved config without ``f2f_uncertainty`` predates the setting: its weights
        were trained with the "fused" rule, so that is what it gets.
        """
        return load(cls, {"f2f_uncertainty": "fused", **data}, "model.")
