"""The whole-history MAP smoother (tracker.estimation.smoother): its Gauss-Newton step
against a dense least-squares solve, its solution against the truth's cost, and runs
with it in every configuration it supports."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tracker.cli import SCENARIO_DIR
from tracker.core import runner, scenario
from tracker.core.runner import run
from tracker.core.scenario import ScenarioError
from tracker.estimation import smoother


def _problem(accel: float, robot_frame: bool, n_steps: int = 60, seed: int = 0):
    """A small TrajectoryMAP: a turning robot, a cv target, observations every 5 steps
    (one of a landmark), with random inputs."""
    sc = scenario.load(SCENARIO_DIR / "consistency_robot_frame.toml")
    sc = scenario.with_overrides(sc, {"estimation.target_accel_sigma_mps2": accel,
                                      "sensor.bearing_frame": "robot" if robot_frame
                                      else "world"}, source="test")
    rng = np.random.default_rng(seed)
    m0 = np.array([0.0, 0.0, 0.3, 8.0, 5.0, 1.0, 0.4])
    p0 = np.diag([0.02, 0.02, 0.01, 1.0, 1.0, 0.2, 0.2]) ** 2
    tm = smoother.TrajectoryMAP(m0, p0, sc)
    truth = m0 + rng.standard_normal(7) * np.sqrt(np.diag(p0))
    for k in range(n_steps):
        dl, dr = 0.02 + 0.002 * math.sin(k / 7.0), 0.02 + 0.002 * math.cos(k / 5.0)
        tm.add_step(dl, dr, 1.0 + 0.5 * (k % 3 == 0))
        if k % 5 == 4:
            x = truth + 0.05 * k / n_steps
            point = (3.0, -4.0) if k % 15 == 4 else None
            px, py = point if point else (x[3], x[4])
            rng_m = math.hypot(px - x[0], py - x[1]) + 0.3 * rng.standard_normal()
            brg = math.atan2(py - x[1], px - x[0]) - (x[2] if robot_frame else 0.0)
            tm.add_observation(rng_m, brg + 0.05 * rng.standard_normal(), point)
    return tm, rng


def _residuals(tm, x0, w, args):
    """The stacked whitened residuals whose half squared norm is J."""
    steps, obs, m0, p0i, qw_t, r, b, dt, lt, robot_frame = args
    xs = smoother._simulate(x0, w, steps, b, dt, lt)
    out = [np.linalg.cholesky(p0i).T @ (x0 - m0)]
    sd = np.sqrt(steps[:, 2:4])
    out.append((w[:, :2] / np.where(sd > 0, sd, 1.0)).ravel())
    if qw_t > 0:
        out.append(w[:, 2:].ravel())
    h, hm = np.empty(2), np.empty((2, 7))
    for o in obs:
        smoother._measure(xs[int(o[0])], o, robot_frame, h, hm)
        out.append(np.array([(o[1] - h[0]) / math.sqrt(r[0]),
                             smoother._wrap(o[2] - h[1]) / math.sqrt(r[1])]))
    return np.concatenate(out)


@pytest.mark.parametrize("accel, robot_frame", [(0.0, True), (0.3, True), (0.3, False)],
                         ids=["static_target", "target_noise", "world_bearings"])
def test_the_gauss_newton_step_is_the_linearised_least_squares_minimiser(accel, robot_frame):
    # The KF + modified Bryson-Frazier pass against the dense normal equations of the
    # same residuals, their Jacobian by central differences; and J = |r|^2 / 2.
    tm, rng = _problem(accel, robot_frame)
    steps, obs, w = tm._arrays()
    x0 = tm.m0 + rng.standard_normal(7) * 0.5 * np.sqrt(np.diag(tm.p0))
    w = rng.standard_normal(w.shape) * 1e-3
    if accel == 0.0:
        w[:, 2:] = 0.0
    args = (steps, obs, tm.m0, tm._p0i, tm._qw_t, tm._r, tm._b, tm._dt, tm._lt,
            tm._robot_frame)
    c, xs = smoother._cost(x0, w, *args)
    r0 = _residuals(tm, x0, w, args)
    assert c == pytest.approx(0.5 * r0 @ r0, rel=1e-12)
    free = [slice(None)] if accel > 0 else [slice(0, 2)]
    cols = [(i, None) for i in range(7)] + [(k, j) for k in range(w.shape[0])
                                            for j in range(w.shape[1])[free[0]]]
    jac = np.empty((r0.size, len(cols)))
    for c_i, (a, j) in enumerate(cols):
        h = 1e-6
        xp, xm, wp, wm = x0.copy(), x0.copy(), w.copy(), w.copy()
        if j is None:
            xp[a] += h
            xm[a] -= h
        else:
            wp[a, j] += h
            wm[a, j] -= h
        jac[:, c_i] = (_residuals(tm, xp, wp, args) - _residuals(tm, xm, wm, args)) / (2 * h)
    dz = np.linalg.lstsq(jac, -r0, rcond=None)[0]
    x0n, wn, _, p_last = smoother._gauss_newton_step(x0, w, xs, steps, obs, tm.m0, tm.p0,
                                                     tm._qw_t, tm._r, tm._b, tm._dt,
                                                     tm._lt, tm._robot_frame)
    want_w = w.copy()
    want_w[:, free[0]] += dz[7:].reshape(w.shape[0], -1)
    # (central differences of step 1e-6 leave about 1e-8 in the dense solution)
    np.testing.assert_allclose(x0n, x0 + dz[:7], rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(wn, want_w, rtol=1e-4, atol=5e-8)
    assert np.all(np.linalg.eigvalsh(p_last) > 0)


def test_solve_lowers_the_cost_below_the_truths_and_holds_the_truth():
    # A seeded ideal run of the robot-frame study (30 s) replayed into the smoother: the
    # ideal world moves the robot by the midpoint model on the true wheel travel, so the
    # truth is a point of the smoother's own parameter space; the MAP's cost decreases
    # solve by solve to below the truth's, and there it stays (a stationary point: one
    # more Gauss-Newton step moves nothing).
    sc = scenario.load(SCENARIO_DIR / "consistency_robot_frame.toml")
    sc = scenario.with_overrides(sc, {"duration_s": 30.0, "seed": 1003}, source="test")
    inputs = []
    make = runner._make_estimator

    def recording(scenario_, s0, rng):
        est = make(scenario_, s0, rng)
        predict, update = est.predict, est.update
        inputs.append(("start", np.array(est.x), np.array(est.cartesian_cov())))

        def rec_predict(d_left, d_right, k_scale=1.0):
            inputs.append(("p", d_left, d_right, k_scale))
            predict(d_left, d_right, k_scale)

        def rec_update(obs):
            ok, nis = update(obs)
            if ok:
                inputs.append(("u", obs))
            return ok, nis
        est.predict, est.update = rec_predict, rec_update
        return est

    runner._make_estimator = recording
    try:
        res = run(sc)
    finally:
        runner._make_estimator = make
    _, x_start, p_start = inputs[0]
    tm = smoother.TrajectoryMAP(x_start, p_start, sc)
    for ev in inputs[1:]:
        if ev[0] == "p":
            tm.add_step(ev[1], ev[2], ev[3])
        else:
            tm.add_observation(ev[1].range_m, ev[1].bearing_rad)
    t = res.table
    truth = np.stack([np.asarray(t[k]) for k in ("robot_x_m", "robot_y_m", "robot_theta_rad")],
                     axis=1)
    dth = np.angle(np.exp(1j * np.diff(truth[:, 2])))
    ds = np.hypot(np.diff(truth[:, 0]), np.diff(truth[:, 1]))
    b = sc.robot.wheelbase_m
    steps, obs, _ = tm._arrays()
    w_true = np.zeros((steps.shape[0], 6))
    w_true[:, 0] = ds + 0.5 * b * dth - steps[:, 1]
    w_true[:, 1] = ds - 0.5 * b * dth - steps[:, 0]
    th_t = float(sc.target.theta_rad)
    x0_true = np.array([truth[0, 0], truth[0, 1], truth[0, 2], sc.target.x_m, sc.target.y_m,
                        sc.target.speed_mps * math.cos(th_t),
                        sc.target.speed_mps * math.sin(th_t)])
    args = (steps, obs, tm.m0, tm._p0i, tm._qw_t, tm._r, tm._b, tm._dt, tm._lt,
            tm._robot_frame)
    c_true, xs_true = smoother._cost(x0_true, w_true, *args)
    assert np.abs(xs_true[:, 2] - np.unwrap(truth[:, 2])).max() < 1e-9  # truth reproduced
    costs = []
    for _ in range(4):
        x_last, p_last, progressed = tm.solve()
        costs.append(tm.cost)
    assert costs == sorted(costs, reverse=True) and costs[0] < c_true
    assert costs[-1] == pytest.approx(costs[-2], rel=1e-9)
    x0, w = tm._x0, tm._w
    xs = smoother._simulate(x0, w, steps, tm._b, tm._dt, tm._lt)
    x0n, wn, m_last, _ = smoother._gauss_newton_step(x0, w, xs, *args[:3], tm.p0, *args[4:])
    assert np.abs(x0n - x0).max() < 1e-6 and np.abs(wn - w).max() < 1e-8
    np.testing.assert_allclose(m_last, x_last, atol=1e-6)  # the filter about it ends there
    assert np.all(np.linalg.eigvalsh(p_last) > 0)


def _short(name: str, **over):
    sc = scenario.load(SCENARIO_DIR / f"{name}.toml")
    return scenario.with_overrides(sc, {"duration_s": 30.0, "seed": 1001,
                                        "estimation.smoother": "map", **over}, source="test")


@pytest.mark.parametrize("name, over", [
    ("consistency_robot_frame", {}),
    ("consistency_robot_frame", {"estimation.filter": "ekf"}),
    ("consistency_world", {}),
    ("consistency_landmarks", {}),
    ("pn_straight_target", {"estimation.guidance_uses_estimate": True}),
], ids=["aligned", "plain_ekf", "world_bearings", "landmarks", "quick_start"])
def test_runs_with_the_smoother_are_re_anchored_and_consistent(name, over):
    res = run(_short(name, **over))
    m = res.metrics
    assert m["n_smoother_solves"] >= 5 and m["n_smoother_kept"] >= m["n_smoother_solves"] // 2
    assert 0.5 < m["nees_robot_mean"] < 12.0 and np.isfinite(m["nees_target_mean"])
    assert m["consistency_robot"] in ("honest", "optimistic", "pessimistic")


def test_the_smoother_in_the_physics_world():
    # MuJoCo's wheels slip, so the smoother's model is the filter's, not the world's; it
    # still runs end to end and re-anchors (8 s: four solves).
    res = run(_short("consistency_robot_frame", duration_s=8.0), "physics")
    m = res.metrics
    assert m["n_smoother_solves"] == 4 and m["n_smoother_kept"] >= 1
    assert np.isfinite(m["nees_robot_mean"])


def test_the_smoother_without_the_cv_model_is_refused_with_one_message():
    sc = scenario.load(SCENARIO_DIR / "consistency_robot_frame.toml")
    with pytest.raises(ScenarioError, match=r"estimation.smoother = 'map': needs "
                                            r"estimation.target_model = 'cv'"):
        scenario.with_overrides(sc, {"estimation.smoother": "map",
                                     "estimation.target_model": "ctrv"}, source="test")
    with pytest.raises(ScenarioError, match="smoother"):
        scenario.with_overrides(sc, {"estimation.smoother": "rts"}, source="test")


def test_without_observations_the_smoother_leaves_the_filter_alone():
    # Dead reckoning only (the sensor off): nothing to re-read, so no solve and no
    # re-anchoring (the filter's own covariance is second order, the solution's first).
    plain = run(scenario.with_overrides(_short("consistency_robot_frame"),
                                        {"sensor.enabled": False, "estimation.smoother": "none"},
                                        source="test"))
    res = run(_short("consistency_robot_frame", **{"sensor.enabled": False}))
    assert res.metrics["n_smoother_solves"] == 0
    np.testing.assert_array_equal(res.table["est_robot_x_m"], plain.table["est_robot_x_m"])
    np.testing.assert_array_equal(res.table["est_robot_cov_xx_m2"],
                                  plain.table["est_robot_cov_xx_m2"])


def test_near_the_target_the_filter_is_left_alone():
    # Issue 14's 40 s case passes within 2 m of the target: target observations nearer
    # than estimation.smoother_min_range_m stay the filter's, and a period with one is not
    # solved nor re-anchored; with the rule off (0 m) more periods are (not all: a track
    # restart starts the history, and its schedule, anew).
    from test_consistency import inconsistent_case

    sc = scenario.with_overrides(inconsistent_case(0), {"estimation.filter": "invariant_ekf",
                                                        "estimation.smoother": "map"},
                                 source="test")
    ruled = run(sc).metrics
    every = run(scenario.with_overrides(sc, {"estimation.smoother_min_range_m": 0.0},
                                        source="test")).metrics
    assert ruled["min_range_m"] < 2.0
    assert ruled["n_smoother_solves"] < every["n_smoother_solves"]
