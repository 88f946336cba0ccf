"""Wheel odometry: Jacobians by finite differences, the Chong-Kleeman straight-line
closed form by propagation and by Monte Carlo of the ideal encoder noise."""

import math

import numpy as np
import pytest
from common import monte_carlo_odometry
from scipy.stats import chi2, norm

from tracker.core.state import wrap_angle
from tracker.models import odometry
from tracker.worlds.backend import EncoderModel

B = 0.3  # wheelbase (m), the scenario default


def _diff(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = a - b
    d[2] = wrap_angle(d[2])
    return d


def numeric_jacobians(pose, d_left, d_right, b, h=1e-6):
    """Central differences of step_pose: (3x3 in pose, 3x2 in (dsR, dsL))."""
    fp = np.empty((3, 3))
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        fp[:, j] = _diff(odometry.step_pose(pose + e, d_left, d_right, b),
                         odometry.step_pose(pose - e, d_left, d_right, b)) / (2 * h)
    fd = np.empty((3, 2))
    fd[:, 0] = _diff(odometry.step_pose(pose, d_left, d_right + h, b),
                     odometry.step_pose(pose, d_left, d_right - h, b)) / (2 * h)
    fd[:, 1] = _diff(odometry.step_pose(pose, d_left + h, d_right, b),
                     odometry.step_pose(pose, d_left - h, d_right, b)) / (2 * h)
    return fp, fd


@pytest.mark.parametrize(("pose", "d_left", "d_right"), [
    ((0.0, 0.0, 0.0), 0.02, 0.02),        # straight
    ((1.0, -2.0, 0.7), 0.015, 0.025),     # turning left
    ((3.0, 1.0, -2.0), 0.03, -0.01),      # sharp right
    ((0.0, 0.0, 1.2), -0.01, 0.01),       # spin in place
    ((0.5, 0.5, 3.1), -0.02, -0.018),     # reversing, heading near +pi (wrap)
])
def test_jacobians_match_finite_differences(pose, d_left, d_right):
    pose = np.array(pose)
    fp, fd = odometry.jacobians(pose[2], d_left, d_right, B)
    nfp, nfd = numeric_jacobians(pose, d_left, d_right, B)
    # Central differences with h = 1e-6 on trig functions of O(1) arguments: truncation
    # ~h^2 and rounding ~eps/h ~ 1e-10, so rel 1e-5 (scaled by the largest entry) is loose.
    for ana, num in ((fp, nfp), (fd, nfd)):
        scale = max(1.0, np.abs(num).max())
        np.testing.assert_allclose(ana, num, rtol=0, atol=1e-5 * scale)


def test_ticks_to_travel_and_propagate_leaves_inputs_alone():
    assert odometry.ticks_to_travel_m(2048, wheel_radius_m=0.05, ticks_per_rev=2048) == \
        pytest.approx(2 * math.pi * 0.05)
    pose, cov = np.array([1.0, 2.0, 0.3]), np.diag([0.1, 0.2, 0.01])
    pose0, cov0 = pose.copy(), cov.copy()
    odometry.propagate(pose, cov, 0.1, 0.12, wheelbase_m=B, k_left_m=1e-3, k_right_m=1e-3)
    assert np.array_equal(pose, pose0) and np.array_equal(cov, cov0)


def test_spin_in_place_adds_only_heading_variance():
    pose, cov = np.zeros(3), np.zeros((3, 3))
    d = 0.01
    for _ in range(100):
        pose, cov = odometry.propagate(pose, cov, -d, d, wheelbase_m=B, k_left_m=1e-4,
                                       k_right_m=1e-4)
    # ds = 0 each step, so Fp = I and Fd's x, y rows are (cos thm, cos thm)/2 and
    # (sin thm, sin thm)/2: each step adds k|d|/2 to Pxx + Pyy and 2 k|d|/b^2 to Ptt.
    assert pose[:2] == pytest.approx([0.0, 0.0], abs=1e-15)
    assert pose[2] == pytest.approx(wrap_angle(100 * 2 * d / B))
    assert cov[2, 2] == pytest.approx(100 * 2 * 1e-4 * d / B**2, rel=1e-12)
    assert cov[0, 0] + cov[1, 1] == pytest.approx(100 * 0.5 * 1e-4 * d, rel=1e-12)


def chong_kleeman_straight(k: float, D: float, b: float) -> dict[str, float]:
    """Robot-frame covariance after a straight line of length D, kL = kR = k."""
    return {"xx": k * D / 2, "yy": 2 * k * D**3 / (3 * b**2), "tt": 2 * k * D / b**2,
            "yt": k * D**2 / b**2}


@pytest.mark.parametrize("heading", [0.0, 0.9, -2.4])
def test_straight_line_propagation_matches_chong_kleeman(heading):
    k, D, n = 1e-5, 20.0, 400
    ds = D / n
    pose = np.array([1.0, -1.0, heading])
    cov = np.zeros((3, 3))
    for _ in range(n):
        pose, cov = odometry.propagate(pose, cov, ds, ds, wheelbase_m=B, k_left_m=k, k_right_m=k)
    c, s = math.cos(heading), math.sin(heading)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    robot = rot.T @ cov @ rot  # into the robot's frame at the start (x along the line)
    cf = chong_kleeman_straight(k, D, B)
    # Pxx, Ptt grow by the same amount each step: exact. Pyy, Pyt are Riemann sums of
    # the continuous integrals; the midpoint model makes their error O(1/n^2)
    # (measured 1/(4 n^2) relative for Pyy), so 1/n^2 bounds it.
    assert robot[0, 0] == pytest.approx(cf["xx"], rel=1e-9)
    assert robot[2, 2] == pytest.approx(cf["tt"], rel=1e-9)
    assert robot[1, 2] == pytest.approx(cf["yt"], rel=1.0 / n**2)
    assert robot[1, 1] == pytest.approx(cf["yy"], rel=1.0 / n**2)
    assert abs(robot[0, 1]) < 1e-12 and abs(robot[0, 2]) < 1e-12




def _variance_bounds(sigma2, M, p):
    lo, hi = chi2.ppf([(1 - p) / 2, (1 + p) / 2], M - 1)
    return sigma2 * lo / (M - 1), sigma2 * hi / (M - 1)


def test_straight_line_monte_carlo_of_encoder_noise_matches_chong_kleeman():
    # k = 1e-6, D = 1 m keeps the heading-induced along-track error (k D^2 / (2 b^2),
    # second order) at 1 % of the along-track sigma, so the first-order closed form is
    # the right reference; over tens of metres it is not (see the NEES test in
    # test_estimation.py).
    k, D, n, M = 1e-6, 1.0, 25, 1500
    end = monte_carlo_odometry(D / n, D / n, n, k, M, seed=20261212)
    cf = chong_kleeman_straight(k, D, B)
    s = np.cov(end.T)
    # Four checks, each two-sided at 99.9 %: the sample variance (M-1) s^2 / sigma^2 is
    # chi-square with M-1 dof; the sample covariance is near normal with variance
    # (s_y^2 s_t^2 + s_yt^2) / M.
    for (i, key) in ((0, "xx"), (1, "yy"), (2, "tt")):
        lo, hi = _variance_bounds(cf[key], M, 0.999)
        assert lo < s[i, i] < hi, (key, s[i, i], cf[key], lo, hi)
    sd = math.sqrt((cf["yy"] * cf["tt"] + cf["yt"] ** 2) / M)
    assert abs(s[1, 2] - cf["yt"]) < norm.ppf(0.9995) * sd
    assert abs(s[0, 1]) < norm.ppf(0.9995) * math.sqrt(cf["xx"] * cf["yy"] / M)


def test_arc_monte_carlo_matches_propagation():
    # A left arc (dtheta = 0.06 rad per step, 1.5 rad in all): the propagated covariance
    # against the sample covariance of the same encoder noise, in the propagated
    # covariance's own principal axes (each then an independent chi-square check).
    k, n, M = 1e-6, 25, 1000
    ds, dth = 0.06, 0.06
    d_left, d_right = ds - 0.5 * B * dth, ds + 0.5 * B * dth
    pose, cov = np.zeros(3), np.zeros((3, 3))
    for _ in range(n):
        pose, cov = odometry.propagate(pose, cov, d_left, d_right, wheelbase_m=B, k_left_m=k,
                                       k_right_m=k)
    end = monte_carlo_odometry(d_left, d_right, n, k, M, seed=7)
    err = end - pose
    err[:, 2] = [wrap_angle(a) for a in err[:, 2]]
    lam, vec = np.linalg.eigh(cov)
    proj = err @ vec
    for j in range(3):
        lo, hi = _variance_bounds(lam[j], M, 0.999)
        assert lo < np.var(proj[:, j], ddof=1) < hi, (j, np.var(proj[:, j], ddof=1), lam[j])


def test_encoder_model_quantises_and_is_noise_free_with_k_zero():
    enc = EncoderModel(wheel_radius_m=0.05, ticks_per_rev=100, k_left_m=0.0, k_right_m=0.0,
                       rng=np.random.default_rng(0))
    mpt = 2 * math.pi * 0.05 / 100
    for _ in range(10):
        left, right = enc.advance(0.37 * mpt, -1.26 * mpt)
    assert (left, right) == (round(3.7), round(-12.6))
    enc.reset()
    assert enc.ticks() == (0, 0)


def test_propagate_equals_the_matrix_form():
    rng = np.random.default_rng(7)
    for _ in range(50):
        pose = rng.normal(size=3)
        a = rng.normal(size=(3, 3)) * 0.1
        cov = a @ a.T
        d_left, d_right = rng.normal(0.02, 0.02, size=2)
        b, kl, kr = 0.3, 2e-5, 3e-5
        fp, fd = odometry.jacobians(pose[2], d_left, d_right, b)
        want = fp @ cov @ fp.T + fd @ odometry.wheel_noise(d_left, d_right, kl, kr) @ fd.T
        new_pose, new_cov = odometry.propagate(pose, cov, d_left, d_right, wheelbase_m=b,
                                               k_left_m=kl, k_right_m=kr)
        np.testing.assert_allclose(new_cov, want, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(new_pose, odometry.step_pose(pose, d_left, d_right, b),
                                   rtol=0, atol=1e-15)


def test_wheel_travel_noise_is_fd_n_fd_transpose():
    fp, fd = odometry.jacobians(0.4, 0.018, 0.025, 0.3)
    want = fd @ odometry.wheel_noise(0.018, 0.025, 2e-5, 3e-5) @ fd.T
    got = odometry.wheel_travel_noise(0.4, 0.018, 0.025, wheelbase_m=0.3, k_left_m=2e-5,
                                      k_right_m=3e-5)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-18)


def test_pose_jacobian_is_the_fp_of_jacobians():
    fp, _ = odometry.jacobians(-2.1, 0.031, 0.012, 0.3)
    np.testing.assert_array_equal(odometry.pose_jacobian(-2.1, 0.031, 0.012, 0.3), fp)


def test_dead_reckoning_float_step_is_propagate_bit_for_bit():
    """DeadReckoning's chong_kleeman step on floats gives propagate's bits, step after step."""
    rng = np.random.default_rng(3)
    pose = np.array([0.3, -1.2, 2.9])
    a = rng.normal(size=(3, 3))
    cov = a @ a.T * 1e-3
    dr = odometry.DeadReckoning(pose, cov, wheelbase_m=0.31, k_left_m=2e-4, k_right_m=3e-4)
    assert dr.values() == (pose[0], pose[1], pose[2], cov[0, 0], cov[0, 1], cov[1, 1],
                           cov[0, 2], cov[1, 2], cov[2, 2])
    for _ in range(500):
        d_left, d_right = rng.normal(0.02, 0.01, size=2).tolist()
        pose, cov = odometry.propagate(pose, cov, d_left, d_right, wheelbase_m=0.31,
                                       k_left_m=2e-4, k_right_m=3e-4)
        dr.advance(d_left, d_right)
        assert dr.values() == (pose[0], pose[1], pose[2], cov[0, 0], cov[0, 1], cov[1, 1],
                               cov[0, 2], cov[1, 2], cov[2, 2])
    np.testing.assert_array_equal(dr.pose, pose)
    np.testing.assert_array_equal(dr.cov, cov)
