"""PointNet (Qi et al., CVPR 2017), the paper's baseline encoder, on the same points.

Input batching: the very SparseTensor the sparse networks take. Its rows are the points (the mean
point, x y z reflectance, of each 0.2 m voxel: ~40k a scan, the paper's comparison point) and
coords[:, 0] says which scan each belongs to; the voxel grid itself is not used. Packed rows need
no padding or mask: the shared MLP is a per-row Linear, the max pool is per batch item, and an
item with no points (a blackout) pools to zeros and still gives a finite output.

Layers: input transform (a T-Net predicting a 3x3 matrix applied to x y z; the other channels
pass through), shared MLP 64-64, feature transform (a T-Net predicting a 64x64 matrix), shared
MLP 64-128-1024, max pool. The T-Nets are slimmer than the original's (shared MLP 64-128-128 and
fully connected 64 instead of 64-128-1024 and 512-256) so that the network lands on the paper's
0.87M parameters and 7.88 GMACs on ~40k points; each starts near the identity transform. The
original's orthogonality regularizer on the feature transform is not used (the paper's loss has
none).

max_points > 0 keeps at most that many points of each scan, as PointNet is usually trained (its
cost grows linearly with the points): a random subset in training mode, evenly spaced rows in
eval mode, so deployment is deterministic. 0 keeps every point (the efficiency comparison).
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from lidarnav import sparse

from .heads import mlp


class SharedMLP(nn.Module):
    """Per-point Linear + BatchNorm + ReLU layers on a SparseTensor's rows (empty-safe BatchNorm)."""

    def __init__(self, channels: Sequence[int]):
        super().__init__()
        self.linears = nn.ModuleList(nn.Linear(a, b, bias=False) for a, b in zip(channels[:-1], channels[1:]))
        self.norms = nn.ModuleList(sparse.BatchNorm(b) for b in channels[1:])

    def forward(self, x: sparse.SparseTensor) -> sparse.SparseTensor:
        for linear, norm in zip(self.linears, self.norms):
            x = norm(x.replace(linear(x.feats)))
            x = x.replace(torch.relu(x.feats))
        return x


class PointTransform(nn.Module):
    """Applies one [C, C] matrix per batch item to that item's points: feats[i] @ mats[batch[i]].

    A module (without parameters) so that MAC counting can see it: N C^2 multiply-accumulates.
    """

    def forward(self, feats: torch.Tensor, batch: torch.Tensor, mats: torch.Tensor) -> torch.Tensor:
        if mats.shape[1] <= 4:  # small matrices: one gathered matrix per point is cheap
            return torch.bmm(feats[:, None, :], mats[batch]).squeeze(1)
        out = torch.empty(feats.shape[0], mats.shape[2], dtype=feats.dtype, device=feats.device)
        for b in range(mats.shape[0]):
            rows = (batch == b).nonzero().squeeze(1)
            out[rows] = feats[rows] @ mats[b]
        return out


class TNet(nn.Module):
    """Predicts a [size, size] transform per batch item from its points, starting near the identity.

    The output layer starts with small weights, not zeros: zeros would block every gradient to
    the layers before it on the first step.
    """

    def __init__(self, in_channels: int, size: int, shared: Sequence[int] = (64, 128, 128), fc: Sequence[int] = (64,)):
        super().__init__()
        self.size = size
        self.shared = SharedMLP([in_channels, *shared])
        self.fc = mlp([shared[-1], *fc])
        self.out = nn.Linear(fc[-1], size * size)
        nn.init.normal_(self.out.weight, std=1e-3)
        with torch.no_grad():
            self.out.bias.copy_(torch.eye(size).flatten())

    def forward(self, x: sparse.SparseTensor) -> torch.Tensor:
        pooled = sparse.global_max_pool(self.shared(x))
        return self.out(self.fc(pooled)).view(-1, self.size, self.size)


def subsample_points(x: sparse.SparseTensor, max_points: int, random: bool) -> sparse.SparseTensor:
    """At most max_points rows of each batch item: a random subset, or evenly spaced rows."""
    batch = x.coords[:, 0].to(torch.int64)
    counts = torch.bincount(batch, minlength=x.batch_size)
    if len(batch) == 0 or int(counts.max()) <= max_points:
        return x
    if random:  # rows grouped by item, in random order within each
        order = torch.argsort(batch.double() + torch.rand(len(batch), dtype=torch.float64, device=batch.device))
    else:
        order = torch.argsort(batch, stable=True)
    kept = counts.clamp(max=max_points)
    item = torch.repeat_interleave(torch.arange(len(counts), device=batch.device), kept)
    j = torch.arange(len(item), device=batch.device) - torch.repeat_interleave(torch.cumsum(kept, 0) - kept, kept)
    if not random:
        j = j * counts[item] // kept[item]
    rows = order[torch.cumsum(counts, 0)[item] - counts[item] + j]
    return sparse.SparseTensor(feats=x.feats[rows], coords=x.coords[rows], stride=x.stride, batch_size=x.batch_size)


class PointNetEncoder(nn.Module):
    """Points (a SparseTensor's rows, [N, in_channels], x y z first) -> global feature [B, 1024]."""

    def __init__(self, in_channels: int = 4, first: Sequence[int] = (64, 64), second: Sequence[int] = (64, 128, 1024),
                 max_points: int = 0):
        super().__init__()
        if in_channels < 3:
            raise ValueError(f"PointNet needs x y z as the first channels, got in_channels={in_channels}")
        if max_points < 0:
            raise ValueError(f"max_points must be >= 0 (0: all points), got {max_points}")
        self.max_points = max_points
        self.input_tnet = TNet(in_channels, 3)
        self.first = SharedMLP([in_channels, *first])
        self.feature_tnet = TNet(first[-1], first[-1])
        self.second = SharedMLP([first[-1], *second])
        self.transform = PointTransform()
        self.out_channels = second[-1]

    def forward(self, x: sparse.SparseTensor) -> torch.Tensor:
        if self.max_points:
            x = subsample_points(x, self.max_points, random=self.training)
        batch = x.coords[:, 0].to(torch.int64)
        xyz = self.transform(x.feats[:, :3], batch, self.input_tnet(x))
        x = self.first(x.replace(torch.cat([xyz, x.feats[:, 3:]], 1)))
        x = x.replace(self.transform(x.feats, batch, self.feature_tnet(x)))
        return sparse.global_max_pool(self.second(x))
