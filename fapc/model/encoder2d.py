"""2D RGB-D encoders: FuseNet (the paper's) and a light variant with the same interface.

Both take a normalised RGB image and a depth image and return per-pixel features.
Depth features are fused into the RGB branch by addition at the end of every encoder
stage (FuseNet's fusion); the decoder brings the RGB branch back up to full resolution
(FuseNet) or to half the input resolution (light). Callers sample the feature map at
pixel positions (``fapc.model.pixels``), so the output resolution may differ from the
frame's.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from fapc.data.frame import Intrinsics
from fapc.model.config import EncoderConfig
from fapc.model.hha import hha

RGB_MEAN = (0.485, 0.456, 0.406)
RGB_STD = (0.229, 0.224, 0.225)

# FuseNet / VGG16 stages: (channels, convolutions); decoder mirrors them.
VGG16_STAGES: tuple[tuple[int, int], ...] = ((64, 2), (128, 2), (256, 3), (512, 3), (512, 3))


def conv_bn_relu(c_in: int, c_out: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    )


class FuseNetEncoder(nn.Module):
    """FuseNet without multi-scale layers, ending in per-pixel features (paper).

    Args:
        out_channels: per-pixel feature size (paper: 128).
        width_mult: scales all VGG16 channel counts (1.0 = the paper's network).

    Shapes:
        rgb: (B, 3, H, W) float32 normalised; depth: (B, D, H, W) float32 (D = 1: scaled
        depth, D = 3: HHA).
        returns (B, out_channels, H, W) float32 (H, W divisible by 32 not required).
    """

    def __init__(self, out_channels: int = 128, width_mult: float = 1.0,
                 depth_channels: int = 1) -> None:
        super().__init__()
        stages = [(max(4, round(c * width_mult)), n) for c, n in VGG16_STAGES]
        self.rgb_stages, self.depth_stages = nn.ModuleList(), nn.ModuleList()
        rgb_in, depth_in = 3, depth_channels
        for channels, n in stages:
            self.rgb_stages.append(self._stage(rgb_in, channels, n))
            self.depth_stages.append(self._stage(depth_in, channels, n))
            rgb_in = depth_in = channels
        self.decoder = nn.ModuleList()
        for i in reversed(range(len(stages))):
            channels, n = stages[i]
            out = stages[i - 1][0] if i > 0 else stages[0][0]
            layers = [conv_bn_relu(channels, channels) for _ in range(n - 1)]
            layers.append(conv_bn_relu(channels, out))
            self.decoder.append(nn.Sequential(*layers))
        self.head = nn.Conv2d(stages[0][0], out_channels, 3, padding=1)

    @staticmethod
    def _stage(c_in: int, c_out: int, n: int) -> nn.Sequential:
        return nn.Sequential(*[conv_bn_relu(c_in if i == 0 else c_out, c_out) for i in range(n)])

    def forward(self, rgb: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        x, d = rgb, depth
        pools: list[tuple[torch.Tensor, torch.Size]] = []
        for rgb_stage, depth_stage in zip(self.rgb_stages, self.depth_stages, strict=True):
            d = depth_stage(d)
            x = rgb_stage(x) + d  # FuseNet: depth fused into RGB by addition
            size = x.shape
            x, idx = F.max_pool2d(x, 2, 2, ceil_mode=True, return_indices=True)
            d = F.max_pool2d(d, 2, 2, ceil_mode=True)
            pools.append((idx, size))
        for block, (idx, size) in zip(self.decoder, reversed(pools), strict=True):
            x = F.max_unpool2d(x, idx, 2, 2, output_size=size[-2:])
            x = block(x)
        return self.head(x)


class LightEncoder(nn.Module):
    """A small two-branch RGB-D encoder-decoder with FuseNet's additive depth fusion.

    Four stride-2 stages per branch (depth fused into RGB after each), a top-down
    decoder with additive skips, features at half the input resolution.

    Shapes:
        rgb: (B, 3, H, W); depth: (B, D, H, W).
        returns (B, out_channels, ceil(H/2), ceil(W/2)) float32.
    """

    def __init__(self, out_channels: int = 32, widths: tuple[int, ...] = (24, 48, 96, 128),
                 depth_channels: int = 1):
        super().__init__()
        self.rgb_stages, self.depth_stages = nn.ModuleList(), nn.ModuleList()
        rgb_in, depth_in = 3, depth_channels
        for i, c in enumerate(widths):
            rgb = [conv_bn_relu(rgb_in, c, 2)] + ([conv_bn_relu(c, c)] if i > 0 else [])
            self.rgb_stages.append(nn.Sequential(*rgb))
            depth_c = max(8, c // 2)
            self.depth_stages.append(nn.Sequential(conv_bn_relu(depth_in, depth_c, 2),
                                                   nn.Conv2d(depth_c, c, 1)))
            rgb_in, depth_in = c, depth_c
        self.lateral = nn.ModuleList(nn.Conv2d(c, widths[0] * 2, 1) for c in widths)
        self.smooth = nn.ModuleList(conv_bn_relu(widths[0] * 2, widths[0] * 2) for _ in widths)
        self.head = nn.Conv2d(widths[0] * 2, out_channels, 1)

    def forward(self, rgb: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        x, d = rgb, depth
        skips = []
        for rgb_stage, depth_stage in zip(self.rgb_stages, self.depth_stages, strict=True):
            d_features = depth_stage[0](d)
            x = rgb_stage(x) + depth_stage[1](d_features)  # additive depth fusion
            d = d_features
            skips.append(x)
        y = self.smooth[-1](self.lateral[-1](skips[-1]))
        for i in range(len(skips) - 2, -1, -1):
            y = F.interpolate(y, size=skips[i].shape[-2:], mode="bilinear", align_corners=False)
            y = self.smooth[i](y + self.lateral[i](skips[i]))
        return self.head(y)


def init_weights(module: nn.Module) -> nn.Module:
    """He initialisation of the convolutions (as torchvision's VGG), BN at identity."""
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.BatchNorm2d):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)
    return module


def build_encoder(config: EncoderConfig) -> nn.Module:
    depth_channels = 3 if config.depth_input == "hha" else 1
    if config.kind == "fusenet":
        return init_weights(FuseNetEncoder(config.out_channels, config.width_mult,
                                           depth_channels))
    return init_weights(LightEncoder(config.out_channels, tuple(config.widths),
                                     depth_channels))


HHA_SHIFT = np.array([0.0, 1.0, 0.0], np.float32).reshape(3, 1, 1)  # height - 1 m


def prepare_inputs(
    color: np.ndarray,
    depth: np.ndarray,
    config: EncoderConfig,
    device: torch.device,
    intrinsics: Intrinsics | None = None,
    pose: np.ndarray | None = None,
    floor: float = 0.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Resize and normalise one frame for the encoder.

    Args:
        color: (H, W, 3) uint8 RGB.
        depth: (H, W) float32 metres, 0 = none.
        intrinsics, pose: the frame's camera and (4, 4) camera-to-world pose, world +z
            up; required when ``config.depth_input == "hha"``.
        floor: the floor's world z, metres (HHA heights are measured from it).
    Returns:
        rgb (1, 3, h, w) float32 normalised and depth (1, D, h, w) float32, on ``device``;
        (h, w) = the encoder's input size (or (H, W) when that is 0).
    """
    if config.input_width and (color.shape[1], color.shape[0]) != (
        config.input_width, config.input_height
    ):
        size = (config.input_width, config.input_height)
        color = cv2.resize(color, size, interpolation=cv2.INTER_AREA)
        depth = cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST)
        if intrinsics is not None:
            intrinsics = intrinsics.scaled(*size)
    rgb = torch.from_numpy(np.ascontiguousarray(color)).to(device)
    rgb = rgb.permute(2, 0, 1).unsqueeze(0).float().div_(255.0)  # (1, 3, h, w)
    mean = torch.tensor(RGB_MEAN, device=device).view(1, 3, 1, 1)
    std = torch.tensor(RGB_STD, device=device).view(1, 3, 1, 1)
    rgb = (rgb - mean) / std
    if config.depth_input == "hha":
        if intrinsics is None:
            raise ValueError("depth_input 'hha' needs the frame's intrinsics (and pose)")
        geo = hha(np.asarray(depth, np.float32), intrinsics, pose, floor) - HHA_SHIFT  # (3, h, w)
        return rgb, torch.from_numpy(geo).to(device).unsqueeze(0)
    d = torch.from_numpy(np.ascontiguousarray(depth, dtype=np.float32)).to(device)
    d = d.view(1, 1, *d.shape) / config.depth_scale_m  # (1, 1, h, w)
    return rgb, d
