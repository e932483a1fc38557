"""Sparse 3D convolutions over cached kernel maps.

Semantics (all kinds): ``weight`` is [k^3, Cin, Cout]; offset i is
o_i = (ax, ay, az) - (k - 1) // 2 for (ax, ay, az) in itertools.product(range(k), repeat=3), and

    out[p] = sum_i in[s * p + o_i] @ weight[i]  (+ bias),

missing input sites contributing nothing: exactly torch.nn.functional.conv3d with padding
(k - 1) // 2 and stride s, read at the output sites. The inverse conv is conv_transpose3d with
the same stride and padding: out[s * p + o_i] += in[p] @ weight[i].

Execution: float32 on CPU runs natively, output row by output row over the map's CSR row lists
(native.list_conv; the input gradient is the transposed conv, the weight gradient
native.weight_grad). Otherwise gather-GEMM-scatter in torch ops: the identity offset of a
submanifold conv is one direct matmul; the other offsets are bucketed by pair count
(kmap.ExecPlan): one gather of all pair rows, one bmm per bucket, and one sparse matmul that adds
every product into its output row.
"""

from __future__ import annotations

import math
import threading
from contextlib import contextmanager
from typing import Callable

import torch
from torch import nn

from . import native
from .kmap import CHUNK, ExecPlan, KernelMap
from .tensor import SparseTensor

_deterministic_cuda = False


def set_deterministic(mode: bool) -> None:
    """Deterministic scatter on CUDA: add offset by offset (each index_add_ hits a row at most
    once, so no two float atomics meet) instead of one sparse matmul per conv.

    CPU is always deterministic: its sparse matmul is row-parallel and sums each row in a fixed
    order, and weight gradients reduce in fixed chunks, so the bits do not depend on the thread
    count (tested).
    """
    global _deterministic_cuda
    _deterministic_cuda = bool(mode)


def _per_offset(device: torch.device) -> bool:
    return _deterministic_cuda and device.type != "cpu"


class _Workspace(threading.local):
    """Reusable scratch buffers for the gathered rows and the pair products of one conv call.

    Freshly allocated buffers of this size (tens of MB) cost more in first-touch page faults than
    the gather or the GEMM that fills them; reusing them across calls and passes avoids that.
    Thread-local, and never handed out of a conv call.
    """

    def __init__(self):
        self.buffers: dict[tuple, torch.Tensor] = {}

    def get(self, role: str, rows: int, cols: int, like: torch.Tensor) -> torch.Tensor:
        key = (role, like.device, like.dtype)
        buf = self.buffers.get(key)
        if buf is None or buf.numel() < rows * cols:
            buf = like.new_empty(max(rows * cols, 1))
            self.buffers[key] = buf
        return buf[: rows * cols].view(rows, cols)


_workspace = _Workspace()


def _gather(src: torch.Tensor, index: torch.Tensor, role: str) -> torch.Tensor:
    """Rows `index` of src into a workspace buffer. torch.gather over the broadcast index runs
    2-4x faster here than index_select, which copies row by row (same bits)."""
    out = _workspace.get(role, index.numel(), src.shape[1], src)
    return torch.gather(src, 0, index[:, None].expand(-1, src.shape[1]), out=out)


def _bucket_gemm(rows: torch.Tensor, weight: torch.Tensor, plan: ExecPlan, transpose: bool) -> torch.Tensor:
    """Buffer [P, C] of every pair's product: rows of bucket g times weight[offset] (or its transpose)."""
    cols = weight.shape[1] if transpose else weight.shape[2]
    buf = _workspace.get("products", plan.rows, cols, rows)
    weights = weight.index_select(0, plan.offsets)
    if transpose:
        weights = weights.transpose(1, 2)
    for first, g, start, m in plan.buckets:
        stop = start + g * m
        torch.bmm(rows[start:stop].view(g, m, -1), weights[first:first + g], out=buf[start:stop].view(g, m, cols))
    return buf


def _scatter_add(out: torch.Tensor, buf: torch.Tensor, kmap: KernelMap, plan: ExecPlan, to_input: bool) -> torch.Tensor:
    """Add the buffer rows into their output rows of `out` (input rows, for the input gradient).

    One sparse matmul with a cached 0/1 CSR matrix: row-parallel and in a fixed order, so the
    bits do not depend on the thread count; set_deterministic(True) adds offset by offset on CUDA.
    """
    if not _per_offset(buf.device):
        return out.addmm_(plan.scatter(to_input, buf.dtype), buf)
    dst = kmap.in_idx if to_input else kmap.out_idx
    for i, start, count in plan.segments:
        out.index_add_(0, dst[i], buf[start:start + count])
    return out


def _pair_products(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a^T @ b for a [G, M, Cin], b [G, M, Cout] -> [G, Cin, Cout], reduced chunk by chunk in a
    fixed order (see CHUNK)."""
    g, m = a.shape[:2]
    pad = -m % CHUNK
    if pad:
        a = torch.cat([a, a.new_zeros(g, pad, a.shape[2])], 1)
        b = torch.cat([b, b.new_zeros(g, pad, b.shape[2])], 1)
    chunks = (m + pad) // CHUNK
    a = a.reshape(g * chunks, CHUNK, a.shape[2])
    b = b.reshape(g * chunks, CHUNK, b.shape[2])
    return torch.bmm(a.transpose(1, 2), b).view(g, chunks, a.shape[2], b.shape[2]).sum(1)


def _identity_or_zeros(x: torch.Tensor, weight: torch.Tensor, kmap: KernelMap, n: int, transpose: bool) -> torch.Tensor:
    """The identity offset's direct matmul (the start of the sum), or zeros without one."""
    if kmap.identity is None:
        return x.new_zeros(n, weight.shape[1] if transpose else weight.shape[2])
    w = weight[kmap.identity]
    return x @ (w.t() if transpose else w)


def _conv_forward(x: torch.Tensor, weight: torch.Tensor, kmap: KernelMap) -> torch.Tensor:
    if native.convolves(x, weight):
        return native.list_conv(x, kmap.row_lists(), weight)
    out = _identity_or_zeros(x, weight, kmap, kmap.n_out, transpose=False)
    plan = kmap.plan()
    if plan is not None:
        prods = _bucket_gemm(_gather(x, plan.take_in, "rows"), weight, plan, transpose=False)
        _scatter_add(out, prods, kmap, plan, to_input=False)
    return out


def _conv_backward(x, weight, kmap, grad_out, need_x: bool, need_w: bool):
    if native.convolves(grad_out, weight):  # the input gradient is the transposed conv
        grad_x = native.list_conv(grad_out, kmap.transposed().row_lists(), weight.transpose(1, 2)) if need_x else None
        grad_w = native.weight_grad(x, grad_out, kmap.offset_lists()) if need_w else None
        return grad_x, grad_w
    plan = kmap.plan()
    grad_x = grad_w = None
    if plan is not None:
        padded = torch.cat([grad_out, grad_out.new_zeros(1, grad_out.shape[1])])
        g_rows = _gather(padded, plan.take_out, "grad_rows")
    if need_x:
        grad_x = _identity_or_zeros(grad_out, weight, kmap, kmap.n_in, transpose=True)
        if plan is not None:
            _scatter_add(grad_x, _bucket_gemm(g_rows, weight, plan, transpose=True), kmap, plan, to_input=True)
    if need_w:
        grad_w = torch.zeros_like(weight)
        if kmap.identity is not None:
            grad_w[kmap.identity] = _pair_products(x[None], grad_out[None])[0]
        if plan is not None:
            x_rows = _gather(x, plan.take_in, "rows")
            per_offset = [
                _pair_products(x_rows[start:start + g * m].view(g, m, -1), g_rows[start:start + g * m].view(g, m, -1))
                for _, g, start, m in plan.buckets
            ]
            grad_w.index_copy_(0, plan.offsets, torch.cat(per_offset))
    return grad_x, grad_w


class _SparseConvFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, feats, weight, kmap):
        ctx.kmap = kmap
        ctx.save_for_backward(feats, weight)
        return _conv_forward(feats, weight, kmap)

    @staticmethod
    def backward(ctx, grad_out):
        feats, weight = ctx.saved_tensors
        grad_feats, grad_weight = _conv_backward(
            feats, weight, ctx.kmap, grad_out.contiguous(), ctx.needs_input_grad[0], ctx.needs_input_grad[1]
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
