"""lidarnav.sparse: a sparse 3D convolution engine in PyTorch (depends on torch alone).

Sites are exact integer coordinates; kernel maps are built on the tensor's device from exact
packed keys and cached per stride, so every conv of a level shares one; a custom backward reuses
them. Two backends run the index work and the convolutions (backend.py, which picks one per
step from the tensor): on CPU a small C++ library compiled on first use (native.py: merge walks
over the sorted keys, row-wise convolutions in registers); on CUDA, and wherever that library is
unavailable, torch ops (3x3x3 maps read off the next coarser grid's, gather-GEMM-scatter). See
conv.py for the semantics, reference.py for a naive engine to check against, and docs/engine.md.
"""

from . import native
from .backend import NATIVE, TORCH_OPS, Backend, backend_for
from .conv import SparseConv3d, SparseInverseConv3d, SubMConv3d, record_convs, sparse_conv
from .gemm import set_deterministic
from .kmap import KernelMap, kernel_offsets
from .nn import BatchNorm, GlobalAvgPool, GlobalMaxPool, ReLU, conv_bn, global_avg_pool, global_max_pool
from .tensor import MapCache, SparseTensor, sparse_collate, voxelize

__all__ = [
    "SparseTensor", "sparse_collate", "MapCache", "voxelize", "KernelMap", "kernel_offsets",
    "SubMConv3d", "SparseConv3d", "SparseInverseConv3d", "sparse_conv", "record_convs",
    "set_deterministic", "BatchNorm", "ReLU", "conv_bn", "GlobalAvgPool", "GlobalMaxPool",
    "global_avg_pool", "global_max_pool", "Backend", "backend_for", "NATIVE", "TORCH_OPS", "native",
]
