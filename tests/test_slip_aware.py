"""Slip-aware odometry: the inflation law, its triggers, and its effect on NEES."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from tracker.core import runner, scenario
from tracker.core.scenario import ScenarioError
from tracker.core.state import BackendStep, Pose2D
from tracker.estimation.slip_aware import SlipAwareOdometry

ORIGIN = Pose2D(0.0, 0.0, 0.0)


def _hook(**odometry):
    sc = scenario.from_dict({"odometry": {"slip_aware": True, **odometry}})
    r, b = sc.robot.wheel_radius_m, sc.robot.wheelbase_m
    return sc, SlipAwareOdometry(sc, wheel_radius_m=r, wheelbase_m=b)


def _feed(sc, hook, d_left_ticks, d_right_ticks, gyro, n, start=0):
    """n steps of constant tick increments and gyro; returns scales and wheel travels."""
    r, b = sc.robot.wheel_radius_m, sc.robot.wheelbase_m
    dt = sc.sim.control_dt_s
    m = 2 * math.pi * r / sc.odometry.ticks_per_rev
    scales, travel = [], []
    for i in range(1, n + 1):
        step = BackendStep(robot=ORIGIN, target=ORIGIN,
                           encoder_left_ticks=start + i * d_left_ticks,
                           encoder_right_ticks=start + i * d_right_ticks, gyro_z_radps=gyro)
        dl, dr = d_left_ticks * m, d_right_ticks * m
        scales.append(hook.k_scale(step, (dr - dl) / b / dt))
        travel.append((dl, dr))
    return np.array(scales), np.array(travel)


def test_agreeing_encoders_and_gyro_leave_the_noise_alone():
    sc, hook = _hook()
    r, b, dt = sc.robot.wheel_radius_m, sc.robot.wheelbase_m, sc.sim.control_dt_s
    m = 2 * math.pi * r / sc.odometry.ticks_per_rev
    # A gentle left arc; the gyro reports exactly what the encoders say.
    gyro = (130 - 120) * m / b / dt
    scales, _ = _feed(sc, hook, 120, 130, gyro, 200)
    assert np.all(scales == 1.0)
    assert hook.n_gyro_steps == 0


def test_gyro_disagreement_adds_the_square_of_the_accumulated_heading_error():
    # The right wheel spins (its encoder says a turn), the chassis goes straight
    # (gyro 0): over the episode the heading variance added must equal (E)^2, with E
    # the accumulated encoder-minus-gyro heading, i.e. (E b)^2 of wheel variance.
    sc, hook = _hook()
    b, dt = sc.robot.wheelbase_m, sc.sim.control_dt_s
    k = sc.odometry.k_left_m
    scales, travel = _feed(sc, hook, 100, 160, 0.0, 50)
    nominal = k * np.abs(travel).sum(axis=1)
    added = float(np.sum((scales - 1.0) * nominal))
    r = sc.robot.wheel_radius_m
    m = 2 * math.pi * r / sc.odometry.ticks_per_rev
    e_heading = 50 * (60 * m / b / dt) * dt
    assert hook.n_gyro_steps == 50
    assert added == pytest.approx((e_heading * b) ** 2, rel=1e-9)
    # Inflation grows with the episode (the error adds up in one direction).
    assert np.all(np.diff(scales[1:]) > 0)


def test_innovation_trigger_holds_then_releases():
    # Straight-line wheelspin: encoders and gyro agree, only the innovation tells.
    sc, hook = _hook(slip_innovation_k_scale=25.0, slip_innovation_hold_s=0.2)
    scales, _ = _feed(sc, hook, 100, 100, 0.0, 5)
    assert np.all(scales == 1.0)
    hook.observe_nis(3.0)  # below the 99 % chi-square(2) quantile (9.21): nothing
    assert _feed(sc, hook, 100, 100, 0.0, 1, start=500)[0][0] == 1.0
    hook.observe_nis(50.0)
    hold = round(0.2 / sc.sim.control_dt_s)
    scales, _ = _feed(sc, hook, 100, 100, 0.0, hold + 3, start=600)
    assert np.all(scales[:hold] == 25.0) and np.all(scales[hold:] == 1.0)


def test_runner_builds_the_hook_from_the_scenario():
    base = scenario.from_dict({"duration_s": 4.0, "seed": 3})
    off = runner.run(base)
    assert np.all(off.table["odo_k_scale"][1:] == 1.0)
    assert "slip_aware_gyro_steps" not in off.metrics
    on = runner.run(scenario.with_overrides(base, {"odometry.slip_aware": True}))
    assert "slip_aware_gyro_steps" in on.metrics
    # Same world, same seed: the truth and the dead reckoning do not change.
    for col in ("robot_x_m", "robot_y_m", "odo_x_m", "odo_y_m"):
        np.testing.assert_array_equal(on.table[col], off.table[col])


def test_slip_keys_are_validated():
    with pytest.raises(ScenarioError, match=r"odometry.slip_gyro_gate_probability = 1.5: must be < 1"):
        scenario.from_dict({"odometry": {"slip_gyro_gate_probability": 1.5}})
    with pytest.raises(ScenarioError, match=r"odometry.slip_innovation_k_scale = 0.5: must be >= 1"):
        scenario.from_dict({"odometry": {"slip_innovation_k_scale": 0.5}})


def test_slip_aware_odometry_brings_nees_down_on_a_spin_out():
    # physics_spinout, first 5 s: the wheels spin up at the start; the nominal filter's
    # robot NEES is in the thousands, the slip-aware one's near its chi-square range.
    sc = scenario.load(Path(__file__).resolve().parent.parent / "scenarios" / "physics_spinout.toml")
    sc = scenario.with_overrides(sc, {"duration_s": 5.0})
    nominal = runner.run(sc, "physics").metrics
    aware = runner.run(scenario.with_overrides(sc, {"odometry.slip_aware": True}), "physics").metrics
    assert nominal["nees_robot_mean"] > 1000
    assert aware["nees_robot_mean"] < 30
    # Coverage measured 0.016 nominal, 0.108 aware: the inflation is a heuristic for slip
    # that is not white wheel noise, so it narrows the gap rather than closing it (it
    # read 0.2 higher while the propagation over-stated the vector variance; se2 tests).
    assert aware["ellipse95_coverage_robot"] > nominal["ellipse95_coverage_robot"] + 0.05
    assert aware["slip_aware_gyro_steps"] > 0
