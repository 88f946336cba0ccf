"""The invariant filter's aligned chart (tracker.estimation.aligned): robot-frame bearings
to a cv target without landmarks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tracker.core import scenario
from tracker.core.runner import run
from tracker.core.state import Pose2D
from tracker.estimation.aligned import AlignedEstimator, make_estimator
from tracker.estimation.invariant import InvariantEstimator
from tracker.models import se2
from tracker.models.sensing import Observation

X_HAT = np.array([40.0, -25.0, 0.7, 48.0, -18.0, 0.9, 0.6])  # far from the origin


def _estimator(**est) -> AlignedEstimator:
    sc = scenario.from_dict({"sensor": {"bearing_frame": "robot"},
                             "odometry": {"k_left_m": 1e-3, "k_right_m": 1.5e-3},
                             "estimation": {"target_accel_sigma_mps2": 0.05, **est}})
    e = make_estimator(sc, Pose2D(0.0, 0.0, 0.0), Pose2D(12.0, 8.0, 0.5), 1.2,
                       np.random.default_rng(1))
    assert isinstance(e, AlignedEstimator)
    return e


def _covariance(seed: int) -> np.ndarray:
    a = np.random.default_rng(seed).normal(size=(7, 7)) * 0.3
    p = a @ a.T + np.diag([2.0, 1.5, 0.5, 0.3, 0.4, 0.01, 0.02])
    p[2, :] *= 0.5
    p[:, 2] *= 0.5  # heading sd about 0.6 rad: no wrap-around in the samples
    return p


def _rot(c, s, v):
    return np.stack([c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1]], axis=1)


def _truth(x_hat: np.ndarray, z: np.ndarray) -> np.ndarray:
    """True states (m, 7) whose chart errors about x_hat are z (m, 7): the inverse chart."""
    th = z[:, 2]
    c, s = np.cos(th), np.sin(th)
    a, b = se2._v_coeffs(th)
    p = _rot(c, s, np.broadcast_to(x_hat[:2], (len(z), 2))) + np.stack(
        [a * z[:, 0] - b * z[:, 1], b * z[:, 0] + a * z[:, 1]], axis=1)
    p_t = p + _rot(c, s, x_hat[3:5] - x_hat[:2] + z[:, 3:5])
    v = _rot(c, s, x_hat[5:7] + z[:, 5:7])
    return np.column_stack([p, x_hat[2] + th, p_t, v])


def test_the_chart_and_its_first_order_cartesian_maps():
    e = _estimator()
    z = np.random.default_rng(2).multivariate_normal(np.zeros(7), _covariance(0), 500)
    truth = _truth(X_HAT, z)
    back = e._errors_rows(np.broadcast_to(X_HAT, truth.shape), truth)
    assert np.max(np.abs(back - z)) < 1e-9
    t = e._cartesian_to_xi(X_HAT)
    assert np.allclose(t @ e._to_cartesian(X_HAT[None])[0], np.eye(7), atol=1e-12)
    e._f.x[:] = X_HAT
    e._f.P = _covariance(0)
    t_inv = e._to_cartesian(X_HAT[None])[0]
    assert e.cartesian_cov() == pytest.approx(t_inv @ _covariance(0) @ t_inv.T, rel=1e-12)
    # T is the Jacobian of the chart at the estimate: finite differences of the truth
    eps = 1e-6
    jac = np.empty((7, 7))
    for j in range(7):
        dz = np.zeros((2, 7))
        dz[0, j], dz[1, j] = eps, -eps
        tr = _truth(X_HAT, dz)
        jac[:, j] = (tr[0] - tr[1]) / (2 * eps)
    assert np.allclose(jac, e._to_cartesian(X_HAT[None])[0], atol=1e-6)


def test_propagation_against_a_monte_carlo_of_the_exact_step():
    # The second-order part of the step (P' - S - M) against a Monte Carlo of the exact
    # odometry and cv step, with the first-order part subtracted sample by sample (a
    # control variate): it must be much closer than leaving the second order out.
    e = _estimator()
    f = e._f
    p0 = _covariance(1)
    dt, b = e._dt, e._b
    dl, dr = 0.018, 0.024
    rng = np.random.default_rng(3)
    n = 400_000
    z = rng.multivariate_normal(np.zeros(7), p0, n)
    wr, wl = math.sqrt(e._k[1] * dr), math.sqrt(e._k[0] * dl)
    nu = rng.standard_normal((n, 2))
    acc = rng.multivariate_normal(np.zeros(4), e._q_cv, n)
    truth = _truth(X_HAT, z)
    d_l, d_r = dl + wl * nu[:, 1], dr + wr * nu[:, 0]
    ds, ph = 0.5 * (d_l + d_r), (d_r - d_l) / b
    thm = truth[:, 2] + 0.5 * ph
    after = truth.copy()
    after[:, 0] += ds * np.cos(thm)
    after[:, 1] += ds * np.sin(thm)
    after[:, 2] += ph
    after[:, 3:5] += dt * truth[:, 5:7] + acc[:, :2]
    after[:, 5:7] += acc[:, 2:]
    captured = {}
    step = AlignedEstimator._covariance_step

    def spy(s, m):
        captured["s"], captured["m"] = s.copy(), m.copy()
        return step(s, m)

    f.x[:] = X_HAT
    f.P = p0
    e._covariance_step = spy
    e.predict_numpy(dl, dr)
    s, m, p1 = captured["s"], captured["m"], np.array(f.P)
    err = e._errors_rows(np.broadcast_to(f.x, after.shape), after)
    # each sample's first-order part: F z + Z nu + the target's noise
    predicted = X_HAT.copy()
    predicted[:3] = _midpoint(X_HAT[:3], dl, dr, b)
    predicted[3:5] += dt * X_HAT[5:7]
    zcols, _, _ = e._noise_columns(predicted.tolist(), dl, dr, 1.0)
    lin = z.copy()
    lin[:, 3:5] += dt * z[:, 5:7]
    lin += nu @ zcols.T
    lin[:, 3:] += acc
    cov = np.cov(np.column_stack([err, lin]).T)
    second_mc = cov[:7, :7] - cov[7:, 7:]
    second_filter = p1 - s - m
    assert np.allclose(zcols @ zcols.T, m - np.pad(e._q_cv, ((3, 0), (3, 0))), atol=1e-15)
    # the error stays centred (the mean shift), within the Monte Carlo's noise
    assert np.all(np.abs(err.mean(axis=0)) < 5 * np.sqrt(np.diag(cov[:7, :7]) / n))
    for block in (np.s_[:3, :3], np.s_[:3, 3:], np.s_[3:, 3:]):
        ref = np.linalg.norm(second_mc[block])
        assert np.linalg.norm(second_mc[block] - second_filter[block]) < 0.15 * ref, block


def _midpoint(pose, dl, dr, b):
    ds, dth = 0.5 * (dl + dr), (dr - dl) / b
    thm = pose[2] + 0.5 * dth
    return np.array([pose[0] + ds * math.cos(thm), pose[1] + ds * math.sin(thm),
                     pose[2] + dth])


def test_the_compiled_predict_is_the_numpy_one():
    a, b = _estimator(), _estimator()
    rng = np.random.default_rng(8)
    for trial in range(20):
        x = X_HAT + rng.normal(size=7) * [30, 30, 3, 30, 30, 1, 1]
        p = _covariance(trial)
        for e in (a, b):
            e._f.x[:] = x
            e._f.P = p
        dl, dr = rng.uniform(-0.03, 0.03, 2)
        k = rng.uniform(0.5, 3.0)
        a.predict(dl, dr, k)
        b.predict_numpy(dl, dr, k)
        assert a._f.x == pytest.approx(b._f.x, rel=1e-12, abs=1e-12)
        pa, pb = np.array(a._f.P), np.array(b._f.P)
        assert np.max(np.abs(pa - pb)) <= 1e-12 * np.max(np.abs(pb))
        assert a.covariance_finite()


def test_the_compiled_update_is_the_numpy_one():
    a, b = _estimator(), _estimator()
    rng = np.random.default_rng(9)
    accepted = 0
    for trial in range(30):
        x = X_HAT + rng.normal(size=7) * [3, 3, 3, 3, 3, 1, 1]
        p = _covariance(trial) * 0.05
        d = x[3:5] - x[:2]
        spread = 0.05 if trial % 3 else 3.0  # a third far outside the gate
        obs = Observation(range_m=float(np.hypot(*d) + spread * rng.normal()),
                          bearing_rad=float(math.atan2(d[1], d[0]) - x[2]
                                            + spread * rng.normal()), landmark=None)
        for e in (a, b):
            e._f.x[:] = x
            e._f.P = p
        oka, nisa = a.update(obs)
        okb, nisb = b.update_numpy(obs)
        assert oka == okb and nisa == pytest.approx(nisb, rel=1e-10)
        accepted += oka
        assert a._f.x == pytest.approx(b._f.x, rel=1e-12, abs=1e-12)
        pa, pb = np.array(a._f.P), np.array(b._f.P)
        assert np.max(np.abs(pa - pb)) <= 1e-12 * np.max(np.abs(pb))
        assert a.n_accepted == b.n_accepted and a.n_rejected == b.n_rejected
    assert 5 <= accepted <= 25  # both branches of the gate were taken


def test_the_observation_sees_the_target_block_only_and_its_jacobian():
    e = _estimator()
    e._f.x[:] = X_HAT
    e._f.P = _covariance(4) * 1e-2
    h0, hx1, _ = e._measurement(None)
    ht = e._ht.copy()
    assert np.all(ht[:3] == 0.0) and np.all(ht[5:] == 0.0)

    def h(z):
        tr = _truth(X_HAT, z[None])[0]
        d = tr[3:5] - tr[:2]
        return np.array([np.hypot(*d), math.atan2(d[1], d[0]) - tr[2]])

    assert h(np.zeros(7)) == pytest.approx([h0, hx1], abs=1e-12)
    eps = 1e-6
    for j in range(7):
        dz = np.zeros(7)
        dz[j] = eps
        fd = (h(dz) - h(-dz)) / (2 * eps)
        fd[1] = (fd[1] + math.pi) % (2 * math.pi) - math.pi
        assert fd == pytest.approx(ht[j], abs=1e-6), j


def test_the_retraction_resets_the_target_errors_exactly():
    e = _estimator()
    f = e._f
    z = np.random.default_rng(5).multivariate_normal(np.zeros(7), _covariance(2), 50)
    truth = _truth(X_HAT, z)
    delta = np.array([0.3, -0.2, 0.15, 0.05, -0.08, 0.01, -0.02])
    f.x[:] = X_HAT
    f.P = _covariance(2)
    before = np.array(f.P)
    f.retract(delta)
    after = e._errors_rows(np.broadcast_to(f.x, truth.shape), truth)
    c, s = math.cos(delta[2]), math.sin(delta[2])
    for ix in (3, 5):  # w_new = R(d_th) (w - d_w), exactly
        shifted = z[:, ix:ix + 2] - delta[ix:ix + 2]
        assert np.max(np.abs(after[:, ix:ix + 2] - _rot(c, s, shifted))) < 1e-9
    # the robot-frame estimate of the target does not move with the heading correction
    q_before = _body(X_HAT[2], X_HAT[3:5] - X_HAT[:2] + delta[3:5])
    q_after = _body(f.x[2], f.x[3:5] - f.x[:2])
    assert q_after == pytest.approx(q_before, abs=1e-12)
    g = np.eye(7)
    g[3:5, 3:5] = g[5:7, 5:7] = [[c, -s], [s, c]]
    assert np.array(f.P) == pytest.approx(g @ before @ g.T, abs=1e-12)


def _body(th, d):
    c, s = math.cos(th), math.sin(th)
    return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1]])


def test_heading_alone_is_carried_through_a_step_unchanged():
    # The unobservable direction: a heading error by itself stays a heading error (the
    # target's errors never see the accumulated heading), whatever the estimate.
    e = _estimator(target_accel_sigma_mps2=0.0)
    e._k = (0.0, 0.0)
    e._cv_cfg[1] = e._cv_cfg[2] = 0.0
    for x_hat in (X_HAT, np.array([-3.0, 7.0, -2.0, 1.0, 1.0, -0.4, 0.8])):
        e._f.x[:] = x_hat
        p = np.zeros((7, 7))
        p[2, 2] = 0.4
        e._f.P = p
        e.predict(0.02, 0.021)
        assert np.array(e._f.P) == pytest.approx(p, abs=1e-15)
        e._f.P = p
        e.predict_numpy(0.02, 0.021)
        assert np.array(e._f.P) == pytest.approx(p, abs=1e-15)


def test_the_runner_picks_the_chart_by_configuration():
    robot_frame = scenario.from_dict({"sensor": {"bearing_frame": "robot"}, "duration_s": 3.0})
    world = scenario.from_dict({"sensor": {"bearing_frame": "world"}, "duration_s": 3.0})
    landmarks = scenario.from_dict({"sensor": {"bearing_frame": "robot"}, "duration_s": 3.0,
                                    "estimation": {"landmarks": [{"x_m": 5.0, "y_m": 5.0}]}})
    ctrv = scenario.from_dict({"sensor": {"bearing_frame": "robot"}, "duration_s": 3.0,
                               "estimation": {"target_model": "ctrv"}})
    args = (Pose2D(0.0, 0.0, 0.0), Pose2D(12.0, 8.0, 0.5), 1.0, np.random.default_rng(0))
    assert type(make_estimator(robot_frame, *args)) is AlignedEstimator
    for sc in (world, landmarks, ctrv):
        assert type(make_estimator(sc, *args)) is InvariantEstimator
    res = run(robot_frame)
    assert res.metrics["nees_robot_mean"] > 0 and np.isfinite(res.table["nees_target"]).all()
    # the offset in the robot's axes is the w_T block: its NEES is the target position's
    assert res.metrics["nees_relative_body_mean"] == pytest.approx(
        res.metrics["nees_target_position_mean"], rel=1e-9)


def test_a_track_restart_takes_the_sensor_alone():
    e = _estimator()
    e._f.x[:] = X_HAT
    e._f.P = _covariance(3)
    obs = Observation(range_m=6.0, bearing_rad=0.4, landmark=None)
    e.reinitialise_target(np.array([obs.range_m, obs.bearing_rad]))
    p = np.array(e._f.P)
    assert np.all(p[:3, 3:] == 0.0)
    assert p[:3, :3] == pytest.approx(_covariance(3)[:3, :3])
    q = _body(e._f.x[2], e._f.x[3:5] - e._f.x[:2])
    assert q == pytest.approx([6.0 * math.cos(0.4), 6.0 * math.sin(0.4)], abs=1e-12)


@pytest.mark.parametrize("frame", ["robot", "world"], ids=["aligned", "xi"])
def test_the_covariance_history_drops_what_nothing_keeps_and_nothing_changes(frame, monkeypatch):
    # The filter's covariance rows live in one buffer; as it fills, the rows nothing refers
    # to (a predict's row an update superseded) are dropped and the rest renumbered. A
    # run with a tiny initial buffer (many renumberings) gives the same table, bit for bit.
    from tracker.estimation.invariant import RightInvariantEKF

    sc = scenario.from_dict({"sensor": {"bearing_frame": frame, "rate_hz": 10.0},
                             "duration_s": 12.0})
    ref = run(sc)
    monkeypatch.setattr(RightInvariantEKF, "_INITIAL_ROWS", 4)
    res = run(sc)
    for name, col in ref.table.items():
        assert np.array_equal(col, res.table[name], equal_nan=True), name
    assert res.metrics["nees_robot_mean"] == ref.metrics["nees_robot_mean"]
