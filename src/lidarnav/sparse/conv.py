"""Sparse 3D convolutions over cached kernel maps.

Semantics (all kinds): ``weight`` is [k^3, Cin, Cout]; offset i is
o_i = (ax, ay, az) - (k - 1) // 2 for (ax, ay, az) in itertools.product(range(k), repeat=3), and

    out[p] = sum_i in[s * p + o_i] @ weight[i]  (+ bias),

missing input sites contributing nothing: exactly torch.nn.functional.conv3d with padding
(k - 1) // 2 and stride s, read at the output sites. The inverse conv is conv_transpose3d with
the same stride and padding: out[s * p + o_i] += in[p] @ weight[i].

Execution is the backend's (backend.backend_for, picked per call from the features): float32 on
CPU runs natively, output row by output row over the map's CSR row lists (native.list_conv; the
input gradient is the transposed conv, the weight gradient native.weight_grad); otherwise
gather-GEMM-scatter in torch ops (gemm.py).
"""

from __future__ import annotations

import math
from contextlib import contextmanager
from typing import Callable

import torch
from torch import nn

from .backend import backend_for
from .kmap import KernelMap
from .tensor import SparseTensor


class _SparseConvFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, feats, weight, kmap):
        ctx.kmap = kmap
        ctx.save_for_backward(feats, weight)
        return backend_for(feats).conv_forward(feats, weight, kmap)

    @staticmethod
    def backward(ctx, grad_out):
        feats, weight = ctx.saved_tensors
        grad_out = grad_out.contiguous()
        grad_feats, grad_weight = backend_for(grad_out).conv_backward(
            feats, weight, ctx.kmap, grad_out, ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        )
        return grad_feats, grad_weight, None


def sparse_conv(feats: torch.Tensor, weight: torch.Tensor, kmap: KernelMap) -> torch.Tensor:
    """Functional form: out rows = kmap.n_out, out[b] = sum over pairs (a, b) of offset i of feats[a] @ weight[i]."""
    if weight.dim() != 3 or weight.shape[0] != kmap.kernel_volume or weight.shape[1] != feats.shape[1]:
        raise ValueError(
            f"weight {tuple(weight.shape)} does not fit a kernel of {kmap.kernel_volume} offsets "
            f"and {feats.shape[1]} input channels"
        )
    if weight.device != feats.device:
        raise ValueError(f"weight on {weight.device} but feats on {feats.device}")
    _record(kmap, weight.shape[1], weight.shape[2])
    return _SparseConvFunction.apply(feats.contiguous(), weight, kmap)


# ---- conv records -------------------------------------------------------------------------------

_counters: list[list[dict]] = []


@contextmanager
def record_convs():
    """Collects one record per conv run inside the block: sites in and out, pairs, channels and
    MACs (pairs x Cin x Cout). eval.macs.count_macs adds the dense layers to a model's count.

    >>> with record_convs() as layers:
    ...     model(x)
    >>> sum(l["macs"] for l in layers)
    """
    layers: list[dict] = []
    _counters.append(layers)
    try:
        yield layers
    finally:
        _counters.remove(layers)


def _record(kmap: KernelMap, cin: int, cout: int) -> None:
    for layers in _counters:
        layers.append(
            dict(n_in=kmap.n_in, n_out=kmap.n_out, pairs=kmap.num_pairs, cin=cin, cout=cout,
                 macs=kmap.macs(cin, cout))
        )


# ---- modules ------------------------------------------------------------------------------------


class _SparseConvNd(nn.Module):
    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, bias: bool):
        super().__init__()
        if kernel_size < 1:
            raise ValueError(f"kernel_size must be >= 1, got {kernel_size}")
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.kernel_size = kernel_size
        self.weight = nn.Parameter(torch.empty(kernel_size**3, in_channels, out_channels))
        self.bias = nn.Parameter(torch.empty(out_channels)) if bias else None
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # torch.nn.Conv3d's default: kaiming_uniform(a=sqrt(5)) = U(-1/sqrt(fan_in), 1/sqrt(fan_in))
        bound = 1.0 / math.sqrt(self.in_channels * self.kernel_size**3)
        nn.init.uniform_(self.weight, -bound, bound)
        if self.bias is not None:
            nn.init.uniform_(self.bias, -bound, bound)

    def _check(self, x: SparseTensor) -> None:
        if not isinstance(x, SparseTensor):
            raise ValueError(f"{type(self).__name__} takes a SparseTensor, got {type(x).__name__}")
        if x.feats.shape[1] != self.in_channels:
            raise ValueError(f"{type(self).__name__}: expected {self.in_channels} channels, got {x.feats.shape[1]}")

    def _apply_map(self, x: SparseTensor, kmap: KernelMap) -> torch.Tensor:
        out = sparse_conv(x.feats, self.weight, kmap)
        return out + self.bias if self.bias is not None else out

    def target(self, x: SparseTensor) -> tuple[KernelMap, Callable[[torch.Tensor], SparseTensor]]:
        """The kernel map of this conv on `x` and what makes the output tensor of its features."""
        raise NotImplementedError

    def forward(self, x: SparseTensor) -> SparseTensor:
        self._check(x)
        kmap, output = self.target(x)
        return output(self._apply_map(x, kmap))

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, bias={self.bias is not None}"


class SubMConv3d(_SparseConvNd):
    """Submanifold conv: output sites = input sites (the active set does not dilate)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, dilation: int = 1, bias: bool = False):
        if kernel_size % 2 != 1:
            raise ValueError(f"SubMConv3d needs an odd kernel_size, got {kernel_size}")
        super().__init__(in_channels, out_channels, kernel_size, bias)
        self.dilation = dilation

    def target(self, x: SparseTensor):
        return x.maps.submanifold(x.stride, self.kernel_size, self.dilation), x.replace


class SparseConv3d(_SparseConvNd):
    """Strided conv: output sites = unique floor(coord / stride) of the input sites, per batch item."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 2, stride: int = 2, bias: bool = False):
        if stride < 2:
            raise ValueError("SparseConv3d is the downsampling conv (stride >= 2); use SubMConv3d for stride 1")
        super().__init__(in_channels, out_channels, kernel_size, bias)
        self.stride = stride

    def target(self, x: SparseTensor):
        coarse, kmap = x.maps.downsample(x.stride, self.kernel_size, self.stride)
        stride = x.stride * self.stride
        return kmap, lambda feats: SparseTensor._derived(feats, coarse, stride, x.batch_size, x.maps)

    def extra_repr(self) -> str:
        return super().extra_repr() + f", stride={self.stride}"


class SparseInverseConv3d(_SparseConvNd):
    """Transposed conv back to the sites the matching SparseConv3d (same kernel, stride) came from."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 2, stride: int = 2, bias: bool = False):
        super().__init__(in_channels, out_channels, kernel_size, bias)
        self.stride = stride

    def target(self, x: SparseTensor):
        if x.stride % self.stride:
            raise ValueError(f"tensor stride {x.stride} is not a multiple of {self.stride}")
        fine, kmap = x.maps.upsample(x.stride, self.kernel_size, self.stride)
        return kmap, lambda feats: SparseTensor._derived(feats, fine, x.stride // self.stride, x.batch_size, x.maps)

    def extra_repr(self) -> str:
        return super().extra_repr() + f", stride={self.stride}"
