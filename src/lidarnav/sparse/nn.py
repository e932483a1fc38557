"""Point-wise layers and pooling on SparseTensor features."""

from __future__ import annotations

import torch
from torch import nn

from .backend import backend_for
from .conv import _SparseConvNd, _record
from .tensor import SparseTensor


class BatchNorm(nn.BatchNorm1d):
    """BatchNorm over the features of all sites. An empty tensor (a LiDAR blackout) passes unchanged.

    In eval mode with running statistics it is one fused multiply-add over the rows: the generic
    batch_norm kernel walks an [N, C] input channel by channel and costs several times more.
    """

    def forward(self, x: SparseTensor) -> SparseTensor:
        if len(x) == 0:
            return x
        affine = self.scale_shift()
        if affine is None:
            return x.replace(super().forward(x.feats))
        scale, shift = affine
        return x.replace(torch.addcmul(shift, x.feats, scale))

    def scale_shift(self) -> tuple[torch.Tensor, torch.Tensor] | None:
        """(scale, shift) of the eval-mode map x * scale + shift, or None while it normalises by
        batch statistics (training, or no running statistics). Cached until a statistic or
        parameter changes (the tensors and their in-place versions key it): recomputing it is a
        dozen small ops per layer and pass."""
        if self.training or not self.track_running_stats or self.running_mean is None:
            return None
        tensors = (self.running_mean, self.running_var, self.weight, self.bias)
        key = tuple((id(t), t._version) if t is not None else None for t in tensors)
        key += (self.eps, torch.is_grad_enabled())
        cached = getattr(self, "_scale_shift", None)
        if cached is not None and cached[0] == key:
            return cached[1]
        scale = torch.rsqrt(self.running_var + self.eps)
        if self.weight is not None:
            scale = scale * self.weight
        shift = -self.running_mean * scale
        if self.bias is not None:
            shift = shift + self.bias
        if not (scale.requires_grad or shift.requires_grad):  # a graph's part is never reused
            self._scale_shift = (key, (scale, shift))
        return scale, shift


def conv_bn(x: SparseTensor, conv: _SparseConvNd, bn: BatchNorm, relu: bool = False,
            residual: SparseTensor | None = None) -> SparseTensor:
    """bn(conv(x)), plus `residual`'s features, then ReLU if `relu`: in inference, where the backend
    has a fused pass (Backend.conv_bn: float32 on CPU, natively), one pass, the BatchNorm's
    eval-mode affine map, the residual and the ReLU applied to each output row as it is stored;
    otherwise the layers one by one (training, CUDA, float64)."""
    affine = bn.scale_shift()
    if (affine is not None and isinstance(conv, _SparseConvNd) and conv.bias is None and not torch.is_grad_enabled()
            and len(x)):
        conv._check(x)
        kmap, output = conv.target(x)
        scale, shift = affine
        feats = backend_for(x.feats).conv_bn(x.feats, conv.weight, kmap, scale, shift,
                                             None if residual is None else residual.feats, relu)
        if feats is not None:
            _record(kmap, conv.in_channels, conv.out_channels)
            return output(feats)
    y = bn(conv(x))
    feats = y.feats if residual is None else y.feats + residual.feats
    return y.replace(torch.relu(feats) if relu else feats)


class ReLU(nn.ReLU):
    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace(super().forward(x.feats))


def _batch_index(x: SparseTensor) -> torch.Tensor:
    return x.coords[:, 0].to(torch.int64)


def global_avg_pool(x: SparseTensor) -> torch.Tensor:
    """[batch_size, C] mean over each item's sites; zeros for an item with none."""
    if x.batch_size == 1:  # one plain reduction: a scatter into one row is 50x slower on CPU
        return x.feats.mean(0, keepdim=True) if len(x) else x.feats.new_zeros(1, x.feats.shape[1])
    idx = _batch_index(x)
    total = x.feats.new_zeros(x.batch_size, x.feats.shape[1]).index_add_(0, idx, x.feats)
    count = torch.bincount(idx, minlength=x.batch_size).clamp_(min=1).to(x.feats.dtype)
    return total / count[:, None]


def global_max_pool(x: SparseTensor) -> torch.Tensor:
    """[batch_size, C] max over each item's sites; zeros for an item with none."""
    if x.batch_size == 1:
        return x.feats.amax(0, keepdim=True) if len(x) else x.feats.new_zeros(1, x.feats.shape[1])
    idx = _batch_index(x)[:, None].expand_as(x.feats)
    out = x.feats.new_zeros(x.batch_size, x.feats.shape[1])
    return out.scatter_reduce(0, idx, x.feats, reduce="amax", include_self=False)


class GlobalAvgPool(nn.Module):
    def forward(self, x: SparseTensor) -> torch.Tensor:
        return global_avg_pool(x)


class GlobalMaxPool(nn.Module):
    def forward(self, x: SparseTensor) -> torch.Tensor:
        return global_max_pool(x)
