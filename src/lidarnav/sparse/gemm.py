"""Gather-GEMM-scatter: the torch-op convolution (backend.TorchOps: CUDA, float64, and CPU
without the native library), over a map's execution plan (kmap.ExecPlan).

The identity offset of a submanifold conv is one direct matmul; the other offsets are bucketed by
pair count: one gather of all pair rows, one bmm per bucket, and one sparse matmul that adds
every product into its output row (set_deterministic: offset by offset on CUDA). The input
gradient is the same with roles swapped; weight gradients reduce over fixed chunks of pairs.
"""

from __future__ import annotations

import threading

import torch

from .kmap import CHUNK, ExecPlan, KernelMap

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


def forward(x: torch.Tensor, weight: torch.Tensor, kmap: KernelMap) -> torch.Tensor:
    """out[b] = sum over the pairs (a, b) of offset i of x[a] @ weight[i]."""
    out = _identity_or_zeros(x, weight, kmap, kmap.n_out, transpose=False)
    plan = kmap.plan()
    if plan is not None:
        prods = _bucket_gemm(_gather(x, plan.take_in, "rows"), weight, plan, transpose=False)
        _scatter_add(out, prods, kmap, plan, to_input=False)
    return out


def backward(x: torch.Tensor, weight: torch.Tensor, kmap: KernelMap, grad_out: torch.Tensor, need_x: bool,
             need_w: bool) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """The input and weight gradients of forward (each None unless asked for)."""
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
