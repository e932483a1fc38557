"""Kernel maps: for every kernel offset, the (input row, output row) pairs a convolution touches.

Built on the tensor's device from exact packed keys (see coords.py) with sorted search, no Python
loop over voxels. Offsets follow ``itertools.product(range(k), repeat=3)``: offset i is
(ax, ay, az) - (k - 1) // 2 (times the dilation), az fastest.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import torch

from .coords import CoordPacker


def kernel_offsets(kernel_size: int, dilation: int = 1, centred: bool = True) -> list[tuple[int, int, int]]:
    """The offsets o_i of a kernel, in weight order. `centred=False` gives (ax, ay, az) themselves."""
    r = (kernel_size - 1) // 2 if centred else 0
    return [
        tuple((a - r) * dilation for a in axes)
        for axes in itertools.product(range(kernel_size), repeat=3)
    ]


# Weight gradients reduce over all pairs of an offset. One long GEMM lets the BLAS split that
# reduction across threads, which changes the bits with the thread count; buckets are padded to
# whole chunks so the reduction runs over fixed-size chunks in a fixed order instead.
CHUNK = 128


def _scatter_matrix(dst: torch.Tensor, n_dst: int) -> tuple[torch.Tensor, torch.Tensor]:
    """CSR rows and columns of the 0/1 matrix [n_dst, P] that sums row r of a [P, C] buffer into
    row dst[r] (dst < 0: padding, dropped). Within a row the columns keep their buffer order, so the
    sum order is fixed."""
    real = (dst >= 0).nonzero().squeeze(1)
    order = torch.argsort(dst[real], stable=True)
    cols = real[order]
    crow = torch.zeros(n_dst + 1, dtype=torch.int64, device=dst.device)
    crow[1:] = torch.cumsum(torch.bincount(dst[real], minlength=n_dst), 0)
    return crow, cols


@dataclass
class ExecPlan:
    """How a conv with this map runs: offsets (all but the identity) bucketed by pair count, each
    bucket's pairs laid out in one buffer of P rows, [G, M] per bucket (M a multiple of CHUNK).

    Forward: gather input rows `take_in`, one bmm per bucket, then one sparse matmul `scatter_out`
    adds every buffer row into its output row. The input gradient is the same with roles swapped.
    Padding rows gather row 0 of the input (harmless: never scattered) and the zero row n_out of a
    padded output gradient (so they add nothing to the weight gradient).
    """

    buckets: list[tuple[torch.Tensor, int, int, int]]  # (offsets [G], start row, G, M)
    take_in: torch.Tensor  # [P] input rows
    take_out: torch.Tensor  # [P] output rows, padding -> n_out
    counts: list[list[int]]  # real pairs per offset of each bucket
    out_csr: tuple[torch.Tensor, torch.Tensor]
    in_csr: tuple[torch.Tensor, torch.Tensor]
    n_in: int
    n_out: int
    _mats: dict = field(default_factory=dict, repr=False)

    @property
    def rows(self) -> int:
        return self.take_in.numel()

    def scatter(self, to_input: bool, dtype: torch.dtype) -> torch.Tensor:
        """The [n, P] CSR matrix summing buffer rows into output rows (or input rows)."""
        key = (to_input, dtype)
        mat = self._mats.get(key)
        if mat is None:
            crow, cols = self.in_csr if to_input else self.out_csr
            n = self.n_in if to_input else self.n_out
            ones = torch.ones(cols.numel(), dtype=dtype, device=cols.device)
            mat = torch.sparse_csr_tensor(crow, cols, ones, size=(n, self.rows), check_invariants=False)
            self._mats[key] = mat
        return mat


@dataclass
class KernelMap:
    """Pairs per offset of one convolution, from `n_in` input sites to `n_out` output sites."""

    n_in: int
    n_out: int
    kernel_volume: int
    in_idx: list[torch.Tensor]  # per offset, int64 rows of the input
    out_idx: list[torch.Tensor]  # per offset, int64 rows of the output
    identity: int | None = None  # offset whose pairs are (i, i) for all i: one direct matmul
    _plan: ExecPlan | None = field(default=None, repr=False)
    _transposed: "KernelMap | None" = field(default=None, repr=False)

    @property
    def pair_counts(self) -> list[int]:
        return [self.n_in if i == self.identity else int(t.numel()) for i, t in enumerate(self.in_idx)]

    @property
    def num_pairs(self) -> int:
        return sum(self.pair_counts)

    def macs(self, in_channels: int, out_channels: int) -> int:
        """Multiply-accumulates of a conv with this map: pairs x Cin x Cout."""
        return self.num_pairs * in_channels * out_channels

    def transposed(self) -> "KernelMap":
        """The map of the transposed convolution (the same pairs, in and out swapped); cached."""
        if self._transposed is None:
            self._transposed = KernelMap(
                self.n_out, self.n_in, self.kernel_volume, self.out_idx, self.in_idx, self.identity
            )
            self._transposed._transposed = self
        return self._transposed

    def plan(self, min_fill: float = 0.6) -> ExecPlan | None:
        """Bucketed execution plan (see ExecPlan), cached; None when no offset but the identity has pairs.

        An offset joins the current bucket while its count is at least `min_fill` of the bucket's
        largest, which bounds the padding waste; mirrored offsets of a submanifold map have equal
        counts and always share a bucket.
        """
        if self._plan is not None or not any(
            c for i, c in enumerate(self.pair_counts) if i != self.identity
        ):
            return self._plan
        counts = self.pair_counts
        order = sorted(
            (i for i in range(self.kernel_volume) if i != self.identity and counts[i] > 0),
            key=lambda i: (-counts[i], i),
        )
        groups: list[list[int]] = []
        for i in order:
            if groups and counts[i] >= min_fill * counts[groups[-1][0]]:
                groups[-1].append(i)
            else:
                groups.append([i])
        dev = self.in_idx[order[0]].device
        buckets, take_in, dst_in, dst_out = [], [], [], []
        start = 0
        for group in groups:
            m = -(-counts[group[0]] // CHUNK) * CHUNK
            for i in group:
                pad = m - counts[i]
                take_in.append(torch.cat([self.in_idx[i], self.in_idx[i].new_zeros(pad)]))
                dst_in.append(torch.cat([self.in_idx[i], self.in_idx[i].new_full((pad,), -1)]))
                dst_out.append(torch.cat([self.out_idx[i], self.out_idx[i].new_full((pad,), -1)]))
            buckets.append((torch.tensor(group, device=dev), start, len(group), m))
            start += len(group) * m
        dst_in, dst_out = torch.cat(dst_in), torch.cat(dst_out)
        self._plan = ExecPlan(
            buckets=buckets,
            take_in=torch.cat(take_in),
            take_out=torch.where(dst_out >= 0, dst_out, torch.full_like(dst_out, self.n_out)),
            counts=[[counts[i] for i in group] for group in groups],
            out_csr=_scatter_matrix(dst_out, self.n_out),
            in_csr=_scatter_matrix(dst_in, self.n_in),
            n_in=self.n_in,
            n_out=self.n_out,
        )
        return self._plan


def _empty_index(device) -> torch.Tensor:
    return torch.empty(0, dtype=torch.int64, device=device)


def lookup(sorted_keys: torch.Tensor, queries: torch.Tensor) -> torch.Tensor:
    """Row of each query in `sorted_keys` (unique), or -1 where absent."""
    if sorted_keys.numel() == 0:
        return torch.full_like(queries, -1)
    pos = torch.searchsorted(sorted_keys, queries).clamp_(max=sorted_keys.numel() - 1)
    return torch.where(sorted_keys[pos] == queries, pos, torch.full_like(pos, -1))


def submanifold_map(keys: torch.Tensor, packer: CoordPacker, kernel_size: int, dilation: int = 1) -> KernelMap:
    """Map of a submanifold conv over sites with sorted unique `keys`: output p reads input p + o.

    Offsets o and -o have mirrored pairs, so only half the kernel is searched. Offsets sharing
    (ox, oy) form a column of consecutive keys (z is the fastest digit), so one searchsorted per
    column finds the window where all of its z offsets can only be, and a gather of that window
    resolves them: 4 searches for a 3x3x3 kernel instead of 26.
    """
    if kernel_size % 2 != 1:
        raise ValueError(f"submanifold convolution needs an odd kernel size, got {kernel_size}")
    n = keys.numel()
    k = kernel_size
    r = (k - 1) // 2
    volume = k**3
    dev = keys.device
    in_idx: list[torch.Tensor] = [_empty_index(dev) for _ in range(volume)]
    out_idx: list[torch.Tensor] = [_empty_index(dev) for _ in range(volume)]
    centre = volume // 2
    rows = torch.arange(n, device=dev)
    in_idx[centre] = rows
    out_idx[centre] = rows
    if n == 0:
        return KernelMap(0, 0, volume, in_idx, out_idx, identity=centre)

    def index(ax: int, ay: int, az: int) -> int:
        return (ax * k + ay) * k + az

    span = 2 * r * dilation + 1  # keys a column window can hold
    window = torch.arange(span, device=dev)
    none = torch.full((n,), -1, dtype=torch.int64, device=dev)
    for ax, ay in itertools.product(range(k), repeat=2):
        ox, oy = (ax - r) * dilation, (ay - r) * dilation
        if (ox, oy) < (0, 0):
            continue  # mirrored from (-ox, -oy)
        base = keys + packer.delta((ox, oy, 0))
        if (ox, oy) == (0, 0):
            # own column: the sites above i are the rows after i
            start = rows + 1
        else:
            start = torch.searchsorted(keys, base - r * dilation)
        cand = (start[:, None] + window).clamp_(max=n - 1).t().contiguous()  # [span, n]
        diff = keys[cand] - base  # [span, n]
        for iz in range(2 * r + 1):
            oz = (iz - r) * dilation
            if (ox, oy) == (0, 0) and oz <= 0:
                continue
            # keys are unique and sorted, so at most one window slot holds base + oz
            nbr = none
            for m in range(span):
                nbr = torch.where(diff[m] == oz, cand[m], nbr)
            sel = (nbr >= 0).nonzero().squeeze(1)
            nbr = nbr[sel]
            fwd = index(ax, ay, iz)
            back = index(k - 1 - ax, k - 1 - ay, k - 1 - iz)
            out_idx[fwd], in_idx[fwd] = sel, nbr
            out_idx[back], in_idx[back] = nbr, sel
    return KernelMap(n, n, volume, in_idx, out_idx, identity=centre)


def strided_map(
    coords: torch.Tensor,
    coarse_keys: torch.Tensor,
    coarse_packer: CoordPacker,
    inverse: torch.Tensor,
    kernel_size: int,
    stride: int,
) -> KernelMap:
    """Map of a strided conv: output p (a coarse site) reads input s * p + o_i.

    For kernel size == stride (offsets 0..s-1) every input has exactly one output, its coarse
    site `inverse`, so the map is read off the remainders with no search. Otherwise each offset
    searches the coarse sites whose fine image s * p + o is an input.
    """
    n = coords.shape[0]
    dev = coords.device
    volume = kernel_size**3
    offsets = kernel_offsets(kernel_size)
    rows = torch.arange(n, device=dev)
    if kernel_size == stride:
        rem = coords[:, 1:] - stride * torch.div(coords[:, 1:], stride, rounding_mode="floor")
        offset_id = (rem[:, 0] * kernel_size + rem[:, 1]) * kernel_size + rem[:, 2]
        order = torch.argsort(offset_id, stable=True)
        counts = torch.bincount(offset_id, minlength=volume).tolist()
        in_idx = list(torch.split(rows[order], counts))
        out_idx = list(torch.split(inverse[order], counts))
        return KernelMap(n, coarse_keys.numel(), volume, in_idx, out_idx)
    in_idx, out_idx = [], []
    for o in offsets:
        shifted = coords.clone()
        shifted[:, 1:] -= torch.tensor(o, dtype=coords.dtype, device=dev)
        ok = (torch.remainder(shifted[:, 1:], stride) == 0).all(1)
        sel = ok.nonzero().squeeze(1)
        p = shifted[sel]
        p[:, 1:] = torch.div(p[:, 1:], stride, rounding_mode="floor")
        pos = lookup(coarse_keys, coarse_packer.pack(p))
        hit = pos >= 0
        in_idx.append(sel[hit])
        out_idx.append(pos[hit])
    return KernelMap(n, coarse_keys.numel(), volume, in_idx, out_idx)
