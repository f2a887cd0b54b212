"""Typed configuration of the networks: the paper's sizes and a light CPU variant.

``ModelConfig.paper()`` follows the paper and its supplement (FuseNet with two VGG16
encoders, 128-d per-pixel features, weight net 3->8->16->16->32, FC 1024->256->128).
``ModelConfig.light()`` keeps the same structure with smaller sizes so one frame runs
in a few milliseconds on a 2-core CPU.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, is_dataclass
from typing import Any

from fapc.data.labels import NUM_CLASSES

ENCODER_KINDS = ("fusenet", "light")
DEPTH_INPUTS = ("depth", "hha")
UNCERTAINTIES = ("entropy", "top2_ratio")
F2F_UNCERTAINTIES = ("conv", "fused")


@dataclass(frozen=True)
class EncoderConfig:
    """The 2D RGB-D encoder producing per-pixel features."""

    kind: str = "light"  # "fusenet" (paper: two VGG16 encoders, decoder) or "light"
    out_channels: int = 32  # per-pixel feature size C2d (paper: 128)
    input_width: int = 160  # frames are resized to this before encoding (paper: native)
    input_height: int = 120  # 0 for input_width/input_height = keep the frame's size
    width_mult: float = 1.0  # fusenet only: scales every VGG channel count (1.0 = paper)
    widths: tuple[int, ...] = (24, 48, 96, 128)  # light only: channels of the 4 stages
    depth_scale_m: float = 4.0  # depth is divided by this before entering the network
    # depth branch input: "depth" (FuseNet's, metres / depth_scale_m) or "hha" (disparity,
    # world height, normal-up cosine: needs the pose; world +z must be up)
    depth_input: str = "hha"

    def validate(self) -> None:
        if self.kind not in ENCODER_KINDS:
            raise ValueError(f"encoder.kind must be one of {ENCODER_KINDS}, got {self.kind!r}")
        if self.out_channels <= 0:
            raise ValueError(f"encoder.out_channels must be > 0, got {self.out_channels}")
        if self.input_width < 0 or self.input_height < 0:
            raise ValueError("encoder.input_width/input_height must be >= 0")
        if (self.input_width == 0) != (self.input_height == 0):
            raise ValueError("encoder.input_width and input_height must both be 0 or both > 0")
        if self.width_mult <= 0:
            raise ValueError(f"encoder.width_mult must be > 0, got {self.width_mult}")
        if self.depth_input not in DEPTH_INPUTS:
            raise ValueError(f"encoder.depth_input must be one of {DEPTH_INPUTS}, "
                             f"got {self.depth_input!r}")
        if len(self.widths) != 4 or min(self.widths) <= 0:
            raise ValueError(f"encoder.widths must be 4 positive ints, got {self.widths}")


@dataclass(frozen=True)
class PointConvConfig:
    """The fusion-aware point convolution and the per-point head."""

    neighbours: int = 8  # K neighbours per point (the point itself is added as a K+1-th)
    weight_hidden: tuple[int, ...] = (8, 16, 16)  # weight-net MLP on relative xyz (paper)
    weight_out: int = 8  # Cmid: weight-net output per neighbour (paper: 32)
    fc: tuple[int, ...] = (128, 64)  # FC after (C x K)(K x Cmid); last = point feature D
    coord_scale_m: float = 0.1  # relative coordinates are divided by this
    # add a linear map of the point's own fused 2D feature to the conv output (not in the
    # paper: the point head lagged the 2D head by 0.06 mIoU after 200 CPU updates)
    center_skip: bool = False

    def validate(self) -> None:
        if self.neighbours <= 0:
            raise ValueError(f"pointconv.neighbours must be > 0, got {self.neighbours}")
        if self.weight_out <= 0 or any(h <= 0 for h in self.weight_hidden):
            raise ValueError("pointconv.weight_hidden/weight_out must be positive")
        if not self.fc or any(d <= 0 for d in self.fc):
            raise ValueError(f"pointconv.fc must be non-empty positive sizes, got {self.fc}")
        if self.coord_scale_m <= 0:
            raise ValueError(f"pointconv.coord_scale_m must be > 0, got {self.coord_scale_m}")

    @property
    def feature_dim(self) -> int:
        return int(self.fc[-1])


@dataclass(frozen=True)
class ModelConfig:
    """Everything that fixes the network's parameters (saved with the weights)."""

    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    pointconv: PointConvConfig = field(default_factory=PointConvConfig)
    num_classes: int = NUM_CLASSES  # classifier outputs (20 ScanNet benchmark classes)
    uncertainty: str = "entropy"  # "entropy" (of the softmax) or "top2_ratio" (public code)
    aux_head: bool = True  # per-pixel 2D classifier on the encoder (training loss only)
    # which prediction's uncertainty decides whether this frame's conv feature replaces
    # the stored best one (frame-to-frame fusion): "conv" = the classifier on the conv
    # feature alone, the paper's U(p, i) "given by the convoluted feature"; "fused" = the
    # frame's output after the max with the stored feature (the rule of every weights
    # file saved before this setting existed: see from_dict)
    f2f_uncertainty: str = "conv"

    def __post_init__(self) -> None:
        self.encoder.validate()
        self.pointconv.validate()
        if self.num_classes < 2:
            raise ValueError(f"num_classes must be >= 2, got {self.num_classes}")
        if self.uncertainty not in UNCERTAINTIES:
            raise ValueError(
                f"uncertainty must be one of {UNCERTAINTIES}, got {self.uncertainty!r}"
            )
        if self.f2f_uncertainty not in F2F_UNCERTAINTIES:
            raise ValueError(f"f2f_uncertainty must be one of {F2F_UNCERTAINTIES}, "
                             f"got {self.f2f_uncertainty!r}")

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
        merged = _merge(presets[name]().to_dict(), overrides or {}, "model")
        return cls.from_dict(merged)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ModelConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise ``ValueError`` naming them.

        A saved config without ``f2f_uncertainty`` predates the setting: its weights
        were trained with the "fused" rule, so that is what it gets.
        """
        return _from_dict(cls, {"f2f_uncertainty": "fused", **data}, "model")


def _merge(base: dict[str, Any], overrides: dict[str, Any], where: str) -> dict[str, Any]:
    out = dict(base)
    for key, value in overrides.items():
        if key not in base:
            raise ValueError(f"unknown {where} setting {key!r}")
        if isinstance(base[key], dict) and isinstance(value, dict):
            out[key] = _merge(base[key], value, f"{where}.{key}")
        else:
            out[key] = value
    return out


def _from_dict(cls: type, data: dict[str, Any], where: str) -> Any:
    known = {f.name: f for f in fields(cls)}
    unknown = set(data) - set(known)
    if unknown:
        raise ValueError(f"unknown {where} setting(s): {sorted(unknown)}")
    values: dict[str, Any] = {}
    for name, value in data.items():
        default = getattr(cls(), name) if name in known else None
        if is_dataclass(default) and isinstance(value, dict):
            values[name] = _from_dict(type(default), value, f"{where}.{name}")
        elif isinstance(default, tuple):
            values[name] = tuple(value)
        else:
            values[name] = value
    return cls(**values)
