"""Exact integer keys for voxel coordinates, voxelization and downsampling.

Coordinates (batch, x, y, z) are packed into one int64 by a mixed-radix code over the bounding
box of the tensor, widened by a margin on each spatial side. The code is exact (no hash, no
collisions) and order-preserving (lexicographic in batch, x, y, z), and shifting a site by a
spatial offset that stays inside the margin shifts its key by a constant: the kernel-map search
relies on all three properties.
"""

from __future__ import annotations

import torch

# Spatial margin of the packed box: offsets up to +-MARGIN voxels (kernel radius x dilation)
# stay exact. Kernel size 3 with dilation up to 8, or kernel size up to 17, fit.
MARGIN = 8
_MAX_KEYS = 2**62


class CoordPacker:
    """Packs int coordinates [N, 4] (batch, x, y, z) into exact, sortable int64 keys."""

    def __init__(self, coords: torch.Tensor, margin: int = MARGIN):
        if coords.shape[0] == 0:
            lo = torch.zeros(4, dtype=torch.int64, device=coords.device)
            hi = lo.clone()
        else:
            lo = coords.amin(0).to(torch.int64)
            hi = coords.amax(0).to(torch.int64)
        pad = torch.tensor([0, margin, margin, margin], dtype=torch.int64, device=coords.device)
        lo, hi = lo - pad, hi + pad
        radix = (hi - lo + 1).tolist()
        total = radix[0] * radix[1] * radix[2] * radix[3]
        if total >= _MAX_KEYS:
            raise ValueError(
                f"coordinate range {radix} too large to pack exactly into int64; "
                "check the voxel size and the point coordinates"
            )
        self.margin = margin
        self.lo = lo
        self.radix = radix
        # place values of batch, x, y, z
        self.place = [radix[1] * radix[2] * radix[3], radix[2] * radix[3], radix[3], 1]
        self._place = torch.tensor(self.place, dtype=torch.int64, device=coords.device)

    def pack(self, coords: torch.Tensor) -> torch.Tensor:
        return ((coords.to(torch.int64) - self.lo) * self._place).sum(1)

    def unpack(self, keys: torch.Tensor) -> torch.Tensor:
        out = torch.empty(keys.shape[0], 4, dtype=torch.int64, device=keys.device)
        rest = keys
        for i, p in enumerate(self.place):
            out[:, i] = torch.div(rest, p, rounding_mode="floor")
            rest = rest - out[:, i] * p
        return (out + self.lo).to(torch.int32)

    def delta(self, offset: tuple[int, int, int]) -> int:
        """Key difference of a spatial offset (dx, dy, dz); exact while |d| <= margin."""
        if max(abs(o) for o in offset) > self.margin:
            raise ValueError(f"offset {offset} exceeds the packing margin {self.margin}")
        return offset[0] * self.place[1] + offset[1] * self.place[2] + offset[2]


def unique_coords(coords: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Unique rows of int coords [N, 4], sorted lexicographically, and the inverse index."""
    packer = CoordPacker(coords, margin=0)
    keys, inverse = torch.unique(packer.pack(coords), sorted=True, return_inverse=True)
    return packer.unpack(keys), inverse


def downsample_coords(coords: torch.Tensor, factor: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Sites of a stride-`factor` grid: unique (b, floor(x/f), floor(y/f), floor(z/f)) per batch item.

    Returns the coarse coords (sorted) and, for every fine site, the row of its coarse site.
    """
    coarse = coords.clone()
    coarse[:, 1:] = torch.div(coords[:, 1:], factor, rounding_mode="floor")
    return unique_coords(coarse)


def voxelize(points: torch.Tensor, voxel_size: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Quantize points [N, C] (C >= 3: x, y, z, then any features) to voxels of `voxel_size` metres.

    Returns ``(coords, feats, inverse)``: coords int32 [M, 3] = unique floor(xyz / voxel_size) in
    lexicographic order, feats [M, C] the mean of each voxel's points, and inverse int64 [N] the
    voxel row of every point. N = 0 gives M = 0.
    """
    if not isinstance(points, torch.Tensor) or points.dim() != 2 or points.shape[1] < 3:
        raise ValueError(f"points must be a tensor [N, C>=3], got {getattr(points, 'shape', type(points))}")
    if not points.is_floating_point():
        raise ValueError(f"points must be floating point, got {points.dtype}")
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be positive, got {voxel_size}")
    if not bool(torch.isfinite(points).all()):
        raise ValueError("points contain NaN or inf; drop non-finite points before voxelizing")
    n, c = points.shape
    grid = torch.floor(points[:, :3] / voxel_size)
    if n and float(grid.abs().max()) >= 2**30:
        raise ValueError("points too far from the origin for int32 voxel coordinates")
    coords4 = torch.zeros(n, 4, dtype=torch.int64, device=points.device)
    coords4[:, 1:] = grid.to(torch.int64)
    coords, inverse = unique_coords(coords4)
    m = coords.shape[0]
    counts = torch.bincount(inverse, minlength=m).clamp_(min=1).to(points.dtype)
    feats = points.new_zeros(m, c).index_add_(0, inverse, points) / counts[:, None]
    return coords[:, 1:].contiguous(), feats, inverse
