"""Guidance laws: unit behaviour, and capture times against the closed forms.

Pure pursuit of a target on a straight line (speeds vP > vT, initial range r0, phi0 the
angle from the target's velocity to the pursuer->target line of sight): the quantity
vP r + vT r cos(phi) falls at exactly vP^2 - vT^2 per second, so capture (r = 0) comes at
T = r0 (vP + vT cos phi0) / (vP^2 - vT^2), and the range reaches a capture radius rc at
T_rc = [r0 (vP + vT cos phi0) - rc (vP + vT cos phi_c)] / (vP^2 - vT^2).
"""

import math

import numpy as np
import pytest

from tracker.core import runner, scenario
from tracker.core.scenario import GuidanceConfig
from tracker.models.guidance import Guidance


def chase(r0, psi0, v_p, v_t, th_t, *, dt, rc, law="pursuit", N=1.0, c=0.0, duration=100.0):
    """Truth-only run (no sensing, no filter), unlimited turn rate, robot aimed at the target."""
    sc = scenario.from_dict({
        "duration_s": duration,
        "sim": {"control_dt_s": dt, "capture_radius_m": rc},
        "physics": {"timestep_s": dt},
        "robot": {"x_m": 0.0, "y_m": 0.0, "theta_rad": psi0, "speed_mps": v_p,
                  "max_turn_rate_radps": math.inf},
        "target": {"x_m": r0 * math.cos(psi0), "y_m": r0 * math.sin(psi0), "theta_rad": th_t,
                   "speed_mps": v_t, "maneuver": "straight"},
        "guidance": {"law": law, "N": N, "c_rad": c},
        "sensor": {"enabled": False, "rate_hz": 1.0 / dt},
        "estimation": {"enabled": False},
    })
    return runner.run(sc)


def pursuit_time(r0, phi0, v_p, v_t, rc=0.0, phi_c=0.0):
    return (r0 * (v_p + v_t * math.cos(phi0)) - rc * (v_p + v_t * math.cos(phi_c))) / (
        v_p**2 - v_t**2)


GEOMETRIES = [  # r0 (m), psi0 (rad), vP, vT (m/s), target heading (rad)
    (10.0, 0.0, 1.0, 0.5, math.pi / 2),     # crossing
    (10.0, 0.0, 1.0, 0.5, 0.0),             # tail chase (phi0 = 0)
    (10.0, 0.0, 1.0, 0.5, math.pi),         # head on (phi0 = pi)
    (20.0, math.pi / 4, 4.0, 2.0, math.pi / 2),  # the seed's speeds
    (8.0, 1.0, 2.0, 1.5, 2.5),              # oblique, vT / vP = 0.75
]


@pytest.mark.parametrize("geom", GEOMETRIES, ids=["crossing", "tail", "head_on", "seed", "oblique"])
def test_pure_pursuit_capture_time_matches_closed_form(geom):
    r0, psi0, v_p, v_t, th_t = geom
    dt, rc = 0.002, 0.01
    res = chase(*geom, dt=dt, rc=rc)
    t = res.table
    assert res.metrics["captured"]
    phi0 = th_t - psi0
    phi_c = t["target_theta_rad"][-1] - t["los_rad"][-1]
    want = pursuit_time(r0, phi0, v_p, v_t, rc=t["range_m"][-1], phi_c=phi_c)
    # The discrete law aims at the line of sight of the step's start and holds it for dt:
    # the heading lags by O(dt), which delays capture by a measured 1.6 dt at most (at
    # dt = 0.01 and 0.001 alike); 2 dt bounds it. With the final range in the formula,
    # no sampling error of the capture instant enters.
    assert res.metrics["capture_time_s"] == pytest.approx(want, abs=2 * dt)
    # The r = 0 closed form, the capture radius accounted for to first order.
    assert res.metrics["capture_time_s"] == pytest.approx(
        pursuit_time(r0, phi0, v_p, v_t), abs=2 * dt + rc * (v_p + v_t) / (v_p**2 - v_t**2))


def test_pure_pursuit_invariant_falls_linearly_and_error_shrinks_with_dt():
    geom = GEOMETRIES[0]
    r0, psi0, v_p, v_t, th_t = geom
    errors = []
    for dt in (0.01, 0.001):
        res = chase(*geom, dt=dt, rc=0.01)
        t = res.table
        phi = t["target_theta_rad"] - t["los_rad"]
        inv = v_p * t["range_m"] + v_t * t["range_m"] * np.cos(phi)
        drift = inv - (inv[0] - (v_p**2 - v_t**2) * t["t_s"])
        errors.append(np.abs(drift).max())
    # O(dt) discretisation: ten times smaller step, about ten times smaller error.
    assert errors[1] < errors[0] / 5
    assert errors[1] < 5e-3


def collision_course_bound(r0, psi0, v_p, v_t, th_t, rc):
    """Earliest t with |p_T(t) - p_P(0)| - rc = vP t: no pursuer at vP can capture sooner."""
    p0 = np.array([r0 * math.cos(psi0), r0 * math.sin(psi0)])
    u = v_t * np.array([math.cos(th_t), math.sin(th_t)])
    roots = np.roots([u @ u - v_p**2, 2 * (p0 @ u) - 2 * v_p * rc, p0 @ p0 - rc**2])
    return min(r.real for r in roots if abs(r.imag) < 1e-12 and r.real > 0)


@pytest.mark.parametrize("geom", [GEOMETRIES[0], GEOMETRIES[3], GEOMETRIES[4],
                                  (10.0, 0.0, 1.0, 0.8, math.pi / 2)],
                         ids=["crossing", "seed", "oblique", "fast_target"])
def test_pn_captures_between_collision_course_bound_and_pure_pursuit(geom):
    r0, psi0, v_p, v_t, th_t = geom
    # rc must exceed half a step (vP dt / 2 = 0.02 m at the seed's 4 m/s), or a PN robot
    # that leads the target can step over it and orbit.
    dt, rc = 0.01, 0.05
    lower = collision_course_bound(*geom, rc)
    upper = pursuit_time(r0, th_t - psi0, v_p, v_t)
    times = {}
    for law, N in (("rate", 3.0), ("linear", 2.0), ("linear", 3.0), ("rate", 5.0)):
        # The linear law with c = (1 - N) psi0 starts aimed at the target, like the others:
        # theta - psi0 = N (psi - psi0), the integrated rate law.
        c = (1.0 - N) * psi0 if law == "linear" else 0.0
        res = chase(*geom, dt=dt, rc=rc, law=law, N=N, c=c)
        assert res.metrics["captured"], (law, N)
        times[(law, N)] = res.metrics["capture_time_s"]
        assert lower <= times[(law, N)] <= upper, (law, N, lower, times[(law, N)], upper)
    # A larger navigation constant leads more and captures sooner; the linear and rate
    # forms of N = 3 agree to a couple of steps.
    assert times[("rate", 5.0)] < times[("rate", 3.0)] < times[("linear", 2.0)]
    assert times[("linear", 3.0)] == pytest.approx(times[("rate", 3.0)], abs=3 * dt)


# ---- the laws, unit by unit ---------------------------------------------------------------


def make(law="linear", N=3.0, c=0.0, w_max=math.inf, dt=0.1):
    return Guidance(GuidanceConfig(law=law, N=N, c_rad=c), speed_mps=1.0,
                    max_turn_rate_radps=w_max, control_dt_s=dt)


def test_linear_law_heading_and_unwrapping_across_pi():
    g = make(N=2.5, c=0.1)
    assert g.heading_command(3.1) == pytest.approx(2.5 * 3.1 + 0.1)
    # psi crosses +pi to -pi + 0.05: the unwrapped psi keeps growing, so N psi does not jump.
    assert g.heading_command(-math.pi + 0.05) == pytest.approx(2.5 * (math.pi + 0.05) + 0.1)
    assert g.heading_command(3.1) == pytest.approx(2.5 * 3.1 + 0.1)


def test_linear_law_turns_at_most_max_rate_and_reaches_heading_with_unlimited_rate():
    g = make(N=1.0, w_max=2.0, dt=0.1)
    tw = g.command(robot_theta_rad=0.0, range_m=5.0, psi_rad=1.0, target_vel_mps=(0, 0))
    assert tw.v_mps == 1.0 and tw.omega_radps == 2.0
    g = make(N=1.0, dt=0.1)
    tw = g.command(robot_theta_rad=0.0, range_m=5.0, psi_rad=-1.0, target_vel_mps=(0, 0))
    assert tw.omega_radps == pytest.approx(-1.0 / 0.1)
    # The heading error is wrapped: from +3 rad to a command of -3 rad is 0.283 rad left.
    g = make(N=1.0, dt=1.0)
    tw = g.command(robot_theta_rad=3.0, range_m=5.0, psi_rad=-3.0, target_vel_mps=(0, 0))
    assert tw.omega_radps == pytest.approx(2 * math.pi - 6.0)


def test_pursuit_ignores_N_and_c():
    g = make(law="pursuit", N=7.0, c=2.0)
    assert g.heading_command(0.4) == pytest.approx(0.4)


def test_rate_law_is_N_times_los_rate():
    g = make(law="rate", N=4.0, w_max=math.inf)
    # Robot at the origin heading +x at 1 m/s, target 10 m north moving +x at 0.5 m/s:
    # r psi' = (vT - vR) . (-sin psi, cos psi) = (-0.5, 0) . (-1, 0) = 0.5.
    tw = g.command(robot_theta_rad=0.0, range_m=10.0, psi_rad=math.pi / 2,
                   target_vel_mps=(0.5, 0.0))
    assert tw.omega_radps == pytest.approx(4.0 * 0.05)
    g = make(law="rate", N=4.0, w_max=0.1)
    tw = g.command(robot_theta_rad=0.0, range_m=10.0, psi_rad=math.pi / 2,
                   target_vel_mps=(0.5, 0.0))
    assert tw.omega_radps == pytest.approx(0.1)


# ---- the frame-invariant reference and avoidance by the deviation constant ----------------


def test_initial_reference_measures_from_the_initial_geometry():
    g = Guidance(GuidanceConfig(N=3.0, c_rad=0.2, reference="initial"), speed_mps=1.0,
                 max_turn_rate_radps=math.inf, control_dt_s=0.1)
    # theta0 = 0.5 at psi0 = 1.0: the first command is theta0 + c.
    assert g.heading_command(1.0, 0.5) == pytest.approx(0.7)
    # Later calls: theta0 + N (psi - psi0) + c, whatever heading the robot has then.
    assert g.heading_command(1.1, 2.0) == pytest.approx(0.5 + 3.0 * 0.1 + 0.2)
    world = make(N=3.0, c=0.2)
    assert world.heading_command(1.0, 0.5) == pytest.approx(3.2)


def _avoider(law="linear", N=1.0, c=0.0, margin=0.3):
    from tracker.models.obstacles import Disc

    cfg = GuidanceConfig(law=law, N=N, c_rad=c, avoid_obstacles=True, safety_margin_m=margin)
    return Guidance(cfg, speed_mps=1.0, max_turn_rate_radps=math.inf, control_dt_s=0.1,
                    obstacles=(Disc(5.0, 0.0, 1.0),), footprint_radius_m=0.2)


def test_avoidance_steers_along_the_cone_edge_with_a_retuned_c():
    g = _avoider()
    # Target dead behind the pillar (psi = 0): pursuit's course is inside the cone of the
    # pillar grown by 0.2 + 0.3, half-angle asin(1.5 / 5); the nearer edges tie, left wins.
    half = math.asin(1.5 / 5.0)
    g.command(robot_theta_rad=0.0, range_m=10.0, psi_rad=0.0, target_vel_mps=(0, 0))
    assert g.mode == 1 and g.n_switches == 1
    assert g.heading_cmd_rad == pytest.approx(half)
    assert g.c_rad == pytest.approx(half)  # theta = N psi + c with N = 1, psi = 0
    # The side holds for the episode even when the course moves to the right half.
    g.command(robot_theta_rad=half, range_m=10.0, psi_rad=-0.05, target_vel_mps=(0, 0))
    assert g.heading_cmd_rad == pytest.approx(half)
    # A course outside the cone: tracking again, with the scenario's c.
    g.command(robot_theta_rad=half, range_m=10.0, psi_rad=half + 0.01, target_vel_mps=(0, 0))
    assert g.mode == 0 and g.n_switches == 2 and g.c_rad == 0.0
    assert g.heading_cmd_rad == pytest.approx(half + 0.01)
    # Leaving where the course crosses the edge: the command moves by the course's 0.01.
    assert g.max_switch_jump_rad == pytest.approx(0.01)


def test_avoidance_ignores_an_obstacle_beyond_the_target_and_clear_courses():
    g = _avoider()
    g.command(robot_theta_rad=0.0, range_m=3.0, psi_rad=0.0, target_vel_mps=(0, 0))
    assert g.mode == 0 and g.heading_cmd_rad == 0.0
    g.command(robot_theta_rad=0.0, range_m=10.0, psi_rad=0.5, target_vel_mps=(0, 0))
    assert g.mode == 0 and g.n_switches == 0


def test_avoidance_with_the_rate_law_uses_the_course_one_step_ahead():
    g = _avoider(law="rate", N=3.0)
    half = math.asin(1.5 / 5.0)
    tw = g.command(robot_theta_rad=0.0, range_m=10.0, psi_rad=0.0, target_vel_mps=(0, 0))
    assert g.mode == 1 and tw.omega_radps == pytest.approx(half / 0.1)


def test_avoidance_does_not_jump_across_the_cone_when_the_course_leaves_by_the_far_edge():
    g = _avoider()
    half = math.asin(1.5 / 5.0)
    g.command(robot_theta_rad=0.0, range_m=10.0, psi_rad=0.05, target_vel_mps=(0, 0))
    assert g.mode == 1 and g.heading_cmd_rad == pytest.approx(half)  # left edge is nearer
    # The course swings out past the right edge: still avoiding, on the left edge.
    g.command(robot_theta_rad=half, range_m=10.0, psi_rad=-half - 0.1, target_vel_mps=(0, 0))
    assert g.mode == 1 and g.heading_cmd_rad == pytest.approx(half)
    # Out through the chosen (left) edge: tracking, continuously.
    g.command(robot_theta_rad=half, range_m=10.0, psi_rad=half + 0.005, target_vel_mps=(0, 0))
    assert g.mode == 0 and g.max_switch_jump_rad == pytest.approx(0.005)
