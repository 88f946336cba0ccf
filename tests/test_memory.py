"""The filter's model of its errors' memory (tracker.estimation.memory) and its use in
the single-run test (tracker.estimation.consistency.mean_test)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_consistency import kalman_memory, kalman_random_walk

from tracker.cli import SCENARIO_DIR
from tracker.core import scenario
from tracker.core.runner import run
from tracker.core.state import Pose2D
from tracker.estimation import consistency as cons
from tracker.estimation.aligned import AlignedEstimator, make_estimator
from tracker.estimation.ekf import JointEstimator
from tracker.estimation.invariant import InvariantEstimator
from tracker.estimation.memory import SPACING_S, ErrorMemory
from tracker.models import odometry
from tracker.models.sensing import Observation


def test_dead_reckoning_memory_is_the_random_walks_closed_form():
    # e_s = e_t + independent increments: C(s, t) = sqrt(P_t / P_s), so the rows' tau is
    # (1/n) sum_s sum_t min(P_s, P_t) / max(P_s, P_t), P_k = p0 + k q.
    n, dt, q, p0 = 1000, SPACING_S / 10, 1e-4, 1e-2  # a grid of 10 rows
    tau, spread = kalman_memory(n, measured=False, dt=dt, q=q, p0=p0).autocorrelation_times(
        slice(0, 1))
    pk = p0 + q * np.arange(n)
    ratio = np.minimum.outer(pk, pk) / np.maximum.outer(pk, pk)
    assert tau == pytest.approx(ratio.sum() / n, rel=0.03)
    assert spread == pytest.approx((ratio**2).sum() / n, rel=0.03)
    assert tau > 300  # a long memory: about 2 effective samples in 1000 rows


@pytest.mark.parametrize("measured, dt", [(False, SPACING_S / 10), (True, SPACING_S / 2)])
def test_model_memory_predicts_the_spread_of_run_means_over_trials(measured, dt):
    # For Gaussian errors Var(mean of w^2 over n rows) = 2 tau / n: 2000 seeded trials of
    # the same filter give the spread the model's tau must predict (the sample variance's
    # relative sd is about 5 % here; 0.85-1.18 is beyond 3 of them). The observed filter's
    # memory (about 30 rows) is resolved by a grid of 2 rows.
    n = 1000
    nees, _ = kalman_random_walk(2000, n, 1, measured=measured, seed=7)
    tau, _ = kalman_memory(n, measured=measured, dt=dt).autocorrelation_times(slice(0, 1))
    ratio = float(np.var(nees.mean(axis=1), ddof=1)) / (2.0 * tau / n)
    assert 0.85 < ratio < 1.18, (tau, ratio)


def test_a_memory_the_grid_does_not_resolve_comes_out_short_never_long():
    # The observed filter on a grid of 10 rows: 1 + S (tau_grid - 1) is short of the truth
    # (then the data's memory, the longer, decides), not longer than it.
    n = 1000
    nees, _ = kalman_random_walk(2000, n, 1, measured=True, seed=7)
    tau, _ = kalman_memory(n, measured=True, dt=SPACING_S / 10).autocorrelation_times(
        slice(0, 1))
    truth = float(np.var(nees.mean(axis=1), ddof=1)) * n / 2.0
    assert 0.6 * truth < tau < truth


def test_the_model_memory_judges_only_a_mean_below_the_dimension():
    rng = np.random.default_rng(3)
    w = rng.standard_normal((3, 2000))  # white: the data's memory is about one row
    for scale, verdict in ((0.5, "pessimistic"), (2.0, "optimistic")):
        v = scale * w
        nees = (v * v).sum(axis=0)
        plain = cons.mean_test(nees, 3, signed=v)
        with_model = cons.mean_test(nees, 3, signed=v, model_taus=(500.0, 300.0))
        assert plain.verdict == verdict and plain.n_eff > 1000
        if scale < 1:  # below: the longer memory (4 effective samples) decides
            assert with_model.n_eff == pytest.approx(4.0)
            assert with_model.p_value > plain.p_value
        else:  # above: the data's alone
            assert with_model.n_eff == plain.n_eff and with_model.verdict == verdict
    # a model memory shorter than the data's changes nothing
    nees = 0.5 * (w * w).sum(axis=0)
    assert (cons.mean_test(nees, 3, signed=np.sqrt(0.5) * w, model_taus=(1.0, 1.0)).n_eff
            == cons.mean_test(nees, 3, signed=np.sqrt(0.5) * w).n_eff)


# ---- the recorded transitions are the filters' -----------------------------------------

ROBOT0, TARGET0, SPEED = Pose2D(0.0, 0.0, 0.2), Pose2D(12.0, 8.0, 0.5), 1.2
# perturbation of the initial estimate (Cartesian layout: robot x, y, theta, target)
DELTA = np.array([0.02, -0.015, 0.004, 0.03, -0.02, 0.004, -0.003])


def _filter(kind: str):
    frame = "robot" if kind in ("aligned", "ekf_robot") else "world"
    landmarks = ([{"x_m": 5.0, "y_m": 6.0}, {"x_m": 20.0, "y_m": -4.0}]
                 if kind in ("invariant_landmarks", "ekf_landmarks") else [])
    sc = scenario.from_dict({
        "sensor": {"bearing_frame": frame},
        "odometry": {"k_left_m": 1e-8, "k_right_m": 1.5e-8},
        "estimation": {"filter": "ekf" if kind.startswith("ekf") else "invariant_ekf",
                       "target_accel_sigma_mps2": 0.01, "landmarks": landmarks,
                       "init_robot_pos_sigma_m": 0.02, "init_robot_theta_sigma_rad": 0.005,
                       "init_target_pos_sigma_m": 0.05, "init_target_vel_sigma_mps": 0.01}})
    rng = np.random.default_rng(0)
    if kind.startswith("ekf"):
        est = JointEstimator(sc, ROBOT0, TARGET0, SPEED, rng)
        est._ekf.x = est._ekf.x * 0.0 + _truth(0, sc) + DELTA
    else:
        est = make_estimator(sc, ROBOT0, TARGET0, SPEED, rng)
        assert isinstance(est, AlignedEstimator) == (kind == "aligned")
        assert isinstance(est, InvariantEstimator)
        est._f.x[:] = _truth(0, sc) + DELTA
    return sc, est


def _truth(k: int, sc, robot=None) -> np.ndarray:
    dt = sc.sim.control_dt_s
    vx, vy = SPEED * math.cos(TARGET0.theta_rad), SPEED * math.sin(TARGET0.theta_rad)
    r = robot if robot is not None else ROBOT0.as_array()
    return np.array([*r, TARGET0.x_m + vx * k * dt, TARGET0.y_m + vy * k * dt, vx, vy])


@pytest.mark.parametrize("kind", ["ekf_robot", "ekf_landmarks", "invariant",
                                  "invariant_landmarks", "aligned"])
def test_recorded_transitions_carry_the_filters_errors(kind):
    # Exact inputs (wheel travel and observations of the truth) and a small initial error:
    # the error then evolves as e_s = Phi(s, 0) e_0 to first order, Phi the chained
    # transitions the memory recorded (predicts' F, updates' P+ G P-^-1).
    sc, est = _filter(kind)
    b = sc.robot.wheelbase_m
    every = sc.sensor_every_n_steps
    landmarks = [(lm.x_m, lm.y_m) for lm in sc.estimation.landmarks]
    robot = ROBOT0.as_array()
    tv = est.target_truth_vector
    e0 = est.errors(ROBOT0, tv(TARGET0, SPEED, 0.0))
    errors = {0: e0}
    for k in range(1, 601):
        d_left, d_right = 0.02 - 0.001 * b, 0.02 + 0.001 * b  # 1 m/s, 0.1 rad/s
        robot = odometry.step_pose(robot, d_left, d_right, b)
        est.predict(d_left, d_right)
        truth = _truth(k, sc, robot)
        pose = Pose2D(*robot)
        if k % every == 0:
            for point in [None, *range(len(landmarks))]:
                px, py = truth[3:5] if point is None else landmarks[point]
                dx, dy = px - robot[0], py - robot[1]
                bearing = math.atan2(dy, dx) - (robot[2] if sc.sensor.bearing_frame == "robot"
                                                else 0.0)
                ok, _ = est.update(Observation(math.hypot(dx, dy), bearing, point))
                assert ok
            target = Pose2D(truth[3], truth[4], TARGET0.theta_rad)
            errors[k] = est.errors(pose, tv(target, SPEED, 0.0))
    rows, _, a = est.memory.grid()
    assert rows.size > 10
    phi = np.eye(est.dim_x)
    worst = 0.0
    for j in range(1, rows.size):
        phi = a[j] @ phi
        predicted, actual = phi @ e0, errors[int(rows[j])]
        worst = max(worst, float(np.linalg.norm(actual - predicted) / np.linalg.norm(e0)))
    assert worst < 0.02, worst
    # and the transitions are not the identity: the errors did change
    assert np.linalg.norm(errors[int(rows[-1])] - e0) > 0.2 * np.linalg.norm(e0)


def test_the_robot_frame_run_its_slow_error_hides_in_is_not_called_pessimistic():
    # consistency_robot_frame, a trial seed of `tracker sweep` whose robot error stayed
    # small (robot NEES 1.04 of 3): the data's memory alone gave n_eff 467 and
    # "pessimistic" (p < 1e-6); the filter's own model gives it about 2 effective samples.
    sc = scenario.with_overrides(scenario.load(SCENARIO_DIR / "consistency_robot_frame.toml"),
                                 {"seed": 8385193558921492902}, source="test")
    m = run(sc).metrics
    assert m["nees_robot_mean"] < 1.2
    assert m["consistency_robot"] == "honest"
    assert m["consistency_robot_n_eff"] < 5.0


@pytest.mark.parametrize("kind", ["ekf_robot", "invariant", "aligned", "ekf_landmarks"])
def test_a_restart_keeps_what_the_new_target_inherits_from_the_robot(kind):
    # Restarted from an exact observation, the target's new position error is the
    # restart's transition times the old error (its robot columns), to first order.
    sc, est = _filter(kind)
    b = sc.robot.wheelbase_m
    robot = ROBOT0.as_array()
    for _ in range(40):
        robot = odometry.step_pose(robot, 0.02, 0.021, b)
        est.predict(0.02, 0.021)
    truth = _truth(40, sc, robot)
    tv = est.target_truth_vector
    target = Pose2D(truth[3], truth[4], TARGET0.theta_rad)
    before = est.errors(Pose2D(*robot), tv(target, SPEED, 0.0))
    dx, dy = truth[3] - robot[0], truth[4] - robot[1]
    bearing = math.atan2(dy, dx) - (robot[2] if sc.sensor.bearing_frame == "robot" else 0.0)
    est.reinitialise_target(np.array([math.hypot(dx, dy), bearing]))
    kind_, _, a = est.memory._log[-1]
    assert kind_ == "restart" and not np.any(a[5:])  # the velocity: a fresh draw
    after = est.errors(Pose2D(*robot), tv(target, SPEED, 0.0))
    np.testing.assert_allclose(after[:3], before[:3], atol=1e-12)  # the robot: unchanged
    # (second order: the range times the heading error squared, 0.5 % of the errors here;
    # the first-order heading term r e_th is 0.07 m, a wrong sign or a missing one fails)
    np.testing.assert_allclose(after[3:5], a[3:5] @ before, atol=1e-2 * np.abs(before).max())


def test_a_covariance_the_chain_cannot_use_leaves_the_data_memory():
    # a singular covariance before an update, or a non-finite one: no model memory (None),
    # and the test falls back on the data's
    for bad in (np.zeros((1, 1)), np.full((1, 1), np.nan)):
        mem = ErrorMemory(1, SPACING_S / 10, cv=False)
        mem.start([[1e-2]])
        for _ in range(40):
            mem.steps += 1
            mem.observed(bad, [[1e-2]], True)
        assert mem.autocorrelation_times(slice(0, 1)) is None
    rng = np.random.default_rng(4)
    w = 0.5 * rng.standard_normal((3, 500))
    nees = (w * w).sum(axis=0)
    assert (cons.mean_test(nees, 3, signed=w, model_taus=lambda first_row: None).n_eff
            == cons.mean_test(nees, 3, signed=w).n_eff)
