"""Kernel maps: for every kernel offset, the (input row, output row) pairs a convolution touches.

Built on the tensor's device with no Python loop over voxels, from exact packed keys (see
coords.py): on CPU natively (search_rows: merge walks straight into CSR row lists), with torch ops
by sorted search or, for 3x3x3 submanifold maps, read off the next coarser grid's neighbour table
(half_from_parent). A map keeps the backend that built it (backend.py), whose steps build its
views on first use. Offsets follow ``itertools.product(range(k), repeat=3)``: offset i is
(ax, ay, az) - (k - 1) // 2 (times the dilation), az fastest.
"""

from __future__ import annotations

import functools
import itertools
import warnings
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable

import torch

from . import native
from .coords import CoordPacker

if TYPE_CHECKING:
    from .backend import Backend


def kernel_offsets(kernel_size: int, dilation: int = 1) -> list[tuple[int, int, int]]:
    """The offsets o_i of a kernel, in weight order (for an even kernel: 0 .. k - 1)."""
    return list(_offsets(kernel_size, dilation))


@functools.lru_cache(maxsize=None)
def _offsets(kernel_size: int, dilation: int) -> tuple[tuple[int, int, int], ...]:
    """kernel_offsets, built once: every level of a pass asks for them."""
    r = (kernel_size - 1) // 2
    return tuple(tuple((a - r) * dilation for a in axes) for axes in itertools.product(range(kernel_size), repeat=3))


# Weight gradients reduce over all pairs of an offset. One long GEMM lets the BLAS split that
# reduction across threads, which changes the bits with the thread count; buckets are padded to
# whole chunks so the reduction runs over fixed-size chunks in a fixed order instead.
CHUNK = 256
# An offset joins a bucket while its pair count is at least this share of the bucket's largest,
# which bounds the padding of the bucket's bmm.
BUCKET_FILL = 0.8


@dataclass
class ExecPlan:
    """How a conv with this map runs: offsets (all but the identity) bucketed by pair count, each
    bucket's pairs laid out in one buffer of P rows, [G, M] per bucket (M a multiple of CHUNK).

    Forward: gather input rows `take_in`, gather the weights of `offsets` (one index_select, so
    that each bucket's are a slice), one bmm per bucket, then one sparse matmul adds every buffer
    row into its output row. The input gradient is the same with roles swapped. Padding rows
    gather row 0 of the input (harmless: never scattered) and the zero row n_out of a padded
    output gradient (so they add nothing to the weight gradient).
    """

    offsets: torch.Tensor  # [O] the offsets in buffer order
    buckets: list[tuple[int, int, int, int]]  # (first offset's place in `offsets`, G, start row, M)
    segments: list[tuple[int, int, int]]  # per offset in buffer order: (offset, start row, pairs)
    take_in: torch.Tensor  # [P] input rows
    take_out: torch.Tensor  # [P] output rows, padding -> n_out
    pairs: int  # buffer rows that hold a pair (the rest is padding)
    n_in: int
    n_out: int
    kernel_volume: int
    backend: "Backend"  # the map's (its bin_order sorts the scatter's columns)
    mirrored: bool = False  # KernelMap.mirrored
    _mats: dict = field(default_factory=dict, repr=False)

    @property
    def rows(self) -> int:
        return self.take_in.numel()

    def scatter(self, to_input: bool, dtype: torch.dtype) -> torch.Tensor:
        """The [n, P] 0/1 CSR matrix that adds every buffer row into its output row (or input row).

        Within a row the columns keep buffer order, so the sum order is fixed. Built on first use:
        inference never needs the input-side one. For a mirrored map the input side is the output
        side with every pair swapped for its mirror (no sort; the sum order is fixed too).
        """
        key = (to_input, dtype)
        mat = self._mats.get(key)
        if mat is None and to_input and self.mirrored:
            out_side = self.scatter(False, dtype)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)
                mat = torch.sparse_csr_tensor(out_side.crow_indices(), self._mirror()[out_side.col_indices()],
                                              out_side.values(), size=out_side.shape, check_invariants=False)
            self._mats[key] = mat
        if mat is None:
            n = self.n_in if to_input else self.n_out
            # destination of every buffer row, padding rows -> n (sorted behind all real rows)
            dst = torch.where(self.take_out < self.n_out, self.take_in, n) if to_input else self.take_out
            order, counts = self.backend.bin_order(dst, n + 1)
            cols = order[: self.pairs]
            crow = torch.zeros(n + 1, dtype=torch.int64, device=dst.device)
            torch.cumsum(counts[:n], 0, out=crow[1:])
            ones = torch.ones(cols.numel(), dtype=dtype, device=cols.device)
            with warnings.catch_warnings():  # "sparse CSR support is in beta": we use mm alone
                warnings.simplefilter("ignore", UserWarning)
                mat = torch.sparse_csr_tensor(crow, cols, ones, size=(n, self.rows), check_invariants=False)
            self._mats[key] = mat
        return mat

    def _mirror(self) -> torch.Tensor:
        """[P] the buffer row of each row's mirrored pair: mirrored offsets share a bucket, so
        their segments are the same size."""
        first = {i: start for i, start, _ in self.segments}
        dev = self.take_in.device
        shift = torch.tensor([first[self.kernel_volume - 1 - i] - start for i, start, _ in self.segments], device=dev)
        sizes = torch.tensor([m for _, g, _, m in self.buckets for _ in range(g)], device=dev)
        return torch.arange(self.rows, device=dev) + shift.repeat_interleave(sizes)


class KernelMap:
    """The pairs of one convolution from `n_in` input sites to `n_out` output sites, in two views
    built on first use from what made the map: per offset, the (input row, output row) pairs
    (`in_idx`, `out_idx`: the gather-GEMM-scatter plan and the backward), and per output row, the
    input row it reads at each offset (`table()`, `row_lists()`: the native forward on CPU).

    `pairs` is (in_idx, out_idx), lists of int64 rows per offset, or a function building them;
    `backend` the backend that built the map, whose steps build its other views (backend.py);
    `table` a function building the gather table, else it is built from the pairs. `identity`:
    the offset whose pairs are (i, i) for all i (one direct matmul); `mirrored`: pair j of offset i
    is pair j of offset k^3 - 1 - i with in and out swapped (submanifold maps).
    """

    def __init__(self, n_in: int, n_out: int, kernel_volume: int,
                 pairs: tuple[list[torch.Tensor], list[torch.Tensor]] | Callable, backend: "Backend",
                 identity: int | None = None, mirrored: bool = False, table: Callable | None = None,
                 lists: Callable | None = None):
        self.n_in, self.n_out, self.kernel_volume = n_in, n_out, kernel_volume
        self.backend = backend
        self.identity, self.mirrored = identity, mirrored
        self._pairs = pairs
        self._table = table
        self._lists = lists
        self._offset_lists = None
        self._plan: ExecPlan | None = None
        self._transposed: KernelMap | None = None

    def __repr__(self) -> str:
        return f"KernelMap(n_in={self.n_in}, n_out={self.n_out}, kernel_volume={self.kernel_volume})"

    def _pair_lists(self) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        if callable(self._pairs):
            self._pairs = self._pairs()
        return self._pairs

    @property
    def in_idx(self) -> list[torch.Tensor]:
        """Per offset, the int64 input rows of its pairs."""
        return self._pair_lists()[0]

    @property
    def out_idx(self) -> list[torch.Tensor]:
        """Per offset, the int64 output rows of its pairs."""
        return self._pair_lists()[1]

    def table(self) -> torch.Tensor:
        """[n_out, k^3] int32 gather table (any strides): the input row each output reads at each
        offset, n_in where none (a conv reads at most one input per output and offset); cached."""
        if callable(self._table):
            self._table = self._table()
        if self._table is None:
            in_idx, out_idx = self._pair_lists()
            dev = in_idx[0].device
            kv = self.kernel_volume
            counts = torch.tensor([t.numel() for t in in_idx], device=dev)
            offsets = torch.arange(kv, device=dev).repeat_interleave(counts)
            table = torch.full((self.n_out * kv,), self.n_in, dtype=torch.int32, device=dev)
            table.index_put_((torch.cat(out_idx) * kv + offsets,), torch.cat(in_idx).to(torch.int32))
            self._table = table.view(self.n_out, kv)
        return self._table

    def row_lists(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The table's pairs row by row (native.row_lists), for the native forward; cached."""
        if callable(self._lists):
            self._lists = self._lists()
        if self._lists is None:
            self._lists = native.row_lists(self.table(), self.n_in)
        return self._lists

    def offset_lists(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The row lists' pairs offset by offset (native.offset_lists), for the native weight
        gradient; cached."""
        if self._offset_lists is None:
            self._offset_lists = native.offset_lists(self.row_lists(), self.kernel_volume)
        return self._offset_lists

    @property
    def pair_counts(self) -> list[int]:
        return [self.n_in if i == self.identity else int(t.numel()) for i, t in enumerate(self.in_idx)]

    @property
    def num_pairs(self) -> int:
        if self._lists is not None and not callable(self._lists):  # the native row lists: no pairs to build
            return int(self._lists[0][-1])
        return sum(self.pair_counts)

    def macs(self, in_channels: int, out_channels: int) -> int:
        """Multiply-accumulates of a conv with this map: pairs x Cin x Cout."""
        return self.num_pairs * in_channels * out_channels

    def transposed(self) -> "KernelMap":
        """The map of the transposed convolution (the same pairs, in and out swapped); cached. The
        two maps refer to each other, a cycle that only the cyclic collector frees (training
        collects every few steps: train.trainer.TRIM_EVERY)."""
        if self._transposed is None:
            kv = self.kernel_volume
            if self.mirrored:  # input i feeds output o at offset k exactly when o reads i at k^3 - 1 - k
                table, lists = (lambda: self.table().flip(1)), (lambda: native.mirrored_lists(self.row_lists(), kv))
            else:
                table, lists = (lambda: self.backend.transpose_table(self.table(), self.n_in)), None
            self._transposed = KernelMap(self.n_out, self.n_in, kv, lambda: (self.out_idx, self.in_idx), self.backend,
                                         self.identity, self.mirrored, table=table, lists=lists)
            self._transposed._transposed = self
        return self._transposed

    def plan(self) -> ExecPlan | None:
        """Bucketed execution plan (see ExecPlan and BUCKET_FILL), cached; None when no offset but
        the identity has pairs. Mirrored offsets of a submanifold map have equal counts and always
        share a bucket."""
        if self._plan is not None:
            return self._plan
        counts = self.pair_counts
        order = sorted(
            (i for i in range(self.kernel_volume) if i != self.identity and counts[i] > 0),
            key=lambda i: (-counts[i], i),
        )
        if not order:
            return None
        groups: list[list[int]] = []
        for i in order:
            if groups and counts[i] >= BUCKET_FILL * counts[groups[-1][0]]:
                groups[-1].append(i)
            else:
                groups.append([i])
        dev = self.in_idx[order[0]].device
        sizes = [-(-counts[g[0]] // CHUNK) * CHUNK for g in groups]
        widest = max(sizes)
        pad_in = torch.zeros(widest, dtype=torch.int64, device=dev)
        pad_out = torch.full((widest,), self.n_out, dtype=torch.int64, device=dev)
        take_in, take_out, buckets, segments = [], [], [], []
        start = 0
        for group, m in zip(groups, sizes):
            buckets.append((len(segments), len(group), start, m))
            for i in group:
                take_in += [self.in_idx[i], pad_in[: m - counts[i]]]
                take_out += [self.out_idx[i], pad_out[: m - counts[i]]]
                segments.append((i, start, counts[i]))
                start += m
        self._plan = ExecPlan(
            offsets=torch.tensor(order, device=dev),
            buckets=buckets,
            segments=segments,
            take_in=torch.cat(take_in),
            take_out=torch.cat(take_out),
            pairs=sum(counts[i] for i in order),
            n_in=self.n_in,
            n_out=self.n_out,
            kernel_volume=self.kernel_volume,
            backend=self.backend,
            mirrored=self.mirrored,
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


def search_half(keys: torch.Tensor, packer: CoordPacker, kernel_size: int, dilation: int = 1) -> torch.Tensor:
    """Half table of a submanifold conv over sites with sorted unique `keys`: [H, n] int32, row j
    the input row that each site reads at offset centre + 1 + j, or n where there is none
    (H = (k^3 - 1) / 2). n is one past the last row: the empty slot of every table built on it.

    Offsets o and -o have mirrored pairs, so only the offsets after the centre are searched: the
    columns (ox, oy) > (0, 0) and, in a site's own column, the offsets above it. Offsets sharing
    (ox, oy) are consecutive keys (z is the fastest digit), so one search per column finds the
    window of 2r + 1 slots where all of its z offsets can only be, and one pass per slot checks
    every column and z offset at once: a 3x3x3 kernel costs one search of 4n keys and a dozen
    element-wise passes, whatever the number of sites.
    """
    if kernel_size % 2 != 1:
        raise ValueError(f"submanifold convolution needs an odd kernel size, got {kernel_size}")
    n = keys.numel()
    k = kernel_size
    r = (k - 1) // 2
    volume = k**3
    dev = keys.device
    if n == 0 or r == 0:
        return torch.full((volume // 2, n), n, dtype=torch.int32, device=dev)
    reach = r * dilation
    oz = torch.tensor([(iz - r) * dilation for iz in range(k)], dtype=keys.dtype, device=dev)
    columns = [(ax, ay) for ax, ay in itertools.product(range(k), repeat=2) if (ax - r, ay - r) > (0, 0)]
    shift = torch.tensor([packer.delta(((ax - r) * dilation, (ay - r) * dilation, 0)) for ax, ay in columns],
                         dtype=keys.dtype, device=dev)
    # int32 rows through the search (half the memory traffic)
    base = keys + shift[:, None]  # [columns, n]: each site's key moved to the column
    start = torch.searchsorted(keys, base - reach, out_int32=True)
    found = torch.full((k, len(columns), n), n, dtype=torch.int32, device=dev)
    # keys are unique sorted integers, so slot m of a window holds a key >= base - reach + m: it
    # can only be offsets oz >= m - reach, those from index ceil(m / dilation) on
    for m in range(2 * reach + 1):
        lo = -(-m // dilation)
        cand = (start + m).clamp_(max=n - 1)
        diff = keys.index_select(0, cand.view(-1)).view_as(cand) - base
        found[lo:] = torch.where(diff == oz[lo:, None, None], cand, found[lo:])
    own = torch.full((r, n), n, dtype=torch.int32, device=dev)  # (0, 0, oz > 0): a later row
    rows32 = torch.arange(n, dtype=torch.int32, device=dev)
    for m in range(1, reach + 1):
        lo = -(-m // dilation) - 1
        cand = (rows32 + m).clamp_(max=n - 1)
        own[lo:] = torch.where(keys.index_select(0, cand) - keys == oz[r + 1 + lo:, None], cand, own[lo:])
    # index order: the own column (ox, oy) = (0, 0) first, then the columns in itertools order
    return torch.cat([own, found.transpose(0, 1).reshape(-1, n)])


def map_from_half(half: torch.Tensor, kernel_size: int, backend: "Backend") -> KernelMap:
    """The KernelMap of a submanifold half table (see search_half): its pairs and their mirrors,
    built on first use, and its gather table, the neighbour_table."""
    volume = kernel_size**3
    n = half.shape[1]
    return KernelMap(n, n, volume, lambda: _half_pairs(half, volume, backend), backend, identity=volume // 2,
                     mirrored=volume > 1, table=lambda: neighbour_table(half).t())


def _half_pairs(half: torch.Tensor, volume: int, backend: "Backend") -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    centre = volume // 2
    n = half.shape[1]
    dev = half.device
    in_idx: list[torch.Tensor] = [_empty_index(dev) for _ in range(volume)]
    out_idx: list[torch.Tensor] = [_empty_index(dev) for _ in range(volume)]
    in_idx[centre] = out_idx[centre] = torch.arange(n, device=dev)
    if n == 0 or centre == 0:
        return in_idx, out_idx
    counts, sites, nbrs = backend.compact_half(half)  # all offsets at once, offset-major
    for j, (sel, nbr) in enumerate(zip(sites.split(counts), nbrs.split(counts))):
        fwd = centre + 1 + j
        back = volume - 1 - fwd  # the mirrored offset -o
        out_idx[fwd], in_idx[fwd] = sel, nbr
        out_idx[back], in_idx[back] = nbr, sel
    return in_idx, out_idx


def search_rows(keys: torch.Tensor, packer: CoordPacker, kernel_size: int, dilation: int = 1,
                beside: native.Coarsening | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Native only: the row lists of a submanifold conv over sorted unique `keys`, by one merge
    walk per (x, y) column of the kernel (native.neighbour_rows, which runs the coarsening `beside`
    on one of its threads): the pairs of neighbour_table(search_half(...)), row by row."""
    if kernel_size % 2 != 1:
        raise ValueError(f"submanifold convolution needs an odd kernel size, got {kernel_size}")
    return native.neighbour_rows(keys, packer.deltas(_offsets(kernel_size, dilation)), beside)


def map_from_rows(lists: tuple[torch.Tensor, torch.Tensor], kernel_size: int, backend: "Backend") -> KernelMap:
    """The KernelMap of a submanifold conv's row lists (search_rows); its gather table, and its
    pairs (those of the half table in the table's columns after the centre), built on first use."""
    volume = kernel_size**3
    n = lists[0].numel() - 1
    table = functools.lru_cache(maxsize=None)(lambda: native.rows_table(lists, volume, n))
    return KernelMap(n, n, volume, lambda: _half_pairs(table()[:, volume // 2 + 1:].t().contiguous(), volume, backend),
                     backend, identity=volume // 2, mirrored=volume > 1, table=table, lists=lambda: lists)


def neighbour_table(half: torch.Tensor) -> torch.Tensor:
    """The full table [k^3, n] int32 of a half table: the input row each site reads at every
    offset, n where there is none."""
    h, n = half.shape
    sites = torch.arange(n, dtype=torch.int32, device=half.device)
    # mirrors: site s reads half[j, s] at offset centre + 1 + j, so half[j, s] reads s at offset
    # centre - 1 - j; absent pairs write to the spare column n
    back = torch.full((h, n + 1), n, dtype=torch.int32, device=half.device)
    back.scatter_(1, half.long(), sites.expand(h, n))
    return torch.cat([back[:, :n].flip(0), sites[None], half])


def child_table(codes: torch.Tensor, parent: torch.Tensor, n_parent: int, slots: int = 8) -> torch.Tensor:
    """[n_parent + 1, slots] int32: the fine row in each child slot (block_codes) of each coarse
    site, n (the number of fine sites) where empty; the extra last row is empty, for the coarse
    sentinel. It is the gather table of a strided conv with kernel = stride (slots = stride^3)."""
    n = codes.numel()
    table = torch.full(((n_parent + 1) * slots,), n, dtype=torch.int32, device=codes.device)
    table[parent * slots + codes] = torch.arange(n, dtype=torch.int32, device=codes.device)
    return table.view(n_parent + 1, slots)


@functools.lru_cache(maxsize=None)
def _parent_lookup(device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """For the 13 offsets o after the centre of a 3x3x3 kernel and the 8 child codes c: the
    coarse-grid offset q = floor((c + o) / 2) as an index of the 3x3x3 kernel, and the child code
    of (c + o) mod 2 there (per axis); [13 * 8] each, offset-major."""
    parents, slots = [], []
    for o in kernel_offsets(3)[14:]:
        for c in range(8):
            t = [((c >> (2 - a)) & 1) + o[a] for a in range(3)]
            q = [v // 2 + 1 for v in t]
            parents.append((q[0] * 3 + q[1]) * 3 + q[2])
            slots.append((t[0] % 2) * 4 + (t[1] % 2) * 2 + t[2] % 2)
    return (torch.tensor(parents, dtype=torch.int32, device=device),
            torch.tensor(slots, dtype=torch.int32, device=device))


def half_from_parent(codes: torch.Tensor, parent: torch.Tensor, children: torch.Tensor,
                     parent_table: torch.Tensor) -> torch.Tensor:
    """Half table of a 3x3x3 submanifold conv read off the stride-2 grid's, with no search.

    The neighbour of fine site s at offset o lies in the coarse site parent(s) + q, in the child
    slot of (c + o) mod 2, where c is the child code of s and q = floor((c + o) / 2) per axis: so
    it is children[parent_table[q, parent(s)], slot], one gather in each table (the sentinels
    lead to the empty row of `children`, and so to the fine sentinel).
    codes, parent: [n] child code and coarse row of each fine site (int32); children: the
    child_table; parent_table: the coarse grid's neighbour_table.
    """
    n, n_parent = codes.numel(), parent_table.shape[1]
    q, slot = _parent_lookup(codes.device)
    # all lookups are flat gathers (a gather along the inner dim of a [13, 8] table is far slower)
    pick = (torch.arange(0, 13 * 8, 8, dtype=torch.int32, device=codes.device)[:, None] + codes).view(-1)
    rows = (q * n_parent).index_select(0, pick).view(13, n).add_(parent)
    coarse = parent_table.view(-1).index_select(0, rows.view(-1))
    return children.view(-1).index_select(0, coarse.mul_(8).add_(slot.index_select(0, pick))).view(13, n)


def strided_map(
    coords: torch.Tensor,
    coarse_keys: torch.Tensor,
    coarse_packer: CoordPacker,
    inverse: torch.Tensor,
    codes: torch.Tensor,
    kernel_size: int,
    stride: int,
    child_lists: tuple[torch.Tensor, torch.Tensor] | None,
    backend: "Backend",
) -> KernelMap:
    """Map of a strided conv: output p (a coarse site) reads input s * p + o_i.

    For kernel size == stride (offsets 0..s-1) every input has exactly one output, its coarse
    site `inverse`, at its offset `codes` (block_codes), so the map needs no search; its row
    lists are `child_lists` where the native coarsening made them (backend.Native.coarsen). Otherwise
    each offset searches the coarse sites whose fine image s * p + o is an input.
    """
    n = coords.shape[0]
    dev = coords.device
    volume = kernel_size**3
    if kernel_size == stride:
        n_out = coarse_keys.numel()

        def pairs():
            order, counts = backend.bin_order(codes, volume)  # input rows, grouped by offset
            counts = counts.tolist()
            return list(torch.split(order, counts)), list(torch.split(inverse[order], counts))

        return KernelMap(n, n_out, volume, pairs, backend,
                         table=lambda: child_table(codes, inverse, n_out, volume)[:n_out], lists=child_lists)
    in_idx, out_idx = [], []
    for o in _offsets(kernel_size, 1):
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
    return KernelMap(n, coarse_keys.numel(), volume, (in_idx, out_idx), backend)
