"""The sample cache read back: `SampleCache`, a torch Dataset over the shards `data.prepare` wrote
(the layout is in its docstring), and `collate`, which batches its samples."""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from lidarnav.data.augment import AugmentConfig, Augmenter
from lidarnav.data.drive import MANEUVERS
from lidarnav.data.prepare import CONFIG_FILE, SHARDS, PrepareConfig
from lidarnav.sparse import sparse_collate


class SampleCache(torch.utils.data.Dataset):
    """The samples of a cache as dicts: coords int32 [M, 3], feats float32 [M, C], y float32 [K],
    maneuver int64 [], frame int64 [], drive str, and map uint8 [2, S, S] when the drive had one.

    `maneuvers` keeps only samples of those labels (LiDAR-only models train on lane_stable).
    With `augment`, items are augmented (augment.py) by a generator seeded from (seed, epoch,
    index), so every worker and every rerun draws the same; call `set_epoch` between epochs.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        augment: AugmentConfig | None = None,
        seed: int = 0,
        maneuvers: Sequence[str] | None = None,
    ) -> None:
        self.root = Path(root)
        path = self.root / CONFIG_FILE
        if not path.exists():
            raise ValueError(f"{self.root} is not a sample cache (no {CONFIG_FILE}); run `lidarnav prepare` first")
        self.config = PrepareConfig.from_json(json.loads(path.read_text()))
        self.shards = sorted(p for p in (self.root / SHARDS).iterdir() if p.is_dir() and not p.name.startswith("."))
        wanted = None if maneuvers is None else {MANEUVERS.index(m) for m in maneuvers}
        index, kept = [], []
        for s, shard in enumerate(self.shards):
            codes = np.load(shard / "maneuver.npy")
            rows = [i for i in range(len(codes)) if wanted is None or int(codes[i]) in wanted]
            index.extend((s, i) for i in rows)
            kept.append(codes[rows])
        self.index = np.asarray(index, dtype=np.int64).reshape(-1, 2)
        # [len(self)] the maneuver label (index into MANEUVERS) of every sample
        self.maneuver_codes = np.concatenate(kept).astype(np.int64) if kept else np.zeros(0, np.int64)
        self.seed = seed
        # shared memory: set_epoch reaches DataLoader workers, persistent ones included
        self._epoch = torch.zeros((), dtype=torch.int64).share_memory_()
        self.augmenter = None
        if augment is not None:
            self.augmenter = Augmenter(self.config.voxel_size, self.config.labels.offsets, self.config.map.resolution, augment)
        self._arrays: dict[int, dict[str, np.ndarray]] = {}

    def __len__(self) -> int:
        return len(self.index)

    @property
    def epoch(self) -> int:
        return int(self._epoch)

    def set_epoch(self, epoch: int) -> None:
        """Draw new augmentations for the next epoch (call before iterating the DataLoader)."""
        self._epoch.fill_(epoch)

    def _shard(self, s: int) -> dict[str, np.ndarray]:
        if s not in self._arrays:  # opened lazily, so each DataLoader worker maps its own
            self._arrays[s] = {p.stem: np.load(p, mmap_mode="r") for p in self.shards[s].glob("*.npy")}
        return self._arrays[s]

    def __getitem__(self, i: int) -> dict:
        s, j = (int(v) for v in self.index[i])
        arrays = self._shard(s)
        a, b = arrays["offsets"][j], arrays["offsets"][j + 1]
        sample = {
            "coords": torch.from_numpy(arrays["coords"][a:b].astype(np.int32)),
            "feats": torch.from_numpy(arrays["feats"][a:b].astype(np.float32)),
            "y": torch.from_numpy(np.array(arrays["y"][j], dtype=np.float32)),
            "maneuver": torch.tensor(int(arrays["maneuver"][j])),
            "frame": torch.tensor(int(arrays["frame"][j])),
            "drive": self.shards[s].name.rsplit("-", 1)[0],
        }
        for key in ("map", "route"):
            if key in arrays:
                sample[key] = torch.from_numpy(np.array(arrays[key][j]))
        if self.augmenter is not None:
            sample = self.augmenter(sample, np.random.default_rng([self.seed, self.epoch, i]))
        return sample


def collate(batch: Sequence[dict]) -> dict:
    """Batch samples: lidar = SparseTensor (batch index first), y [B, K], maneuver [B], frame [B],
    drive (list), and map float32 [B, 2, S, S] in [0, 1] (and route float32 [B, P, 2]) when every
    sample has one."""
    with_map = sum("map" in s for s in batch)
    if with_map not in (0, len(batch)):
        raise ValueError(f"{with_map} of {len(batch)} samples have a map; prepare map and map-less drives into separate caches")
    out = {
        "lidar": sparse_collate([s["coords"] for s in batch], [s["feats"] for s in batch]),
        "y": torch.stack([s["y"] for s in batch]),
        "maneuver": torch.stack([s["maneuver"] for s in batch]),
        "frame": torch.stack([s["frame"] for s in batch]),
        "drive": [s["drive"] for s in batch],
    }
    if with_map:
        out["map"] = torch.stack([s["map"] for s in batch]).to(torch.float32) / 255.0
    if with_map and all("route" in s for s in batch):
        out["route"] = torch.stack([s["route"] for s in batch]).to(torch.float32)
    return out
