"""Fast-LiDARNet: the paper's efficient sparse-conv LiDAR encoder.

A stem conv, then four residual blocks (two 3x3x3 submanifold convs with BatchNorm and ReLU
each) of 16, 16, 32, 64 channels, each followed by a stride-2 sparse conv, and global pooling.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from lidarnav import sparse


class ConvBNReLU(nn.Module):
    def __init__(self, conv: nn.Module, channels: int, relu: bool = True):
        super().__init__()
        self.conv = conv
        self.bn = sparse.BatchNorm(channels)
        self.relu = relu

    def forward(self, x: sparse.SparseTensor, residual: sparse.SparseTensor | None = None) -> sparse.SparseTensor:
        """bn(conv(x)) (+ residual), then ReLU if the layer has one; fused in inference (sparse.conv_bn)."""
        return sparse.conv_bn(x, self.conv, self.bn, relu=self.relu, residual=residual)


class ResidualBlock(nn.Module):
    """x + BN(conv(ReLU(BN(conv(x))))), then ReLU: two submanifold convs at constant width."""

    def __init__(self, channels: int):
        super().__init__()
        self.first = ConvBNReLU(sparse.SubMConv3d(channels, channels, 3), channels)
        self.second = ConvBNReLU(sparse.SubMConv3d(channels, channels, 3), channels)

    def forward(self, x: sparse.SparseTensor) -> sparse.SparseTensor:
        return self.second(self.first(x), residual=x)


class FastLiDARNetBackbone(nn.Module):
    """Sparse voxel features [N, in_channels] -> pooled [B, 2 * widths[-1]] (average and max).

    `down_kernel` is the kernel of the stride-2 convs (2: each fine site feeds one coarse site,
    the cheapest; 3: overlapping).
    """

    def __init__(self, in_channels: int = 4, widths: Sequence[int] = (16, 16, 32, 64), down_kernel: int = 2):
        super().__init__()
        self.stem = ConvBNReLU(sparse.SubMConv3d(in_channels, widths[0], 3), widths[0])
        stages = []
        for i, width in enumerate(widths):
            out = widths[min(i + 1, len(widths) - 1)]
            stages.append(nn.Sequential(
                ResidualBlock(width),
                ConvBNReLU(sparse.SparseConv3d(width, out, down_kernel, stride=2), out),
            ))
        self.stages = nn.ModuleList(stages)
        self.out_channels = 2 * widths[-1]

    def features(self, x: sparse.SparseTensor) -> sparse.SparseTensor:
        """The last stage's sparse features (stride 2^len(widths))."""
        x = self.stem(x)
        for stage in self.stages:
            x = stage(x)
        return x

    def forward(self, x: sparse.SparseTensor) -> torch.Tensor:
        x = self.features(x)
        return torch.cat([sparse.global_avg_pool(x), sparse.global_max_pool(x)], 1)
