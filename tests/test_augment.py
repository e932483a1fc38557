"""Augmentation: the yaw correction against closed-form road geometry, maps, seeding."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from lidarnav.data.augment import AugmentConfig, Augmenter, move_points, shift_correction, warp_map, yaw_correction
from lidarnav.data.routemap import ROUTE_CHANNEL, metres_to_pixels

L = 20.0


def drive_path(delta: float, road_curvature: float, step: float = 0.001, offset: float = 0.0) -> tuple[float, float, float]:
    """Drive L metres with curvature road + yaw_correction(s) + shift_correction(s), from (0, offset)
    with heading -delta to the road.

    Exact circular-arc steps in world coordinates; the road is the x axis (straight) or the
    circle of radius R through the origin, tangent to x, centred at (0, R).
    """
    x, y = 0.0, offset
    heading = -delta
    s_grid = np.arange(0.0, L, step) + step / 2
    kappa = road_curvature + yaw_correction(delta, s_grid, L) + shift_correction(offset, s_grid, L)
    for k in kappa:
        if abs(k) < 1e-12:
            x, y = x + step * math.cos(heading), y + step * math.sin(heading)
        else:
            new = heading + k * step
            x, y = x + (math.sin(new) - math.sin(heading)) / k, y - (math.cos(new) - math.cos(heading)) / k
            heading = new
    return x, y, heading


def test_correction_closed_form_values():
    delta = 0.1
    np.testing.assert_allclose(yaw_correction(delta, np.array([0.0, 10.0, 20.0, 25.0]), L), [0.02, 0.005, -0.01, 0.0])


@pytest.mark.parametrize("delta", [math.radians(10), math.radians(-4)])
def test_correction_returns_to_centre_on_a_straight_road(delta):
    x, y, heading = drive_path(delta, 0.0)
    assert abs(heading) < 1e-6  # exact: the integral of the correction cancels the heading error
    assert abs(y) < 0.02  # lateral offset back to the centre line (linearised condition)
    assert x == pytest.approx(L, abs=0.5)
    # without the correction the car ends far off the line
    assert abs(L * math.sin(delta)) > 0.5


@pytest.mark.parametrize("offset", [1.0, -0.6])
def test_shift_correction_returns_to_centre_on_a_straight_road(offset):
    np.testing.assert_allclose(shift_correction(offset, np.array([0.0, 10.0, 20.0, 25.0]), L),
                               [-6 * offset / L**2, 0.0, 6 * offset / L**2, 0.0])
    x, y, heading = drive_path(0.0, 0.0, offset=offset)
    assert abs(heading) < 1e-6 and abs(y) < 0.01 and x == pytest.approx(L, abs=0.1)
    x, y, heading = drive_path(math.radians(8), 0.0, offset=offset)  # both corrections add up
    assert abs(heading) < 1e-6 and abs(y) < 0.03


@pytest.mark.parametrize("radius", [50.0, -80.0])
def test_correction_returns_to_centre_on_an_arc(radius):
    delta = math.radians(10)
    x, y, heading = drive_path(delta, 1.0 / radius)
    # back on the circle of radius |R| about (0, R), and tangent to it
    offset = math.hypot(x, y - radius) - abs(radius)
    tangent = math.atan2(x, radius - y) if radius > 0 else math.atan2(-x, y - radius)
    assert abs(offset) < 0.05
    assert abs((heading - tangent + math.pi) % (2 * math.pi) - math.pi) < 0.01


def test_warp_map_moves_a_dot_like_the_world():
    shape, res = (64, 64), 80.0 / 64
    image = np.zeros((2, *shape), np.uint8)
    r, c = np.rint(metres_to_pixels(np.array(20.0), np.array(0.0), shape, res)).astype(int)  # 20 m ahead
    image[:, r, c] = 255
    warped = warp_map(image, math.pi / 2, (0.0, -5.0), res)  # rotate left 90 deg, then 5 m right
    rr, cc = np.argwhere(warped[0])[0]
    er, ec = metres_to_pixels(np.array(0.0), np.array(15.0), shape, res)  # (0, 20) - (0, 5)
    assert abs(rr - er) <= 1 and abs(cc - ec) <= 1


def test_route_points_move_with_the_map():
    shape, res = (64, 64), 80.0 / 64
    points = np.array([[20.0, 0.0], [10.0, -8.0], [-5.0, 12.5]])
    image = np.zeros((2, *shape), np.uint8)
    for x, y in points:
        r, c = np.rint(metres_to_pixels(np.array(x), np.array(y), shape, res)).astype(int)
        image[:, r, c] = 255
    angle, shift = 0.4, (1.5, -3.0)
    warped = warp_map(image, angle, shift, res)
    for x, y in move_points(points, angle, shift):  # every moved point lands on a lit pixel of the warped map
        r, c = np.rint(metres_to_pixels(np.array(x), np.array(y), shape, res)).astype(int)
        assert warped[0, r - 1:r + 2, c - 1:c + 2].max() == 255
    np.testing.assert_allclose(move_points(np.array([[20.0, 0.0]]), math.pi / 2, (0.0, -5.0)), [[0.0, 15.0]], atol=1e-12)


def test_augmenter_moves_route_points_and_hides_them_with_the_route():
    aug = Augmenter(0.2, np.arange(10.0), map_resolution=80 / 64)
    route = torch.tensor([[5.0 * i, 1.5] for i in range(8)])
    seen = hidden = 0
    for seed in range(200):
        for maneuver in (0, 1):
            s = {**sample(maneuver), "route": route}
            a = aug(s, np.random.default_rng(seed))
            gen = np.random.default_rng(seed)
            gen.uniform(0.95, 1.05)
            delta = gen.uniform(-math.radians(10), math.radians(10))
            angle, shift = delta + gen.normal(0.0, math.pi / 20), gen.normal(0.0, 3.0, size=2)
            blackout, drop = gen.random(2) < (0.25, 0.25)
            if maneuver == 0 and (blackout or drop):
                assert not a["route"].any()
                hidden += 1
            else:
                np.testing.assert_allclose(a["route"].numpy(), move_points(route.numpy(), angle, shift), atol=1e-5)
                seen += 1
    assert hidden > 50 and seen > 300 and a["route"].dtype == torch.float32
    assert a["map"][ROUTE_CHANNEL].max() == 255  # no stroke dropped by default
    strokeless = Augmenter(0.2, np.arange(10.0), map_resolution=80 / 64, config=AugmentConfig(route_stroke_drop_p=1.0))
    b = strokeless({**sample(1), "route": route}, np.random.default_rng(0))  # a turn: the points tell the route alone
    assert b["map"][ROUTE_CHANNEL].max() == 0 and b["map"][0].max() == 255 and b["route"].abs().max() > 10


def sample(maneuver: int, with_map: bool = True) -> dict:
    rng = np.random.default_rng(0)
    pts = torch.tensor(rng.uniform(-30, 30, size=(500, 4)), dtype=torch.float32)
    coords = torch.floor(pts[:, :3] / 0.2).to(torch.int32)
    out = {"coords": coords, "feats": pts, "y": torch.zeros(10), "maneuver": torch.tensor(maneuver)}
    if with_map:
        out["map"] = torch.full((2, 64, 64), 255, dtype=torch.uint8)
    return out


def test_augmenter_is_seeded_and_rotates_points():
    aug = Augmenter(0.2, np.arange(10.0), map_resolution=80 / 64)
    a = aug(sample(0), np.random.default_rng(7))
    b = aug(sample(0), np.random.default_rng(7))
    for key in ("coords", "feats", "y", "map"):
        assert torch.equal(a[key], b[key])
    gen = np.random.default_rng(7)
    scale, delta = gen.uniform(0.95, 1.05), gen.uniform(-math.radians(10), math.radians(10))
    np.testing.assert_allclose(a["y"].numpy(), yaw_correction(delta, np.arange(10.0)), atol=1e-7)
    # radii scale by `scale`, azimuths turn by delta; voxel coords agree with the new means
    src = sample(0)["feats"]
    assert a["feats"][:, :3].norm(dim=1).max() == pytest.approx(float(src[:, :3].norm(dim=1).max()) * scale, rel=1e-5)
    np.testing.assert_array_equal(a["coords"].numpy(), np.floor(a["feats"][:, :3].numpy() / 0.2))
    assert len(a["feats"]) == 500


def test_augmenter_shifts_points_sideways_with_the_correction():
    aug = Augmenter(0.2, np.arange(10.0), config=AugmentConfig(scale=(1.0, 1.0), max_yaw=0.0, max_shift=1.5))
    a = aug(sample(0, with_map=False), np.random.default_rng(3))
    gen = np.random.default_rng(3)
    gen.uniform(1.0, 1.0), gen.uniform(0.0, 0.0)
    lateral = gen.uniform(-1.5, 1.5)
    np.testing.assert_allclose(a["y"].numpy(), shift_correction(lateral, np.arange(10.0)), atol=1e-7)
    src = sample(0)["feats"]
    assert float(a["feats"][:, 1].mean()) == pytest.approx(float(src[:, 1].mean()) - lateral, abs=1e-4)


def test_map_dropout_only_on_lane_stable_frames():
    aug = Augmenter(0.2, np.arange(10.0), map_resolution=80 / 64, config=AugmentConfig(map_shift_std=0.0))
    blackouts = {0: 0, 1: 0}
    route_drops = {0: 0, 1: 0}
    n = 400
    for maneuver in (0, 1):
        for seed in range(n):
            m = aug(sample(maneuver), np.random.default_rng(seed))["map"]
            centre = m[:, 28:36, 28:36]  # survives any rotation of a full white map
            blackouts[maneuver] += int(centre.max() == 0)
            route_drops[maneuver] += int(centre[0].min() == 255 and centre[ROUTE_CHANNEL].max() == 0)
    assert blackouts[1] == 0 and route_drops[1] == 0
    # blackout p = 0.25; the route is seen dropped only when the map is not blacked out: 0.75 * 0.25
    assert abs(blackouts[0] / n - 0.25) < 0.07 and abs(route_drops[0] / n - 0.1875) < 0.06


def test_augmenter_needs_map_resolution_for_maps():
    with pytest.raises(ValueError, match="map_resolution"):
        Augmenter(0.2, np.arange(10.0))(sample(0), np.random.default_rng(0))
    out = Augmenter(0.2, np.arange(10.0))(sample(0, with_map=False), np.random.default_rng(0))
    assert "map" not in out
