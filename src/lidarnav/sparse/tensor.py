"""SparseTensor: features on integer sites, the kernel maps its layers share, and voxelize,
which makes the sites of a point cloud."""

from __future__ import annotations

from typing import Sequence

import torch

from .backend import Grid, backend_for
from .coords import CoordPacker
from .kmap import KernelMap, child_table, half_from_parent, neighbour_table, search_half, strided_map

# Submanifold 3x3x3 maps of grids with fewer sites are searched instead of read off the coarser grid.
SEARCH_BELOW = 512


def voxelize(points: torch.Tensor, voxel_size: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Quantize points [N, C] (C >= 3: x, y, z, then any features) to voxels of `voxel_size` metres.

    Returns ``(coords, feats, inverse)``: coords int32 [M, 3] = unique floor(xyz / voxel_size) in
    lexicographic order, feats [M, C] the mean of each voxel's points, and inverse int64 [N] the
    voxel row of every point. N = 0 gives M = 0. Non-finite points raise ValueError.
    """
    if not isinstance(points, torch.Tensor) or points.dim() != 2 or points.shape[1] < 3:
        raise ValueError(f"points must be a tensor [N, C>=3], got {getattr(points, 'shape', type(points))}")
    if not points.is_floating_point():
        raise ValueError(f"points must be floating point, got {points.dtype}")
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be positive, got {voxel_size}")
    n, c = points.shape
    if n == 0:
        empty = torch.zeros(0, dtype=torch.int64, device=points.device)
        return torch.zeros(0, 3, dtype=torch.int32, device=points.device), points.new_zeros(0, c), empty
    return backend_for(points).voxelize(points, voxel_size)


class MapCache:
    """Coordinates and kernel maps of one network pass, shared by every tensor derived from the input.

    Keyed by tensor stride (and kernel size, dilation), so all convs of a level reuse one map and
    an inverse conv reuses the map of the downsampling conv it undoes. Each map is built by the
    backend of the grid's coords (backend.backend_for).
    """

    def __init__(self):
        self._store: dict[tuple, object] = {}

    def coords(self, stride: int) -> torch.Tensor:
        return self._store[("coords", stride)]

    def set_coords(self, stride: int, coords: torch.Tensor) -> None:
        self._store.setdefault(("coords", stride), coords)

    def keys(self, stride: int) -> tuple[CoordPacker, torch.Tensor, torch.Tensor | None]:
        """Packer, sorted keys and the sorting permutation (None when coords are already sorted)."""
        entry = self._store.get(("keys", stride))
        if entry is None:
            coords = self.coords(stride)
            backend = backend_for(coords)
            packer = backend.packer(coords)
            keys, ascending = backend.pack_keys(coords, packer)
            order = None
            if not ascending:
                keys, order = torch.sort(keys)
                if bool((keys[1:] == keys[:-1]).any()):
                    raise ValueError("coords contain duplicate sites; voxelize or merge them first")
            entry = (packer, keys, order)
            self._store[("keys", stride)] = entry
        return entry

    def submanifold(self, stride: int, kernel_size: int, dilation: int) -> KernelMap:
        key = ("subm", stride, kernel_size, dilation)
        kmap = self._store.get(key)
        if kmap is None:
            kmap = backend_for(self.coords(stride)).submanifold(self, stride, kernel_size, dilation)
            self._store[key] = kmap
        return kmap

    def half(self, stride: int, kernel_size: int, dilation: int) -> torch.Tensor:
        """Half table of a submanifold map in the tensor's rows (kmap.search_half); cached.

        The torch path (the native one walks sorted sites into row lists: backend.Native): a
        3x3x3 map of a grid with at least SEARCH_BELOW sites is read off the stride-2 grid's
        neighbour table (kmap.half_from_parent), built the same way in turn; smaller grids, and
        those whose stride-2 grid is no smaller, are searched."""
        key = ("half", stride, kernel_size, dilation)
        half = self._store.get(key)
        if half is None:
            packer, keys, order = self.keys(stride)
            n = keys.numel()
            # the coarse grid must be smaller, or the recursion would not end
            if (kernel_size, dilation) == (3, 1) and n >= SEARCH_BELOW and self._coarsens(stride):
                codes, parent, children = self._children(stride)
                half = half_from_parent(codes, parent, children, self._table(2 * stride))
            else:
                half = search_half(keys, packer, kernel_size, dilation)
                if order is not None:  # from sorted rows back to the tensor's rows (n stays n)
                    rows = torch.cat([order.to(torch.int32), order.new_full((1,), n, dtype=torch.int32)])
                    half = torch.empty_like(half).index_copy_(1, order, rows[half.long()])
            self._store[key] = half
        return half

    def _table(self, stride: int) -> torch.Tensor:
        """Neighbour table of the 3x3x3 submanifold map of this grid (kmap.neighbour_table); cached."""
        key = ("table", stride)
        table = self._store.get(key)
        if table is None:
            table = neighbour_table(self.half(stride, 3, 1))
            self._store[key] = table
        return table

    def has_coarse(self, stride: int, factor: int) -> bool:
        """Whether the stride * factor grid over this one is built (coarse)."""
        return ("parent", stride, factor) in self._store

    def coarse(self, stride: int, factor: int
               ) -> tuple[torch.Tensor, torch.Tensor, tuple[torch.Tensor, torch.Tensor] | None]:
        """The coarse row of every site on the stride * factor grid, whose coords and keys this
        stores, its place in its block (coords.block_codes), and the native path's row lists of
        the strided conv with kernel = stride (else None); cached."""
        entry = self._store.get(("parent", stride, factor))
        if entry is None:
            packer, _, _ = self.keys(stride)
            coords = self.coords(stride)
            entry = self.add_coarse(stride, factor, backend_for(coords).coarsen(coords, packer, factor))
        return entry

    def add_coarse(self, stride: int, factor: int, grid: Grid
                   ) -> tuple[torch.Tensor, torch.Tensor, tuple[torch.Tensor, torch.Tensor] | None]:
        """Stores the stride * factor grid over this one (Backend.coarsen); returns what coarse does."""
        coarse_packer, keys, coarse, parent, codes, lists = grid
        self._store.setdefault(("keys", stride * factor), (coarse_packer, keys, None))
        self.set_coords(stride * factor, coarse)
        entry = self._store[("parent", stride, factor)] = (parent, codes, lists)
        return entry

    def _coarsens(self, stride: int) -> bool:
        """Whether the stride-2 grid has fewer sites (so a recursion over coarser grids ends)."""
        self.coarse(stride, 2)
        return len(self.coords(2 * stride)) < len(self.coords(stride))

    def _children(self, stride: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Child codes, coarse rows and the stride-2 grid's child table (kmap.child_table); cached."""
        key = ("children", stride)
        entry = self._store.get(key)
        if entry is None:
            parent, codes, _ = self.coarse(stride, 2)
            parent = parent.to(torch.int32)
            entry = (codes, parent, child_table(codes, parent, len(self.coords(2 * stride))))
            self._store[key] = entry
        return entry

    def downsample(self, stride: int, kernel_size: int, factor: int) -> tuple[torch.Tensor, KernelMap]:
        """Coarse coords (at stride * factor) and the map of a strided conv from `stride`."""
        key = ("down", stride, kernel_size, factor)
        entry = self._store.get(key)
        if entry is None:
            parent, codes, lists = self.coarse(stride, factor)
            packer, keys, _ = self.keys(stride * factor)
            fine = self.coords(stride)
            kmap = strided_map(fine, keys, packer, parent, codes, kernel_size, factor, lists, backend_for(fine))
            entry = (self.coords(stride * factor), kmap)
            self._store[key] = entry
        return entry

    def upsample(self, stride: int, kernel_size: int, factor: int) -> tuple[torch.Tensor, KernelMap]:
        """Fine coords (at stride // factor) and the transposed map of the conv that made `stride`."""
        fine_stride = stride // factor
        key = ("down", fine_stride, kernel_size, factor)
        if key not in self._store:
            raise ValueError(
                f"no stride-{factor} conv with kernel {kernel_size} led to stride {stride}: "
                "an inverse conv undoes a downsampling conv of the same pass"
            )
        _, kmap = self._store[key]
        return self.coords(fine_stride), kmap.transposed()


class SparseTensor:
    """Features `feats` [N, C] on sites `coords` int32 [N, 4] = (batch, x, y, z).

    Coordinates are in units of the tensor's own grid; `stride` is that grid's spacing in input
    voxels (1 for the input, 2 after one stride-2 conv, ...). Sites must be unique.
    """

    def __init__(
        self,
        feats: torch.Tensor,
        coords: torch.Tensor,
        stride: int = 1,
        batch_size: int | None = None,
        maps: MapCache | None = None,
    ):
        if not isinstance(feats, torch.Tensor) or feats.dim() != 2:
            raise ValueError(f"feats must be a tensor [N, C], got {getattr(feats, 'shape', type(feats))}")
        if not isinstance(coords, torch.Tensor) or coords.dim() != 2 or coords.shape[1] != 4:
            raise ValueError(
                f"coords must be a tensor [N, 4] (batch, x, y, z), got {getattr(coords, 'shape', type(coords))}"
            )
        if coords.dtype not in (torch.int32, torch.int64, torch.int16):
            raise ValueError(f"coords must be integer (int32), got {coords.dtype}")
        if feats.shape[0] != coords.shape[0]:
            raise ValueError(f"feats has {feats.shape[0]} rows but coords has {coords.shape[0]}")
        if feats.device != coords.device:
            raise ValueError(f"feats on {feats.device} but coords on {coords.device}")
        if not isinstance(stride, int) or stride < 1:
            raise ValueError(f"stride must be a positive int, got {stride!r}")
        coords = coords.to(torch.int32)
        n = coords.shape[0]
        if n:
            first, last = (int(v) for v in torch.aminmax(coords[:, 0]))
            if first < 0:
                raise ValueError("batch indices in coords[:, 0] must be >= 0")
        if batch_size is None:
            batch_size = last + 1 if n else 1
        self.feats = feats
        self.coords = coords
        self.stride = stride
        self.batch_size = batch_size
        self.maps = maps if maps is not None else MapCache()
        self.maps.set_coords(stride, coords)

    @classmethod
    def _derived(cls, feats, coords, stride, batch_size, maps) -> "SparseTensor":
        """A layer's output: sites and maps from the engine itself, so nothing to validate
        (the checks of __init__ cost a device sync per layer)."""
        x = cls.__new__(cls)
        x.feats, x.coords, x.stride, x.batch_size, x.maps = feats, coords, stride, batch_size, maps
        return x

    def replace(self, feats: torch.Tensor) -> "SparseTensor":
        """The same sites (and maps) with new features."""
        if feats.dim() != 2 or feats.shape[0] != self.feats.shape[0]:
            raise ValueError(f"new feats have shape {tuple(feats.shape)}, expected [{self.feats.shape[0]}, C]")
        return SparseTensor._derived(feats, self.coords, self.stride, self.batch_size, self.maps)

    @property
    def device(self) -> torch.device:
        return self.feats.device

    def __len__(self) -> int:
        return self.feats.shape[0]

    def __repr__(self) -> str:
        return (
            f"SparseTensor(n={len(self)}, channels={self.feats.shape[1]}, stride={self.stride}, "
            f"batch_size={self.batch_size}, device={self.device})"
        )

    def to(self, device) -> "SparseTensor":
        """A copy on `device` (kernel maps are rebuilt there)."""
        return SparseTensor(self.feats.to(device), self.coords.to(device), self.stride, self.batch_size)


def sparse_collate(coords: Sequence[torch.Tensor], feats: Sequence[torch.Tensor]) -> SparseTensor:
    """Batch per-sample sites [M_b, 3] and features [M_b, C] into one SparseTensor (batch index first)."""
    if len(coords) != len(feats):
        raise ValueError(f"{len(coords)} coord tensors but {len(feats)} feature tensors")
    if not coords:
        raise ValueError("nothing to collate")
    rows = []
    for b, c in enumerate(coords):
        if c.dim() != 2 or c.shape[1] != 3:
            raise ValueError(f"sample {b}: coords must be [M, 3], got {tuple(c.shape)}")
        rows.append(torch.cat([torch.full((c.shape[0], 1), b, dtype=torch.int32, device=c.device), c.to(torch.int32)], 1))
    return SparseTensor(torch.cat(list(feats)), torch.cat(rows), batch_size=len(coords))
