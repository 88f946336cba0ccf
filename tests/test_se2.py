"""Dead reckoning in exponential coordinates of SE(2) (tracker.models.se2): the group
maps, the straight-line closed form to second order in k, a seeded Monte Carlo of the
wheel noise (binomial bounds on the coverage), and the runner's columns and metric."""

import math

import numpy as np
import pytest
from scipy.stats import binom, chi2

from tracker.core import run_data, runner, scenario
from tracker.models import odometry, se2

B = 0.3


def test_exp_log_round_trip_and_compose():
    rng = np.random.default_rng(3)
    xi = rng.normal(size=(200, 3)) * [2.0, 2.0, 1.0]
    xi[:, 2] = np.clip(xi[:, 2], -3.0, 3.0)
    np.testing.assert_allclose(se2.log(se2.exp(xi)), xi, atol=1e-12)
    np.testing.assert_allclose(se2.log(se2.exp(np.array([1e-6, 2.0, 1e-9]))), [1e-6, 2.0, 1e-9],
                               atol=1e-14)
    p, q = rng.normal(size=3), rng.normal(size=3)
    np.testing.assert_allclose(se2.compose(se2.compose(p, q), se2.inverse(q)), p, atol=1e-12)
    # A constant twist (v, 0, w) for time 1 ends on the arc of radius v / w.
    v, w = 2.0, 0.5
    end = se2.exp(np.array([v, 0.0, w]))
    np.testing.assert_allclose(end, [v / w * math.sin(w), v / w * (1 - math.cos(w)), w],
                               atol=1e-12)
    # Ad_X xi = log(X exp(xi) X^-1) for a small xi (to first order; exactly for any).
    x = np.array([1.0, -2.0, 0.7])
    small = np.array([1e-3, -2e-3, 3e-3])
    conj = se2.log(se2.compose(se2.compose(x, se2.exp(small)), se2.inverse(x)))
    np.testing.assert_allclose(conj, se2.adjoint(x) @ small, atol=1e-12)


def test_twist_noise_is_the_derivative_of_the_increment():
    """Q = G N G^T with G = d log(U(d)^-1 U(d + delta)) / d delta, by central differences."""
    dl, dr, h = 0.018, 0.026, 1e-7
    g = np.empty((3, 2))
    u0 = se2.increment(dl, dr, B)
    for j, (ddl, ddr) in enumerate(((0.0, h), (h, 0.0))):  # columns (right, left)
        plus = se2.log(se2.compose(se2.inverse(u0), se2.increment(dl + ddl, dr + ddr, B)))
        minus = se2.log(se2.compose(se2.inverse(u0), se2.increment(dl - ddl, dr - ddr, B)))
        g[:, j] = (plus - minus) / (2 * h)
    k = 1e-4
    want = g @ np.diag([k * dr, k * dl]) @ g.T
    got = se2.twist_noise(dl, dr, wheelbase_m=B, k_left_m=k, k_right_m=k)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9 * np.abs(want).max())


def _straight(k: float, distance_m: float, ds: float):
    pose, cov = np.zeros(3), np.zeros((3, 3))
    for _ in range(int(round(distance_m / ds))):
        pose, cov = se2.propagate(pose, cov, ds, ds, wheelbase_m=B, k_left_m=k, k_right_m=k)
    return pose, cov


def test_straight_line_closed_form_to_second_order():
    """Constant twist (straight, equal k). Per metre the step noise is Q_rho_x = k/2,
    Q_th = 2k/b^2 (Q_rho_y, Q_rho_y th vanish with the step), so the first-order terms
    integrate to Chong-Kleeman's robot-frame closed form (S_th = 2kD/b^2,
    S_y th = kD^2/b^2, S_y = 2kD^3/(3b^2)), and the second-order terms add to the
    along-track variance d S_x / dD = 1/4 Q_th S_y - 1/6 S_th Q_x - 1/6 Q_th S_x, i.e.

        S_x(D) = kD/2 + k^2 D^4 / (12 b^4) - k^2 D^2 / (6 b^2) + O(k^3),

    the along-track spread of the shortening. At k = 1e-6 over 40 m the O(k^3) rest is
    ~1e-4 relative; the 2 cm steps' Riemann sums differ from the integrals by ds/D."""
    k, d, ds = 1e-6, 40.0, 0.02
    pose, cov = _straight(k, d, ds)
    np.testing.assert_allclose(pose, [d, 0.0, 0.0], atol=1e-9)
    assert cov[2, 2] == pytest.approx(2 * k * d / B**2, rel=1e-12)
    assert cov[1, 2] == pytest.approx(k * d**2 / B**2, rel=2 * ds / d)
    assert cov[1, 1] == pytest.approx(2 * k * d**3 / (3 * B**2), rel=3 * ds / d)
    second = k**2 * d**4 / (12 * B**4) - k**2 * d**2 / (6 * B**2)
    assert cov[0, 0] == pytest.approx(k * d / 2 + second, rel=4 * ds / d)
    assert second > k * d / 2  # the term the first order misses is not small here
    assert cov[0, 1] == pytest.approx(0.0, abs=1e-15) and cov[0, 2] == pytest.approx(0.0, abs=1e-15)


def _monte_carlo(k: float, wheels, n_trials: int, seed: int):
    """True poses (n, 3) after driving ``wheels`` (list of (dL, dR)) with wheel noise, and
    the dead-reckoning mean and covariances (se2, Chong-Kleeman) of the measured travel."""
    rng = np.random.default_rng(seed)
    truth = np.zeros((n_trials, 3))
    pose, sig = np.zeros(3), np.zeros((3, 3))
    cpose, ccov = np.zeros(3), np.zeros((3, 3))
    for dl, dr in wheels:
        # Measured travel is the truth plus noise of variance k |d| (EncoderModel).
        tl = dl - rng.standard_normal(n_trials) * math.sqrt(k * abs(dl))
        tr = dr - rng.standard_normal(n_trials) * math.sqrt(k * abs(dr))
        ds, dth = 0.5 * (tl + tr), (tr - tl) / B
        truth = se2.compose(truth, np.stack([ds * np.cos(dth / 2), ds * np.sin(dth / 2), dth], 1))
        pose, sig = se2.propagate(pose, sig, dl, dr, wheelbase_m=B, k_left_m=k, k_right_m=k)
        cpose, ccov = odometry.propagate(cpose, ccov, dl, dr, wheelbase_m=B, k_left_m=k,
                                         k_right_m=k)
    return truth, pose, sig, cpose, ccov


@pytest.mark.parametrize("path", ["straight", "weave"])
def test_monte_carlo_coverage_of_the_second_order_region(path):
    """50 m at k = 1e-3 m^2/m (heading sigma ~1 rad at the end), 800 seeded trials.

    The skewed along-track error caps any Gaussian's 3-dof 95 % coverage near 0.93
    (DESIGN.md); the goal is >= 0.90. The count inside is Binomial(800, p): we require
    it above the 0.1 % quantile for p = 0.90 (so the data cannot reject p >= 0.90), and
    Chong-Kleeman's below the 99.9 % quantile for p = 0.5 (measured: 0.00 straight,
    0.17 weaving).
    The mean of xi^T Sigma^-1 xi is 3 when Sigma is the true covariance of xi: checked
    to 4 standard errors of the sample's own spread (not chi-square's: it is 2.5-4x)."""
    n, k, ds = 800, 1e-3, 0.1
    steps = int(50.0 / ds)
    if path == "straight":
        wheels = [(ds, ds)] * steps
    else:
        wheels = []
        for i in range(steps):
            dth = 0.8 * math.sin(2 * math.pi * i * ds / 8.0) * ds
            wheels.append((ds - dth * B / 2, ds + dth * B / 2))
    truth, pose, sig, cpose, ccov = _monte_carlo(k, wheels, n, seed=11)
    d2 = se2.mahalanobis2(se2.body_error(np.broadcast_to(pose, truth.shape), truth),
                          np.broadcast_to(sig, (n, 3, 3)))
    c95 = chi2.ppf(0.95, 3)
    inside = int(np.sum(d2 <= c95))
    assert inside >= binom.ppf(0.001, n, 0.90), inside / n
    assert abs(d2.mean() - 3.0) <= 4 * d2.std() / math.sqrt(n)
    e = truth - cpose
    e[:, 2] = (e[:, 2] + math.pi) % (2 * math.pi) - math.pi
    ck = se2.mahalanobis2(e, np.broadcast_to(ccov, (n, 3, 3)))
    assert int(np.sum(ck <= c95)) <= binom.ppf(0.999, n, 0.5)


def test_region_points_lie_on_the_region_surface_and_the_footprint_area():
    pose = np.array([2.0, 1.0, 0.4])
    _, sig = _straight(1e-3, 20.0, 0.1)
    pts = se2.region_points(pose, sig, 0.95, n_theta=9, n_phi=16)
    assert pts.shape == (9, 16, 3)
    d2 = se2.mahalanobis2(se2.body_error(np.broadcast_to(pose, (144, 3)), pts.reshape(-1, 3)),
                          np.broadcast_to(sig, (144, 3, 3)))
    np.testing.assert_allclose(d2, chi2.ppf(0.95, 3), rtol=1e-9)
    # For a small covariance exp is the identity: the footprint is the ellipse of the
    # position block at the 3-dof radius, pi chi2_3 sqrt(det); the raster is within 3 %.
    small = np.diag([1e-4, 4e-4, 1e-6])
    want = math.pi * chi2.ppf(0.95, 3) * math.sqrt(1e-4 * 4e-4)
    assert se2.footprint_area_m2(pose, small) == pytest.approx(want, rel=0.03)
    # A banana's footprint is a curved band, far smaller than its bounding box.
    xy = pts[..., :2].reshape(-1, 2)
    box = float(np.prod(xy.max(axis=0) - xy.min(axis=0)))
    assert 0 < se2.footprint_area_m2(pose, sig, n_samples=50_000) < 0.6 * box


def test_runner_writes_the_se2_covariance_and_the_coverage_metric():
    data = {"duration_s": 6.0, "sim": {"stop_on_capture": False},
            "target": {"x_m": 100.0, "y_m": 0.0, "theta_rad": 0.0},
            "odometry": {"uncertainty": "se2", "k_left_m": 1e-4, "k_right_m": 1e-4},
            "sensor": {"bearing_frame": "world"}}
    res = runner.run(scenario.from_dict(data))
    t = res.table
    sc = scenario.from_dict(data)
    mpt = 2 * math.pi * sc.robot.wheel_radius_m / sc.odometry.ticks_per_rev
    pose = np.array([t["odo_x_m"][0], t["odo_y_m"][0], t["odo_theta_rad"][0]])
    cov = np.array([[t["odo_cov_xx_m2"][0], t["odo_cov_xy_m2"][0], t["odo_cov_xt_mrad"][0]],
                    [t["odo_cov_xy_m2"][0], t["odo_cov_yy_m2"][0], t["odo_cov_yt_mrad"][0]],
                    [t["odo_cov_xt_mrad"][0], t["odo_cov_yt_mrad"][0], t["odo_cov_tt_rad2"][0]]])
    for i in range(1, t["t_s"].size):
        dl = (t["encoder_left_ticks"][i] - t["encoder_left_ticks"][i - 1]) * mpt
        dr = (t["encoder_right_ticks"][i] - t["encoder_right_ticks"][i - 1]) * mpt
        pose, cov = se2.propagate(pose, cov, dl, dr, wheelbase_m=B, k_left_m=1e-4, k_right_m=1e-4)
    assert t["odo_cov_yy_m2"][-1] == pytest.approx(cov[1, 1], rel=1e-9)
    assert t["odo_cov_tt_rad2"][-1] == pytest.approx(cov[2, 2], rel=1e-9)
    assert t["odo_x_m"][-1] == pytest.approx(pose[0], abs=1e-9)
    d2 = run_data.dead_reckoning_mahalanobis2(t, "se2")
    assert res.metrics["dead_reckoning_coverage95"] == pytest.approx(
        float(np.mean(d2[np.isfinite(d2)] <= chi2.ppf(0.95, 3))))
    ck = runner.run(scenario.with_overrides(sc, {"odometry.uncertainty": "chong_kleeman"}))
    assert 0.0 <= ck.metrics["dead_reckoning_coverage95"] <= 1.0
    assert "odo_cov_tt_rad2" in ck.table


def test_second_order_noise_against_a_monte_carlo_of_one_composition():
    """cov(log(exp(a) exp(m))) - S for a joint state SO(2) x| R^4 (the robot's and one
    more world vector), a ~ N(0, S) not small (heading sigma 0.3 rad, vectors ~1 m),
    m ~ N(0, M) small: the closed form against 10^6 antithetic samples (+m and -m, so
    the terms odd in m cancel exactly). Without the 1/12 (E[ad_m^2] S + S E[ad_m^2]^T)
    term the closed form is off by 46 % of the increment's largest element; with it,
    under 1 % (the sampling error here is ~0.3 %)."""
    rot, vec = 2, (0, 1, 3, 4)

    def coeffs(th):
        return se2._v_coeffs(th)

    def g_exp(xi):
        a, b = coeffs(xi[:, rot])
        out = xi.copy()
        for ix, iy in ((0, 1), (3, 4)):
            out[:, ix] = a * xi[:, ix] - b * xi[:, iy]
            out[:, iy] = b * xi[:, ix] + a * xi[:, iy]
        return out

    def g_log(x):
        a, b = coeffs(x[:, rot])
        d = a * a + b * b
        out = x.copy()
        for ix, iy in ((0, 1), (3, 4)):
            out[:, ix] = (a * x[:, ix] + b * x[:, iy]) / d
            out[:, iy] = (-b * x[:, ix] + a * x[:, iy]) / d
        return out

    def g_mul(x, y):
        c, s = np.cos(x[:, rot]), np.sin(x[:, rot])
        out = np.empty_like(x)
        for ix, iy in ((0, 1), (3, 4)):
            out[:, ix] = x[:, ix] + c * y[:, ix] - s * y[:, iy]
            out[:, iy] = x[:, iy] + s * y[:, ix] + c * y[:, iy]
        out[:, rot] = x[:, rot] + y[:, rot]
        return out

    rng = np.random.default_rng(1)
    a_ = rng.standard_normal((5, 5))
    s = a_ @ a_.T
    s[rot] *= 0.3
    s[:, rot] *= 0.3
    b_ = rng.standard_normal((5, 5))
    m = 1e-3 * b_ @ b_.T
    n = 1_000_000
    a = rng.standard_normal((n, 5)) @ np.linalg.cholesky(s).T
    dm = rng.standard_normal((n, 5)) @ np.linalg.cholesky(m).T
    inc = np.zeros((5, 5))
    for sign in (1.0, -1.0):
        xi = g_log(g_mul(g_exp(a), g_exp(sign * dm)))
        inc += (xi.T @ xi - a.T @ a) / (2 * n)
    closed = se2.second_order_noise(s, m, rotation=rot, vectors=vec)
    scale = np.abs(inc).max()
    assert np.abs(closed - inc).max() < 0.01 * scale
    assert inc[4, 4] < 0  # the composition can narrow a long axis of S (not a sampling accident)
