"""The engine's two backends, and the one function that picks between them.

Every step of a pass whose work differs between the native CPU library (native.py) and torch ops
is a method of a backend: the packer's bounds and the sites' keys, unique and stable-binned
integers, voxelization, coarsening to the stride-2 grid, submanifold maps, transposed tables, the
pairs of a half table, and the conv forward, backward and fused conv-BatchNorm pass. TorchOps
runs each in torch ops; Native runs each in the library and hands what the library does not take
(float64 features, keys of other integer types) to its TorchOps twin. Both give the same index
results and the same convs to rounding; the tests run every layer on both and against dense
references.

backend_for(t) picks, from the tensor a step works on: Native for a CPU tensor while the
library is on, else TorchOps (CUDA; LIDARNAV_NATIVE=0; inside native.torch_ops_only(); no C++
compiler found, with one warning). Layers pick per call (MapCache per map, a conv per forward and
backward); a KernelMap keeps the backend that built it, whose steps build its lazy views.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol

import torch

from . import gemm, native
from .coords import CoordPacker, coarse_keys, quantize
from .kmap import KernelMap, map_from_half, map_from_rows, search_rows

if TYPE_CHECKING:
    from .tensor import MapCache

# a coarsening: (coarse packer, sorted unique coarse keys, coarse coords [M, 4], coarse row of
# every fine site [N], block codes [N], the kernel = stride conv's row lists or None)
Grid = tuple[CoordPacker, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor,
             tuple[torch.Tensor, torch.Tensor] | None]


class Backend(Protocol):
    """The steps a backend runs. Index results are equal on both backends, bit for bit."""

    name: str  # "native" or "torch-ops"

    def packer(self, coords: torch.Tensor) -> CoordPacker:
        """The packer of the bounding box of sites [N, 4] (CoordPacker.of)."""
        ...

    def pack_keys(self, coords: torch.Tensor, packer: CoordPacker) -> tuple[torch.Tensor, bool]:
        """packer.pack(coords), and whether the keys strictly ascend."""
        ...

    def unique_inverse(self, keys: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """torch.unique(keys, sorted=True, return_inverse=True) of integer keys [n]."""
        ...

    def bin_order(self, keys: torch.Tensor, bins: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The stable order of integer keys in [0, bins) and their counts:
        (torch.sort(keys, stable=True).indices, torch.bincount(keys, minlength=bins))."""
        ...

    def voxelize(self, points: torch.Tensor, voxel_size: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """tensor.voxelize of points [N > 0, C] after its argument checks."""
        ...

    def coarsen(self, coords: torch.Tensor, packer: CoordPacker, factor: int) -> Grid:
        """The stride-`factor` grid over sites `coords` packed by `packer` (coords.coarse_keys)."""
        ...

    def submanifold(self, maps: MapCache, stride: int, kernel_size: int, dilation: int) -> KernelMap:
        """The submanifold map of the grid of `maps` at `stride` (MapCache.submanifold)."""
        ...

    def transpose_table(self, table: torch.Tensor, n_in: int) -> torch.Tensor:
        """The gather table [n_in, k^3] of the transposed conv of a gather table [n_out, k^3]
        (entries >= n_in none): the output each input feeds at each offset, n_out where none."""
        ...

    def compact_half(self, half: torch.Tensor) -> tuple[list[int], torch.Tensor, torch.Tensor]:
        """The entries below n per row of a half table [h, n] (kmap.search_half), and its (site,
        neighbour) pairs, offset-major, int64 each."""
        ...

    def conv_forward(self, x: torch.Tensor, weight: torch.Tensor, kmap: KernelMap) -> torch.Tensor:
        """out[b] = sum over the pairs (a, b) of offset i of x[a] @ weight[i]."""
        ...

    def conv_backward(self, x: torch.Tensor, weight: torch.Tensor, kmap: KernelMap, grad_out: torch.Tensor,
                      need_x: bool, need_w: bool) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """The input and weight gradients of conv_forward (each None unless asked for)."""
        ...

    def conv_bn(self, x: torch.Tensor, weight: torch.Tensor, kmap: KernelMap, scale: torch.Tensor,
                shift: torch.Tensor, residual: torch.Tensor | None, relu: bool) -> torch.Tensor | None:
        """conv_forward, then out * scale + shift per channel, + residual and ReLU (each if
        given) in one inference pass; None where the backend has none (the layers run one by
        one: nn.conv_bn)."""
        ...

    def filter_points(self, points: torch.Tensor, min_range: float) -> torch.Tensor | None:
        """The finite rows of float32 points [N, C] at least min_range from the origin, in order;
        None where the backend has no such pass (data.points.filter_points runs its torch ops)."""
        ...


class TorchOps:
    """The backend in torch ops: CUDA's, and CPU's when the native library is off."""

    name = "torch-ops"

    def packer(self, coords: torch.Tensor) -> CoordPacker:
        return CoordPacker.of(coords)

    def pack_keys(self, coords: torch.Tensor, packer: CoordPacker) -> tuple[torch.Tensor, bool]:
        keys = packer.pack(coords)
        return keys, keys.numel() <= 1 or bool((keys[1:] > keys[:-1]).all())

    def unique_inverse(self, keys: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return torch.unique(keys, sorted=True, return_inverse=True)

    def bin_order(self, keys: torch.Tensor, bins: int) -> tuple[torch.Tensor, torch.Tensor]:
        # keys of the narrowest type, which torch's CPU sort runs 1.5-2x faster than int32
        small = torch.uint8 if bins <= 2**8 else torch.int16 if bins <= 2**15 else torch.int32
        return torch.sort(keys.to(small), stable=True).indices, torch.bincount(keys, minlength=bins)

    def voxelize(self, points: torch.Tensor, voxel_size: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return quantize(points, voxel_size, self.unique_inverse)

    def coarsen(self, coords: torch.Tensor, packer: CoordPacker, factor: int) -> Grid:
        return coarse_keys(coords, packer, factor)

    def submanifold(self, maps: MapCache, stride: int, kernel_size: int, dilation: int) -> KernelMap:
        # the half table: searched, or read off the stride-2 grid's (MapCache.half)
        return map_from_half(maps.half(stride, kernel_size, dilation), kernel_size, self)

    def transpose_table(self, table: torch.Tensor, n_in: int) -> torch.Tensor:
        n_out, kv = table.shape
        out = torch.full(((n_in + 1) * kv,), n_out, dtype=torch.int32, device=table.device)
        slots = table.long().clamp_(max=n_in) * kv + torch.arange(kv, device=table.device)
        rows = torch.arange(n_out, dtype=torch.int32, device=table.device)[:, None].expand(n_out, kv)
        mask = table < n_in
        out[slots[mask]] = rows[mask]
        return out.view(n_in + 1, kv)[:n_in]

    def compact_half(self, half: torch.Tensor) -> tuple[list[int], torch.Tensor, torch.Tensor]:
        h, n = half.shape
        flat = (half < n).view(-1).nonzero().squeeze(1)
        counts = torch.searchsorted(flat, torch.arange(h + 1, device=half.device) * n).diff().tolist()
        return counts, flat.remainder(n), half.view(-1).index_select(0, flat).to(torch.int64)

    def conv_forward(self, x: torch.Tensor, weight: torch.Tensor, kmap: KernelMap) -> torch.Tensor:
        return gemm.forward(x, weight, kmap)

    def conv_backward(self, x: torch.Tensor, weight: torch.Tensor, kmap: KernelMap, grad_out: torch.Tensor,
                      need_x: bool, need_w: bool) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        return gemm.backward(x, weight, kmap, grad_out, need_x, need_w)

    def conv_bn(self, x: torch.Tensor, weight: torch.Tensor, kmap: KernelMap, scale: torch.Tensor,
                shift: torch.Tensor, residual: torch.Tensor | None, relu: bool) -> torch.Tensor | None:
        return None

    def filter_points(self, points: torch.Tensor, min_range: float) -> torch.Tensor | None:
        return None


class Native(TorchOps):
    """The backend in the native library (CPU): int32 sites, int32 or int64 keys, float32 points
    and convs; anything else runs on the TorchOps twin."""

    name = "native"

    def packer(self, coords: torch.Tensor) -> CoordPacker:
        if coords.shape[0] == 0 or coords.dtype != torch.int32:
            return super().packer(coords)
        return CoordPacker(*native.bounds(coords), coords.device)

    def pack_keys(self, coords: torch.Tensor, packer: CoordPacker) -> tuple[torch.Tensor, bool]:
        return native.pack_keys(coords, packer.lo, packer.place, packer.dtype)

    def unique_inverse(self, keys: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if keys.dtype not in (torch.int32, torch.int64):
            return super().unique_inverse(keys)
        return native.unique_inverse(keys)

    def bin_order(self, keys: torch.Tensor, bins: int) -> tuple[torch.Tensor, torch.Tensor]:
        if keys.dtype not in (torch.int32, torch.int64):
            return super().bin_order(keys, bins)
        return native.bin_order(keys, bins)

    def voxelize(self, points: torch.Tensor, voxel_size: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        if points.dtype == torch.float32:
            voxels = native.voxelize(points, voxel_size)
            if voxels is not None:
                return voxels  # else a value is not finite or too far out: the torch path says which
        return super().voxelize(points, voxel_size)  # its unique keys natively

    def coarsen(self, coords: torch.Tensor, packer: CoordPacker, factor: int) -> Grid:
        coarse = packer.coarsened(factor)
        return _grid(native.Coarsening(coords, factor, coarse.lo, coarse.place).run(), coarse)

    def submanifold(self, maps: MapCache, stride: int, kernel_size: int, dilation: int) -> KernelMap:
        packer, keys, order = maps.keys(stride)
        if order is not None:  # rows out of key order: the half table, which maps the pairs back to them
            return super().submanifold(maps, stride, kernel_size, dilation)
        # row lists by one merge walk per kernel column; with a 3x3x3 map the stride-2 grid too
        # (the torch path reads the map off it; a stride-2 conv needs it), coarsened on one thread
        # while the others walk
        job = coarse = None
        if (kernel_size, dilation) == (3, 1) and not maps.has_coarse(stride, 2):
            coarse = packer.coarsened(2)
            job = native.Coarsening(maps.coords(stride), 2, coarse.lo, coarse.place)
        kmap = map_from_rows(search_rows(keys, packer, kernel_size, dilation, job), kernel_size, self)
        if job is not None:
            maps.add_coarse(stride, 2, _grid(job, coarse))
        return kmap

    def transpose_table(self, table: torch.Tensor, n_in: int) -> torch.Tensor:
        return native.transpose_table(table, n_in)

    def compact_half(self, half: torch.Tensor) -> tuple[list[int], torch.Tensor, torch.Tensor]:
        return native.compact_half(half)

    def conv_forward(self, x: torch.Tensor, weight: torch.Tensor, kmap: KernelMap) -> torch.Tensor:
        if x.dtype == weight.dtype == torch.float32:
            return native.list_conv(x, kmap.row_lists(), weight)
        return super().conv_forward(x, weight, kmap)

    def conv_backward(self, x: torch.Tensor, weight: torch.Tensor, kmap: KernelMap, grad_out: torch.Tensor,
                      need_x: bool, need_w: bool) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        if grad_out.dtype == weight.dtype == torch.float32:  # the input gradient is the transposed conv
            grad_x = native.list_conv(grad_out, kmap.transposed().row_lists(), weight.transpose(1, 2)) if need_x else None
            grad_w = native.weight_grad(x, grad_out, kmap.offset_lists()) if need_w else None
            return grad_x, grad_w
        return super().conv_backward(x, weight, kmap, grad_out, need_x, need_w)

    def conv_bn(self, x: torch.Tensor, weight: torch.Tensor, kmap: KernelMap, scale: torch.Tensor,
                shift: torch.Tensor, residual: torch.Tensor | None, relu: bool) -> torch.Tensor | None:
        if x.dtype == weight.dtype == torch.float32:
            return native.list_conv(x, kmap.row_lists(), weight, scale, shift, residual, relu)
        return super().conv_bn(x, weight, kmap, scale, shift, residual, relu)

    def filter_points(self, points: torch.Tensor, min_range: float) -> torch.Tensor | None:
        return native.filter_points(points, min_range)


def _grid(job: native.Coarsening, packer: CoordPacker) -> Grid:
    """A coarsening the library ran, as coarsen returns it; `packer` is the coarse grid's."""
    coarse, keys, inverse, codes, lists = job.result()
    return packer, keys.to(packer.dtype), coarse, inverse, codes, lists


TORCH_OPS = TorchOps()
NATIVE = Native()


def backend_for(t: torch.Tensor) -> Backend:
    """The backend of a step on tensor `t`: Native for a CPU tensor while the library is on,
    else TorchOps."""
    return NATIVE if t.device.type == "cpu" and native.enabled() else TORCH_OPS
