"""The right-invariant EKF (tracker.estimation.invariant): Jacobians against finite
differences of its own retraction, the invariance that gives it its name, a seeded
consistency check beside the plain EKF's, and both filters through the runner in both
worlds."""

import math

import numpy as np
import pytest
from scipy.stats import chi2

from tracker.core import runner, scenario
from tracker.core.state import Pose2D, wrap_angle
from tracker.estimation.ekf import JointEstimator
from tracker.estimation.invariant import InvariantEstimator
from tracker.models import odometry
from tracker.models.sensing import Observation

LANDMARK = (3.0, -4.0)


def _estimator(model: str, frame: str, **est) -> InvariantEstimator:
    sc = scenario.from_dict({"sensor": {"bearing_frame": frame},
                             "estimation": {"target_model": model,
                                            "landmarks": [{"x_m": 3.0, "y_m": -4.0}], **est}})
    return InvariantEstimator(sc, Pose2D(1.0, 2.0, 0.5), Pose2D(8.0, 5.0, 1.0), 0.7,
                              np.random.default_rng(0))


CASES = [pytest.param(m, f, id=f"{m}-{f}") for m in ("cv", "ctrv") for f in ("robot", "world")]


@pytest.mark.parametrize(("model", "frame"), CASES)
@pytest.mark.parametrize("point", [None, LANDMARK], ids=["target", "landmark"])
def test_measurement_jacobian_against_finite_differences_of_the_retraction(model, frame, point):
    """H = d h(exp(xi) X_hat) / d xi at xi = 0, by central differences (h = 1e-6)."""
    est = _estimator(model, frame)
    f = est._f
    x0 = f.x.copy()
    _, jac, _, _ = est._jacobian(point)
    num = np.empty_like(jac)
    eps = 1e-6
    for j in range(est.dim_x):
        out = []
        for sgn in (1.0, -1.0):
            f.x = x0.copy()
            d = np.zeros(est.dim_x)
            d[j] = sgn * eps
            f.retract(d)
            hx = est._jacobian(point)[0]  # h itself (the second-order mean term apart)
            out.append(hx)
        diff = out[0] - out[1]
        diff[1] = wrap_angle(diff[1])
        num[:, j] = diff / (2 * eps)
    f.x = x0
    np.testing.assert_allclose(jac, num, rtol=0, atol=1e-6 * max(1.0, np.abs(num).max()))
    if point is None:
        # the translation direction (xi_p = xi_T) is unobservable at any estimate; the
        # rotation too with robot-frame bearings
        shift = np.zeros(est.dim_x)
        shift[[0, 3]] = 1.0
        assert np.allclose(jac @ shift, 0.0, atol=1e-15)
        rot = np.zeros(est.dim_x)
        rot[2] = 1.0
        assert np.allclose(jac @ rot, [0.0, 0.0 if frame == "robot" else 1.0], atol=1e-15)


@pytest.mark.parametrize(("model", "frame"), CASES)
def test_errors_invert_the_retraction_and_the_cartesian_map(model, frame):
    est = _estimator(model, frame)
    f = est._f
    x0 = f.x.copy()
    delta = np.random.default_rng(1).normal(size=est.dim_x) * 0.4
    f.retract(delta)
    truth = f.x.copy()
    f.x = x0.copy()
    err = est.errors(Pose2D(*truth[:3]), truth[3:])
    np.testing.assert_allclose(err, delta, atol=1e-12)
    # cartesian_cov uses T^-1 = d(retract)/d(xi) at 0: check it by differences
    t_inv = np.empty((est.dim_x, est.dim_x))
    for j in range(est.dim_x):
        cols = []
        for sgn in (1.0, -1.0):
            f.x = x0.copy()
            d = np.zeros(est.dim_x)
            d[j] = sgn * 1e-6
            f.retract(d)
            cols.append(f.x.copy())
        t_inv[:, j] = (cols[0] - cols[1]) / 2e-6
    f.x = x0
    f.P = np.eye(est.dim_x)
    np.testing.assert_allclose(est.cartesian_cov(), t_inv @ t_inv.T, atol=1e-8)


def _propagate_pair(cls, model: str, steps: int = 200):
    """Two filters with the same P and inputs but different estimates (no process noise)."""
    sc = scenario.from_dict({"odometry": {"k_left_m": 0.0, "k_right_m": 0.0},
                             "estimation": {"target_model": model,
                                            "target_accel_sigma_mps2": 0.0,
                                            "target_turn_accel_sigma_radps2": 0.0}})
    a = cls(sc, Pose2D(0.0, 0.0, 0.0), Pose2D(5.0, 5.0, 0.0), 0.5, np.random.default_rng(0))
    b = cls(sc, Pose2D(40.0, -7.0, 2.5), Pose2D(-3.0, 9.0, -1.0), 1.5, np.random.default_rng(1))
    (b._f if cls is InvariantEstimator else b._ekf).P = a.P.copy()
    rng = np.random.default_rng(2)
    for _ in range(steps):
        dl, dr = 0.02 + 0.01 * rng.standard_normal(2)
        a.predict(dl, dr)
        b.predict(dl, dr)
    return a, b


def test_the_propagated_error_covariance_does_not_depend_on_the_estimate():
    """The invariant filter's name: along a trajectory, F (and so P without process
    noise) is the same whatever the estimate; the plain EKF's is not."""
    a, b = _propagate_pair(InvariantEstimator, "cv")
    np.testing.assert_allclose(a.P, b.P, rtol=1e-12, atol=0)
    ea, eb = _propagate_pair(JointEstimator, "cv")
    assert np.abs(ea.P - eb.P)[:3, :3].max() > 0.3 * np.abs(ea.P[:3, :3]).max()


@pytest.mark.parametrize("model", ["cv", "ctrv"])
def test_the_error_itself_is_invariant_under_odometry_and_cv_motion(model):
    """Truth and estimate driven by the same (noise-free) wheel travel: the robot part of
    xi = log(X X_hat^-1) does not move at all, however large it is, and the CV target's
    obeys xi_T' = xi_T + dt xi_v exactly (the dynamics are group-affine)."""
    est = _estimator(model, "robot")
    f = est._f
    x_hat = f.x.copy()
    delta = np.array([3.0, -2.0, 1.2, 1.0, -0.5, 0.3, -0.2, 0.1][: est.dim_x])
    f.retract(delta)
    truth = InvariantEstimator.__new__(InvariantEstimator)
    truth.__dict__.update(est.__dict__)  # same configuration; its own filter state
    from tracker.estimation.invariant import RightInvariantEKF

    truth._f = RightInvariantEKF(est.dim_x, est._vectors, est._f.ctrv_heading)
    truth._f.x = f.x.copy()
    truth._f.P = np.eye(est.dim_x)
    f.x = x_hat
    rng = np.random.default_rng(5)
    dt = est._dt
    for _ in range(150):
        dl, dr = 0.02 + 0.01 * rng.standard_normal(2)
        est.predict(dl, dr)
        truth.predict(dl, dr)
        tx = truth._f.x
        err = est.errors(Pose2D(*tx[:3]), tx[3:])
        np.testing.assert_allclose(err[:3], delta[:3], atol=1e-9)
        if model == "cv":
            delta[3:5] += dt * delta[5:7]
            np.testing.assert_allclose(err, delta, atol=1e-9)


@pytest.mark.parametrize("model", ["cv", "ctrv"])
def test_reinitialised_track_is_psd_and_consistent_with_the_robot(model):
    est = _estimator(model, "robot", reinit_after_rejections=3)
    obs = Observation(range_m=8.0, bearing_rad=math.pi / 2 - est.x[2])
    # far from the predicted target: gated out three times, then the track restarts
    for _ in range(3):
        assert not est.update(obs)[0]
    assert est.n_reinitialised == 1
    phi = est.x[2] + obs.bearing_rad
    assert est.x[3:5] == pytest.approx([est.x[0] + 8 * math.cos(phi),
                                        est.x[1] + 8 * math.sin(phi)], abs=1e-12)
    p = est.P
    assert np.allclose(p, p.T) and np.linalg.eigvalsh(p).min() > 0
    # robot-frame bearings: the new target error is xi_p + J_z dz, so its cross-covariance
    # with the robot is the robot's position rows
    np.testing.assert_allclose(p[3:5, :3], p[0:2, :3], atol=1e-15)
    assert est.update(obs)[0]


def test_consistent_where_the_plain_ekf_is_not():
    """The setup of test_estimation's EKF-SLAM test (robot-frame bearings, no landmarks,
    150 s, seeds 100-109), where the plain EKF's 10-run robot NEES ends above twice its
    99 % chi-square band: the invariant filter's stays inside the band at the start and
    over the last 10 s, and its 95 % pose region holds the truth at least 0.90 of the
    steps over all runs (measured 0.992: a little pessimistic here)."""
    from test_estimation import HONEST, anees_bounds, monte_carlo

    M = 10
    data = {**HONEST, "duration_s": 150.0,
            "odometry": {"k_left_m": 1e-6, "k_right_m": 1e-6},
            "sensor": {**HONEST["sensor"], "bearing_frame": "robot"},
            "estimation": {"target_accel_sigma_mps2": 0.3, "filter": "invariant_ekf"}}
    robot = monte_carlo(M, data, first_seed=100)["nees_robot"]
    lo, hi = anees_bounds(M, 3, 0.99)
    avg = robot.mean(axis=0)
    assert lo < avg[:300].mean() < hi
    assert lo < avg[-100:].mean() < hi, avg[-100:].mean()
    assert np.mean(robot <= chi2.ppf(0.95, 3)) >= 0.90


FILTER_CASES = [pytest.param(f, m, id=f"{f}-{m}") for f in ("ekf", "invariant_ekf")
                for m in ("cv", "ctrv")]


@pytest.mark.parametrize("backend", ["ideal", "physics"])
@pytest.mark.parametrize(("filt", "model"), FILTER_CASES)
def test_both_filters_through_the_runner_in_both_worlds(backend, filt, model):
    """4 s of PN on the estimate with a landmark, gating, slip-aware odometry: both
    filters run in both worlds, deterministically, and track the truth."""
    data = {"duration_s": 4.0, "seed": 3, "sim": {"stop_on_capture": False},
            "target": {"x_m": 6.0, "y_m": 3.0, "theta_rad": 1.0, "maneuver": "circle"},
            "odometry": {"slip_aware": True, "uncertainty": "se2"},
            "estimation": {"filter": filt, "target_model": model, "guidance_uses_estimate": True,
                           "landmarks": [{"x_m": 5.0, "y_m": -3.0}]}}
    sc = scenario.from_dict(data)
    a, b = runner.run(sc, backend), runner.run(sc, backend)
    assert a.ok, a.failure
    for col in ("est_robot_x_m", "est_target_x_m", "nees_robot", "est_robot_cov_xx_m2"):
        np.testing.assert_array_equal(a.table[col], b.table[col])
    m = a.metrics
    assert m["n_landmark_accepted"] > 0 and m["n_target_accepted"] > 0
    assert m["robot_pos_rmse_m"] < 0.1 and m["target_pos_rmse_m"] < 1.5
    for key in ("nees_robot_mean", "nees_target_mean", "pose95_coverage_robot",
                "dead_reckoning_coverage95"):
        assert m[key] is not None and math.isfinite(m[key]), key
    assert np.all(a.table["est_robot_cov_xx_m2"] > 0)


@pytest.mark.parametrize("frame", ["robot", "world"])
@pytest.mark.parametrize("point", [None, LANDMARK], ids=["target", "landmark"])
def test_second_order_measurement_terms_against_monte_carlo(frame, point):
    """The predicted measurement's mean (h + the second-order term) and covariance
    (H P H^T + the second-order term) against the exact h of X = exp(xi) X_hat, xi ~
    N(0, P), for a P as the world-frame filter has it: heading sigma 0.14 rad, the
    line-of-sight error xi_T - xi_p (or xi_p for a landmark) anticorrelated with the
    rotation's lever arm -xi_th J d, the Cartesian relative error small. The second-order
    terms taken from cov(xi_T - xi_p) alone predicted a range bias of 0.24 m and a range
    variance 2.5x the truth here. Bounds: 5 standard errors of the sample mean, and 5 %
    of the sample variance (its standard error is 1.6 % at 8000 samples)."""
    sc = scenario.from_dict({"sensor": {"bearing_frame": frame},
                             "estimation": {"landmarks": [{"x_m": 3.0, "y_m": -4.0}]}})
    est = InvariantEstimator(sc, Pose2D(30.0, 20.0, 0.5), Pose2D(50.0, 32.0, 1.0), 0.7,
                             np.random.default_rng(0))
    f, n = est._f, est.dim_x
    rng = np.random.default_rng(5)
    a = rng.standard_normal((n, n)) * 0.1
    p = a @ a.T
    p[2, :] = p[:, 2] = 0.0
    p[2, 2] = 0.02
    x0 = f.x.copy()
    d = x0[3:5] - x0[0:2] if point is None else np.array(point) - x0[0:2]
    t = np.eye(n)
    t[[3, 0][point is not None], 2], t[[4, 1][point is not None], 2] = (
        (d[1], -d[0]) if point is None else (x0[1], -x0[0]))
    f.P = t @ p @ t.T
    hx, h, mean, extra = est._jacobian(point)
    xi = rng.multivariate_normal(np.zeros(n), f.P, 8000)
    z = np.empty((len(xi), 2))
    for k, e in enumerate(xi):
        f.x = x0.copy()
        f.retract(e)
        z[k] = est._jacobian(point)[0]
    f.x = x0
    dz = z - hx
    dz[:, 1] = (dz[:, 1] + math.pi) % (2 * math.pi) - math.pi
    cov = np.cov(dz.T)
    se = np.sqrt(np.diag(cov) / len(dz))
    assert np.all(np.abs(dz.mean(0) - mean) <= 5 * se), (dz.mean(0), mean)
    pred = h @ f.P @ h.T + extra
    np.testing.assert_allclose(np.diag(pred), np.diag(cov), rtol=0.05, err_msg=f"{mean} {dz.mean(0)}")


# ---- the fast filter against a frozen copy of the unoptimised code (issue 12) -------

FROZEN_CASES = [pytest.param(m, f, id=f"{m}-{f}") for m in ("cv", "ctrv") for f in ("robot", "world")]


def _assert_close_per_element(got: np.ndarray, want: np.ndarray, tol: float) -> float:
    """Every element of P within tol of the frozen one, relative to its own scale
    sqrt(P_ii P_jj) (what the element is measured against: a correlation of 1e-12)."""
    d = np.sqrt(np.abs(np.diag(want)))
    scale = np.outer(d, d)
    worst = float((np.abs(got - want) / scale).max())
    assert worst < tol, worst
    return worst


@pytest.mark.parametrize(("model", "frame"), FROZEN_CASES)
def test_fast_invariant_filter_gives_the_frozen_filters_estimates(model, frame):
    # The same wheel travels (slip-aware k_scale now and then) and observations (target
    # and two landmarks, outliers gated out, lost tracks restarted) through today's
    # invariant filter and the frozen copy of the unoptimised one (tests/frozen_invariant.py,
    # with the corrected se2.second_order_noise): every estimate element to 1e-12 of its
    # size (angles: of 1 rad) and every covariance element to 1e-12 of
    # sqrt(P_ii P_jj), after every predict and every update, and the same gate verdicts,
    # NIS, restarts, errors and Cartesian covariance.
    import frozen_invariant

    sc = scenario.from_dict({
        "sensor": {"bearing_frame": frame},
        "estimation": {"target_model": model, "reinit_after_rejections": 3,
                       "filter": "invariant_ekf",
                       "landmarks": [{"x_m": 5.0, "y_m": 0.0}, {"x_m": 0.0, "y_m": 8.0}]},
    }, "test")
    args = (sc, Pose2D(0.0, 0.0, 0.3), Pose2D(6.0, 4.0, 1.0), 0.8)
    fast = InvariantEstimator(*args, np.random.default_rng(3))
    frozen = frozen_invariant.InvariantEstimator(*args, np.random.default_rng(3))
    rng = np.random.default_rng(4)
    robot, target = np.array([0.0, 0.0, 0.3]), np.array([6.0, 4.0])
    tol = 1e-12
    # ctrv: the Jacobian's v/w^2 (sin th - sin th1) + v dt cos th1 / w cancels to
    # v dt^2 / 2, amplifying a rounding difference in the turn rate w by 2 / (|w| dt);
    # with w weakly observed and wandering near 0, two correct implementations drift
    # apart past 1e-12 after ~80 steps (as the plain EKF's frozen test notes). So ctrv
    # runs free for its first 60 steps, then every operation (predict, update,
    # restart) is checked from the frozen filter's own state (resynchronised after
    # each check): 1e-12 per operation.
    n_steps, free_steps, turn = (1500, 1500, 0.001) if model == "cv" else (400, 60, 0.001)
    x_scale = np.ones(fast.dim_x)

    def check():
        x_scale[:] = np.maximum(x_scale, np.abs(frozen.x))
        assert float((np.abs(fast.x - frozen.x) / x_scale).max()) < tol
        _assert_close_per_element(fast.P, frozen.P, tol)
        if k >= free_steps:
            fast._f.x, fast._f.P = frozen.x.copy(), frozen.P.copy()

    k = 0
    check()
    updates = 0
    for k in range(n_steps):  # noqa: B007  (check reads k)
        d_left, d_right = 0.02 + 0.004 * rng.standard_normal(2)
        if k % 50 == 25:
            d_left, d_right = -d_left, d_right  # a spin on the spot now and then
        scale = 1.0 if k % 7 else 3.0
        fast.predict(d_left, d_right, scale)
        frozen.predict(d_left, d_right, scale)
        check()
        robot = odometry.step_pose(robot, d_left, d_right, sc.robot.wheelbase_m)
        target += 0.016 * np.array([math.cos(turn * k), math.sin(turn * k)])
        if k % 5 == 0:
            points = [(None, target)] + [(j, np.array(p)) for j, p in
                                         enumerate(((5.0, 0.0), (0.0, 8.0)))]
            for landmark, (px, py) in points:
                dx, dy = px - robot[0], py - robot[1]
                psi = math.atan2(dy, dx)
                bearing = wrap_angle(psi - robot[2]) if frame == "robot" else psi
                outlier = 2.0 if k % 95 == 0 else 0.0  # now and then far outside the gate
                obs = Observation(range_m=math.hypot(dx, dy) + 0.3 * rng.standard_normal()
                                  + outlier, bearing_rad=wrap_angle(
                                      bearing + 0.2 * rng.standard_normal() + outlier),
                                  landmark=landmark)
                got, want = fast.update(obs), frozen.update(obs)
                assert got[0] == want[0]
                assert got[1] == pytest.approx(want[1], rel=tol, abs=tol)
                updates += got[0]
                check()
        fast.keep_covariance_row()
        frozen.keep_covariance_row()
    assert updates > n_steps / 3 and fast.n_rejected > 5 and fast.n_reinitialised >= 1
    assert (fast.n_accepted, fast.n_rejected, fast.n_reinitialised, fast.n_landmark_accepted,
            fast.n_landmark_rejected) == (
        frozen.n_accepted, frozen.n_rejected, frozen.n_reinitialised,
        frozen.n_landmark_accepted, frozen.n_landmark_rejected)
    for got_p, want_p in zip(fast.covariance_rows(), frozen.covariance_rows(), strict=True):
        _assert_close_per_element(got_p, want_p, tol)  # (kept as each step ended)
    truth = frozen.target_truth_vector(Pose2D(6.0, 4.0, 1.0), 0.8, 0.0)
    np.testing.assert_allclose(fast.errors(Pose2D(*robot), truth),
                               frozen.errors(Pose2D(*robot), truth), rtol=0, atol=1e-9)
    _assert_close_per_element(fast.cartesian_cov(), frozen.cartesian_cov(), 1e-9)


def test_compiled_kernels_repeat_the_python_and_numpy_operations_bit_for_bit():
    # tracker.estimation.kernels' premise: its primitives give the very bits of the
    # Python float code and the numpy (OpenBLAS) products they replaced, so that every
    # output stays the same (the frozen-filter test above checks the whole filter).
    from tracker.estimation import invariant, kernels

    rng = np.random.default_rng(11)
    for _ in range(3000):
        a = float(rng.standard_normal() * 10.0)
        assert kernels.wrap_angle(a) == wrap_angle(a)
        th = float(rng.standard_normal() * 10.0 ** rng.integers(-9, 1))
        assert kernels.v_matrix(th) == invariant._v_matrix(th)
    for n in (7, 8):
        for _ in range(300):
            p = rng.standard_normal((n, n))
            ht = rng.standard_normal((n, 2))
            pht = np.empty((n, 2))
            kernels.gemm_fma(p, ht, pht)
            assert np.array_equal(pht, np.dot(p, ht))
            li = np.array([[rng.standard_normal(), rng.standard_normal()],
                           [0.0, rng.standard_normal()]])
            w = np.empty((n, 2))
            kernels.gemm_fma(pht, li, w)
            assert np.array_equal(w, np.dot(pht, li))
            wwt = np.empty((n, n))
            kernels.gemm_fma(w, np.ascontiguousarray(w.T), wwt)
            assert np.array_equal(wwt, np.dot(w, w.T))
            z0, z1 = (float(v) for v in rng.standard_normal(2))
            d = np.empty(n)
            kernels.gemv2_fma(w, z0, z1, d)
            assert np.array_equal(d, np.dot(w, (z0, z1)))


def test_a_covariance_read_stays_what_it_was():
    # P is a read-only view of one row of the filter's covariance history: later
    # predicts and updates write new rows, so what was read does not change, and the
    # history grows past its first allocation.
    est = _estimator("cv", "robot")
    p0 = est.P
    before = p0.copy()
    with pytest.raises(ValueError):
        p0[0, 0] = 1.0
    rows = est._f._buf.shape[0]
    for _ in range(rows + 10):
        est.predict(0.02, 0.021)
        est.keep_covariance_row()
    est.update(Observation(range_m=7.5, bearing_rad=0.4))
    assert np.array_equal(p0, before) and not np.array_equal(est.P, before)
    assert est._f._buf.shape[0] > rows
    kept = est.covariance_rows()
    assert kept.shape == (rows + 10, 7, 7) and np.array_equal(kept[-1], est._f.P_prior)


@pytest.mark.parametrize("model", ["cv", "ctrv"])
def test_cartesian_entries_are_numpys_stacked_products_bit_for_bit(model):
    # estimate_rows' Cartesian covariance columns: kernels.cartesian_entries against the
    # stacked t_inv @ p_rows @ t_inv^T that it replaces (the same fma chains).
    from tracker.estimation import kernels

    est = _estimator(model, "world")
    f, n = est._f, est.dim_x
    rng = np.random.default_rng(12)
    rows = 400
    x = rng.standard_normal((rows, n)) * 20.0
    a = rng.standard_normal((rows, n, n))
    p = a @ a.transpose(0, 2, 1)
    t_inv = np.broadcast_to(np.eye(n), (rows, n, n)).copy()
    v = est._vectors
    for i in range(0, len(v), 2):
        t_inv[:, v[i], 2], t_inv[:, v[i + 1], 2] = -x[:, v[i + 1]], x[:, v[i]]
    if model == "ctrv":
        t_inv[:, 5, 2] = 1.0
    want = t_inv @ p @ t_inv.transpose(0, 2, 1)
    got = np.empty((rows, len(kernels.CARTESIAN_ENTRIES)))
    kernels.cartesian_entries(x, p, f._vector_index, f._heading_index, got)
    for e, (i, j) in enumerate(kernels.CARTESIAN_ENTRIES):
        assert np.array_equal(got[:, e], want[:, i, j])
