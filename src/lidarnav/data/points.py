"""Point preparation for the LiDAR network: range filter, then voxels.

Points within `min_range` metres of the sensor (3D distance) are the car itself and the ground
right under it; they are dropped, as are non-finite points. The rest are quantized with the
engine's voxelize: coords = floor(xyz / voxel_size), features = the mean point (x y z reflectance)
of each voxel.
"""

from __future__ import annotations

import numpy as np
import torch

from lidarnav.sparse import backend_for, voxelize

VOXEL_SIZE = 0.2  # m, the paper's quantization
MIN_RANGE = 3.0  # m


def filter_points(points: np.ndarray | torch.Tensor, min_range: float = MIN_RANGE) -> torch.Tensor:
    """Drop non-finite points and points closer than min_range (3D) to the origin; [N, C>=3] float32."""
    pts = torch.as_tensor(points, dtype=torch.float32)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"points must be [N, C >= 3] with x y z first, got shape {tuple(pts.shape)}")
    kept = backend_for(pts).filter_points(pts, min_range)  # None: the torch ops below
    if kept is not None:
        return kept
    x, y, z = pts[:, 0], pts[:, 1], pts[:, 2]
    # squared ranges (no square root); a sum is finite exactly when all of its terms are, so one
    # check covers every column (a squared range that overflows is dropped too)
    r2 = x * x + y * y + z * z
    total = r2
    for c in range(3, pts.shape[1]):  # a column at a time: a row sum over [N, C] is far slower
        total = total + pts[:, c]
    keep = (r2 >= min_range * min_range) & torch.isfinite(total)
    return pts.index_select(0, keep.nonzero().squeeze(1))  # faster than boolean-mask indexing


def prepare_points(
    points: np.ndarray | torch.Tensor, voxel_size: float = VOXEL_SIZE, min_range: float = MIN_RANGE
) -> tuple[torch.Tensor, torch.Tensor]:
    """Filter a scan and voxelize it: (coords int32 [M, 3], feats float32 [M, C] mean point per voxel)."""
    coords, feats, _ = voxelize(filter_points(points, min_range), voxel_size)
    return coords, feats
