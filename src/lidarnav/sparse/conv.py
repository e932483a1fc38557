"""Sparse 3D convolutions by gather-GEMM-scatter over cached kernel maps.

Semantics (all kinds): ``weight`` is [k^3, Cin, Cout]; offset i is
o_i = (ax, ay, az) - (k - 1) // 2 for (ax, ay, az) in itertools.product(range(k), repeat=3), and

    out[p] = sum_i in[s * p + o_i] @ weight[i]  (+ bias),

missing input sites contributing nothing: exactly torch.nn.functional.conv3d with padding
(k - 1) // 2 and stride s, read at the output sites. The inverse conv is conv_transpose3d with
the same stride and padding: out[s * p + o_i] += in[p] @ weight[i].

Execution: the identity offset of a submanifold conv is one direct matmul; the other offsets are
bucketed by pair count and each bucket is one gather, one bmm and one scatter-add.
"""

from __future__ import annotations

import math
from contextlib import contextmanager

import torch
from torch import nn

from .kmap import KernelMap
from .tensor import SparseTensor

_deterministic: bool | None = None  # None: on for CPU, off for CUDA


def set_deterministic(mode: bool | None) -> None:
    """Deterministic scatter: one index_add per offset (each output row hit at most once per
    call, so no two float atomics meet). `None` (default): deterministic on CPU, bucketed on CUDA.

    On CPU, index_add_ is sequential in index order, so the bucketed scatter gives the same bits
    at any thread count too; on CUDA it uses atomics and so does not.
    """
    global _deterministic
    _deterministic = mode


def _per_offset(device: torch.device) -> bool:
    mode = _deterministic if _deterministic is not None else device.type == "cpu"
    return bool(mode) and device.type != "cpu"


def _with_zero_row(x: torch.Tensor) -> torch.Tensor:
    return torch.cat([x, x.new_zeros(1, x.shape[1])])


def _gather_gemm_scatter(
    src: torch.Tensor, weight: torch.Tensor, kmap: KernelMap, out_rows: int, transpose: bool
) -> torch.Tensor:
    """sum over offsets of src[a] @ W[i] scattered to rows b, for pairs (a, b) of every offset.

    transpose=False: a = input rows, b = output rows, W = weight (the forward pass).
    transpose=True: a = output rows, b = input rows, W = weight^T (the input gradient).
    """
    dev = src.device
    cols = weight.shape[1] if transpose else weight.shape[2]
    out = src.new_empty(out_rows + 1, cols)
    if kmap.identity is not None:
        w = weight[kmap.identity]
        torch.mm(src, w.t() if transpose else w, out=out[:out_rows])
        out[out_rows].zero_()
    else:
        out.zero_()
    if not kmap.groups():
        return out[:out_rows]
    src = _with_zero_row(src)
    per_offset = _per_offset(dev)
    for g in kmap.groups():
        take, put = (g.out_pad, g.in_pad) if transpose else (g.in_pad, g.out_pad)
        w = weight[g.offsets]
        y = torch.bmm(src[take], w.transpose(1, 2) if transpose else w)
        if per_offset:
            for row, count in enumerate(g.counts):
                out.index_add_(0, put[row, :count], y[row, :count])
        else:
            out.index_add_(0, put.reshape(-1), y.reshape(-1, cols))
    return out[:out_rows]


# Weight gradients reduce over all pairs. One long GEMM lets the BLAS split that reduction
# across threads, which changes the bits with the thread count; fixed-size chunks reduced in a
# fixed order keep them the same.
_CHUNK = 256


def _pair_products(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a^T @ b for a [G, M, Cin], b [G, M, Cout] -> [G, Cin, Cout], with a fixed reduction order."""
    g, m = a.shape[:2]
    pad = -m % _CHUNK
    if pad:
        a = torch.cat([a, a.new_zeros(g, pad, a.shape[2])], 1)
        b = torch.cat([b, b.new_zeros(g, pad, b.shape[2])], 1)
    chunks = (m + pad) // _CHUNK
    a = a.reshape(g * chunks, _CHUNK, a.shape[2])
    b = b.reshape(g * chunks, _CHUNK, b.shape[2])
    return torch.bmm(a.transpose(1, 2), b).view(g, chunks, a.shape[2], b.shape[2]).sum(1)


def _weight_grad(x: torch.Tensor, grad_out: torch.Tensor, weight: torch.Tensor, kmap: KernelMap) -> torch.Tensor:
    grad_w = torch.zeros_like(weight)
    if kmap.identity is not None:
        grad_w[kmap.identity] = _pair_products(x[None], grad_out[None])[0]
    if kmap.groups():
        x, grad_out = _with_zero_row(x), _with_zero_row(grad_out)
        for g in kmap.groups():
            grad_w[g.offsets] = _pair_products(x[g.in_pad], grad_out[g.out_pad])
    return grad_w


class _SparseConvFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, feats, weight, kmap):
        ctx.kmap = kmap
        ctx.save_for_backward(feats, weight)
        return _gather_gemm_scatter(feats, weight, kmap, kmap.n_out, transpose=False)

    @staticmethod
    def backward(ctx, grad_out):
        feats, weight = ctx.saved_tensors
        kmap = ctx.kmap
        grad_out = grad_out.contiguous()
        grad_feats = grad_weight = None
        if ctx.needs_input_grad[0]:
            grad_feats = _gather_gemm_scatter(grad_out, weight, kmap, kmap.n_in, transpose=True)
        if ctx.needs_input_grad[1]:
            grad_weight = _weight_grad(feats, grad_out, weight, kmap)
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


# ---- MAC counting -------------------------------------------------------------------------------

_counters: list[list[dict]] = []


@contextmanager
def count_macs():
    """Collects one record per conv run inside the block: pairs, MACs (pairs x Cin x Cout), sites.

    >>> with count_macs() as layers:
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

    def extra_repr(self) -> str:
        return f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, bias={self.bias is not None}"


class SubMConv3d(_SparseConvNd):
    """Submanifold conv: output sites = input sites (the active set does not dilate)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, dilation: int = 1, bias: bool = False):
        if kernel_size % 2 != 1:
            raise ValueError(f"SubMConv3d needs an odd kernel_size, got {kernel_size}")
        super().__init__(in_channels, out_channels, kernel_size, bias)
        self.dilation = dilation

    def forward(self, x: SparseTensor) -> SparseTensor:
        self._check(x)
        kmap = x.maps.submanifold(x.stride, self.kernel_size, self.dilation)
        return x.replace(self._apply_map(x, kmap))


class SparseConv3d(_SparseConvNd):
    """Strided conv: output sites = unique floor(coord / stride) of the input sites, per batch item."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 2, stride: int = 2, bias: bool = False):
        if stride < 2:
            raise ValueError("SparseConv3d is the downsampling conv (stride >= 2); use SubMConv3d for stride 1")
        super().__init__(in_channels, out_channels, kernel_size, bias)
        self.stride = stride

    def forward(self, x: SparseTensor) -> SparseTensor:
        self._check(x)
        coarse, kmap = x.maps.downsample(x.stride, self.kernel_size, self.stride)
        return SparseTensor(self._apply_map(x, kmap), coarse, x.stride * self.stride, x.batch_size, x.maps)

    def extra_repr(self) -> str:
        return super().extra_repr() + f", stride={self.stride}"


class SparseInverseConv3d(_SparseConvNd):
    """Transposed conv back to the sites the matching SparseConv3d (same kernel, stride) came from."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 2, stride: int = 2, bias: bool = False):
        super().__init__(in_channels, out_channels, kernel_size, bias)
        self.stride = stride

    def forward(self, x: SparseTensor) -> SparseTensor:
        self._check(x)
        if x.stride % self.stride:
            raise ValueError(f"tensor stride {x.stride} is not a multiple of {self.stride}")
        fine, kmap = x.maps.upsample(x.stride, self.kernel_size, self.stride)
        return SparseTensor(self._apply_map(x, kmap), fine, x.stride // self.stride, x.batch_size, x.maps)

    def extra_repr(self) -> str:
        return super().extra_repr() + f", stride={self.stride}"
