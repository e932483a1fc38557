"""Validating how well the variance flags failed scans: a corrupted copy of the validation
frames (`CorruptedScans`) and the AUROC of scores on it against the clean frames (`auroc`)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from torch.utils.data import Dataset

from lidarnav.data.faults import ScanFaultConfig, corrupt_scan
from lidarnav.data.points import prepare_points
from lidarnav.data.prepare import PrepareConfig


class CorruptedScans(Dataset):
    """Each sample of `base` with its scan corrupted by failure kinds[i % len(kinds)].

    The cached voxels (mean point x y z reflectance) stand in for the points; the corrupted
    scan is prepared as the runtime prepares one (range filter, voxels). Draws are seeded by
    (seed, i), so every validation sees the same corrupted set.
    """

    def __init__(self, base: Dataset, kinds: Sequence[str], prepare: PrepareConfig, seed: int = 0,
                 faults: ScanFaultConfig = ScanFaultConfig()) -> None:
        if not kinds:
            raise ValueError("no failure kinds to inject")
        self.base, self.kinds, self.prepare, self.seed, self.faults = base, tuple(kinds), prepare, seed, faults

    def __len__(self) -> int:
        return len(self.base)

    def kind(self, i: int) -> str:
        return self.kinds[i % len(self.kinds)]

    def __getitem__(self, i: int) -> dict:
        sample = dict(self.base[i])
        scan = corrupt_scan(sample["feats"].numpy(), self.kind(i), np.random.default_rng([self.seed, i]), self.faults)
        sample["coords"], sample["feats"] = prepare_points(scan, self.prepare.voxel_size, self.prepare.min_range)
        return sample


def auroc(positive: np.ndarray, negative: np.ndarray) -> float:
    """Area under the ROC curve of scores: P(positive > negative) + P(tie) / 2 (Mann-Whitney U)."""
    positive, negative = np.asarray(positive, np.float64).ravel(), np.asarray(negative, np.float64).ravel()
    if len(positive) == 0 or len(negative) == 0:
        raise ValueError("AUROC needs at least one positive and one negative score")
    if not (np.isfinite(positive).all() and np.isfinite(negative).all()):
        raise ValueError("AUROC scores must be finite")
    _, inverse, counts = np.unique(np.concatenate([positive, negative]), return_inverse=True, return_counts=True)
    mid_rank = np.cumsum(counts) - (counts - 1) / 2.0  # 1-based average rank of each distinct score
    u = mid_rank[inverse[: len(positive)]].sum() - len(positive) * (len(positive) + 1) / 2.0
    return float(u / (len(positive) * len(negative)))
