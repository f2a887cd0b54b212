"""The fusion-aware point convolution (PointConv over a map neighbourhood).

``FPC_p(W, F) = sum_{dp in Omega(p)} W(dp) F(p + dp)``: a weight net maps each
neighbour's relative position to ``Cmid`` weights; the (C x K) neighbour features are
multiplied by the (K x Cmid) weights and the flattened (C * Cmid) result goes through
fully connected layers to the point feature.
"""

from __future__ import annotations

import torch
from torch import nn


def mlp(sizes: tuple[int, ...], last_relu: bool = True) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2 or last_relu:
            layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class FusionAwarePointConv(nn.Module):
    """PointConv on fused 2D-3D features over an n-ring (or kNN) neighbourhood.

    Args:
        in_channels: C, the fused per-point 2D feature size.
        weight_hidden: hidden sizes of the weight net on relative xyz (paper 8, 16, 16).
        weight_out: Cmid, weights per neighbour (paper 32).
        fc: sizes of the fully connected layers after the convolution (paper
            1024, 256, 128); the last one is the output feature size D.
        coord_scale_m: relative coordinates are divided by this before the weight net.
        center_skip: add a linear map of the point's own feature (neighbour column 0,
            which is the point itself) to the output (zero-initialised; not in the paper).

    Shapes:
        rel_xyz: (N, K, 3) float32 neighbour minus centre, metres.
        features: (N, K, C) float32 neighbour features.
        valid: (N, K) bool, False for padding neighbours (they contribute nothing).
        returns (N, D) float32.

    The sum over neighbours is divided by the number of valid ones (a mean), so points
    with few neighbours (map borders) see features of the same scale as the others; a
    LayerNorm on the (C * Cmid) result keeps the FC input at unit scale (He-initialised
    layers), which made training on CPU converge several times faster.
    """

    def __init__(
        self,
        in_channels: int,
        weight_hidden: tuple[int, ...] = (8, 16, 16),
        weight_out: int = 32,
        fc: tuple[int, ...] = (1024, 256, 128),
        coord_scale_m: float = 0.1,
        center_skip: bool = False,
    ) -> None:
        super().__init__()
        self.in_channels, self.weight_out = in_channels, weight_out
        self.coord_scale_m = coord_scale_m
        self.weight_net = mlp((3, *weight_hidden, weight_out))
        self.norm = nn.LayerNorm(in_channels * weight_out)
        self.fc = mlp((in_channels * weight_out, *fc))
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.kaiming_normal_(m.weight, nonlinearity="relu")
                nn.init.zeros_(m.bias)
        self.skip = nn.Linear(in_channels, fc[-1]) if center_skip else None
        if self.skip is not None:
            nn.init.zeros_(self.skip.weight)
            nn.init.zeros_(self.skip.bias)

    def _weights(self, rel_xyz: torch.Tensor) -> torch.Tensor:
        """The weight net on (N, K, 3) offsets -> (Cmid, N, K): its layers applied to the
        (3, N K) columns, W @ x + b, which on CPU runs about twice as fast as the rows
        (matrix products with 8 or 16 outputs are slow in the row layout)."""
        n, k, _ = rel_xyz.shape
        x = (rel_xyz / self.coord_scale_m).reshape(n * k, 3).t()  # (3, N K)
        for layer in self.weight_net:
            if isinstance(layer, nn.Linear):
                x = torch.addmm(layer.bias.unsqueeze(1), layer.weight, x)
            else:
                x = layer(x)
        return x.view(self.weight_out, n, k)

    def forward(
        self, rel_xyz: torch.Tensor, features: torch.Tensor, valid: torch.Tensor
    ) -> torch.Tensor:
        n, _, c = features.shape
        if c != self.in_channels:
            raise ValueError(f"features have {c} channels, the conv expects {self.in_channels}")
        weights = self._weights(rel_xyz)  # (Cmid, N, K)
        # the mean over the valid neighbours folded into their weights: padding weighs 0
        share = valid / valid.sum(dim=1, keepdim=True).clamp_min(1)  # (N, K)
        weights = weights * share.to(weights.dtype)
        # (Cmid x K)(K x C) per point: a batched matmul whose operands need no copy (3x
        # faster on CPU than (C x K)(K x Cmid) of the transposed features)
        conv = torch.bmm(weights.transpose(0, 1), features)  # (N, Cmid, C)
        conv = conv.transpose(1, 2).reshape(n, c * self.weight_out)  # (N, C * Cmid), c-major
        out = self.fc(self.norm(conv))  # (N, D)
        if self.skip is not None:
            out = out + self.skip(features[:, 0])
        return out
