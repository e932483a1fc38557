import math
from dataclasses import replace

import numpy as np
import pytest

from lidarnav.data.drive import OXTS_FIELDS, format_oxts, parse_oxts_line
from lidarnav.data.labels import curvature
from lidarnav.data.osm import LocalProjection
from lidarnav.sim.sensors import GRAVITY, CoarseGps, ImuNoise, OxtsSensor, WheelOdometry
from lidarnav.sim.vehicle import Vehicle

PROJ = LocalProjection(48.41, 15.6)


def _circle_packets(seed, kappa=0.05, v=8.0, n=600, **kw):
    rng = np.random.default_rng(seed)
    sensor = OxtsSensor(PROJ, rng, **kw)
    car = Vehicle(speed=v, curvature=kappa)
    states, packets = [], []
    for _ in range(n):
        states.append(car.step(kappa, v))
        packets.append(sensor.packet(states[-1]))
    return sensor, states, np.array(packets)


def test_packet_has_the_30_fields_and_round_trips_the_text_format():
    _, _, p = _circle_packets(0, n=3)
    assert p.dtype.names == OXTS_FIELDS
    back = parse_oxts_line(format_oxts(p[1]))
    assert all(back[f] == p[1][f] for f in OXTS_FIELDS)


def test_packets_agree_with_the_vehicle_within_noise():
    sensor, states, p = _circle_packets(1, gps=CoarseGps(np.random.default_rng(9), sigma=0.0, jitter=0.0))
    x = np.array([s.x for s in states])
    y = np.array([s.y for s in states])
    yaw = np.array([s.yaw for s in states])
    gx, gy = PROJ.to_xy(p["lat"], p["lon"])
    np.testing.assert_allclose(gx, x, atol=1e-6)  # an exact GPS: only the projection round trip
    np.testing.assert_allclose(gy, y, atol=1e-6)
    dyaw = np.angle(np.exp(1j * (p["yaw"] - yaw)))
    assert np.abs(dyaw).max() < 5 * ImuNoise().attitude_std
    np.testing.assert_allclose(p["ve"], 8.0 * np.cos(yaw), atol=0.1)
    np.testing.assert_allclose(p["vn"], 8.0 * np.sin(yaw), atol=0.1)
    assert np.mean(p["al"]) == pytest.approx(8.0 ** 2 * 0.05, abs=0.02)
    assert np.mean(p["au"]) == pytest.approx(GRAVITY, abs=0.02)


def test_curvature_labels_from_packets_carry_noise_and_bias():
    sensor, _, p = _circle_packets(2)
    y = curvature(p["wz"], p["vf"])
    # the label is the driven 0.05 1/m, off by the gyro bias / speed, with scatter from the noise
    assert np.mean(y) == pytest.approx(0.05, abs=4 * ImuNoise().gyro_bias_std / 8.0)
    assert 0.5 * 0.003 / 8 < np.std(y) < 2.0 * 0.003 / 8
    _, _, again = _circle_packets(2)
    assert np.array_equal(again, p)  # seeded


def test_gps_error_wanders_slowly_and_stays_bounded():
    gps = CoarseGps(np.random.default_rng(3), sigma=12.0, tau=60.0, max_error=30.0, jitter=0.0)
    dt, n = 1.0, 20000
    err = np.array([gps.fix(0.0, 0.0, i * dt) for i in range(n)])
    radius = np.hypot(err[:, 0], err[:, 1])
    assert radius.max() <= 30.0 + 1e-9 and radius.max() > 25.0
    e = err[:, 0] - err[:, 0].mean()
    for lag in (1, 30, 60):  # the OU autocorrelation exp(-lag dt / tau)
        rho = np.dot(e[:-lag], e[lag:]) / np.dot(e, e)
        assert rho == pytest.approx(math.exp(-lag * dt / 60.0), abs=0.08)
    assert np.std(err[:, 0]) == pytest.approx(12.0, rel=0.25)
    with pytest.raises(ValueError):
        gps.fix(0.0, 0.0, 5.0)


def test_wheel_odometry_scale_and_noise():
    wheel = WheelOdometry(np.random.default_rng(4), scale_std=0.01, noise_std=0.05)
    m = np.array([wheel.measure(10.0) for _ in range(4000)])
    assert np.mean(m) == pytest.approx(10.0 * wheel.scale, abs=0.005)
    assert np.std(m) == pytest.approx(0.05, rel=0.1)
    assert wheel.measure(0.0) >= 0.0


def test_tilt_enters_the_accelerometers_and_bad_state_raises():
    rng = np.random.default_rng(5)
    quiet = ImuNoise(0, 0, 0, 0, 0, 0)
    sensor = OxtsSensor(PROJ, rng, noise=quiet, gps=CoarseGps(rng, sigma=0, jitter=0))
    car = Vehicle(speed=5.0)
    st = car.step(0.0, 5.0)
    p = sensor.packet(st, z=2.0, roll=0.1, pitch=0.05)
    assert p["ax"] == pytest.approx(-GRAVITY * math.sin(0.05))
    assert p["ay"] == pytest.approx(GRAVITY * math.sin(0.1))
    assert p["roll"] == 0.1 and p["pitch"] == 0.05 and p["wz"] == 0.0
    with pytest.raises(ValueError):
        sensor.packet(replace(st, speed=math.nan))
