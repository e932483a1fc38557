"""3 m filter and 0.2 m voxels on real KITTI scans, against an independent numpy computation."""

from __future__ import annotations

import contextlib
from pathlib import Path

import numpy as np
import pytest
import torch

from lidarnav.data.drive import Drive
from lidarnav.data.points import filter_points, prepare_points
from lidarnav.sparse import native

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


def numpy_voxels(points: np.ndarray) -> np.ndarray:
    """Unique floor(p / 0.2) of the points at least 3 m away, lexicographic (via packed int64 keys)."""
    keep = np.sqrt((points[:, :3] ** 2).sum(axis=1)) >= 3.0
    grid = np.floor(points[keep, :3] / np.float32(0.2)).astype(np.int64) + 2**20
    keys = np.unique((grid[:, 0] << 42) | (grid[:, 1] << 21) | grid[:, 2])
    return np.stack([keys >> 42, (keys >> 21) & (2**21 - 1), keys & (2**21 - 1)], axis=1) - 2**20


def test_dense_scan_gives_42011_voxels():
    path = DATA / "kitti_dense_scan" / "000000.bin"
    if not path.exists():
        pytest.skip(f"real KITTI data not present: {path}")
    scan = np.fromfile(path, dtype=np.float32).reshape(-1, 4)
    coords, feats = prepare_points(scan)
    assert coords.dtype == torch.int32 and feats.shape == (42_011, 4)
    np.testing.assert_array_equal(coords.numpy(), numpy_voxels(scan))


def test_raw_scans_voxel_counts_and_means():
    root = DATA / "kitti_raw_scans"
    if not root.exists():
        pytest.skip(f"real KITTI data not present: {root}")
    drive = Drive(root)
    for i in range(len(drive)):
        scan = drive.scan(i)
        coords, feats = prepare_points(scan)
        reference = numpy_voxels(scan)
        assert 18_000 <= len(coords) <= 24_500  # 18,196 (frame 0) .. 24,160 (frame 19)
        np.testing.assert_array_equal(coords.numpy(), reference)
    # the features are the mean point of each voxel (checked on the last scan)
    keep = np.linalg.norm(scan[:, :3], axis=1) >= 3.0
    kept = scan[keep]
    _, inverse = np.unique(np.floor(kept[:, :3] / np.float32(0.2)).astype(np.int64), axis=0, return_inverse=True)
    assert len(reference) == inverse.max() + 1
    sums = np.zeros((len(reference), 4))
    np.add.at(sums, inverse.ravel(), kept)
    means = sums / np.bincount(inverse.ravel())[:, None]
    np.testing.assert_allclose(feats.numpy(), means, atol=1e-4)


@pytest.mark.parametrize("torch_ops", [False, True], ids=["native", "torch-ops"])
def test_filter_drops_near_and_non_finite_points(torch_ops):
    with native.torch_ops_only() if torch_ops else contextlib.nullcontext():
        _check_filter()
    # both paths keep the same rows of a large cloud with points on the 3 m sphere
    g = torch.Generator().manual_seed(0)
    cloud = torch.randn(50000, 4, generator=g) * 4
    cloud[::7, :3] *= 3.0 / cloud[::7, :3].norm(dim=1, keepdim=True)
    cloud[::11, 3] = float("nan")
    fast = filter_points(cloud)
    with native.torch_ops_only():
        assert torch.equal(fast, filter_points(cloud))


def _check_filter():
    pts = np.array([[2.9, 0, 0, 1], [3.0, 0, 0, 1], [0, 2, 2.3, 1], [np.nan, 9, 0, 1], [9, 9, 9, np.inf], [-5, 0, 0, 0.5]], np.float32)
    kept = filter_points(pts)
    np.testing.assert_array_equal(kept.numpy(), pts[[1, 2, 5]])  # |(0, 2, 2.3)| = 3.05 m
    np.testing.assert_array_equal(filter_points(pts[:, :3]).numpy(), pts[[1, 2, 4, 5], :3])  # x y z only
    extra = np.concatenate([pts, np.array([[0], [0], [np.nan], [0], [0], [-np.inf]], np.float32)], 1)
    np.testing.assert_array_equal(filter_points(extra).numpy(), extra[[1]])  # every column is checked
    coords, feats = prepare_points(np.zeros((0, 4), np.float32))
    assert coords.shape == (0, 3) and feats.shape == (0, 4)
    with pytest.raises(ValueError, match="x y z"):
        filter_points(np.zeros((4, 2)))
