"""The map encoder: a small 2D CNN over the bird's-eye route image.

Input float [B, 2, H, W] in [0, 1] (channel 0 every road, channel 1 the route; the car at the
centre, heading up), as the sample cache's `collate` gives it. Four stride-2 3x3 convs halve the
image each time; the last feature map is pooled to a fixed 4 x 4 grid and flattened, so where a
road or the route lies (ahead, left, right) survives into the features: a global pool would keep
only how much road there is. Any image of at least 16 px a side works.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

GRID = 4  # cells a side of the pooled feature map


class MapEncoder(nn.Module):
    """Route image [B, in_channels, H, W] -> features [B, out_channels]."""

    def __init__(self, in_channels: int = 2, widths: Sequence[int] = (16, 32, 32, 32), out_channels: int = 64):
        super().__init__()
        layers: list[nn.Module] = []
        cin = in_channels
        for width in widths:
            layers += [nn.Conv2d(cin, width, 3, stride=2, padding=1, bias=False), nn.BatchNorm2d(width), nn.ReLU(inplace=True)]
            cin = width
        self.convs = nn.Sequential(*layers)
        self.pool = nn.AdaptiveAvgPool2d(GRID)
        self.fc = nn.Sequential(nn.Linear(cin * GRID * GRID, out_channels), nn.ReLU(inplace=True))
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.min_size = 2 ** len(widths)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        if image.dim() != 4 or image.shape[1] != self.in_channels:
            raise ValueError(f"route map must be [B, {self.in_channels}, H, W], got {tuple(image.shape)}")
        if min(image.shape[2:]) < max(self.min_size, GRID):
            raise ValueError(f"route map of {tuple(image.shape[2:])} px is too small; need >= {max(self.min_size, GRID)} a side")
        return self.fc(self.pool(self.convs(image)).flatten(1))
