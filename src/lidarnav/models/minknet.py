"""A MinkowskiNet-style sparse encoder, wider and deeper: the model-design ablation's baseline.

The paper compares Fast-LiDARNet with a MinkowskiNet (Choy et al., CVPR 2019) backbone on the
same engine. We take the encoder of MinkUNet18, the common MinkowskiNet configuration: a stem of
two 3x3x3 convs at 32 channels, then four stages, each a stride-2 conv (kernel 2) followed by two
residual blocks, of 32, 64, 128, 256 channels (ResNet-18's layout), and the same avg+max pooling.
Against Fast-LiDARNet (one block per stage, 16-16-32-64, downsampling after each block) it is
twice as deep, four times as wide at the end, and runs its blocks one level coarser.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from lidarnav import sparse

from .fastlidarnet import ConvBNReLU, ResidualBlock


class MinkNetBackbone(nn.Module):
    """Sparse voxel features [N, in_channels] -> pooled [B, 2 * widths[-1]] (average and max)."""

    def __init__(self, in_channels: int = 4, stem: int = 32, widths: Sequence[int] = (32, 64, 128, 256),
                 blocks: int = 2):
        super().__init__()
        self.stem = nn.Sequential(
            ConvBNReLU(sparse.SubMConv3d(in_channels, stem, 3), stem),
            ConvBNReLU(sparse.SubMConv3d(stem, stem, 3), stem),
        )
        stages = []
        cin = stem
        for width in widths:
            stages.append(nn.Sequential(
                ConvBNReLU(sparse.SparseConv3d(cin, width, 2, stride=2), width),
                *(ResidualBlock(width) for _ in range(blocks)),
            ))
            cin = width
        self.stages = nn.Sequential(*stages)
        self.out_channels = 2 * widths[-1]

    def forward(self, x: sparse.SparseTensor) -> torch.Tensor:
        x = self.stages(self.stem(x))
        return torch.cat([sparse.global_avg_pool(x), sparse.global_max_pool(x)], 1)
