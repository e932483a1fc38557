import math

import numpy as np
import pytest

from lidarnav.sim.vehicle import Vehicle, VehicleParams, arc_pose


def _circle(R, s):
    """Closed-form pose after arc length s on a left circle of radius R from the origin, heading +x."""
    return R * math.sin(s / R), R * (1.0 - math.cos(s / R)), s / R


@pytest.mark.parametrize("substeps", [1, 10])
def test_constant_curvature_follows_the_closed_form_arc(substeps):
    kappa, v = 0.08, 9.0
    car = Vehicle(VehicleParams(substeps=substeps), speed=v, curvature=kappa)
    for _ in range(200):
        st = car.step(kappa, v)
    x, y, yaw = _circle(1 / kappa, v * st.t)
    assert st.t == pytest.approx(20.0)
    assert (st.x, st.y) == pytest.approx((x, y), abs=1e-9)
    assert st.yaw == pytest.approx(yaw, abs=1e-12)
    assert st.distance == pytest.approx(v * 20.0) and st.yaw_rate == pytest.approx(kappa * v)


def test_accelerating_on_an_arc_covers_the_closed_form_distance():
    p = VehicleParams(max_accel=1.5)
    car = Vehicle(p, speed=2.0, curvature=-0.05)
    for _ in range(31):  # one frame of latency at 2 m/s, then 3 s at the acceleration limit
        st = car.step(-0.05, 20.0)
    s = 2.0 * 0.1 + 2.0 * 3.0 + 0.5 * 1.5 * 9.0
    x, y, yaw = _circle(-20.0, s)
    assert st.speed == pytest.approx(2.0 + 1.5 * 3.0)
    assert (st.x, st.y, st.yaw) == pytest.approx((x, y, yaw), abs=1e-9)


def test_straight_line_and_arc_pose_limit():
    assert arc_pose(1.0, 2.0, math.pi / 2, 0.0, 5.0) == pytest.approx((1.0, 7.0, math.pi / 2))
    assert arc_pose(0, 0, 0, 1e-12, 10.0) == pytest.approx((10.0, 0.0, 0.0), abs=1e-9)


def test_latency_rate_limit_and_curvature_limit():
    p = VehicleParams()
    car = Vehicle(p, speed=10.0)
    first = car.step(1.0, 10.0)  # beyond the limit; applied one frame late
    assert first.curvature == 0.0 and first.y == pytest.approx(0.0)
    deltas = []
    for _ in range(15):
        st = car.step(1.0, 10.0)
        deltas.append(math.atan(st.curvature * p.wheelbase))
    steps = np.diff([0.0] + deltas)
    assert steps.max() <= p.max_steer_rate * p.dt + 1e-12
    assert steps[0] == pytest.approx(p.max_steer_rate * p.dt)
    assert st.curvature == pytest.approx(p.max_curvature)


def test_a_command_within_the_steering_rate_is_logged_two_frames_later():
    # a frame's OXTS packet is read before its command; the latency holds the command one frame and
    # the wheels reach it within the next, so the curvature logged with frame j + 2 is frame j's
    # command: the lead (`Runtime(lead_s=0.2)`) that gives back a label's timing
    car = Vehicle(VehicleParams(), speed=5.0)
    commands = 0.1 * np.sin(0.1 * np.arange(80))  # at most 0.01 1/m a frame, within the rate limit
    logged = []
    for c in commands:
        logged.append(car.state.curvature)
        car.step(float(c), 5.0)
    np.testing.assert_allclose(logged[2:], commands[:-2], atol=1e-12)
    assert np.abs(np.asarray(logged[1:]) - commands[:-1]).max() > 0.005  # one frame is not enough


def test_speed_limits_and_no_reversing():
    car = Vehicle(VehicleParams(max_decel=4.0), speed=3.0)
    assert car.step(0.0, 0.0).speed == 3.0  # latency: still heading for 3 m/s
    speeds = [car.step(0.0, 0.0).speed for _ in range(10)]
    np.testing.assert_allclose(speeds[:7], 3.0 - 0.4 * np.arange(1, 8), atol=1e-12)
    assert speeds[7:] == [0.0, 0.0, 0.0]
    assert car.state.x == pytest.approx(3.0 * 0.1 + 3.0 ** 2 / (2 * 4.0))


def test_place_resets_pose_and_pending_commands():
    car = Vehicle(speed=5.0)
    car.step(0.2, 5.0)
    st = car.place(10.0, -3.0, 1.0, curvature=0.0)
    assert (st.x, st.y, st.yaw, st.curvature) == (10.0, -3.0, 1.0, 0.0)
    st = car.step(0.0, 5.0)  # the 0.2 command sent before the reset is gone
    assert st.curvature == 0.0 and st.yaw == pytest.approx(1.0)
    with pytest.raises(ValueError):
        car.step(math.nan, 5.0)
    with pytest.raises(ValueError):
        VehicleParams(wheelbase=0.0)
