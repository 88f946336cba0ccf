"""Joint EKF: ellipses, Jacobians by finite differences, one predict/update against a hand
computation, gating, and consistency (NEES, NIS) by seeded Monte Carlo against chi-square
bounds -- including the known inconsistency of the robot-frame joint EKF."""

import math

import numpy as np
import pytest
from common import monte_carlo_odometry
from scipy.stats import chi2

from tracker.core import runner, scenario
from tracker.core.state import Pose2D, wrap_angle
from tracker.estimation import ekf as estimation
from tracker.estimation.ekf import JointEstimator
from tracker.models import odometry
from tracker.models.sensing import Observation

# ---- error ellipses ---------------------------------------------------------------


@pytest.mark.parametrize(("p", "k"), [(0.394, 1.0), (0.865, 2.0), (0.95, 2.447), (0.989, 3.0)])
def test_ellipse_scale_factors(p, k):
    # The table's p are rounded (1 - e^{-1/2} = 0.39347 is quoted as 39.4 %, 1 - e^{-2} =
    # 0.8647, 1 - e^{-4.5} = 0.98889): exact to 1e-3 in p, and k(p) = sqrt(-2 ln(1 - p))
    # within |dk/dp| * 1e-3 = 1e-3 / (k (1 - p)) of the table's k (0.03 at 98.9 %).
    assert abs(1 - math.exp(-k * k / 2) - p) < 1e-3
    assert estimation.ellipse_scale(1 - math.exp(-k * k / 2)) == pytest.approx(k, rel=1e-12)
    assert estimation.ellipse_scale(p) == pytest.approx(k, abs=1e-3 / (k * (1 - p)))


def test_ellipse_scale_is_the_2d_chi_square_quantile():
    for p in (0.1, 0.5, 0.95, 0.999):
        assert estimation.ellipse_scale(p) ** 2 == pytest.approx(chi2.ppf(p, 2), rel=1e-12)


def test_error_ellipse_against_eigen_decomposition():
    rng = np.random.default_rng(5)
    for _ in range(50):
        a = rng.standard_normal((2, 2))
        cov = a @ a.T + 1e-3 * np.eye(2)
        major, minor, angle = estimation.error_ellipse(cov, 0.95)
        lam, vec = np.linalg.eigh(cov)
        k = math.sqrt(chi2.ppf(0.95, 2))
        assert (major, minor) == pytest.approx((k * math.sqrt(lam[1]), k * math.sqrt(lam[0])),
                                               rel=1e-9)
        assert -math.pi / 2 < angle <= math.pi / 2
        # The major axis direction, up to sign.
        u = vec[:, 1]
        assert abs(math.cos(angle) * u[1] - math.sin(angle) * u[0]) < 1e-9


def test_error_ellipse_axis_aligned_and_degenerate():
    assert estimation.error_ellipse(np.diag([4.0, 1.0]), 0.394) == pytest.approx(
        (2.0 * estimation.ellipse_scale(0.394), estimation.ellipse_scale(0.394), 0.0))
    major, minor, angle = estimation.error_ellipse(np.diag([1.0, 9.0]), 0.95)
    assert angle == pytest.approx(math.pi / 2)
    assert estimation.error_ellipse(np.zeros((2, 2)), 0.95) == (0.0, 0.0, 0.0)


@pytest.mark.parametrize(("cov", "p", "match"), [
    (np.eye(2), 1.0, "probability must be in"),
    (np.eye(2), 0.0, "probability must be in"),
    (np.eye(3), 0.95, "2x2"),
    (np.array([[1.0, 0.5], [0.0, 1.0]]), 0.95, "symmetric"),
    (np.array([[1.0, 2.0], [2.0, 1.0]]), 0.95, "positive semi-definite"),
    (np.array([[np.nan, 0.0], [0.0, 1.0]]), 0.95, "finite"),
])
def test_error_ellipse_rejects_bad_input(cov, p, match):
    with pytest.raises(ValueError, match=match):
        estimation.error_ellipse(cov, p)


# ---- Jacobians by finite differences -----------------------------------------------


def numeric_jacobian(f, x, h, angle_rows=()):
    cols = []
    for j in range(x.size):
        e = np.zeros(x.size)
        e[j] = h
        d = f(x + e) - f(x - e)
        for r in angle_rows:
            d[r] = wrap_angle(d[r])
        cols.append(d / (2 * h))
    return np.column_stack(cols)


def assert_jacobian(ana, num, rel=1e-5):
    """Agreement to rel 1e-5 of the Jacobian's largest entry (mujoco's check_jacobian style)."""
    scale = max(1.0, float(np.abs(num).max()))
    np.testing.assert_allclose(ana, num, rtol=0, atol=rel * scale)


@pytest.mark.parametrize("omega", [0.8, -0.4, 1e-2, 1e-4, 1e-7, 0.0])
@pytest.mark.parametrize("theta", [0.3, 3.0])
def test_ctrv_jacobian_matches_finite_differences(omega, theta):
    # Small turn rates cross the 1e-6 branch switch of ctrv_step; h = 1e-4 keeps the
    # rounding of the arc formula's (v/w)(sin - sin) cancellation (~eps v / w / h) below
    # 1e-7 at w = 1e-4, and truncation (h^2 times third derivatives of O(dt^3)) is tiny.
    dt = 0.1
    x = np.array([2.0, -1.0, theta, 1.3, omega])
    num = numeric_jacobian(lambda z: estimation.ctrv_step(z, dt), x, h=1e-4, angle_rows=(2,))
    assert_jacobian(estimation.ctrv_jacobian(x, dt), num)


def test_ctrv_step_is_exact_on_a_circle():
    n, dt = 1000, 0.01
    x = np.array([0.0, 0.0, 0.0, 1.0, 2 * math.pi / (n * dt)])
    for _ in range(n):
        x = estimation.ctrv_step(x, dt)
    assert x[:2] == pytest.approx([0.0, 0.0], abs=1e-9)


def test_cv_transition_is_the_cv_step():
    dt = 0.25
    step = lambda z: np.array([z[0] + dt * z[2], z[1] + dt * z[3], z[2], z[3]])  # noqa: E731
    x = np.array([1.0, 2.0, -0.5, 0.7])
    assert_jacobian(estimation.cv_transition(dt), numeric_jacobian(step, x, h=1e-4))
    assert estimation.cv_transition(dt) @ x == pytest.approx(step(x))


def test_cv_process_noise_is_dt_consistent():
    # Continuous white acceleration: n steps of dt/n compose to exactly one step of dt,
    # sum_i F^i Q(dt/n) F^iT = Q(dt).
    dt, n, sigma = 0.8, 16, 0.3
    f, q = estimation.cv_transition(dt / n), estimation.cv_process_noise(dt / n, sigma)
    p = np.zeros((4, 4))
    for _ in range(n):
        p = f @ p @ f.T + q
    np.testing.assert_allclose(p, estimation.cv_process_noise(dt, sigma), rtol=1e-12, atol=1e-15)
    assert estimation.cv_process_noise(1.0, sigma)[2, 2] == pytest.approx(sigma**2)


def test_ctrv_process_noise_grows_speed_and_turn_rate_variance_by_sigma2_dt():
    q = estimation.ctrv_process_noise(np.array([0, 0, 0.4, 1.0, 0.1]), 0.05, 0.3, 0.1)
    assert q[3, 3] == pytest.approx(0.3**2 * 0.05) and q[4, 4] == pytest.approx(0.1**2 * 0.05)
    assert np.allclose(q, q.T) and np.all(np.linalg.eigvalsh(q) > -1e-18)


@pytest.mark.parametrize("robot_frame", [True, False], ids=["robot_frame", "world_frame"])
@pytest.mark.parametrize("point", [None, (4.0, -3.0)], ids=["target", "landmark"])
@pytest.mark.parametrize("n", [7, 8])
def test_range_bearing_jacobian(robot_frame, point, n):
    rng = np.random.default_rng(11)
    for _ in range(5):
        x = rng.uniform(-5, 5, n)
        x[2] = rng.uniform(-math.pi, math.pi)

        def h_of(z):
            return estimation.range_bearing(z, point, robot_frame)[0]

        hx, jac = estimation.range_bearing(x, point, robot_frame)
        assert jac.shape == (2, n)
        assert_jacobian(jac, numeric_jacobian(h_of, x, h=1e-6, angle_rows=(1,)))
        dx, dy = (x[3] - x[0], x[4] - x[1]) if point is None else (point[0] - x[0],
                                                                   point[1] - x[1])
        psi = math.atan2(dy, dx)
        assert hx[0] == pytest.approx(math.hypot(dx, dy))
        assert hx[1] == pytest.approx(wrap_angle(psi - x[2]) if robot_frame else psi)


def test_odometry_and_ekf_use_the_same_robot_prediction():
    # The EKF's robot block is the odometry model: same mean, same F, same noise.
    sc = scenario.Scenario()
    est = estimation.JointEstimator(sc, Pose2D(0, 0, 0.2), Pose2D(5, 5, 0), 0.5,
                                    np.random.default_rng(0))
    x0, p0 = est.x.copy(), est.P.copy()
    est.predict(0.011, 0.013)
    pose, cov = odometry.propagate(x0[:3], p0[:3, :3], 0.011, 0.013, wheelbase_m=0.3,
                                   k_left_m=sc.odometry.k_left_m, k_right_m=sc.odometry.k_right_m)
    assert est.x[:3] == pytest.approx(pose, abs=1e-15)
    np.testing.assert_allclose(est.P[:3, :3], cov, rtol=1e-13, atol=1e-20)


# ---- one step against a hand computation ------------------------------------------------


@pytest.mark.parametrize("frame", ["robot", "world"])
def test_predict_and_joseph_update_against_hand_computation(frame):
    sc = scenario.from_dict({"sensor": {"bearing_frame": frame, "range_sigma_m": 0.3,
                                        "bearing_sigma_rad": 0.04}})
    est = estimation.JointEstimator(sc, Pose2D(0.5, -0.2, 0.3), Pose2D(6.0, 4.0, 1.0), 0.8,
                                    np.random.default_rng(3))
    x, p = est.x.copy(), est.P.copy()
    dt, b, k = sc.sim.control_dt_s, sc.robot.wheelbase_m, sc.odometry.k_left_m
    dl, dr = 0.019, 0.021

    # predict: x' = f(x, u), P' = F P F^T + Q, block diagonal in robot and target.
    fp, fd = odometry.jacobians(x[2], dl, dr, b)
    f = np.eye(7)
    f[:3, :3], f[3:, 3:] = fp, estimation.cv_transition(dt)
    q = np.zeros((7, 7))
    q[:3, :3] = fd @ np.diag([k * dr, k * dl]) @ fd.T
    q[3:, 3:] = estimation.cv_process_noise(dt, sc.estimation.target_accel_sigma_mps2)
    x_pred = np.concatenate([odometry.step_pose(x[:3], dl, dr, b),
                             estimation.cv_transition(dt) @ x[3:]])
    p_pred = f @ p @ f.T + q
    est.predict(dl, dr)
    np.testing.assert_allclose(est.x, x_pred, rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(est.P, p_pred, rtol=1e-12, atol=1e-18)

    # update: Joseph form, bearing residual wrapped.
    z = np.array([7.0, 0.55])
    hx, h = estimation.range_bearing(x_pred, None, frame == "robot")
    y = z - hx
    y[1] = wrap_angle(y[1])
    r = np.diag([0.3**2, 0.04**2])
    s = h @ p_pred @ h.T + r
    kg = p_pred @ h.T @ np.linalg.inv(s)
    ikh = np.eye(7) - kg @ h
    ok, nis = est.update(Observation(range_m=z[0], bearing_rad=z[1]))
    assert ok and est.n_accepted == 1 and est.n_rejected == 0
    assert nis == pytest.approx(float(y @ np.linalg.solve(s, y)), rel=1e-12)
    x_post = x_pred + kg @ y
    x_post[2] = wrap_angle(x_post[2])
    np.testing.assert_allclose(est.x, x_post, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(est.P, ikh @ p_pred @ ikh.T + kg @ r @ kg.T, rtol=1e-10,
                               atol=1e-16)
    assert np.allclose(est.P, est.P.T, atol=1e-15)


def test_bearing_residual_wraps_across_pi():
    # A target straight behind (world bearing ~ pi): a measurement of -pi + 0.01 against a
    # prediction of pi - 0.01 is a 0.02 rad residual, not 2 pi - 0.02.
    sc = scenario.from_dict({"sensor": {"bearing_frame": "world"},
                             "estimation": {"init_target_pos_sigma_m": 0.5}})
    est = estimation.JointEstimator(sc, Pose2D(0, 0, 0), Pose2D(-10.0, 0.1, 0), 0.5,
                                    np.random.default_rng(1))
    hx, _ = estimation.range_bearing(est.x, None, False)
    z_b = wrap_angle(hx[1] + 0.02)
    ok, nis = est.update(Observation(range_m=hx[0], bearing_rad=z_b))
    assert ok and nis < 1.0
    assert abs(wrap_angle(estimation.range_bearing(est.x, None, False)[0][1] - hx[1])) < 0.02


def test_gate_rejects_an_outlier_and_counts_it():
    sc = scenario.from_dict({"estimation": {"landmarks": [{"x_m": 3.0, "y_m": 0.0}]}})
    est = estimation.JointEstimator(sc, Pose2D(0, 0, 0), Pose2D(8, 6, 0), 0.5,
                                    np.random.default_rng(2))
    x, p = est.x.copy(), est.P.copy()
    hx, _ = estimation.range_bearing(x, None, True)
    ok, nis = est.update(Observation(range_m=hx[0] + 50.0, bearing_rad=hx[1]))
    assert not ok and nis > est.gate == pytest.approx(chi2.ppf(0.999, 2))
    assert (est.n_accepted, est.n_rejected) == (0, 1)
    assert np.array_equal(est.x, x) and np.array_equal(est.P, p)  # untouched
    ok, _ = est.update(Observation(range_m=hx[0] + 0.1, bearing_rad=hx[1], landmark=None))
    assert ok and (est.n_accepted, est.n_rejected) == (1, 1)
    lh, _ = estimation.range_bearing(est.x, (3.0, 0.0), True)
    assert not est.update(Observation(range_m=lh[0], bearing_rad=lh[1] + 1.0, landmark=0))[0]
    assert est.update(Observation(range_m=lh[0], bearing_rad=lh[1], landmark=0))[0]
    assert (est.n_landmark_accepted, est.n_landmark_rejected) == (1, 1)
    assert (est.n_accepted, est.n_rejected) == (1, 1)


def test_nees_function():
    cov = np.diag([4.0, 1.0])
    assert estimation.nees(np.array([2.0, 1.0]), cov) == pytest.approx(2.0)


# ---- consistency by seeded Monte Carlo -----------------------------------------------


def monte_carlo(M: int, data: dict, first_seed: int = 1000) -> dict[str, np.ndarray]:
    """Stack nees_robot, nees_target, nis and error columns of M seeded runs, (M, rows)."""
    out: dict[str, list] = {}
    for m in range(M):
        res = runner.run(scenario.from_dict({**data, "seed": first_seed + m}))
        t = res.table
        for c in ("nees_robot", "nees_target", "nis"):
            out.setdefault(c, []).append(t[c])
        ex, ey = t["est_robot_x_m"] - t["robot_x_m"], t["est_robot_y_m"] - t["robot_y_m"]
        out.setdefault("robot_pos_err2", []).append(ex**2 + ey**2)
        sxx, sxy, syy = (t["est_robot_cov_xx_m2"], t["est_robot_cov_xy_m2"],
                         t["est_robot_cov_yy_m2"])
        out.setdefault("nees_robot_pos", []).append(
            (syy * ex**2 - 2 * sxy * ex * ey + sxx * ey**2) / (sxx * syy - sxy**2))
        dx, dy = t["odo_x_m"] - t["robot_x_m"], t["odo_y_m"] - t["robot_y_m"]
        oxx, oxy, oyy = t["odo_cov_xx_m2"], t["odo_cov_xy_m2"], t["odo_cov_yy_m2"]
        out.setdefault("nees_odo_pos", []).append(
            (oyy * dx**2 - 2 * oxy * dx * dy + oxx * dy**2) / (oxx * oyy - oxy**2))
        out.setdefault("odo_pos_err2", []).append(dx**2 + dy**2)
    return {k: np.array(v) for k, v in out.items()}


def anees_bounds(M: int, dof: int, p: float) -> tuple[float, float]:
    """Two-sided bounds on the M-run average of a chi-square(dof) statistic."""
    lo, hi = chi2.ppf([(1 - p) / 2, (1 + p) / 2], M * dof)
    return lo / M, hi / M


DT = 0.1
#: A run the joint EKF should be honest on: world-frame bearing (so h does not depend
#: on the robot heading), a straight target that the CV model describes exactly (a tiny
#: white acceleration), the target far enough never to be caught, and wheel noise small
#: enough (k = 1e-8 m^2/m, fine encoders) that the first-order odometry covariance holds
#: over the 30 m driven: its second-order along-track error k D^2 / (2 b^2) stays at
#: sqrt(k/2) D^1.5 / b^2 = 0.13 of the along-track sigma (see
#: test_first_order_odometry_covariance_is_overconfident_over_long_distances).
HONEST = {
    "duration_s": 30.0,
    "sim": {"control_dt_s": DT, "stop_on_capture": False},
    "physics": {"timestep_s": DT},
    "robot": {"speed_mps": 1.0},
    "target": {"x_m": 50.0, "y_m": 30.0, "theta_rad": math.pi / 2, "speed_mps": 0.9},
    "odometry": {"k_left_m": 1e-8, "k_right_m": 1e-8, "ticks_per_rev": 1 << 20},
    "sensor": {"bearing_frame": "world", "rate_hz": 10.0},
    "estimation": {"target_accel_sigma_mps2": 1e-3, "filter": "ekf"},
}


def test_ekf_is_consistent_on_the_honest_case_nees_and_nis_within_chi_square_bounds():
    M = 30
    mc = monte_carlo(M, HONEST)
    n_rows = mc["nees_robot"].shape[1]
    # Five well-separated instants (the statistic is correlated in time), each checked
    # two-sided at 99 % for the M-run average: M * ANEES ~ chi2(M * dof).
    checks = np.linspace(0, n_rows - 1, 5).astype(int)
    for name, dof in (("nees_robot", 3), ("nees_target", 4)):
        lo, hi = anees_bounds(M, dof, 0.99)
        avg = mc[name].mean(axis=0)
        for i in checks:
            assert lo < avg[i] < hi, (name, i, avg[i], lo, hi)
    # NIS (2 dof) at every observation: the fraction of instants whose M-run average is
    # inside its 95 % band must be near 95 % (>= 85 %: 400 correlated instants).
    lo, hi = anees_bounds(M, 2, 0.95)
    anis = np.nanmean(mc["nis"], axis=0)[1:]
    inside = np.mean((anis > lo) & (anis < hi))
    assert inside >= 0.85, inside
    lo, hi = anees_bounds(M, 2, 0.99)
    for i in checks[1:]:
        assert lo < anis[i - 1] < hi




def test_first_order_odometry_covariance_is_overconfident_over_long_distances():
    """Chong-Kleeman's covariance is first order; the along-track error is not.

    Driving straight, the heading random walk (variance 2 k s / b^2) shortens the
    along-track progress by (1/2) integral theta^2 ds, whose mean is -k D^2 / (2 b^2) and
    whose spread grows like D^2, while the first-order along-track sigma is only
    sqrt(k D / 2). Their ratio, about sqrt(k/2) D^1.5 / b^2, passes 1 after a few tens of
    metres at k = 1e-5 (b = 0.3 m): the NEES of dead reckoning then exceeds its
    chi-square band with no filter involved (the banana-shaped distribution).
    """
    b, k, M = 0.3, 1e-5, 1000
    lo, hi = anees_bounds(M, 3, 0.99)
    for D, consistent in ((1.0, True), (20.0, False)):
        n = 40
        end = monte_carlo_odometry(D / n, D / n, n, k, M, seed=99)
        pose, cov = np.zeros(3), np.zeros((3, 3))
        for _ in range(n):
            pose, cov = odometry.propagate(pose, cov, D / n, D / n, wheelbase_m=b,
                                           k_left_m=k, k_right_m=k)
        err = end - pose
        anees = float(np.mean(np.einsum("ij,ij->i", err, np.linalg.solve(cov, err.T).T)))
        if consistent:
            assert lo < anees < hi, (D, anees)
        else:
            assert anees > 3 * hi, (D, anees)
            # The second-order along-track bias, to 4 standard errors of the sample mean.
            bias = -k * D**2 / (2 * b**2)
            assert abs(err[:, 0].mean() - bias) < 4 * err[:, 0].std() / math.sqrt(M)
            # The lateral and heading variances are still first order: within chi-square.
            for i in (1, 2):
                vlo, vhi = chi2.ppf([0.0005, 0.9995], M - 1) / (M - 1) * cov[i, i]
                assert vlo < np.var(err[:, i], ddof=1) < vhi


def test_robot_frame_joint_ekf_robot_nees_grows_on_long_runs_known_ekf_slam_issue():
    """The known EKF-SLAM inconsistency (Huang, Mourikis & Roumeliotis 2008/2010), pinned.

    Bearing in the robot frame, no landmarks, a target that may manoeuvre (white
    acceleration 0.3 m/s^2): the robot's absolute pose is not observable (rotate and
    shift the whole scene and every measurement stays the same), yet the EKF, linearising
    at different estimates over time, can gain spurious information in those directions.
    Over 150 s (150 m driven, k = 1e-6) the 10-run robot NEES ends far above its
    chi-square band (19.0 against an upper bound of 5.4 over the last 10 s).

    Two things this does NOT show. The world-frame filter is not consistent here either:
    its robot NEES ends at 8.6, above the band, because over 150 m the first-order
    odometry covariance is itself overconfident (previous test) and a world-frame
    bearing hardly informs the robot's pose. And the robot-frame excess is heavy-tailed:
    one run of ten ends at NEES 128, the median run is about as honest as the
    world-frame median. Seeded (seeds 100-109): fixed numbers, not tolerances.
    """
    M = 10
    data = {**HONEST, "duration_s": 150.0,
            "odometry": {"k_left_m": 1e-6, "k_right_m": 1e-6},
            "sensor": {**HONEST["sensor"], "bearing_frame": "robot"},
            "estimation": {"target_accel_sigma_mps2": 0.3, "filter": "ekf"}}
    robot = monte_carlo(M, data, first_seed=100)["nees_robot"]
    world = monte_carlo(M, {**data, "sensor": {**data["sensor"], "bearing_frame": "world"}},
                        first_seed=100)["nees_robot"]
    lo, hi = anees_bounds(M, 3, 0.99)
    last = slice(-100, None)  # the last 10 s
    early = slice(0, 300)     # the first 30 s: both honest
    r_avg, w_avg = robot.mean(axis=0), world.mean(axis=0)
    assert lo < r_avg[early].mean() < hi and lo < w_avg[early].mean() < hi
    assert r_avg[last].mean() > 2 * hi, r_avg[last].mean()
    assert w_avg[last].mean() > hi, w_avg[last].mean()
    assert r_avg[last].mean() > 1.5 * w_avg[last].mean()
    assert robot[:, last].mean(axis=1).max() > 10 * hi  # the heavy tail


def test_landmarks_bound_the_drift():
    # Large wheel noise (k = 1e-4) over a 40 s run: dead reckoning drifts by metres;
    # two known beacons keep the robot estimate within decimetres, seed after seed.
    data = {**HONEST, "odometry": {"k_left_m": 1e-4, "k_right_m": 1e-4},
            "sensor": {**HONEST["sensor"], "bearing_frame": "robot"},
            "estimation": {"target_accel_sigma_mps2": 0.3, "filter": "ekf"}}
    with_lm = {**data, "estimation": {**data["estimation"], "landmarks": [
        {"x_m": 20.0, "y_m": 0.0}, {"x_m": 10.0, "y_m": 25.0}]}}
    M = 6
    free, fixed = monte_carlo(M, data), monte_carlo(M, with_lm)
    rmse_free = np.sqrt(free["robot_pos_err2"][:, -50:].mean(axis=1))
    rmse_fixed = np.sqrt(fixed["robot_pos_err2"][:, -50:].mean(axis=1))
    assert np.all(rmse_fixed < rmse_free / 5), (rmse_fixed, rmse_free)
    assert np.all(rmse_fixed < 0.3)


def test_a_lost_target_track_is_restarted_from_the_observation():
    sc = scenario.from_dict({"estimation": {"reinit_after_rejections": 3},
                             "sensor": {"bearing_frame": "robot"}})
    robot0, target0 = Pose2D(0.0, 0.0, 0.5), Pose2D(10.0, 0.0, 0.0)
    est = JointEstimator(sc, robot0, target0, 0.5, np.random.default_rng(0))
    # The target is really at (0, 8): range 8, bearing pi/2 - 0.5 in the robot frame.
    obs = Observation(range_m=8.0, bearing_rad=math.pi / 2 - est.x[2])
    for i in range(3):
        ok, _ = est.update(obs)
        assert not ok
        assert est.n_reinitialised == (1 if i == 2 else 0)
    assert est.x[3:5] == pytest.approx([est.x[0], est.x[1] + 8.0], abs=1e-12)
    assert est.x[5:7] == pytest.approx([0.0, 0.0])
    # The new target block is consistent with the robot's: P stays symmetric PSD and the
    # cross-covariance is J_robot P_rr.
    p = est.P
    assert np.allclose(p, p.T)
    assert np.linalg.eigvalsh(p).min() > 0
    assert p[3, 2] == pytest.approx(-8.0 * p[2, 2], rel=1e-9)  # d x_T / d theta_R = -r sin(phi)
    ok, _ = est.update(obs)
    assert ok and est.n_accepted == 1


# ---- the fast filter against a frozen copy of the filterpy-update code (issue 12) ----


@pytest.mark.parametrize(("model", "frame"), [("cv", "robot"), ("cv", "world"), ("ctrv", "robot")])
def test_fast_filter_gives_the_frozen_filters_estimates(model, frame):
    # The same wheel travels and observations (target and two landmarks, some gated out,
    # lost tracks restarted) through today's filter and the frozen pre-issue-12 copy,
    # whose update was filterpy's: with the CV target (the default) every estimate to
    # 1e-12 and every covariance to 1e-12 of its largest entry over 1500 steps (30 s),
    # the covariances between observations as the lazy propagation forms them at the end.
    # CTRV's Jacobian depends on the estimate and its turn rate is weakly observed, so
    # the rounding differences of two correct implementations grow (1e-12 by step 100,
    # 1e-7 by step 1500): there 1e-10 over the 230 steps to its second restart.
    import frozen_ekf

    sc = scenario.from_dict({
        "sensor": {"bearing_frame": frame},
        "estimation": {"target_model": model, "reinit_after_rejections": 3,
                       "landmarks": [{"x_m": 5.0, "y_m": 0.0}, {"x_m": 0.0, "y_m": 8.0}]},
    }, "test")
    args = (sc, Pose2D(0.0, 0.0, 0.3), Pose2D(6.0, 4.0, 1.0), 0.8)
    fast = JointEstimator(*args, np.random.default_rng(3))
    frozen = frozen_ekf.JointEstimator(*args, np.random.default_rng(3))
    rng = np.random.default_rng(4)
    robot, target = np.array([0.0, 0.0, 0.3]), np.array([6.0, 4.0])
    updates, worst_x, worst_p, frozen_p = 0, 0.0, 0.0, []
    n_steps, tol = (1500, 1e-12) if model == "cv" else (230, 1e-10)
    for k in range(n_steps):
        d_left, d_right = 0.02 + 0.004 * rng.standard_normal(2)
        scale = 1.0 if k % 7 else 3.0
        fast.predict(d_left, d_right, scale)
        frozen.predict(d_left, d_right, scale)
        robot = odometry.step_pose(robot, d_left, d_right, sc.robot.wheelbase_m)
        target += 0.016 * np.array([math.cos(0.001 * k), math.sin(0.001 * k)])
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
                assert got[1] == pytest.approx(want[1], rel=1e-12, abs=1e-12)
                updates += got[0]
        worst_x = max(worst_x, float(np.abs(fast.x - frozen.x).max()))
        fast.keep_covariance_row()  # (lazy: P is formed at observations and at the end)
        frozen_p.append(frozen.P.copy())
    kept = fast.covariance_rows()
    assert kept.shape == (n_steps, fast.dim_x, fast.dim_x)
    for got_p, want_p in zip(kept, frozen_p, strict=True):
        worst_p = max(worst_p, float(np.abs(got_p - want_p).max() / np.abs(want_p).max()))
    assert worst_x < tol and worst_p < tol
    assert updates > n_steps / 3 and fast.n_rejected > 5 and fast.n_reinitialised >= 1
    assert (fast.n_accepted, fast.n_rejected, fast.n_reinitialised) == (
        frozen.n_accepted, frozen.n_rejected, frozen.n_reinitialised)
