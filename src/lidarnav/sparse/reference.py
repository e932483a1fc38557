"""A naive sparse engine: the reference our engine is checked and timed against.

Kernel maps from a Python dict over site tuples, queried offset by offset for every site (the
CPU hash map of MinkowskiEngine 0.4), and convs as one gather, matmul and index_add per offset.
It is the baseline of the kernel ablation (`lidarnav bench`, eval.bench) and, in the tests, an
independent reference for pairs, MAC counts and whole networks: naive_engine(model) runs the
same weights on it and computes what our engine computes.
"""

from __future__ import annotations

import copy
import weakref
from typing import Callable

import torch
from torch import nn

from .conv import SparseConv3d, SparseInverseConv3d, SubMConv3d
from .kmap import kernel_offsets
from .tensor import SparseTensor

Pairs = list[tuple[torch.Tensor, torch.Tensor]]  # per offset: (input rows, output rows)


def _table(coords: torch.Tensor) -> tuple[list[tuple[int, ...]], dict[tuple[int, ...], int]]:
    sites = [tuple(c) for c in coords.tolist()]
    return sites, {s: i for i, s in enumerate(sites)}


def _pairs(queries: list[tuple[int, ...]], table: dict, offsets, scale: int, device) -> Pairs:
    """For each offset o and each query site p (row j), the input row of scale * p + o if present."""
    out = []
    for dx, dy, dz in offsets:
        ins, outs = [], []
        for j, (b, x, y, z) in enumerate(queries):
            i = table.get((b, scale * x + dx, scale * y + dy, scale * z + dz))
            if i is not None:
                ins.append(i)
                outs.append(j)
        out.append((torch.tensor(ins, dtype=torch.int64, device=device),
                    torch.tensor(outs, dtype=torch.int64, device=device)))
    return out


def naive_submanifold_pairs(coords: torch.Tensor, kernel_size: int, dilation: int = 1) -> Pairs:
    """Pairs of a submanifold conv over coords [N, 4]: output p reads input p + o_i."""
    sites, table = _table(coords)
    return _pairs(sites, table, kernel_offsets(kernel_size, dilation), 1, coords.device)


def naive_strided_pairs(coords: torch.Tensor, kernel_size: int, stride: int) -> tuple[torch.Tensor, Pairs]:
    """Output sites (unique floor(coords / stride) per item) and the pairs of output p reading
    input stride * p + o_i."""
    sites, table = _table(coords)
    coarse = sorted({(b, x // stride, y // stride, z // stride) for b, x, y, z in sites})
    out = torch.tensor(coarse, dtype=torch.int32, device=coords.device).reshape(-1, 4)
    return out, _pairs(coarse, table, kernel_offsets(kernel_size), stride, coords.device)


class NaiveConv(nn.Module):
    """A SubMConv3d or SparseConv3d run by the naive engine, sharing the original's weights.

    Maps live in `store`, shared by all naive convs of a model and keyed by the input's MapCache
    (as our engine caches them), so the convs of one level share one map per pass and a rerun on
    the same tensor reuses them.
    """

    def __init__(self, conv: SubMConv3d | SparseConv3d, store: weakref.WeakKeyDictionary):
        super().__init__()
        self.conv = conv
        self._maps = store

    def _cached(self, x: SparseTensor, build: Callable):
        key = (type(self.conv).__name__, x.stride, self.conv.kernel_size,
               getattr(self.conv, "dilation", None), getattr(self.conv, "stride", None))
        store = self._maps.setdefault(x.maps, {})
        if key not in store:
            store[key] = build()
        return store[key]

    def forward(self, x: SparseTensor) -> SparseTensor:
        conv = self.conv
        if isinstance(conv, SubMConv3d):
            coords = x.coords
            pairs = self._cached(x, lambda: naive_submanifold_pairs(x.coords, conv.kernel_size, conv.dilation))
            stride = x.stride
        else:
            coords, pairs = self._cached(x, lambda: naive_strided_pairs(x.coords, conv.kernel_size, conv.stride))
            stride = x.stride * conv.stride
        out = x.feats.new_zeros(coords.shape[0], conv.out_channels)
        for (ins, outs), w in zip(pairs, conv.weight):
            if ins.numel():
                out = out.index_add(0, outs, x.feats[ins] @ w)
        if conv.bias is not None:
            out = out + conv.bias
        return SparseTensor(out, coords, stride, x.batch_size, x.maps)


def naive_engine(model: nn.Module) -> nn.Module:
    """A copy of `model` whose sparse convs run on the naive engine (same weights and outputs).

    Submanifold and strided convs only: the inverse conv is not part of the networks ablated.
    """
    model = copy.deepcopy(model)
    convs = [(name, m) for name, m in model.named_modules() if isinstance(m, (SubMConv3d, SparseConv3d))]
    if any(isinstance(m, SparseInverseConv3d) for m in model.modules()):
        raise ValueError("the naive engine has no inverse conv")
    store: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
    for name, conv in convs:
        parent_name, _, attr = name.rpartition(".")
        setattr(model.get_submodule(parent_name) if parent_name else model, attr, NaiveConv(conv, store))
    return model
