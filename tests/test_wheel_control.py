"""Wheel-speed control: twist <-> wheel speeds, and the PI design and law."""

import math

import numpy as np
import pytest

from tracker.core.state import Twist2D
from tracker.models.wheel_control import (
    PIGains,
    WheelPI,
    WheelPlant,
    design_wheel_pi,
    pi_loop,
    pi_step_response,
    twist_to_wheel_speeds,
    wheel_speeds_to_twist,
)

ct = pytest.importorskip("control")

# The default robot's plant as the compiled model gives it (tests/test_world.py
# checks wheel_plant against the model; these numbers are its output).
PLANT = WheelPlant(inertia_kgm2=0.00387625, free_inertia_kgm2=0.00075,
                   damping_Nms_per_rad=0.005, torque_limit_Nm=0.6)
PERIOD_S = 0.002


def test_twist_round_trip_and_saturation_keeps_turn_radius():
    geo = {"wheel_radius_m": 0.05, "wheelbase_m": 0.3}
    w = twist_to_wheel_speeds(Twist2D(1.0, 0.5), **geo)
    back = wheel_speeds_to_twist(w, **geo)
    assert (back.v_mps, back.omega_radps) == pytest.approx((1.0, 0.5))
    sat = twist_to_wheel_speeds(Twist2D(3.0, 1.0), max_wheel_speed_radps=30.0, **geo)
    assert max(abs(sat.left_radps), abs(sat.right_radps)) == pytest.approx(30.0)
    back = wheel_speeds_to_twist(sat, **geo)
    assert back.v_mps / back.omega_radps == pytest.approx(3.0)


def test_gains_place_the_poles():
    d = design_wheel_pi(PLANT, period_s=PERIOD_S, bandwidth_radps=30.0, damping_ratio=0.9)
    j, b = PLANT.inertia_kgm2, PLANT.damping_Nms_per_rad
    assert d.gains.kp_Nms_per_rad == pytest.approx(2 * 0.9 * 30 * j - b)
    assert d.gains.ki_Nm_per_rad == pytest.approx(30**2 * j)
    assert d.gains.period_s == PERIOD_S and d.gains.torque_limit_Nm == 0.6


def test_design_step_response_and_margins():
    d = design_wheel_pi(PLANT, period_s=PERIOD_S)
    assert 0.05 < d.settling_time_s < 0.3
    assert d.rise_time_s < d.settling_time_s
    assert 0.0 < d.overshoot_pct < 20.0     # the PI zero adds overshoot to zeta = 0.9
    assert d.phase_margin_deg > 60.0
    # Gain margin at the Nyquist frequency, where the ZOH loop reaches -180 deg:
    # 1 / |L(-1)|, about (2 J / T) / (Kp + Ki T / 2) for J >> b T.
    j, t, g = PLANT.inertia_kgm2, PERIOD_S, d.gains
    assert d.gain_margin_db == pytest.approx(
        20 * math.log10(2 * j / t / (g.kp_Nms_per_rad + g.ki_Nm_per_rad * t / 2)), abs=0.2)
    assert d.gain_margin_db > 20.0
    # A fully slipping tyre (wheel inertia alone, ~5x less): the loop still holds.
    assert d.free_wheel_stable and d.free_wheel_phase_margin_deg > 45.0
    assert 6.0 < d.free_wheel_gain_margin_db < d.gain_margin_db
    info = d.as_dict()
    assert {"settling_time_s", "overshoot_pct", "phase_margin_deg", "gains_kp_Nms_per_rad",
            "plant_inertia_kgm2"} <= set(info)


def test_the_law_that_runs_is_the_designed_loop():
    # WheelPI on the exact ZOH plant reproduces python-control's closed-loop step.
    d = design_wheel_pi(PLANT, period_s=PERIOD_S)
    _, closed = pi_loop(PLANT, d.gains)
    n = 150
    t = np.arange(n) * PERIOD_S
    _, y_ref = ct.step_response(closed, timepts=t)
    a = math.exp(-PLANT.damping_Nms_per_rad * PERIOD_S / PLANT.inertia_kgm2)
    g = (1 - a) / PLANT.damping_Nms_per_rad
    pi, w, y = WheelPI(d.gains, 1), 0.0, []
    for _ in range(n):
        y.append(w)
        (tau,) = pi.update([1.0], [w])   # a 1 rad/s step: far from the torque limit
        w = a * w + g * tau
    np.testing.assert_allclose(y, np.squeeze(y_ref), atol=1e-9)


def test_anti_windup_limits_overshoot_after_saturation():
    d = design_wheel_pi(PLANT, period_s=PERIOD_S)
    a = math.exp(-PLANT.damping_Nms_per_rad * PERIOD_S / PLANT.inertia_kgm2)
    g = (1 - a) / PLANT.damping_Nms_per_rad

    def peak(pi_update):
        w, top = 0.0, 0.0
        for _ in range(1000):
            tau = pi_update(w)
            assert abs(tau) <= 0.6 + 1e-12
            w = a * w + g * tau
            top = max(top, w)
        return top, w

    pi = WheelPI(d.gains, 1)
    top, final = peak(lambda w: pi.update([40.0], [w])[0])
    integral = [0.0]

    def naive(w):  # the same PI, integrating regardless of saturation
        e = 40.0 - w
        integral[0] += PERIOD_S * e
        u = d.gains.kp_Nms_per_rad * e + d.gains.ki_Nm_per_rad * integral[0]
        return min(0.6, max(-0.6, u))

    naive_top, _ = peak(naive)
    assert final == pytest.approx(40.0, abs=0.01)
    assert top - 40.0 < 0.1 * (naive_top - 40.0)
    assert top < 40.0 * 1.05


def test_reset_clears_the_integral():
    pi = WheelPI(PIGains(kp_Nms_per_rad=0.1, ki_Nm_per_rad=1.0, period_s=0.01,
                         torque_limit_Nm=1.0), 2)
    first = pi.update([1.0, -1.0], [0.0, 0.0])
    pi.update([1.0, -1.0], [0.0, 0.0])
    pi.reset()
    assert pi.update([1.0, -1.0], [0.0, 0.0]) == first


def test_unstable_design_is_refused():
    with pytest.raises(ValueError, match="unstable at period 0.05 s"):
        design_wheel_pi(PLANT, period_s=0.05, bandwidth_radps=200.0)
    with pytest.raises(ValueError, match="must be > 0"):
        design_wheel_pi(PLANT, period_s=0.0)


def test_plant_comes_from_the_compiled_model():
    world = pytest.importorskip("tracker.worlds.physics")
    from tracker.core import scenario

    plant = world.wheel_plant(world.compile_model(scenario.Scenario()))
    assert plant.inertia_kgm2 == pytest.approx(PLANT.inertia_kgm2, rel=1e-6)
    assert plant.free_inertia_kgm2 == pytest.approx(PLANT.free_inertia_kgm2, rel=1e-6)
    assert plant.damping_Nms_per_rad == PLANT.damping_Nms_per_rad
    assert plant.torque_limit_Nm == 0.6


def test_step_response_for_the_report():
    d = design_wheel_pi(PLANT, period_s=PERIOD_S)
    t, y = pi_step_response(d)
    assert t.shape == y.shape and t[-1] == pytest.approx(3 * d.settling_time_s, abs=PERIOD_S)
    assert y.max() == pytest.approx(1 + d.overshoot_pct / 100, rel=1e-6)
    assert y[-1] == pytest.approx(1.0, abs=0.02)
