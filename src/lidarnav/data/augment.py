"""Training-time augmentation of cached samples, seeded (the caller passes the generator).

For each sample, in the sensor frame (x forward, y left, z up):

- scale the points by s ~ U[0.95, 1.05]. The labels are kept: as in the paper this is point-cloud
  noise, not a change of road geometry.
- rotate the points about z by delta ~ U[-10, 10] deg and correct every label y_k so that the car
  returns to the centre line within L = 20 m (see `yaw_correction`).
- optionally (max_shift > 0, not in the paper; off by default) shift the points sideways by
  l ~ U[-max_shift, max_shift] m and correct the labels so that the car returns to the centre
  line within L (see `shift_correction`): the offsets a lane keeper must learn to undo, which
  the expert's logs hold only as small ones.
- map (when present): rotate by the same delta plus N(0, pi/20) (GPS heading noise) and shift by
  N(0, 3 m) in x and y (GPS position noise); then, on lane-stable frames only, black out the whole
  map with p = 0.25 and, independently, remove the route channel with p = 0.25 (on a turn the
  route is what decides the label, so it is never hidden there). The route points beside the
  map (routemap.MapConfig.route_points) move with it and are zeroed with it; with
  `route_stroke_drop_p` > 0 (not the paper's) the image's route channel is removed on any frame
  with that probability and the points kept, so that the route is told by the points alone and
  a policy learns to read them.

The points are re-voxelized after the transform, at the cache's voxel size.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from lidarnav.data.drive import MANEUVERS
from lidarnav.data.routemap import ROUTE_CHANNEL, metres_to_pixels, pixels_to_metres
from lidarnav.sparse import voxelize

LANE_STABLE = MANEUVERS.index("lane_stable")


@dataclass(frozen=True)
class AugmentConfig:
    """Ranges of the augmentation (the paper's values by default); angles in radians, lengths in m."""

    scale: tuple[float, float] = (0.95, 1.05)
    max_yaw: float = math.radians(10.0)
    return_distance: float = 20.0
    max_shift: float = 0.0
    map_shift_std: float = 3.0
    map_rotation_std: float = math.pi / 20
    map_blackout_p: float = 0.25
    route_drop_p: float = 0.25
    route_stroke_drop_p: float = 0.0


def yaw_correction(delta: float, offsets: np.ndarray, return_distance: float = 20.0) -> np.ndarray:
    """Curvature (1/m) to add to the labels at distances `offsets` after rotating the scene by delta.

    Rotating the scan by delta (counter-clockwise) shows the car what it would see were its heading
    psi = -delta off the road direction, on the centre line. Let the car's curvature relative to
    the road be a + b s for s in [0, L], zero after. In road coordinates (small angles, lateral
    offset l, heading error theta):

        theta(s) = psi + a s + b s^2 / 2,        l(s) = psi s + a s^2 / 2 + b s^3 / 6.

    Back on the centre line and parallel to it at s = L, theta(L) = l(L) = 0, gives
    a = -4 psi / L and b = 6 psi / L^2, so

        dy(s) = delta (4 / L - 6 s / L^2)   for s <= L,   0 beyond.

    The heading condition is exact on a straight road (theta is the integral of curvature); the
    offset condition is linearised (sin theta ~ theta), leaving under 2 cm at 10 deg, L = 20 m.
    On a road of curvature k the correction adds to the road's own curvature to first order in k l.
    """
    s = np.asarray(offsets, dtype=np.float64)
    length = float(return_distance)
    return np.where(s <= length, delta * (4.0 / length - 6.0 * s / length**2), 0.0)


def shift_correction(offset: float, offsets: np.ndarray, return_distance: float = 20.0) -> np.ndarray:
    """Curvature (1/m) to add to the labels at distances `offsets` for a car `offset` m left of
    the centre line, parallel to it (the scan shifted right by `offset`).

    As in `yaw_correction`, with l(0) = offset and theta(0) = 0: theta(L) = l(L) = 0 gives
    a = -6 l / L^2 and b = 12 l / L^3, so dy(s) = offset (12 s / L^3 - 6 / L^2) for s <= L, 0 beyond.
    """
    s = np.asarray(offsets, dtype=np.float64)
    length = float(return_distance)
    return np.where(s <= length, offset * (12.0 * s / length**3 - 6.0 / length**2), 0.0)


def warp_map(image: np.ndarray, angle: float, shift: tuple[float, float], resolution: float) -> np.ndarray:
    """Move a heading-up map [C, H, W] as the world moves in the sensor frame: p' = R(angle) p + shift.

    Nearest-neighbour resampling; pixels from outside the input are black.
    """
    _, height, width = image.shape
    rows, cols = np.mgrid[0:height, 0:width]
    x, y = pixels_to_metres(rows, cols, (height, width), resolution)
    c, s = math.cos(angle), math.sin(angle)
    x, y = x - shift[0], y - shift[1]
    src_r, src_c = metres_to_pixels(c * x + s * y, -s * x + c * y, (height, width), resolution)
    src_r, src_c = np.rint(src_r).astype(np.int64), np.rint(src_c).astype(np.int64)
    inside = (src_r >= 0) & (src_r < height) & (src_c >= 0) & (src_c < width)
    out = np.zeros_like(image)
    out[:, inside] = image[:, src_r[inside], src_c[inside]]
    return out


def move_points(points: np.ndarray, angle: float, shift: tuple[float, float]) -> np.ndarray:
    """Sensor-frame points [N, 2] moved as `warp_map` moves the map: p' = R(angle) p + shift."""
    c, s = math.cos(angle), math.sin(angle)
    p = np.asarray(points, dtype=np.float64)
    return np.stack([c * p[:, 0] - s * p[:, 1] + shift[0], s * p[:, 0] + c * p[:, 1] + shift[1]], axis=1)


class Augmenter:
    """Augment cached samples (dicts with coords, feats, y, maneuver and optionally map)."""

    def __init__(
        self,
        voxel_size: float,
        offsets: np.ndarray,
        map_resolution: float | None = None,
        config: AugmentConfig = AugmentConfig(),
    ) -> None:
        self.voxel_size = voxel_size
        self.offsets = np.asarray(offsets, dtype=np.float64)
        self.map_resolution = map_resolution
        self.config = config

    def __call__(self, sample: dict, rng: np.random.Generator) -> dict:
        """Return an augmented copy of `sample`; the draws come from rng, in a fixed order."""
        cfg = self.config
        scale = rng.uniform(*cfg.scale)
        delta = rng.uniform(-cfg.max_yaw, cfg.max_yaw)
        lateral = rng.uniform(-cfg.max_shift, cfg.max_shift) if cfg.max_shift > 0 else 0.0
        out = dict(sample)

        feats = sample["feats"].to(torch.float32).clone()
        c, s = math.cos(delta), math.sin(delta)
        rot = torch.tensor([[c, -s], [s, c]], dtype=torch.float32) * scale
        feats[:, :2] = feats[:, :2] @ rot.T
        feats[:, 2] *= scale
        feats[:, 1] -= lateral
        out["coords"], out["feats"], _ = voxelize(feats, self.voxel_size)

        y = (np.asarray(sample["y"], dtype=np.float64) + yaw_correction(delta, self.offsets, cfg.return_distance)
             + shift_correction(lateral, self.offsets, cfg.return_distance))
        out["y"] = torch.as_tensor(y, dtype=torch.float32)

        if "map" in sample:
            if self.map_resolution is None:
                raise ValueError("a sample has a map but the Augmenter was given no map_resolution")
            angle = delta + rng.normal(0.0, cfg.map_rotation_std)
            noise = rng.normal(0.0, cfg.map_shift_std, size=2)
            shift = (noise[0], noise[1] - lateral)
            image = warp_map(np.asarray(sample["map"]), angle, shift, self.map_resolution)
            lane_stable = int(sample["maneuver"]) == LANE_STABLE
            blackout, drop_route = lane_stable & (rng.random(2) < (cfg.map_blackout_p, cfg.route_drop_p))
            if blackout:
                image[:] = 0
            if drop_route:
                image[ROUTE_CHANNEL] = 0
            if "route" in sample:
                out["route"] = torch.zeros_like(sample["route"]) if blackout or drop_route else torch.as_tensor(
                    move_points(np.asarray(sample["route"]), angle, shift), dtype=torch.float32)
                if rng.random() < cfg.route_stroke_drop_p:
                    image[ROUTE_CHANNEL] = 0
            out["map"] = torch.as_tensor(image)
        return out
