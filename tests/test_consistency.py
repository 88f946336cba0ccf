"""tracker.estimation.consistency: chi-square bounds, the single-run verdict, the
relative covariance and the coverage metrics.

The verdict's false-alarm rate is measured on a linear-Gaussian Kalman filter running on
its own model (honest by construction), with binomial bounds; its power on the same
filter reporting a covariance four times too small, and on the plain EKF in the
inconsistent case of issue 14."""

import math

import numpy as np
import pytest
from common import short_scenario
from scipy.stats import binom

from tracker.core import scenario
from tracker.core.runner import run
from tracker.estimation import consistency as cons
from tracker.estimation.memory import ErrorMemory


def kalman_random_walk(n_trials: int, n_steps: int, dim: int, *, measured: bool, seed: int,
                       q: float = 1e-4, r: float = 0.1, p0: float = 1e-2,
                       cov_scale: float = 1.0):
    """An honest linear Kalman filter on its own model, vectorised over trials.

    Truth x_{k+1} = x_k + w, w ~ N(0, q I) (``dim`` independent axes); with ``measured``
    z = x + v, v ~ N(0, r I), else pure dead reckoning (the covariance grows as p0 + k q,
    the error is a random walk: the long-memory case). ``cov_scale`` multiplies the
    covariance the filter *reports* (1 honest, < 1 optimistic) without changing its gain.

    Returns:
      nees (n_trials, n_steps) and signed normalised errors (n_trials, dim, n_steps).
    """
    rng = np.random.default_rng(seed)
    x = rng.normal(0.0, math.sqrt(p0), (n_trials, dim))
    xh = np.zeros((n_trials, dim))
    p = p0
    nees = np.empty((n_trials, n_steps))
    signed = np.empty((n_trials, dim, n_steps))
    for k in range(n_steps):
        e = (x - xh) / math.sqrt(p * cov_scale)
        signed[:, :, k] = e
        nees[:, k] = np.sum(e * e, axis=1)
        x = x + rng.normal(0.0, math.sqrt(q), (n_trials, dim))
        p = p + q
        if measured:
            z = x + rng.normal(0.0, math.sqrt(r), (n_trials, dim))
            gain = p / (p + r)
            xh = xh + gain * (z - xh)
            p = (1.0 - gain) * p
    return nees, signed


def kalman_memory(n_steps: int, *, measured: bool, dt: float, q: float = 1e-4,
                  r: float = 0.1, p0: float = 1e-2) -> ErrorMemory:
    """The model's memory (tracker.estimation.memory) of :func:`kalman_random_walk`'s
    filter, driven as it runs: one axis stands for each (they are alike), the rows are its
    posteriors, as that function records them; ``dt`` sets the grid's spacing in rows."""
    mem = ErrorMemory(1, dt, cv=False)
    mem.start([[p0]])
    p = p0
    for _ in range(n_steps - 1):
        mem.steps += 1
        mem.carry([[1.0]])
        prior = p + q
        p = prior * (1.0 - prior / (prior + r)) if measured else prior
        mem.observed([[prior]], [[p]], measured)
    return mem


def verdicts(nees, signed, dof):
    return [cons.mean_test(nees[i], dof, signed=signed[i]).verdict for i in range(len(nees))]


# ---- chi-square bounds -------------------------------------------------------------


def test_nees_bounds_match_closed_form_and_scipy_values():
    # 2 dof: chi2 is exponential with mean 2, so the quantiles are -2 ln(1 - q).
    lo, hi = cons.nees_bounds(2, 1, 0.95)
    assert lo == pytest.approx(-2 * math.log(0.975), rel=1e-12)
    assert hi == pytest.approx(-2 * math.log(0.025), rel=1e-12)
    assert cons.nees_bounds(3, 1) == pytest.approx((0.215795, 9.348404), rel=1e-5)
    assert cons.nees_bounds(3, 50) == pytest.approx((2.359690, 3.716009), rel=1e-5)
    lo_a, hi_a = cons.nees_bounds(3, np.array([1, 50]))
    assert lo_a == pytest.approx([0.215795, 2.359690], rel=1e-5)
    assert hi_a == pytest.approx([9.348404, 3.716009], rel=1e-5)
    assert cons.chi2_interval(3) == pytest.approx((0.215795, 9.348404), rel=1e-5)
    assert cons.nees_bounds(4, 1) == pytest.approx((0.484419, 11.143287), rel=1e-5)
    assert cons.nees_bounds(2, 25) == pytest.approx((1.294295, 2.856808), rel=1e-5)
    # many values: mean -> dof +- 1.96 sqrt(2 dof / n) (central limit)
    lo, hi = cons.nees_bounds(3, 10_000)
    half = 1.959964 * math.sqrt(6 / 10_000)
    assert lo == pytest.approx(3 - half, rel=2e-4) and hi == pytest.approx(3 + half, rel=2e-4)
    lo99, hi99 = cons.nees_bounds(3, 1, 0.99)
    assert lo99 < 0.215795 and hi99 > 9.348404


def test_every_report_uses_the_one_definition_of_the_bounds():
    from tracker.campaigns import stats
    from tracker.sinks import report

    assert report.nees_bounds is cons.nees_bounds is stats.nees_bounds
    pytest.importorskip("rerun")
    from tracker.sinks import rerun_sink

    assert rerun_sink.nees_bounds is cons.nees_bounds
    assert report.chi2_interval is cons.chi2_interval


@pytest.mark.parametrize("args, match", [((3, 0), "n must be >= 1"), ((0, 5), "dof must be > 0"),
                                         ((3, 5, 1.0), "probability")])
def test_nees_bounds_reject_bad_arguments(args, match):
    with pytest.raises(ValueError, match=match):
        cons.nees_bounds(*args)


# ---- the single-run verdict --------------------------------------------------------


def test_autocorrelation_time_of_white_noise_is_one_and_of_ar1_its_closed_form():
    rng = np.random.default_rng(0)
    w = rng.standard_normal((3, 20_000))
    nees = np.sum(w * w, axis=0)
    assert cons.autocorrelation_time(nees, w) == pytest.approx(1.0, abs=0.05)
    assert cons.autocorrelation_time(nees) == pytest.approx(1.0, abs=0.05)
    # AR(1) with coefficient a: rho_k = a^k, so the squares have rho_k = a^2k and
    # tau = (1 + a^2) / (1 - a^2) = 9 for a = 0.8945 (a^2 = 0.8).
    a = math.sqrt(0.8)
    e = np.empty((3, 40_000))
    e[:, 0] = rng.standard_normal(3)
    noise = rng.standard_normal((3, 40_000)) * math.sqrt(1 - a * a)
    for k in range(1, e.shape[1]):
        e[:, k] = a * e[:, k - 1] + noise[:, k]
    assert cons.autocorrelation_time(np.sum(e * e, axis=0), e) == pytest.approx(9.0, rel=0.1)
    # The spread's time (Bartlett): rho_k^2 = a^4k, so 1 + 2 sum a^4k = (1 + a^4) / (1 - a^4).
    tau, tau_spread = cons.autocorrelation_times(np.sum(e * e, axis=0), e)
    assert tau_spread == pytest.approx(1.64 / 0.36, rel=0.1)
    # without signed errors, from the series' own rho (about its mean): the same closed forms
    tau, tau_spread = cons.autocorrelation_times(np.sum(e * e, axis=0))
    assert (tau, tau_spread) == pytest.approx((9.0, 1.64 / 0.36), rel=0.15)
    white = cons.autocorrelation_times(nees, w)
    assert white == pytest.approx((1.0, 1.0), abs=0.05)


@pytest.mark.parametrize("measured, n_steps", [(True, 1000), (False, 1000)],
                         ids=["observed", "dead_reckoning"])
def test_false_alarm_rate_on_an_honest_filter_is_at_most_ten_percent(measured, n_steps):
    # 200 seeded runs of an honest filter; the goal is at most 10 % not called honest.
    # Binomial bound: with a true rate of 10 %, more than binom.isf(0.01) calls would
    # happen less than 1 % of the time.
    n = 200
    nees, signed = kalman_random_walk(n, n_steps, 3, measured=measured, seed=11)
    calls = verdicts(nees, signed, 3)
    wolf = sum(v != "honest" for v in calls)
    assert wolf <= binom.isf(0.01, n, 0.10), wolf
    assert wolf / n <= 0.10, wolf


def test_an_optimistic_filter_is_called_optimistic():
    # The same filter reporting a quarter of its covariance: NEES four times too large.
    nees, signed = kalman_random_walk(100, 1000, 3, measured=True, seed=12, cov_scale=0.25)
    calls = verdicts(nees, signed, 3)
    assert sum(v == "optimistic" for v in calls) >= 95
    # ... and a cautious one (four times too large) pessimistic.
    nees, signed = kalman_random_walk(100, 1000, 3, measured=True, seed=13, cov_scale=4.0)
    assert sum(v == "pessimistic" for v in verdicts(nees, signed, 3)) >= 95


def test_the_chi_square_band_of_a_mean_cries_wolf_where_the_verdict_does_not():
    # What the verdict replaces: the band of n independent samples around one run's mean.
    nees, signed = kalman_random_walk(100, 1000, 3, measured=False, seed=14)
    outside = 0
    for v in nees:
        lo, hi = cons.nees_bounds(3, v.size)
        outside += not lo <= v.mean() <= hi
    assert outside >= 80
    assert sum(c != "honest" for c in verdicts(nees, signed, 3)) <= 15


def test_mean_test_result_fields_and_edge_cases():
    # Independent chi2(3) samples: n_eff about n, and a 5 % test rejects about 5 %.
    calls = [cons.mean_test(np.random.default_rng(s).chisquare(3, 500), 3) for s in range(200)]
    assert all(c.n == 500 and 0.0 < c.p_value <= 1.0 for c in calls)
    assert np.median([c.n_eff for c in calls]) == pytest.approx(500, rel=0.2)
    assert np.median([c.dof for c in calls]) == pytest.approx(499, rel=0.2)
    wolf = sum(c.verdict != "honest" for c in calls)
    assert binom.ppf(0.005, 200, 0.05) <= wolf <= binom.isf(0.005, 200, 0.05)
    # The interval holds every value an honest verdict allows; on the whole run alone it
    # holds exactly the values the test does not reject.
    for c in calls[:20]:
        assert c.verdict != "honest" or c.interval[0] <= 3.0 <= c.interval[1]
    for s in range(20):
        c = cons.mean_test(np.random.default_rng(s).chisquare(3, 500), 3, windows=(1.0,))
        assert (c.interval[0] <= 3.0 <= c.interval[1]) == (c.verdict == "honest")
    rng = np.random.default_rng(3)
    assert cons.mean_test(np.full(10, 3.0), 3) is None  # too few samples
    assert cons.mean_test(np.zeros(100), 3) is None
    values = rng.chisquare(2, 100)
    values[::3] = np.nan
    assert cons.mean_test(values, 2).n == 66
    with pytest.raises(ValueError, match="columns"):
        cons.mean_test(values, 2, signed=np.zeros((2, 5)))
    with pytest.raises(ValueError, match="windows"):
        cons.mean_test(values, 2, windows=(1.0, 0.0))


def test_the_windows_combine_by_bonferroni_and_skip_the_short_ones():
    # p is the number of windows tested times the smallest window's own p, each window
    # the run's last share; a window with fewer than MIN_SAMPLES values is left out.
    rng = np.random.default_rng(5)
    w = rng.standard_normal((3, 400)) * np.linspace(0.8, 1.6, 400)  # an excess growing late
    nees = (w * w).sum(axis=0)
    res = cons.mean_test(nees, 3, signed=w)
    singles = {f: cons.mean_test(nees[400 - round(f * 400):], 3,
                                 signed=w[:, 400 - round(f * 400):], windows=(1.0,))
               for f in cons.WINDOWS}
    best = min(singles, key=lambda f: singles[f].p_value)
    assert res.windows == 4 and res.window == best < 1.0
    assert res.p_value == pytest.approx(min(1.0, 4 * singles[best].p_value), rel=1e-12)
    assert res.window_mean == pytest.approx(singles[best].mean, rel=1e-12)
    assert res.mean == pytest.approx(nees.mean(), rel=1e-12)
    assert res.n_eff == pytest.approx(singles[1.0].n_eff, rel=1e-12)
    # 100 values: the last eighth (12) is too short, three windows are tested
    assert cons.mean_test(nees[:100], 3, signed=w[:, :100]).windows == 3
    assert cons.mean_test(nees[:38], 3, signed=w[:, :38]).windows == 1  # half: 19


def test_an_excess_that_grows_with_time_is_found_by_the_later_windows():
    # Dead reckoning whose reported covariance stops growing after the first quarter of
    # the run (information gained where there is none, as the plain EKF's is): its NEES
    # grows from 3 to about 11. The windows call it optimistic more often than a test of
    # the whole run alone does, mostly on a later window.
    n_trials, n_steps, q, p0 = 100, 1000, 1e-4, 1e-2
    nees, signed = kalman_random_walk(n_trials, n_steps, 3, measured=False, seed=21, q=q,
                                      p0=p0)
    honest_p = p0 + q * np.arange(n_steps)
    reported = np.minimum(honest_p, honest_p[n_steps // 4])
    scale = honest_p / reported
    nees, signed = nees * scale, signed * np.sqrt(scale)
    windows = [cons.mean_test(nees[i], 3, signed=signed[i]) for i in range(n_trials)]
    whole = [cons.mean_test(nees[i], 3, signed=signed[i], windows=(1.0,)).verdict
             for i in range(n_trials)]
    found = sum(r.verdict == "optimistic" for r in windows)
    assert found >= whole.count("optimistic") + 10, (found, whole.count("optimistic"))
    assert sum(r.window < 1.0 for r in windows if r.verdict == "optimistic") > found / 2
    assert not any(r.verdict == "pessimistic" for r in windows)


def inconsistent_case(seed: int) -> scenario.Scenario:
    """Issue 14's inconsistent case: robot-frame bearings, no landmarks, a randomly
    turning target, PN on the estimate, k = 2e-4 / 3e-4 m^2/m, 40 s, the plain EKF."""
    sc = short_scenario(40.0, seed, name="sweep_pn_random_target")
    return scenario.with_overrides(sc, {"sim.stop_on_capture": False,
                                        "estimation.filter": "ekf",
                                        "odometry.k_left_m": 2e-4,
                                        "odometry.k_right_m": 3e-4}, source="test")


def test_the_plain_ekf_in_the_inconsistent_case_is_called_optimistic_never_pessimistic():
    calls = [run(inconsistent_case(seed)).metrics for seed in range(12)]
    robot = [m["consistency_robot"] for m in calls]
    # Over 200 seeds (bench/verdicts.py) 92.5 % are called optimistic and none pessimistic
    # (the rest have too few effective samples in 40 s to be called anything; 83.5 % on
    # the whole run alone). At that rate 12 runs give at least 8 optimistic with
    # probability 0.999.
    assert robot.count("pessimistic") == 0
    assert robot.count("optimistic") >= 8
    assert all(m["consistency_robot_p"] is not None for m in calls)


def test_the_invariant_ekf_in_the_same_case_is_called_honest():
    # The consistent filter on the same seeds (the aligned chart): over 200 seeds
    # (bench/verdicts.py) 91.5 % of its runs are called honest (robot); at that rate 8 runs
    # give at most one "not honest" with probability 0.86 (these eight give none).
    calls = [run(scenario.with_overrides(inconsistent_case(seed),
                                         {"estimation.filter": "invariant_ekf"},
                                         source="test")).metrics for seed in range(8)]
    robot = [m["consistency_robot"] for m in calls]
    assert sum(v != "honest" for v in robot) <= 1, robot


# ---- relative covariance and coverage ---------------------------------------------


def test_relative_covariance_against_a_hand_worked_joint_covariance():
    # Robot (x, y, theta), target (x, y, vx, vy). Var(pT - pR) = P_TT + P_RR - P_TR - P_RT.
    p = np.zeros((7, 7))
    p[:3, :3] = [[0.5, 0.1, 0.0], [0.1, 0.4, 0.0], [0.0, 0.0, 0.01]]
    p[3:5, 3:5] = [[0.9, -0.2], [-0.2, 0.7]]
    p[5:, 5:] = np.eye(2)
    cross = np.array([[0.3, 0.05], [0.02, 0.25]])  # Cov(target pos, robot pos)
    p[3:5, :2] = cross
    p[:2, 3:5] = cross.T
    # By hand: xx = 0.9 + 0.5 - 2 * 0.3 = 0.8; yy = 0.7 + 0.4 - 2 * 0.25 = 0.6;
    # xy = -0.2 + 0.1 - 0.05 - 0.02 = -0.17.
    want = np.array([[0.8, -0.17], [-0.17, 0.6]])
    assert cons.relative_covariance(p) == pytest.approx(want, abs=1e-15)
    assert cons.relative_covariance(np.stack([p, p]))[1] == pytest.approx(want, abs=1e-15)
    assert cons.relative_cov_elements(p) == pytest.approx((0.8, -0.17, 0.6), abs=1e-15)
    # Monte Carlo of the joint Gaussian agrees.
    rng = np.random.default_rng(0)
    s = rng.multivariate_normal(np.zeros(7), p, size=200_000)
    emp = np.cov((s[:, 3:5] - s[:, :2]).T)
    assert emp == pytest.approx(want, abs=0.01)


def test_run_records_the_relative_covariance_of_its_joint_covariance():
    res = run(short_scenario(3.0, 2))
    t = res.table
    for col in ("est_rel_cov_xx_m2", "est_rel_cov_xy_m2", "est_rel_cov_yy_m2"):
        assert np.all(np.isfinite(t[col]))
    det = t["est_rel_cov_xx_m2"] * t["est_rel_cov_yy_m2"] - t["est_rel_cov_xy_m2"] ** 2
    assert np.all(det > 0)
    # Robot and target errors are positively correlated (the target is seen from the
    # robot), so the relative variance is below the sum of the absolute ones.
    total = t["est_robot_cov_xx_m2"] + t["est_target_cov_xx_m2"]
    assert np.all(t["est_rel_cov_xx_m2"][1:] < total[1:])
    m = res.metrics
    for key in ("consistency_robot", "consistency_target", "consistency_nis"):
        assert m[key] in cons.VERDICTS
        assert 0.0 <= m[f"{key}_p"] <= 1.0
    assert 0.0 <= m["ellipse95_coverage_relative"] <= 1.0
    assert m["nees_robot_position_mean"] > 0 and m["nees_robot_heading_mean"] > 0


def _table_with_relative_errors(rx, ry, cov):
    n = len(rx)
    zeros = np.zeros(n)
    t = {c: zeros.copy() for c in ("robot_x_m", "robot_y_m", "robot_theta_rad", "est_robot_x_m",
                                   "est_robot_y_m", "est_robot_theta_rad", "est_target_x_m",
                                   "est_target_y_m", "nees_robot", "nees_target", "nis")}
    t["target_x_m"], t["target_y_m"] = np.asarray(rx, float), np.asarray(ry, float)
    for who in ("robot", "target", "rel"):
        t[f"est_{who}_cov_xx_m2"] = np.full(n, cov[0][0])
        t[f"est_{who}_cov_xy_m2"] = np.full(n, cov[0][1])
        t[f"est_{who}_cov_yy_m2"] = np.full(n, cov[1][1])
    t["est_robot_cov_thth_rad2"] = np.ones(n)
    return t


def test_relative_coverage_on_a_constructed_case():
    # Relative errors along the major axis of cov = diag(4, 1): d^2 = x^2 / 4.
    # chi2(2) 95 % = 5.991, so |x| <= 2 sqrt(5.991) = 4.895 is inside: 3 of 5 here.
    cov = [[4.0, 0.0], [0.0, 1.0]]
    rx = [0.0, 4.0, 4.89, 4.90, 10.0]
    t = _table_with_relative_errors(rx, np.zeros(5), cov)
    d2 = cons.relative_d2(t)
    assert d2 == pytest.approx(np.array(rx) ** 2 / 4.0)
    m = cons.run_consistency(t, target_dof=4)
    assert m["ellipse95_coverage_relative"] == pytest.approx(3 / 5)
    assert m["nees_relative_mean"] == pytest.approx(np.mean(np.array(rx) ** 2 / 4.0))
    # The minor axis: |y| <= sqrt(5.991) = 2.448.
    t = _table_with_relative_errors(np.zeros(4), [2.44, 2.45, -2.0, 0.5], cov)
    assert cons.run_consistency(t, target_dof=4)["ellipse95_coverage_relative"] == 0.75


def test_coverage_and_mahalanobis_helpers():
    d2 = cons.mahalanobis2_2d([1.0, 0.0], [0.0, 1.0], [1.0, 1.0], [0.0, 0.0], [4.0, -1.0])
    assert d2[0] == pytest.approx(1.0) and np.isnan(d2[1])
    assert cons.coverage(np.array([1.0, 7.0, np.nan]), 2) == 0.5
    assert cons.coverage(np.array([np.nan]), 2) is None


def test_relative_body_covariance_against_monte_carlo_and_both_filters():
    """q = R(th)^T (p_T - p_R): the first-order covariance against 400k samples of a joint
    Gaussian with small errors, and the invariant filter's (from its xi blocks) equal to
    the same formula applied to its first-order Cartesian covariance."""
    from tracker.estimation.consistency import relative_body_covariance

    rng = np.random.default_rng(4)
    x = np.array([3.0, -2.0, 0.7, 9.0, 4.0, 0.5, 0.1])
    a = rng.standard_normal((7, 7))
    p = 1e-4 * (a @ a.T)
    s = rng.multivariate_normal(x, p, 400_000)
    dx, dy = s[:, 3] - s[:, 0], s[:, 4] - s[:, 1]
    c, sn = np.cos(s[:, 2]), np.sin(s[:, 2])
    q = np.column_stack([c * dx + sn * dy, -sn * dx + c * dy])
    want = relative_body_covariance(p[None], x[None])[0]
    np.testing.assert_allclose(np.cov(q.T), want, rtol=0.02, atol=1e-3 * np.abs(want).max())

    # The invariant filter's, from its xi blocks, is the same first-order map as the
    # formula on its first-order Cartesian covariance (the rotation error cancels).
    from tracker.core.state import Pose2D
    from tracker.estimation.invariant import InvariantEstimator
    from tracker.models.sensing import Observation

    sc = scenario.from_dict({"sensor": {"bearing_frame": "robot"}})
    est = InvariantEstimator(sc, Pose2D(1.0, 2.0, 0.5), Pose2D(8.0, 5.0, 1.0), 0.7,
                             np.random.default_rng(0))
    for i in range(30):
        est.predict(0.05, 0.052)
        if i % 3 == 0:
            est.update(Observation(range_m=7.4, bearing_rad=0.1, landmark=None))
    xr, pr = est.x[None].copy(), est.P[None].copy()
    truth = np.array([[1.0, 2.0, 0.5]])
    cols, _ = est.estimate_rows(xr, pr, truth, np.array([[8.0, 5.0, 1.0]]), np.array([0.7]),
                                np.array([0.0]))
    want = relative_body_covariance(est.cartesian_cov()[None], xr)[0]
    got = np.array([[cols["est_rel_body_cov_xx_m2"][0], cols["est_rel_body_cov_xy_m2"][0]],
                    [cols["est_rel_body_cov_xy_m2"][0], cols["est_rel_body_cov_yy_m2"][0]]])
    np.testing.assert_allclose(got, want, rtol=1e-9)
    # ...and a run reports its coverage (robot-frame study, 8 s)
    m = run(short_scenario(8.0, 3, name="consistency_robot_frame")).metrics
    assert 0.8 <= m["ellipse95_coverage_relative_body"] <= 1.0
