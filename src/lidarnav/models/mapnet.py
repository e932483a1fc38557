"""The map encoder: a small 2D CNN over the bird's-eye route image.

Input float [B, 2, H, W] in [0, 1] (channel 0 every road, channel 1 the route; the car at the
centre, heading up), as the sample cache's `collate` gives it. Four stride-2 3x3 convs halve the
image each time; the last feature map is pooled to a fixed 4 x 4 grid and flattened, so where a
road or the route lies (ahead, left, right) survives into the features: a global pool would keep
only how much road there is. Any image of at least 16 px a side works.

`grid` > 4 (8, 16: not the paper's) pools to that many cells a side instead, each doubling
keeping one more of the last convs at stride 1, so that the cells hold what the convs resolved
(the default's 64 px over 80 m ends in cells of 20 m; grid 8 gives 10 m).

With `coords` the first conv also reads two channels of the pixels' own coordinates (x and y in
[-1, 1], CoordConv: Liu et al., NeurIPS 2018), so that how far ahead a corner lies is an input
the convolutions can pass on directly rather than infer from where the padding is.

`RouteEncoder` reads the route ahead as points (routemap.MapConfig.route_points, not the
paper's): a small MLP over their car-frame coordinates, beside the image's features.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

GRID = 4  # cells a side of the pooled feature map


class MapEncoder(nn.Module):
    """Route image [B, in_channels, H, W] -> features [B, out_channels]."""

    def __init__(self, in_channels: int = 2, widths: Sequence[int] = (16, 32, 32, 32), out_channels: int = 64,
                 coords: bool = False, grid: int = GRID):
        super().__init__()
        unstrided = (grid // GRID).bit_length() - 1
        if grid < GRID or grid != GRID << unstrided or unstrided >= len(widths):
            raise ValueError(f"grid must be {GRID} times a power of two below {GRID << len(widths)}, got {grid}")
        layers: list[nn.Module] = []
        cin = in_channels + (2 if coords else 0)
        for i, width in enumerate(widths):
            stride = 1 if i >= len(widths) - unstrided else 2
            layers += [nn.Conv2d(cin, width, 3, stride=stride, padding=1, bias=False), nn.BatchNorm2d(width), nn.ReLU(inplace=True)]
            cin = width
        self.convs = nn.Sequential(*layers)
        self.pool = nn.AdaptiveAvgPool2d(grid)
        self.fc = nn.Sequential(nn.Linear(cin * grid * grid, out_channels), nn.ReLU(inplace=True))
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.coords = coords
        self.grid = grid
        self.min_size = max(2 ** (len(widths) - unstrided), grid)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        if image.dim() != 4 or image.shape[1] != self.in_channels:
            raise ValueError(f"route map must be [B, {self.in_channels}, H, W], got {tuple(image.shape)}")
        if min(image.shape[2:]) < self.min_size:
            raise ValueError(f"route map of {tuple(image.shape[2:])} px is too small; need >= {self.min_size} a side")
        if self.coords:
            b, _, h, w = image.shape
            y, x = torch.meshgrid(torch.linspace(-1, 1, h, dtype=image.dtype, device=image.device),
                                  torch.linspace(-1, 1, w, dtype=image.dtype, device=image.device), indexing="ij")
            image = torch.cat([image, torch.stack([x, y]).expand(b, 2, h, w)], 1)
        return self.fc(self.pool(self.convs(image)).flatten(1))

    def widen_for_coords(self, state: dict, prefix: str = "") -> dict:
        """`state` (a state dict of this encoder without coords, keys under `prefix`) with the first
        conv given zero weights for the coordinate channels: the same function as before, which
        training can then learn to use."""
        key = prefix + "convs.0.weight"
        weight = state[key]
        if not self.coords or weight.shape[1] != self.in_channels:
            raise ValueError(f"{key} of {tuple(weight.shape)} is not a coordinate-free first conv of this encoder")
        return {**state, key: torch.cat([weight, weight.new_zeros(weight.shape[0], 2, *weight.shape[2:])], 1)}


class RouteEncoder(nn.Module):
    """Route points [B, P, 2] (car frame, metres) -> features [B, out_channels]."""

    SCALE = 20.0  # metres to a unit input: the points reach some 40 m ahead

    def __init__(self, points: int, hidden: int = 128, out_channels: int = 64):
        super().__init__()
        self.points = points
        self.out_channels = out_channels
        self.mlp = nn.Sequential(nn.Linear(2 * points, hidden), nn.ReLU(inplace=True),
                                 nn.Linear(hidden, out_channels), nn.ReLU(inplace=True))

    def forward(self, route: torch.Tensor) -> torch.Tensor:
        if route.dim() != 3 or route.shape[1:] != (self.points, 2):
            raise ValueError(f"route points must be [B, {self.points}, 2], got {tuple(route.shape)}")
        return self.mlp(route.flatten(1) / self.SCALE)
