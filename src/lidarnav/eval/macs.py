"""What a network costs: trainable parameters and multiply-accumulates (MACs) per forward.

The sparse convs' MACs are read off their kernel maps (sparse.record_convs: pairs x Cin x Cout);
the dense layers' (Linear, Conv2d, PointNet's per-point transforms) are counted from the shapes
they run on, by forward hooks.
"""

from __future__ import annotations

import torch
from torch import nn

from lidarnav import sparse
from lidarnav.models.pointnet import PointTransform


def count_parameters(module: nn.Module) -> int:
    """Trainable parameters."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


def count_macs(model: nn.Module, *inputs) -> dict[str, int]:
    """Multiply-accumulates of one forward of `model(*inputs)`: sparse convs (from their kernel
    maps), dense layers (from the shapes they ran on), and the total."""
    dense = [0]

    def hook(module, args, out):
        if isinstance(module, nn.Linear):
            dense[0] += out.numel() // module.out_features * module.in_features * module.out_features
        elif isinstance(module, nn.Conv2d):
            kh, kw = module.kernel_size
            dense[0] += out.numel() * module.in_channels // module.groups * kh * kw
        elif isinstance(module, PointTransform):
            feats, _, mats = args
            dense[0] += feats.shape[0] * mats.shape[1] * mats.shape[2]

    handles = [m.register_forward_hook(hook) for m in model.modules()
               if isinstance(m, (nn.Linear, nn.Conv2d, PointTransform))]
    try:
        with torch.no_grad(), sparse.record_convs() as layers:
            model(*inputs)
    finally:
        for h in handles:
            h.remove()
    conv = sum(layer["macs"] for layer in layers)
    return {"sparse": conv, "dense": dense[0], "total": conv + dense[0]}
