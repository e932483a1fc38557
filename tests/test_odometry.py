import math

import numpy as np
import pytest

from lidarnav.deploy.odometry import OdometryEKF

R, V, DT = 20.0, 5.0, 0.1
W = V / R


def _circle(t):
    """Closed-form pose on a circle of radius R driven counter-clockwise from the origin, heading +x."""
    return R * math.sin(W * t), R * (1.0 - math.cos(W * t)), W * t


def _drive(ekf, seconds, rng, gyro_bias=0.0, gps_std=None, gps_every=10):
    errors = []
    for i in range(int(round(seconds / DT)) + 1):
        t = i * DT
        gps = None
        if gps_std is not None and i % gps_every == 0:
            x, y, _ = _circle(t)
            gps = (x + rng.normal(0, gps_std), y + rng.normal(0, gps_std))
        est = ekf.step(t, V + rng.normal(0, 0.05), W + gyro_bias + rng.normal(0, 0.005), gps)
        x, y, _ = _circle(t)
        errors.append(math.hypot(est.x - x, est.y - y))
    return est, np.array(errors)


def test_one_lap_matches_closed_form_circle():
    rng = np.random.default_rng(0)
    lap = 2 * math.pi * R / V
    est, _ = _drive(OdometryEKF(), lap, rng)
    x, y, yaw = _circle(est.t)
    assert est.d == pytest.approx(2 * math.pi * R, rel=0.01)
    assert math.hypot(est.x - x, est.y - y) < 1.0
    assert abs(est.yaw - yaw) < 0.02
    assert est.speed == pytest.approx(V, abs=0.15) and est.yaw_rate == pytest.approx(W, abs=0.01)


def test_gps_bounds_the_drift_of_a_biased_gyro():
    lap = 2 * math.pi * R / V
    dead, err_dead = _drive(OdometryEKF(), 5 * lap, np.random.default_rng(1), gyro_bias=0.01)
    fused, err_gps = _drive(OdometryEKF(gps_std=3.0), 5 * lap, np.random.default_rng(1),
                            gyro_bias=0.01, gps_std=3.0)
    assert err_dead[-1] > 10.0  # 0.01 rad/s of bias over 126 s: the dead-reckoned circle drifts
    assert err_gps[len(err_gps) // 2:].max() < 2.5
    assert fused.d == pytest.approx(dead.d, rel=0.01)


def test_motion_jacobian_matches_finite_differences():
    ekf = OdometryEKF()
    for w in (0.3, 1e-7):
        state = np.array([1.0, -2.0, 0.7, 4.0, w, 0.01])
        ekf.state, ekf.cov = state.copy(), np.eye(6)
        ekf._predict(0.5)
        analytic = ekf.cov - np.diag([ekf.slip_var * 2.0] * 2 + [0.0, ekf.accel_var * 0.5,
                                                               ekf.yaw_accel_var * 0.5,
                                                               ekf.bias_walk_var * 0.5])
        num = np.zeros((6, 6))
        for j in range(6):
            cols = []
            for sign in (1, -1):
                e = OdometryEKF()
                e.state, e.cov = state.copy(), np.eye(6)
                e.state[j] += sign * 1e-6
                e._predict(0.5)
                cols.append(e.state)
            num[:, j] = (cols[0] - cols[1]) / 2e-6
        np.testing.assert_allclose(analytic, num @ num.T, atol=1e-6)


def test_distance_never_decreases_and_bad_input_raises():
    ekf = OdometryEKF()
    ekf.step(0.0, 2.0, 0.0)
    ds = [ekf.step(0.1 * i, 2.0, 0.0, (0.0, 50.0) if i == 5 else None).d for i in range(1, 10)]
    assert np.all(np.diff(ds) >= 0)
    with pytest.raises(ValueError, match="back"):
        ekf.step(0.5, 1.0, 0.0)
    with pytest.raises(ValueError):
        ekf.step(2.0, math.nan, 0.0)
    ekf.reset()
    assert ekf.step(3.0, 1.0, 0.0).d == 0.0
