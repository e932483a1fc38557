"""Point-wise layers and pooling on SparseTensor features."""

from __future__ import annotations

import torch
from torch import nn

from .tensor import SparseTensor


class BatchNorm(nn.BatchNorm1d):
    """BatchNorm over the features of all sites. An empty tensor (a LiDAR blackout) passes unchanged.

    In eval mode with running statistics it is one fused multiply-add over the rows: the generic
    batch_norm kernel walks an [N, C] input channel by channel and costs several times more.
    """

    def forward(self, x: SparseTensor) -> SparseTensor:
        if len(x) == 0:
            return x
        if self.training or not self.track_running_stats or self.running_mean is None:
            return x.replace(super().forward(x.feats))
        scale = torch.rsqrt(self.running_var + self.eps)
        if self.weight is not None:
            scale = scale * self.weight
        shift = -self.running_mean * scale
        if self.bias is not None:
            shift = shift + self.bias
        return x.replace(torch.addcmul(shift, x.feats, scale))


class ReLU(nn.ReLU):
    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace(super().forward(x.feats))


def _batch_index(x: SparseTensor) -> torch.Tensor:
    return x.coords[:, 0].to(torch.int64)


def global_avg_pool(x: SparseTensor) -> torch.Tensor:
    """[batch_size, C] mean over each item's sites; zeros for an item with none."""
    idx = _batch_index(x)
    total = x.feats.new_zeros(x.batch_size, x.feats.shape[1]).index_add_(0, idx, x.feats)
    count = torch.bincount(idx, minlength=x.batch_size).clamp_(min=1).to(x.feats.dtype)
    return total / count[:, None]


def global_max_pool(x: SparseTensor) -> torch.Tensor:
    """[batch_size, C] max over each item's sites; zeros for an item with none."""
    idx = _batch_index(x)[:, None].expand_as(x.feats)
    out = x.feats.new_zeros(x.batch_size, x.feats.shape[1])
    return out.scatter_reduce(0, idx, x.feats, reduce="amax", include_self=False)


class GlobalAvgPool(nn.Module):
    def forward(self, x: SparseTensor) -> torch.Tensor:
        return global_avg_pool(x)


class GlobalMaxPool(nn.Module):
    def forward(self, x: SparseTensor) -> torch.Tensor:
        return global_max_pool(x)
