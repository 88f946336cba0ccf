"""One conformance suite, both worlds: driven directly through the Backend protocol.

Each backend gets the same wheel-level commands; both must agree on the kinematics
of a straight line and a spin in place, and each must be deterministic.
"""

import math

import numpy as np
import pytest

from tracker.core import scenario
from tracker.core.state import BackendStep, WheelCommand, WheelSpeeds
from tracker.worlds.backend import Backend, IdealBackend

SCENARIO = scenario.from_dict({
    "robot": {"x_m": 1.0, "y_m": -2.0, "theta_rad": 0.5},
    "target": {"x_m": 10.0, "y_m": 10.0, "theta_rad": 1.0},
    "physics": {"motor_torque_limit_Nm": 0.3},
})
STILL = WheelSpeeds(0.0, 0.0)


def _physics(sc, rng):
    from tracker.worlds.physics import MujocoBackend

    return MujocoBackend(sc, rng)


FACTORIES = [pytest.param(IdealBackend, id="ideal"), pytest.param(_physics, id="physics")]


def _drive(backend: Backend, wheels: WheelSpeeds, n_steps: int) -> list[BackendStep]:
    steps = [backend.reset()]
    for _ in range(n_steps):
        steps.append(backend.step(WheelCommand(robot=wheels, target=STILL)))
    return steps


@pytest.mark.parametrize("make", FACTORIES)
def test_protocol_attributes_and_reset(make):
    backend = make(SCENARIO, np.random.default_rng(0))
    assert backend.name in ("ideal", "physics")
    assert backend.wheel_radius_m == pytest.approx(SCENARIO.robot.wheel_radius_m)
    assert backend.wheelbase_m == pytest.approx(SCENARIO.robot.wheelbase_m)
    assert backend.max_wheel_speed_radps > 0.0
    s0 = backend.reset()
    assert (s0.robot.x_m, s0.robot.y_m) == pytest.approx((1.0, -2.0), abs=1e-9)
    assert s0.robot.theta_rad == pytest.approx(0.5, abs=1e-9)
    assert (s0.target.x_m, s0.target.y_m, s0.target.theta_rad) == pytest.approx(
        (10.0, 10.0, 1.0), abs=1e-9)
    assert (s0.encoder_left_ticks, s0.encoder_right_ticks, s0.n_physics_steps) == (0, 0, 0)


@pytest.mark.parametrize("make", FACTORIES)
def test_straight_line(make):
    # 10 rad/s = 0.5 m/s for 2 s: 1 m along the initial heading (physics: less the
    # spin-up of the wheel PI, about 0.05 s, and ~0.2 % of rolling-radius shrink).
    backend = make(SCENARIO, np.random.default_rng(0))
    steps = _drive(backend, WheelSpeeds(10.0, 10.0), 100)
    start, end = steps[0].robot, steps[-1].robot
    dx, dy = end.x_m - start.x_m, end.y_m - start.y_m
    along = dx * math.cos(0.5) + dy * math.sin(0.5)
    across = -dx * math.sin(0.5) + dy * math.cos(0.5)
    assert along == pytest.approx(1.0, rel=0.05)
    assert abs(across) < 0.005
    assert abs(end.theta_rad - 0.5) < 0.005
    # Encoders: cumulative, quantised, and counting the wheels' travel.
    per_tick = 2 * math.pi * backend.wheel_radius_m / SCENARIO.odometry.ticks_per_rev
    for side in ("encoder_left_ticks", "encoder_right_ticks"):
        ticks = [getattr(s, side) for s in steps]
        assert all(isinstance(t, int) for t in ticks)
        assert all(b >= a for a, b in zip(ticks, ticks[1:], strict=False))
        assert ticks[-1] * per_tick == pytest.approx(along, rel=0.01)
    assert steps[-1].n_physics_steps == (SCENARIO.physics_steps_per_control
                                         if backend.name == "physics" else 0)


@pytest.mark.parametrize("make", FACTORIES)
def test_spin_in_place(make):
    # Wheels -w, +w: yaw rate r 2w / b = 0.05 * 10 / 0.3 = 1.667 rad/s, no translation.
    backend = make(SCENARIO, np.random.default_rng(0))
    steps = _drive(backend, WheelSpeeds(-5.0, 5.0), 50)  # 1 s
    start, end = steps[0].robot, steps[-1].robot
    assert math.hypot(end.x_m - start.x_m, end.y_m - start.y_m) < 0.01
    turned = math.remainder(end.theta_rad - start.theta_rad, 2 * math.pi)
    assert turned == pytest.approx(0.05 * 10 / 0.3 * 1.0, rel=0.05)
    assert steps[-1].gyro_z_radps == pytest.approx(0.05 * 10 / 0.3, rel=0.03)
    assert steps[-1].encoder_left_ticks < 0 < steps[-1].encoder_right_ticks


@pytest.mark.parametrize("make", FACTORIES)
def test_deterministic(make):
    wheels = [WheelSpeeds(8.0 + 3 * math.sin(0.1 * k), 12.0) for k in range(60)]

    def run():
        backend = make(SCENARIO, np.random.default_rng(42))
        out = [backend.reset()]
        out += [backend.step(WheelCommand(robot=w, target=WheelSpeeds(6.0, 7.0)))
                for w in wheels]
        return out

    a, b = run(), run()
    for sa, sb in zip(a, b, strict=True):
        assert (sa.robot, sa.target, sa.encoder_left_ticks, sa.encoder_right_ticks,
                sa.gyro_z_radps, sa.slip_left, sa.slip_right) == (
                sb.robot, sb.target, sb.encoder_left_ticks, sb.encoder_right_ticks,
                sb.gyro_z_radps, sb.slip_left, sb.slip_right)
        if sa.qpos is not None:
            assert np.array_equal(sa.qpos, sb.qpos)
    # ... and reset really resets: a second run on the same object repeats the first.
    backend = make(SCENARIO, np.random.default_rng(42))
    backend.reset()
    for w in wheels:
        backend.step(WheelCommand(robot=w, target=WheelSpeeds(6.0, 7.0)))
    assert backend.reset().robot == a[0].robot
