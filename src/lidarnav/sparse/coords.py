"""Exact integer keys for voxel coordinates, voxelization and downsampling.

Coordinates (batch, x, y, z) are packed into one integer by a mixed-radix code over the bounding
box of the tensor, widened by a margin on each spatial side. The code is exact (no hash, no
collisions) and order-preserving (lexicographic in batch, x, y, z), and shifting a site by a
spatial offset that stays inside the margin shifts its key by a constant: the kernel-map search
relies on all three properties. Keys are int32 when the box allows (sorting and searching them is
about twice as fast) and int64 otherwise.

Everything here runs in torch ops; the native twins of the packer's bounds, the coarsening and
voxelization are backend.Native's.
"""

from __future__ import annotations

import itertools
from typing import Callable, Sequence

import torch

# Spatial margin of the packed box: offsets up to +-MARGIN voxels (kernel radius x dilation)
# stay exact. Kernel size 3 with dilation up to 8, or kernel size up to 17, fit.
MARGIN = 8
_INT32_KEYS = 2**31 - 1
_INT64_KEYS = 2**62


class CoordPacker:
    """Packs int coordinates [N, 4] (batch, x, y, z) inside the box [lo, hi] into exact, sortable keys."""

    def __init__(self, lo: list[int], hi: list[int], device: torch.device, margin: int = MARGIN):
        self.bounds = (list(lo), list(hi))
        self.margin = margin
        pad = [0, margin, margin, margin]
        self.lo = [a - p for a, p in zip(lo, pad)]
        self.radix = [b + p - a + 1 for a, b, p in zip(self.lo, hi, pad)]
        total = self.radix[0] * self.radix[1] * self.radix[2] * self.radix[3]
        if total >= _INT64_KEYS:
            raise ValueError(
                f"coordinate box {self.radix} too large to pack exactly; check the voxel size and the point coordinates"
            )
        self.dtype = torch.int32 if total <= _INT32_KEYS else torch.int64
        self.device = device
        # place values of batch, x, y, z
        self.place = [self.radix[1] * self.radix[2] * self.radix[3], self.radix[2] * self.radix[3], self.radix[3], 1]

    @classmethod
    def of(cls, coords: torch.Tensor, margin: int = MARGIN) -> "CoordPacker":
        """The packer of the bounding box of `coords` [N, 4]."""
        if coords.shape[0] == 0:
            return cls([0] * 4, [0] * 4, coords.device, margin)
        lo, hi = torch.aminmax(coords, dim=0)
        return cls(lo.tolist(), hi.tolist(), coords.device, margin)

    def coarsened(self, factor: int) -> "CoordPacker":
        """The packer of coords // factor (spatially), from the bounds alone."""
        lo, hi = self.bounds
        return CoordPacker(lo[:1] + [v // factor for v in lo[1:]], hi[:1] + [v // factor for v in hi[1:]],
                           self.device, self.margin)

    def pack(self, coords: torch.Tensor) -> torch.Tensor:
        """Keys of coords [N, 4] (or [N, 3] spatial ones in batch item `bounds` lo[0])."""
        cols = coords.to(self.dtype).unbind(1)
        d = len(cols)  # 4, or 3 without the batch digit
        key = cols[0] - self.lo[-d]
        for col, lo, radix in zip(cols[1:], self.lo[1 - d:], self.radix[1 - d:]):
            key = (key * radix).add_(col).sub_(lo)
        return key

    def unpack(self, keys: torch.Tensor) -> torch.Tensor:
        out = torch.empty(keys.shape[0], 4, dtype=torch.int32, device=keys.device)
        rest = keys
        for i in (3, 2, 1):
            quotient = torch.div(rest, self.radix[i], rounding_mode="floor")
            out[:, i] = rest - quotient * self.radix[i] + self.lo[i]
            rest = quotient
        out[:, 0] = rest + self.lo[0]
        return out

    def delta(self, offset: tuple[int, int, int]) -> int:
        """Key difference of a spatial offset (dx, dy, dz); exact while |d| <= margin."""
        return self.deltas([offset])[0]

    def deltas(self, offsets: Sequence[tuple[int, int, int]]) -> list[int]:
        """The delta of each offset (a kernel's: one check of the margin for all)."""
        if max(map(abs, itertools.chain.from_iterable(offsets))) > self.margin:
            bad = next(o for o in offsets if max(map(abs, o)) > self.margin)
            raise ValueError(f"offset {bad} exceeds the packing margin {self.margin}")
        px, py = self.place[1], self.place[2]
        return [ox * px + oy * py + oz for ox, oy, oz in offsets]


def block_codes(coords: torch.Tensor, stride: int) -> torch.Tensor:
    """Where each site [N, 4] lies in its stride^3 block of the coarser grid, int32:
    ((x mod s) s + y mod s) s + z mod s (floor remainders, also below zero). That is the site's
    offset in a strided conv with kernel = stride and, for stride 2, its slot in kmap.child_table
    (its child code: bit 2 x, bit 1 y, bit 0 z odd)."""
    rem = torch.remainder(coords[:, 1:], stride)
    return ((rem[:, 0] * stride + rem[:, 1]) * stride + rem[:, 2]).to(torch.int32)


def coarse_keys(coords: torch.Tensor, packer: CoordPacker, factor: int):
    """Sites of the stride-`factor` grid over fine `coords` [N, 4] packed by `packer`, in torch ops
    (backend.Native.coarsen is the native twin).

    Returns (coarse packer, sorted unique coarse keys, coarse coords [M, 4], inverse [N], codes [N],
    lists): the coarse site of fine site i is row inverse[i], at (b, floor(x/f), floor(y/f),
    floor(z/f)), and i lies at block_codes[i] in its block; lists, the row lists of the strided
    conv with kernel = stride, come from the native twin alone (here None).
    """
    coarse_packer = packer.coarsened(factor)
    coarse = coords.clone()
    coarse[:, 1:] = torch.div(coords[:, 1:], factor, rounding_mode="floor")
    keys, inverse = torch.unique(coarse_packer.pack(coarse), sorted=True, return_inverse=True)
    return coarse_packer, keys, coarse_packer.unpack(keys), inverse, block_codes(coords, factor), None


def quantize(points: torch.Tensor, voxel_size: float, unique_inverse: Callable
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """voxelize's torch-op path (tensor.voxelize has the argument checks) on points [N > 0, C]:
    coords int32 [M, 3], mean feats [M, C], inverse int64 [N]. `unique_inverse`: the backend's
    step (backend.TorchOps.unique_inverse), which the native backend runs natively for the
    dtypes its own voxelize does not take. Non-finite points, and points too far out for int32
    coords, raise ValueError."""
    # a column sum is finite exactly when every entry is (barring float overflow, checked exactly)
    if not bool(torch.isfinite(points.sum(0)).all()) and not bool(torch.isfinite(points).all()):
        raise ValueError("points contain NaN or inf; drop non-finite points before voxelizing")
    grid = torch.floor(points[:, :3] / voxel_size)
    # column by column: a reduction over dim 0 of the narrow [N, 3] is twice as slow
    lo, hi = zip(*(torch.aminmax(grid[:, i]) for i in range(3)))
    lo, hi = [float(v) for v in lo], [float(v) for v in hi]
    if max(abs(v) for v in lo + hi) >= 2**30:
        raise ValueError("points too far from the origin for int32 voxel coordinates")
    packer = CoordPacker([0] + [int(v) for v in lo], [0] + [int(v) for v in hi], points.device, margin=0)
    keys, inverse = unique_inverse(packer.pack(grid))
    coords = packer.unpack(keys)[:, 1:].contiguous()
    m, c = coords.shape[0], points.shape[1]
    counts = torch.bincount(inverse, minlength=m).to(points.dtype)
    feats = points.new_zeros(m, c).index_add_(0, inverse, points).div_(counts[:, None])
    return coords, feats, inverse
