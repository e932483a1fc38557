import math

import numpy as np
import pytest
import torch
from torch import nn

pytest.importorskip("open3d", reason="the simulator's ray caster (open3d) is not installed")

from lidarnav.data.labels import LabelConfig  # noqa: E402
from lidarnav.data.prepare import PrepareConfig  # noqa: E402
from lidarnav.deploy import Runtime  # noqa: E402
from lidarnav.eval.probe import probe  # noqa: E402
from lidarnav.sim.lidar import LidarConfig, LidarSensor  # noqa: E402
from lidarnav.sim.world import Material, World  # noqa: E402

WALL_Y = 6.0  # m left of the lane centre, which runs along +x


@pytest.fixture(scope="module")
def wall_world():
    """Flat ground and one long wall beside the lane: where a wall point appears in the sensor
    frame is known exactly for every pose."""
    ground = [(-300, -300, 0), (300, -300, 0), (300, 300, 0), (-300, 300, 0)]
    wall = [(-300, WALL_Y, 0), (300, WALL_Y, 0), (300, WALL_Y, 4), (-300, WALL_Y, 4)]
    verts = np.array(ground + wall, float)
    tris = np.array([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]])
    world = World.from_mesh(verts, tris, [Material.GROUND] * 2 + [Material.WALL] * 2)
    return world, LidarSensor(world, LidarConfig(azimuth_steps=500, drop_prob=0.0))


class WallReader(nn.Module):
    """x_0 from the wall voxels (above the sensor): `a` times their mean lateral coordinate plus
    `b` times the angle of the line through them. Moving the car left by d moves every wall point
    right by exactly d; turning it by psi turns the wall's line by exactly -psi."""

    def __init__(self, a: float, b: float):
        super().__init__()
        self.a, self.b = a, b

    def forward(self, lidar, route_map=None):
        x, y, z = lidar.feats[:, 0], lidar.feats[:, 1], lidar.feats[:, 2]
        on_wall = z > 0.0
        xw, yw = x[on_wall].double(), y[on_wall].double()
        slope = ((xw - xw.mean()) * (yw - yw.mean())).sum() / ((xw - xw.mean()) ** 2).sum()
        x0 = self.a * yw.mean() + self.b * torch.atan(slope)
        return x0.float().reshape(1, 1).expand(1, 5), None


def _runtime(a, b):
    return Runtime(WallReader(a, b), "none", PrepareConfig(labels=LabelConfig(k=5)))


def test_probe_gains_match_a_policy_whose_answer_is_known(wall_world):
    world, lidar = wall_world
    spots = [(0.0, 0.0, 0.0), (40.0, 0.0, 0.0)]
    centring = probe(_runtime(0.02, 0.0), world, lidar, spots)
    assert centring.centring_gain == pytest.approx(-0.02, rel=0.02)
    # a shifted scan moves the wall as a real offset does
    assert centring.shifted_centring_gain == pytest.approx(-0.02, rel=0.02)
    heading = probe(_runtime(0.0, 0.3), world, lidar, spots)
    assert heading.heading_gain == pytest.approx(-0.3, rel=0.02)
    assert heading.x0_yaw.shape == (2, 5) and np.all(np.diff(heading.x0_yaw, axis=1) < 0)
    assert abs(heading.centring_gain) < 1e-3  # an offset does not turn the wall's line


def test_probe_of_a_navigation_policy_needs_the_route(wall_world):
    world, lidar = wall_world
    runtime = _runtime(0.02, 0.0)
    runtime.uses_map = True
    with pytest.raises(ValueError, match="route"):
        probe(runtime, world, lidar, [(0.0, 0.0, 0.0)])


def test_probe_at_one_yaw_reads_the_offsets_and_gives_no_heading_slope(wall_world):
    world, lidar = wall_world
    result = probe(_runtime(0.02, 0.0), world, lidar, [(0.0, 0.0, 0.0)], yaws=[0.0])
    assert result.centring_gain == pytest.approx(-0.02, rel=0.02)
    assert math.isnan(result.heading_gain)
    assert result.to_json()["heading_gain"] is None  # valid JSON, not NaN
