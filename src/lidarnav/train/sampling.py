"""Which frames a training epoch reads: sample caches opened as one dataset, and `FrameSampler`."""

from __future__ import annotations

import math
import os
from collections.abc import Sequence

import numpy as np
import torch
from torch.utils.data import ConcatDataset, Dataset, Sampler

from lidarnav.data.augment import AugmentConfig
from lidarnav.data.cache import SampleCache
from lidarnav.data.drive import MANEUVERS
from lidarnav.data.prepare import PrepareConfig
from lidarnav.train.config import TrainConfig


def open_samples(paths: Sequence[str | os.PathLike], config: TrainConfig, augment: AugmentConfig | None,
                 limit: int = 0, turn_share: float = 0.0, rank: int = 0,
                 world_size: int = 1) -> tuple[Dataset, list[SampleCache], PrepareConfig, FrameSampler]:
    """The samples of caches `paths` (training's maneuvers only) and process `rank`'s sampler of
    `limit` > 0 of them an epoch (all with 0); with `turn_share`, that share of them turn frames.

    All caches must have been prepared alike, at the config's voxel size.
    """
    if not paths:
        raise ValueError("no sample caches given")
    # one seed stream per cache, so that equal indices of two caches draw different augmentations
    caches = [SampleCache(p, augment=augment, seed=config.seed * 1000 + j, maneuvers=config.train_maneuvers)
              for j, p in enumerate(paths)]
    prepare = caches[0].config
    for cache in caches[1:]:
        if cache.config != prepare:
            raise ValueError(f"{cache.root} was prepared with other settings than {caches[0].root}")
    if not math.isclose(prepare.voxel_size, config.voxel_size):
        raise ValueError(f"the caches hold {prepare.voxel_size} m voxels but the config asks for {config.voxel_size} m: "
                         f"prepare with --voxel-size {config.voxel_size} or --set voxel_size={prepare.voxel_size}")
    data: Dataset = caches[0] if len(caches) == 1 else ConcatDataset(caches)
    if len(data) == 0:
        raise ValueError(f"no samples of maneuvers {config.train_maneuvers} in {[str(p) for p in paths]}")
    if turn_share:
        turns = np.concatenate([c.maneuver_codes for c in caches]) == MANEUVERS.index("turn")
        groups = [np.flatnonzero(turns), np.flatnonzero(~turns)]
        counts = [min(round(turn_share * limit), len(groups[0])), 0]
        counts[1] = min(limit - counts[0], len(groups[1]))
    else:
        groups, counts = [np.arange(len(data))], [limit if 0 < limit < len(data) else len(data)]
    return data, caches, prepare, FrameSampler(groups, counts, config.seed, config.resample, rank, world_size)


def _evenly(n: int, k: int, phase: float = 0.0) -> np.ndarray:
    """k of the positions 0 .. n - 1, evenly spaced from the first to the last (all when k >= n);
    phase in [0, 1) moves them that share of a spacing on, the last wrapping round to the front."""
    if k >= n:
        return np.arange(n)
    if k <= 0:
        return np.zeros(0, np.int64)
    spacing = (n - 1) / max(k - 1, 1)
    return np.unique((np.linspace(0, n - 1, k) + phase * spacing).round().astype(np.int64) % n)


class FrameSampler(Sampler[int]):
    """This process's share of an epoch's frames, in a new order each epoch.

    `groups` are index arrays into the dataset (turn frames and the others, or all frames) and
    `counts` how many of each an epoch takes, evenly spaced over the group. With `resample` the
    spacing starts at a phase that moves on each epoch (golden-ratio steps), so successive epochs
    read different frames and many epochs read them all; without, every epoch reads the same
    frames. The order is shuffled by (seed, epoch); process `rank` of `world_size` takes every
    world_size-th frame from its rank (the remainder of a split is dropped).
    """

    GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0

    def __init__(self, groups: Sequence[np.ndarray], counts: Sequence[int], seed: int = 0, resample: bool = True,
                 rank: int = 0, world_size: int = 1) -> None:
        self.groups, self.counts = [np.asarray(g, dtype=np.int64) for g in groups], list(counts)
        self.seed, self.resample, self.rank, self.world_size = seed, resample, rank, world_size
        self.epoch = 0

    def frames(self, epoch: int) -> np.ndarray:
        """The dataset indices epoch `epoch` reads, sorted."""
        phase = (epoch * self.GOLDEN) % 1.0 if self.resample else 0.0
        return np.sort(np.concatenate([g[_evenly(len(g), k, phase)] for g, k in zip(self.groups, self.counts)]))

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return sum(self.counts) // self.world_size

    def __iter__(self):
        frames = self.frames(self.epoch)
        order = torch.randperm(len(frames), generator=torch.Generator().manual_seed(self.seed + self.epoch)).numpy()
        return iter(frames[order][self.rank:len(self) * self.world_size:self.world_size].tolist())
