"""A Velodyne HDL-64E model that ray-casts a `World` with Embree (open3d RaycastingScene).

Poses are the vehicle's, at the ground point under the sensor: either a tuple
(x, y, z_ground, yaw, pitch, roll) in world metres / radians, or a 4x4 world-from-vehicle matrix.
Angles follow the KITTI OXTS convention: yaw counter-clockwise from east (x), pitch positive nose
down (right-handed about the vehicle's left axis), roll positive left side up (about forward);
R = Rz(yaw) Ry(pitch) Rx(roll). The sensor sits `mount_height` (1.73 m, KITTI) above that point
along the vehicle's up axis. Scans come back in the sensor frame, KITTI velodyne convention
(x forward, y left, z up) as float32 [N, 4]: x, y, z, reflectance in [0, 1].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lidarnav.sim.world import World

# Upper block: 32 lasers, +2 to -8.33 deg in 1/3 deg steps; lower block: 32 lasers, -8.83 to -24.8
# deg in ~0.52 deg steps (HDL-64E S2 datasheet spacing, 26.8 deg vertical field of view).
HDL64E_ELEVATIONS_DEG = np.concatenate([np.linspace(2.0, -8.33, 32), np.linspace(-8.83, -24.8, 32)])


@dataclass(frozen=True)
class LidarConfig:
    elevations_deg: tuple[float, ...] = tuple(HDL64E_ELEVATIONS_DEG.tolist())
    azimuth_steps: int = 2000  # per revolution (0.18 deg, about 10 Hz HDL-64E)
    max_range: float = 120.0
    min_range: float = 0.9
    mount_height: float = 1.73
    range_noise: float = 0.02  # m, Gaussian along the ray
    drop_prob: float = 0.02  # returns lost at random
    # weaker returns are lost with probability 1 - intensity / min_intensity: dark asphalt
    # (reflectance 0.1) fades out beyond about 40 m, as on the real sensor
    min_intensity: float = 0.004
    grazing_cos: float = 0.02  # returns at incidence cosines below this (~1 deg) are lost
    intensity_noise: float = 0.1  # relative (log-normal) spread of the intensity
    threads: int = 0  # Embree threads, 0 = all cores


def pose_matrix(pose) -> np.ndarray:
    """4x4 world-from-vehicle matrix of a pose tuple (x, y, z, yaw, pitch, roll) or a 4x4 matrix."""
    p = np.asarray(pose, dtype=np.float64)
    if p.shape == (4, 4):
        m = p
    elif p.shape == (6,):
        x, y, z, yaw, pitch, roll = p
        cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
        m = np.eye(4)
        m[:3, :3] = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]]) @ \
            np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]]) @ np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
        m[:3, 3] = x, y, z
    else:
        raise ValueError(f"pose must be (x, y, z, yaw, pitch, roll) or 4x4, got shape {p.shape}")
    if not np.isfinite(m).all():
        raise ValueError("pose must be finite")
    return m


class LidarSensor:
    """HDL-64E ray caster over a world. `scan(pose, rng)` gives one revolution of returns."""

    def __init__(self, world: World, config: LidarConfig = LidarConfig()):
        import open3d as o3d

        self.world, self.config = world, config
        self._o3d = o3d
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(world.vertices, np.float32)),
                                  o3d.core.Tensor(np.ascontiguousarray(world.triangles, np.uint32)))
        self._reflectance = np.ascontiguousarray(world.reflectance, np.float32)
        el = np.radians(np.asarray(config.elevations_deg, np.float64))
        az = np.arange(config.azimuth_steps) * (2 * np.pi / config.azimuth_steps)
        e, a = np.meshgrid(el, az)  # azimuth-major: one firing of all lasers per step
        self.directions = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)],
                                   -1).reshape(-1, 3).astype(np.float32)
        self._axes = np.ascontiguousarray(self.directions.T)  # [3, R]: each axis contiguous, for the loops below

    @property
    def rays_per_scan(self) -> int:
        return len(self.directions)

    def sensor_matrix(self, pose) -> np.ndarray:
        """4x4 world-from-sensor matrix for a vehicle pose."""
        m = pose_matrix(pose).copy()
        m[:3, 3] += m[:3, 2] * self.config.mount_height
        return m

    def cast(self, pose, directions: np.ndarray | None = None):
        """Noise-free ray cast from the sensor: (range [R], triangle id [R], cos incidence [R]).

        `directions` are unit vectors in the sensor frame (default: the beam pattern); misses give
        range inf and triangle id -1.
        """
        axes = self._axes if directions is None else np.ascontiguousarray(
            np.asarray(directions, np.float32).reshape(-1, 3).T)
        m = self.sensor_matrix(pose).astype(np.float32)
        rays = np.empty((axes.shape[1], 6), np.float32)
        rays[:, :3] = m[:3, 3]
        # rotate with elementwise ops, not a BLAS matmul: BLAS worker threads keep spinning after
        # the call and take the cores from Embree's ray casting (a cast then costs twice as long).
        # One output column at a time, in place: no [R, 3] temporaries (5x faster).
        r = m[:3, :3]
        for k in range(3):
            col = rays[:, 3 + k]
            np.multiply(axes[0], r[k, 0], out=col)
            col += axes[1] * r[k, 1]
            col += axes[2] * r[k, 2]
        dw = rays[:, 3:]
        ans = self._scene.cast_rays(self._o3d.core.Tensor(rays), nthreads=self.config.threads)
        t = ans["t_hit"].numpy()
        prim = ans["primitive_ids"].numpy().astype(np.int64)
        hit = np.isfinite(t)
        prim[~hit] = -1
        cos = np.abs(np.einsum("ij,ij->i", ans["primitive_normals"].numpy(), dw))
        return t, prim, np.where(hit, cos, 0.0)

    def scan(self, pose, rng: np.random.Generator) -> np.ndarray:
        """One revolution: float32 [N, 4] (x, y, z, reflectance) in the sensor frame.

        Range noise, random drop, drop of weak and grazing returns and intensity noise are drawn
        from `rng`, so the same world, pose and rng state give the same bits.
        """
        c = self.config
        t, prim, cos = self.cast(pose)
        idx = np.flatnonzero((t >= c.min_range) & (t <= c.max_range))
        cos = cos[idx]
        inten = self._reflectance[prim[idx]] * cos * np.exp(rng.normal(0.0, c.intensity_noise, len(idx)))
        inten = np.minimum(inten, 1.0)
        keep = (rng.random(len(idx)) >= c.drop_prob) & (cos >= c.grazing_cos)
        keep &= inten >= rng.random(len(idx)) * c.min_intensity
        r = t[idx] + rng.normal(0.0, c.range_noise, len(idx)).astype(np.float32)
        # only the kept returns are built, one axis at a time (np.take on contiguous rows)
        kept, r = idx[keep], r[keep]
        out = np.empty((len(kept), 4), np.float32)
        for k in range(3):
            np.multiply(np.take(self._axes[k], kept), r, out=out[:, k])
        out[:, 3] = inten[keep]
        return out
