"""Data-parallel training: two CPU processes on gloo give the gradients of one process on the whole batch."""

from __future__ import annotations

import datetime

import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from torch import nn

from lidarnav import sparse
from lidarnav.data.cache import collate
from lidarnav.models.policy import Policy, PolicyConfig
from lidarnav.train.config import TrainConfig
from lidarnav.train.distributed import (
    DistContext, SyncDenseBatchNorm, SyncSparseBatchNorm, shutdown, sync_batchnorm, unwrap, wrap,
)
from lidarnav.train.trainer import policy_loss, run_policy

CONFIG = PolicyConfig(backbone="fastlidarnet", map=True, head="hybrid", k=4, hidden=(32,))
LOSS = TrainConfig()
CPU = torch.device("cpu")


def _samples(seed: int = 0) -> list[dict]:
    """Four scans of different sizes (so per-process BatchNorm statistics differ) with maps and labels."""
    g = torch.Generator().manual_seed(seed)
    out = []
    for n in (900, 400, 1500, 250):
        coords = torch.randint(-40, 40, (n, 3), generator=g, dtype=torch.int32)
        coords[:, 2] %= 8  # a flat slab, as a scan is
        coords = torch.unique(coords, dim=0)
        feats = torch.randn(len(coords), 4, generator=g, dtype=torch.float64)
        out.append({"coords": coords, "feats": feats, "y": 0.02 * torch.randn(4, generator=g, dtype=torch.float64),
                    "maneuver": torch.tensor(0), "frame": torch.tensor(len(out)), "drive": "d",
                    "map": torch.randint(0, 256, (2, 32, 32), generator=g, dtype=torch.uint8)})
    return out


def _grads(model: nn.Module, samples: list[dict]) -> tuple[dict, dict]:
    batch = collate(samples)
    batch["map"] = batch["map"].double()
    loss = policy_loss(run_policy(model, batch, True, CPU), batch["y"], LOSS)
    loss.backward()
    inner = unwrap(model)
    grads = {n: p.grad.clone() for n, p in inner.named_parameters()}
    stats = {n: b.clone() for n, b in inner.named_buffers() if "running" in n}
    return grads, stats


def _worker(rank: int, world: int, init: str, state: dict, samples: list[dict], out: str) -> None:
    """Gradients of this process's share of the batch: through `wrap` (synced BatchNorm), then plain DDP."""
    torch.set_num_threads(1)
    # a peer that dies would leave the other waiting for gloo's default 30 min: fail fast instead
    dist.init_process_group("gloo", init_method=f"file://{init}", rank=rank, world_size=world,
                            timeout=datetime.timedelta(seconds=120))
    try:
        share = len(samples) // world
        mine = samples[rank * share:(rank + 1) * share]
        result = {name: _shard_grads(name, rank, world, state, mine) for name in ("synced", "plain")}
        if rank == 0:
            torch.save(result, out)
    finally:
        shutdown()  # the models are gone by now, as shutdown needs


def _shard_grads(name: str, rank: int, world: int, state: dict, mine: list[dict]) -> tuple[dict, dict]:
    policy = Policy(CONFIG).double()
    policy.load_state_dict(state)
    if name == "synced":
        model = wrap(policy, DistContext(rank, world, rank, CPU))
    else:
        model = nn.parallel.DistributedDataParallel(policy)
    return _grads(model, mine)


def test_two_gloo_processes_give_the_single_process_gradients(tmp_path):
    torch.manual_seed(0)
    reference = Policy(CONFIG).double()
    state = {k: v.clone() for k, v in reference.state_dict().items()}
    samples = _samples()
    want_grads, want_stats = _grads(reference.train(), samples)

    out = tmp_path / "rank0.pt"
    mp.spawn(_worker, args=(2, str(tmp_path / "init"), state, samples, str(out)), nprocs=2, join=True)
    runs = torch.load(out, weights_only=True)
    got_grads, got_stats = runs["synced"]
    assert got_grads.keys() == want_grads.keys()
    for name, g in want_grads.items():
        torch.testing.assert_close(got_grads[name], g, rtol=1e-9, atol=1e-12, msg=name)
    for name, s in want_stats.items():
        torch.testing.assert_close(got_stats[name], s, rtol=1e-9, atol=1e-12, msg=name)

    # without synced BatchNorm each process normalises by its own scans: the gradients differ
    plain_grads, _ = runs["plain"]
    worst = max(((plain_grads[n] - g).abs().max() / g.abs().max().clamp_min(1e-30)).item()
                for n, g in want_grads.items())
    assert worst > 1e-3


def test_sync_batchnorm_swaps_every_batchnorm_and_keeps_the_weights():
    torch.manual_seed(1)
    policy = Policy(CONFIG)
    for m in policy.modules():  # non-trivial statistics and affine weights
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            m.running_mean.uniform_(-1, 1)
            m.running_var.uniform_(0.5, 2)
            m.weight.data.uniform_(0.5, 2)
    samples = [{k: v.float() if k in ("feats", "y") else v for k, v in s.items()} for s in _samples(2)]
    batch = collate(samples)
    policy.eval()
    before = policy(batch["lidar"], batch["map"]).x
    keys = list(policy.state_dict())
    synced = sync_batchnorm(policy)
    kinds = [type(m) for m in synced.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    assert SyncSparseBatchNorm in kinds and SyncDenseBatchNorm in kinds
    assert all(k in (SyncSparseBatchNorm, SyncDenseBatchNorm) for k in kinds)
    assert not any(type(m) is sparse.BatchNorm or type(m) is nn.BatchNorm2d for m in synced.modules())
    assert list(synced.state_dict()) == keys and not synced.training
    torch.testing.assert_close(synced(batch["lidar"], batch["map"]).x, before, rtol=0, atol=0)
