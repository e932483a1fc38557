"""lidarnav.sparse: a sparse 3D convolution engine in PyTorch (depends on torch alone).

Sites are exact integer coordinates; kernel maps are built on the tensor's device from exact
packed keys and cached per stride, so every conv of a level shares one; a custom backward reuses
them. On CPU the index work and the convolutions run in a small C++ library compiled on first use
(native.py: merge walks over the sorted keys, row-wise convolutions in registers); on CUDA, and
wherever that library is unavailable, the same steps run as torch ops (3x3x3 maps read off the
next coarser grid's, gather-GEMM-scatter). See conv.py for the semantics.
"""

from . import native
from .conv import SparseConv3d, SparseInverseConv3d, SubMConv3d, count_macs, set_deterministic, sparse_conv
from .coords import voxelize
from .kmap import KernelMap, kernel_offsets
from .nn import BatchNorm, GlobalAvgPool, GlobalMaxPool, ReLU, conv_bn, global_avg_pool, global_max_pool
from .tensor import MapCache, SparseTensor, sparse_collate

__all__ = [
    "SparseTensor", "sparse_collate", "MapCache", "voxelize", "KernelMap", "kernel_offsets",
    "SubMConv3d", "SparseConv3d", "SparseInverseConv3d", "sparse_conv", "count_macs",
    "set_deterministic", "BatchNorm", "ReLU", "conv_bn", "GlobalAvgPool", "GlobalMaxPool",
    "global_avg_pool", "global_max_pool", "native",
]
