"""Data-parallel training through torch.distributed: one process per GPU (or CPU), many nodes.

Start with torchrun, which sets RANK, WORLD_SIZE and LOCAL_RANK:

    torchrun --nproc-per-node 8 -m lidarnav.cli train --config paper --data CACHE --val VAL --out RUN
    torchrun --nnodes 4 --nproc-per-node 8 --rdzv-backend c10d --rdzv-endpoint HOST:29500 -m lidarnav.cli train ...

Each process reads its share of every epoch's samples (sampling.FrameSampler) and DDP averages the
gradients. BatchNorm statistics are summed over all processes (`sync_batchnorm`): with a per-GPU
batch of a few scans the map encoder's BatchNorm2d would otherwise see only those few images,
and synced statistics make the update the one a single process would take on the whole batch.
torch's own SyncBatchNorm takes dense GPU tensors only; ours works on any device and backend
(gloo on CPU included) and on the sparse engine's BatchNorm over SparseTensor features.
"""

from __future__ import annotations

import gc
import itertools
import os
from dataclasses import dataclass

import torch
import torch.distributed as dist
import torch.distributed.nn.functional as dist_fn
from torch import nn

from lidarnav import sparse


@dataclass(frozen=True)
class DistContext:
    """This process's place: rank among world_size, its local rank on the node, its device."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def is_main(self) -> bool:
        """Rank 0 writes checkpoints, logs and progress bars."""
        return self.rank == 0


def init_from_env(device: str | None = None) -> DistContext:
    """Join the process group torchrun describes (NCCL on CUDA, else gloo); a single process without it.

    `device` forces "cpu" or "cuda"; by default CUDA when available (one GPU per local rank).
    """
    use_cuda = torch.cuda.is_available() if device is None else device == "cuda"
    world = int(os.environ.get("WORLD_SIZE", "1"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    dev = torch.device("cuda", local) if use_cuda else torch.device("cpu")
    if use_cuda:
        torch.cuda.set_device(dev)
    if world == 1:
        return DistContext(device=dev)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if use_cuda else "gloo")
    return DistContext(dist.get_rank(), dist.get_world_size(), local, dev)


def shutdown() -> None:
    """Leave the process group, if any. Call it once the DistributedDataParallel models are gone:
    a DDP reducer that outlives the group ends it from its own destructor, which holds the GIL
    while it waits for gloo's worker threads, and a worker still releasing a finished job needs
    the GIL, so the process hangs at exit (now and then). Dropped here, the group is ended by its
    Python object, which releases the GIL first."""
    gc.collect()  # DDP modules can sit in reference cycles
    if dist.is_initialized():
        dist.destroy_process_group()


def _synced_batch_norm(bn: nn.modules.batchnorm._BatchNorm, feats: torch.Tensor) -> torch.Tensor:
    """BatchNorm of rows feats [N, C] with mean and variance over the rows of all processes.

    Sums (count, sum, sum of squares) are all-reduced with autograd, so the backward sums the
    statistics' gradients over processes too: with DDP's averaging the gradient is that of one
    process holding the whole batch.
    """
    c = feats.shape[1]
    local = torch.cat([feats.new_tensor([float(feats.shape[0])]), feats.sum(0), (feats * feats).sum(0)])
    total = dist_fn.all_reduce(local)
    n = total[0]
    if n.item() == 0:  # every process holds an empty tensor (a blackout batch): nothing to normalise
        return feats
    mean = total[1:c + 1] / n
    var = (total[c + 1:] / n - mean * mean).clamp_min(0.0)
    if bn.track_running_stats:
        with torch.no_grad():
            bn.num_batches_tracked += 1
            momentum = 1.0 / float(bn.num_batches_tracked) if bn.momentum is None else bn.momentum
            unbiased = var * (n / (n - 1)) if n.item() > 1 else var
            bn.running_mean.lerp_(mean.detach(), momentum)
            bn.running_var.lerp_(unbiased.detach(), momentum)
    out = (feats - mean) * torch.rsqrt(var + bn.eps)
    return out * bn.weight + bn.bias if bn.affine else out


def _synced(bn: nn.modules.batchnorm._BatchNorm) -> bool:
    return bn.training and dist.is_initialized() and dist.get_world_size() > 1


class SyncSparseBatchNorm(sparse.BatchNorm):
    """The sparse engine's BatchNorm with statistics over all processes (see `_synced_batch_norm`)."""

    def forward(self, x: sparse.SparseTensor) -> sparse.SparseTensor:
        if not _synced(self):
            return super().forward(x)
        return x.replace(_synced_batch_norm(self, x.feats))


class SyncDenseBatchNorm(nn.modules.batchnorm._BatchNorm):
    """BatchNorm1d/2d/3d on dense [B, C, ...] tensors with statistics over all processes."""

    def _check_input_dim(self, input: torch.Tensor) -> None:
        if input.dim() < 2:
            raise ValueError(f"expected at least 2D input, got {input.dim()}D")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not _synced(self):
            return super().forward(x)
        rows = x.transpose(0, 1).reshape(x.shape[1], -1).t()  # [B * spatial, C]
        out = _synced_batch_norm(self, rows)
        return out.t().reshape(x.shape[1], x.shape[0], *x.shape[2:]).transpose(0, 1)


def sync_batchnorm(module: nn.Module) -> nn.Module:
    """`module` with every BatchNorm (sparse and dense) replaced by its synced twin, weights kept."""
    if isinstance(module, (SyncSparseBatchNorm, SyncDenseBatchNorm)):
        return module
    if isinstance(module, nn.modules.batchnorm._BatchNorm):
        twin_type = SyncSparseBatchNorm if isinstance(module, sparse.BatchNorm) else SyncDenseBatchNorm
        twin = twin_type(module.num_features, module.eps, module.momentum, module.affine, module.track_running_stats)
        like = next(itertools.chain(module.parameters(), module.buffers()), None)
        if like is not None:
            twin.to(device=like.device, dtype=like.dtype)
        twin.load_state_dict(module.state_dict())
        return twin.train(module.training)
    for name, child in module.named_children():
        setattr(module, name, sync_batchnorm(child))
    return module


def wrap(model: nn.Module, ctx: DistContext) -> nn.Module:
    """The model on ctx.device; under several processes with synced BatchNorm inside DDP."""
    model = model.to(ctx.device)
    if ctx.world_size == 1:
        return model
    model = sync_batchnorm(model)
    ids = [ctx.device.index] if ctx.device.type == "cuda" else None
    return nn.parallel.DistributedDataParallel(model, device_ids=ids)


def unwrap(model: nn.Module) -> nn.Module:
    """The model inside a DDP wrapper (or the model itself)."""
    return model.module if isinstance(model, nn.parallel.DistributedDataParallel) else model
