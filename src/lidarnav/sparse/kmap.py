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


@dataclass
class OffsetGroup:
    """Offsets whose pair lists are padded to one length so a single bmm serves them all.

    Padding pairs point at row n_in of the input (a zero row) and row n_out of the output (a
    scratch row), so they add nothing.
    """

    offsets: torch.Tensor  # [G] offset indices into the weight
    in_pad: torch.Tensor  # [G, M] input rows
    out_pad: torch.Tensor  # [G, M] output rows
    counts: list[int]  # real pairs per offset


@dataclass
class KernelMap:
    """Pairs per offset of one convolution, from `n_in` input sites to `n_out` output sites."""

    n_in: int
    n_out: int
    kernel_volume: int
    in_idx: list[torch.Tensor]  # per offset, int64 rows of the input
    out_idx: list[torch.Tensor]  # per offset, int64 rows of the output
    identity: int | None = None  # offset whose pairs are (i, i) for all i: one direct matmul
    _groups: list[OffsetGroup] | None = field(default=None, repr=False)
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

    def groups(self, min_fill: float = 0.6) -> list[OffsetGroup]:
        """Offsets (all but the identity) bucketed by pair count, largest first.

        An offset joins the current bucket while its count is at least `min_fill` of the bucket's
        largest, which bounds the padding waste; mirrored offsets of a submanifold map have equal
        counts and always share a bucket.
        """
        if self._groups is not None:
            return self._groups
        counts = self.pair_counts
        order = sorted(
            (i for i in range(self.kernel_volume) if i != self.identity and counts[i] > 0),
            key=lambda i: (-counts[i], i),
        )
        buckets: list[list[int]] = []
        for i in order:
            if buckets and counts[i] >= min_fill * counts[buckets[-1][0]]:
                buckets[-1].append(i)
            else:
                buckets.append([i])
        groups = []
        for bucket in buckets:
            m = counts[bucket[0]]
            dev = self.in_idx[bucket[0]].device
            in_pad = torch.full((len(bucket), m), self.n_in, dtype=torch.int64, device=dev)
            out_pad = torch.full((len(bucket), m), self.n_out, dtype=torch.int64, device=dev)
            for row, i in enumerate(bucket):
                in_pad[row, : counts[i]] = self.in_idx[i]
                out_pad[row, : counts[i]] = self.out_idx[i]
            groups.append(
                OffsetGroup(torch.tensor(bucket, device=dev), in_pad, out_pad, [counts[i] for i in bucket])
            )
        self._groups = groups
        return groups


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
    zs = torch.arange(-r, r + 1, device=dev) * dilation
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
        cand = (start[:, None] + window).clamp_(max=n - 1)
        diff = keys[cand] - base[:, None]  # [n, span]
        match = diff[:, :, None] == zs  # [n, span, 2r+1]
        found = match.any(1)
        where = match.to(torch.uint8).argmax(1)
        for iz in range(2 * r + 1):
            oz = (iz - r) * dilation
            if (ox, oy) == (0, 0) and oz <= 0:
                continue
            sel = found[:, iz].nonzero().squeeze(1)
            nbr = cand[sel, where[sel, iz]]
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
