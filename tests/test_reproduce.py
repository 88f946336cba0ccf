"""`tracker reproduce`: the seed's figures 6-14, checked against independent computations.

One reproduce run (with a small Monte Carlo) feeds every test; each check recomputes
its expectation here, from the seed's listing or from a closed form, without the
module under test.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import chi2, norm

from tracker.models import kinematics
from tracker.studies import reproduce as rp

N_SAMPLES = 20_000
NAVLAW_COLUMNS = ["t_s", "target_x_m", "target_y_m", "robot_x_m", "robot_y_m"]
RUNS = [(1, 0), (3, 0), (10, 0), (3, 10), (3, -25)]
# Statistical checks: seeded, so deterministic; the bound is the one a fair draw
# violates with probability P_FALSE.
P_FALSE = 1e-5


@pytest.fixture(scope="module")
def out(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("reproduce")
    rp.reproduce(d, progress=False, n_samples=N_SAMPLES, n_ekf_runs=10)
    return d


@pytest.fixture(scope="module")
def numbers(out) -> dict:
    return json.loads((out / "reproduce.json").read_text())


def read_csv(path: Path) -> dict[str, np.ndarray]:
    header = path.read_text().splitlines()[0].split(",")
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return {name: data[:, i] for i, name in enumerate(header)}


def header(path: Path) -> list[str]:
    return path.read_text().splitlines()[0].split(",")


# ---- files --------------------------------------------------------------------------

def test_files_exist_with_the_right_columns(out):
    for N, c in RUNS:
        p = out / f"navlaw_N{N}_c{c}.csv"
        assert header(p) == NAVLAW_COLUMNS
        assert read_csv(p)["t_s"].size == 401  # 100 s at 0.25 s, initial state first
    assert (out / "navlaw_N3_c-25.csv").exists()
    assert header(out / "kf_ellipses.csv") == ["step", "true_x1", "true_x2", "est_x1", "est_x2",
                                              "P11", "P12", "P22", "semi_major", "semi_minor",
                                              "angle_rad"]
    assert read_csv(out / "kf_ellipses.csv")["step"].size == 91
    for body in ("robot", "target"):
        p = out / f"kf_path_literal_{body}.csv"
        assert header(p) == ["x", "y", "w"]
        assert read_csv(p)["x"].size == 51  # two user-defined columns + i = 2..50


def test_json_has_the_measurement_pdf_numbers(numbers):
    mp = numbers["measurement_pdf"]
    for key in ("x_mean_m", "y_mean_m", "x_std_m", "y_std_m", "n_samples",
                "x_mean_analytic_m", "y_mean_analytic_m", "x_std_analytic_m", "y_std_analytic_m"):
        assert isinstance(mp[key], int | float), key
    assert mp["n_samples"] == N_SAMPLES
    for key in ("navlaw", "linear_kf", "kf_path", "seed_code_errors"):
        assert key in numbers


def test_plots_for_every_figure_and_a_self_contained_report(out, numbers):
    pngs = sorted((out / "plots").glob("fig*.png"))
    figs = {p.name[3:5] for p in pngs}
    assert figs == {f"{k:02d}" for k in range(6, 15)}
    for p in pngs:
        data = p.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000, p.name
    assert (out / "plots" / "fig10b_navlaw_obstacle_vary_c.png").exists()
    text = (out / "report.html").read_text()
    assert text.count('src="data:image/png;base64,') == 10  # figs 6-14 and the obstacle one
    assert 'src="plots/' not in text and "http://" not in text and "https://" not in text
    for phrase in ("squares the variances", "adds", "state transition"):
        assert phrase in text, phrase


def test_the_seeds_obstacle_claim_built(numbers):
    # The seed's law and geometry around a 2 m pillar: c = -0.3 and 0 rad drive into it,
    # avoiding by the deviation constant every c is caught and keeps the 0.3 m margin.
    plain, avoiding = numbers["obstacle_c"]["plain"], numbers["obstacle_c"]["avoiding"]
    assert [plain[c]["outcome"] for c in ("-0.6", "-0.3", "0", "0.3", "0.6")] == [
        "captured", "collided", "collided", "captured", "captured"]
    assert all(v["outcome"] == "captured" for v in avoiding.values())
    assert min(v["min_clearance_m"] for v in avoiding.values()) > 0.29
    assert all(v["max_switch_jump_rad"] < 0.05 for v in avoiding.values())
    # c values whose path never comes near are untouched by the avoidance
    assert avoiding["0.6"]["capture_time_s"] == plain["0.6"]["capture_time_s"]


# ---- figs 9-10: the navigation law --------------------------------------------------

def seed_loop(N: float, c: float, eps: float = 0.0, seed: int = 0) -> np.ndarray:
    """The seed's MATLAB navigation-law loop, written out again (robot from the origin).

    Returns (401, 4): goal x, y, robot x, y; the initial state first. ``eps`` multiplies
    every heading by (1 + eps * N(0, 1)), a stand-in for rounding differences.
    """
    rng = np.random.default_rng(seed)
    h, vg, vr, thg = 0.25, 2.0, 4.0, math.pi / 2
    xg0, yg0, xr0, yr0 = 20.0, 20.0, 0.0, 0.0
    rows = [(xg0, yg0, xr0, yr0)]
    for _ in range(400):
        xg = vg * math.cos(thg) * h + xg0
        yg = vg * math.sin(thg) * h + yg0
        psi = math.atan2(yg - yr0, xg - xr0)
        th = (N * psi + c) * (1.0 + eps * rng.standard_normal())
        xr = vr * math.cos(th) * h + xr0
        yr = vr * math.sin(th) * h + yr0
        rows.append((xg, yg, xr, yr))
        xg0, yg0, xr0, yr0 = xg, yg, xr, yr
    return np.array(rows)


@pytest.mark.parametrize(("N", "c"), RUNS)
def test_navlaw_matches_the_seed_loop(out, N, c):
    """The runner's path equals the seed's loop to 1e-9 while the loop is predictable.

    Without a stop at capture the robot circles the goal at a range below one step,
    where the heading N psi + c amplifies any difference by about N/r per step: two
    correct implementations then part after a while through rounding alone. The
    horizon is found here by perturbing every heading of the loop by 1e-13 relative
    (hundreds of ulps, more than two orderings of the same arithmetic differ by); up
    to it the comparison is exact to 1e-9, and it must include the whole approach.
    """
    got = read_csv(out / f"navlaw_N{N}_c{c}.csv")
    ref = seed_loop(N, c)
    assert np.allclose(got["t_s"], 0.25 * np.arange(401), atol=1e-12, rtol=0)
    # The goal's straight line is not chaotic: it matches everywhere.
    assert np.max(np.abs(got["target_x_m"] - ref[:, 0])) < 1e-9
    assert np.max(np.abs(got["target_y_m"] - ref[:, 1])) < 1e-9

    pert = seed_loop(N, c, eps=1e-13)
    apart = np.flatnonzero(np.hypot(*(pert[:, 2:] - ref[:, 2:]).T) > 1e-9)
    horizon = int(apart[0]) if apart.size else ref.shape[0]
    rng = np.hypot(ref[:, 0] - ref[:, 2], ref[:, 1] - ref[:, 3])
    first_within_one_step = int(np.flatnonzero(rng <= 1.0)[0])
    assert horizon > first_within_one_step
    if (N, c) == (1, 0):
        assert horizon == ref.shape[0]  # pure pursuit stays predictable for the whole run
    err = np.hypot(got["robot_x_m"][:horizon] - ref[:horizon, 2],
                   got["robot_y_m"][:horizon] - ref[:horizon, 3])
    assert err.max() < 1e-9, (N, c, int(np.argmax(err)), err.max())


def test_navlaw_summary_agrees_with_the_listing_port(numbers):
    for N, c in RUNS:
        v = numbers["navlaw"][f"N{N}_c{c}"]
        assert v["max_deviation_from_listing_before_horizon_m"] < 1e-9
        assert v["first_within_one_step_s"] is not None


def test_same_seed_same_numbers():
    a, _ = rp.measurement_pdf(1000, np.random.default_rng(3))
    b, _ = rp.measurement_pdf(1000, np.random.default_rng(3))
    c, _ = rp.measurement_pdf(1000, np.random.default_rng(4))
    assert a == b and a["x_mean_m"] != c["x_mean_m"]
    from tracker.studies import _seed_code

    motion = _seed_code.path_planning()["robot_motion"]
    r1 = rp.ekf_redo(motion, np.random.default_rng(5))
    r2 = rp.ekf_redo(motion, np.random.default_rng(5))
    assert np.array_equal(r1["x"], r2["x"]) and np.array_equal(r1["P"], r2["P"])


def test_pure_pursuit_run_against_the_closed_form(numbers):
    """N = 1 is pure pursuit: T = r0 (vP + vT cos phi0) / (vP^2 - vT^2)."""
    r0, phi0 = 20 * math.sqrt(2), math.pi / 4
    t_closed = r0 * (4 + 2 * math.cos(phi0)) / (16 - 4)
    nav = numbers["navlaw"]
    assert nav["pure_pursuit_capture_time_s"] == pytest.approx(t_closed, rel=1e-12)
    # Explicit Euler with h = 0.25 s: the first closest approach is within one step of
    # the continuous capture time, and closer than one step's travel.
    assert abs(nav["N1_c0"]["first_closest_approach_s"] - t_closed) <= 0.25
    assert nav["N1_c0"]["first_closest_approach_m"] < 1.0


# ---- figs 6-8: the measurement PDFs --------------------------------------------------

def test_measurement_means_against_the_analytic_ones(numbers):
    """E[x] = r cos(psi) e^{-s^2/2}; the Monte Carlo mean is within the CLT bound."""
    mp = numbers["measurement_pdf"]
    r, psi, s_psi, s_r = 10.0, math.radians(45), 0.4, 0.5
    n = mp["n_samples"]
    ex = r * math.cos(psi) * math.exp(-0.5 * s_psi**2)
    ey = r * math.sin(psi) * math.exp(-0.5 * s_psi**2)
    er2 = r**2 + s_r**2
    damp4 = math.exp(-2 * s_psi**2)
    var_x = 0.5 * er2 * (1 + math.cos(2 * psi) * damp4) - ex**2
    var_y = 0.5 * er2 * (1 - math.cos(2 * psi) * damp4) - ey**2
    cov_xy = 0.5 * er2 * math.sin(2 * psi) * damp4 - ex * ey
    assert mp["x_mean_analytic_m"] == pytest.approx(ex, rel=1e-12)
    assert mp["y_mean_analytic_m"] == pytest.approx(ey, rel=1e-12)
    assert mp["x_std_analytic_m"] == pytest.approx(math.sqrt(var_x), rel=1e-12)
    assert mp["y_std_analytic_m"] == pytest.approx(math.sqrt(var_y), rel=1e-12)
    z = norm.ppf(1 - P_FALSE / 2)
    assert abs(mp["x_mean_m"] - ex) < z * math.sqrt(var_x / n)
    assert abs(mp["y_mean_m"] - ey) < z * math.sqrt(var_y / n)
    # Jointly: n d^T Sigma^-1 d ~ chi^2(2).
    sigma = np.array([[var_x, cov_xy], [cov_xy, var_y]])
    d = np.array([mp["x_mean_m"] - ex, mp["y_mean_m"] - ey])
    assert n * d @ np.linalg.solve(sigma, d) < chi2.ppf(1 - P_FALSE, 2)
    # The first-order mean r cos(psi) is biased by much more than the bound.
    assert mp["x_mean_first_order_m"] - mp["x_mean_m"] > 10 * math.sqrt(var_x / n)


def test_measurement_stds_and_the_exact_density(numbers):
    """The exact density integrates to 1 with the analytic mean and variance, and the
    sample std is within its large-sample bound, var(s^2) = (mu4 - sigma^4) / n."""
    mp = numbers["measurement_pdf"]
    n = mp["n_samples"]
    z = norm.ppf(1 - P_FALSE / 2)
    grid = np.linspace(-12.0, 14.0, 1041)
    for q in ("x", "y"):
        dens = rp.position_density(grid, q, n_psi=4001)
        mass = np.trapezoid(dens, grid)
        mean = np.trapezoid(grid * dens, grid)
        var = np.trapezoid((grid - mean) ** 2 * dens, grid)
        mu4 = np.trapezoid((grid - mean) ** 4 * dens, grid)
        assert mass == pytest.approx(1.0, abs=1e-6)
        assert mean == pytest.approx(mp[f"{q}_mean_analytic_m"], abs=1e-4)
        assert math.sqrt(var) == pytest.approx(mp[f"{q}_std_analytic_m"], abs=2e-4)
        sd_s2 = math.sqrt((mu4 - var**2) / n)
        assert abs(mp[f"{q}_std_m"] ** 2 - mp[f"{q}_std_analytic_m"] ** 2) < z * sd_s2


# ---- fig 11: the linear Kalman filter ------------------------------------------------

def test_kf_ellipses_use_the_eigenvectors(out):
    """semi-axes = sqrt of the eigenvalues; angle = the major eigenvector's (mod pi)."""
    k = read_csv(out / "kf_ellipses.csv")
    seed_off = []
    for i in range(k["step"].size):
        P = np.array([[k["P11"][i], k["P12"][i]], [k["P12"][i], k["P22"][i]]])
        lam, vec = np.linalg.eigh(P)
        major = vec[:, 1]
        want = math.atan2(major[1], major[0])
        d = (k["angle_rad"][i] - want) % math.pi
        assert min(d, math.pi - d) < 1e-9
        assert k["semi_major"][i] == pytest.approx(math.sqrt(lam[1]), rel=1e-12)
        assert k["semi_minor"][i] == pytest.approx(math.sqrt(lam[0]), rel=1e-12)
        seed_phi = 0.5 * math.atan2(2 * P[0, 1], P[0, 0] ** 2 - P[1, 1] ** 2)
        d = (seed_phi - want) % math.pi
        seed_off.append(min(d, math.pi - d))
    assert max(seed_off) > 0.1  # the seed's squared-variance angle is visibly wrong


def test_kf_first_step_by_hand(out):
    k = read_csv(out / "kf_ellipses.csv")
    T, u = 0.5, 1.5
    x1 = (2.9 + T * 3.5, 3.5 + T * u)
    assert (k["true_x1"][0], k["true_x2"][0]) == pytest.approx(x1, abs=1e-12)
    A = np.array([[1, T], [0, 1]])
    P1 = A @ np.diag([1.0, 2.0]) @ A.T + np.array([[0.2, 0.05], [0.05, 0.1]])
    xhat1 = np.array([2 + T * 4, 4 + T * u])
    K = P1 @ np.linalg.inv(P1 + 0.5 * np.eye(2))
    est = xhat1 + K @ (np.array(x1) - xhat1)
    P = P1 - K @ P1
    assert (k["est_x1"][0], k["est_x2"][0]) == pytest.approx(tuple(est), abs=1e-12)
    assert (k["P11"][0], k["P12"][0], k["P22"][0]) == pytest.approx(
        (P[0, 0], P[0, 1], P[1, 1]), abs=1e-12)
    # and the truth row 91 is the noise-free plant: x2 grows by T u per step
    assert k["true_x2"][-1] == pytest.approx(3.5 + 91 * T * u, abs=1e-9)


# ---- figs 12-14: the literal port ----------------------------------------------------

def _var3(v) -> float:
    """Sample variance (n - 1) of three numbers, as MATLAB's cov of one column."""
    m = sum(v) / 3
    return sum((a - m) ** 2 for a in v) / 2


def test_literal_port_first_steps_by_hand(out, numbers):
    """Column 3 (the listing's first loop pass, i = 2) of X_D and X_R by hand."""
    pi = math.pi
    b = (0.2, 0.1, 0.1)
    dest = read_csv(out / "kf_path_literal_target.csv")
    robot = read_csv(out / "kf_path_literal_robot.csv")
    # user-defined columns 1 and 2
    for k in (0, 1):
        assert (dest["x"][k], dest["y"][k], dest["w"][k]) == pytest.approx(
            (-0.9, 0.9 * math.sin(pi), 0.9 * pi), abs=1e-12)
        assert (robot["x"][k], robot["y"][k], robot["w"][k]) == pytest.approx(
            (-1.0, math.sin(pi), pi), abs=1e-12)

    # destination, i = 2: wd3 = HD33 vd td2 + wd2, td3 = wd3 / 2, step HD11 vd
    wd3 = 0.5 * 0.9 * pi + 0.9 * pi
    td3 = wd3 / 2
    xd3 = 0.5 * 0.9 * math.cos(td3) - 0.9
    yd3 = 0.5 * 0.9 * math.sin(td3) + 0.9 * math.sin(pi)
    col1 = (-0.9, 0.9 * math.sin(pi), 0.9 * pi)
    col3 = (xd3, yd3, wd3)
    # cov of [col1 col2 col3]: its diagonal is the variance of each column's entries
    var = (_var3(col1), _var3(col1), _var3(col3))
    d = [v * 0.25 + v for v in var]  # HD P HD' + P, diagonal kept by .*eye(3)
    gain = [di * 0.5 / (0.25 * di + 0.3) for di in d]
    upd = [x + g * (x + bi - 0.5 * x) for x, g, bi in zip(col3, gain, b, strict=True)]
    assert (dest["x"][2], dest["y"][2], dest["w"][2]) == pytest.approx(tuple(upd), rel=1e-12)
    # The "update" adds: P = d + d HD'(HD d HD' + X_W)^-1 HD d, larger than d.
    p_lit = [di + di * 0.5 / (0.25 * di + 0.3) * 0.5 * di for di in d]
    lit = numbers["kf_path"]["dest"]["ellipses"]["1"]["literal_cov_2x2"]
    assert (lit[0][0], lit[1][1]) == pytest.approx((p_lit[0], p_lit[1]), rel=1e-12)
    assert lit[0][0] > d[0]
    for k in ("1", "15"):  # every page is diagonal (.*eye(3))
        assert numbers["kf_path"]["dest"]["ellipses"][k]["literal_cov_2x2"][0][1] == 0.0

    # robot, i = 2: tr3 = td3, wr3 = 2 tr3, step H11 vr
    h = 0.492
    xr3 = h * math.cos(td3) - 1.0
    yr3 = h * math.sin(td3) + math.sin(pi)
    rcol1 = (-1.0, math.sin(pi), pi)
    rcol3 = (xr3, yr3, 2 * td3)
    var = (_var3(rcol1), _var3(rcol1), _var3(rcol3))
    d = [v * h * h + v for v in var]
    gain = [di * h / (h * h * di + 0.3) for di in d]
    upd = [x + g * (x + bi - h * x) for x, g, bi in zip(rcol3, gain, b, strict=True)]
    assert (robot["x"][2], robot["y"][2], robot["w"][2]) == pytest.approx(tuple(upd), rel=1e-12)

    # destination, i = 3: the motion goes on from the *un-updated* xd3, yd3, wd3 while
    # the covariance uses the updated column 3
    wd4 = 0.45 * td3 + wd3
    td4 = wd4 / 2
    xd4 = 0.45 * math.cos(td4) + xd3
    yd4 = 0.45 * math.sin(td4) + yd3
    col4 = (xd4, yd4, wd4)
    var = (_var3(col1), _var3(tuple(upd_d := (dest["x"][2], dest["y"][2], dest["w"][2]))),
           _var3(col4))
    assert upd_d[0] != xd3
    d = [v * 0.25 + v for v in var]
    gain = [di * 0.5 / (0.25 * di + 0.3) for di in d]
    upd4 = [x + g * (x + bi - 0.5 * x) for x, g, bi in zip(col4, gain, b, strict=True)]
    assert (dest["x"][3], dest["y"][3], dest["w"][3]) == pytest.approx(tuple(upd4), rel=1e-12)


def test_literal_ellipse_of_the_seed_draws_the_minor_axis_along_phi():
    from tracker.studies import _seed_code

    P = np.array([[4.0, 0.0], [0.0, 1.0]])  # major axis along x
    a, b, phi = _seed_code.seed_ellipse(P)
    assert (a, b, phi) == pytest.approx((1.0, 2.0, 0.0))  # sqrt(lambda_min) drawn along x


# ---- figs 12-14: the EKF redo is honest --------------------------------------------

def test_ekf_redo_is_consistent_by_seeded_monte_carlo():
    """NEES of the EKF redo averages the state dimension 3 (honest covariance).

    Runs are independent: the mean over 60 runs is within the normal bound of the
    per-run means' spread; and at each step the run average times 60 is chi^2(180), so
    nearly every step lies inside that step's two-sided 1 - P_FALSE band.
    """
    from tracker.studies import _seed_code

    lit = _seed_code.path_planning()
    rng = np.random.default_rng(7)
    n_runs = 60
    z = norm.ppf(1 - P_FALSE / 2)
    for motion in (lit["robot_motion"], lit["dest_motion"]):
        nees = np.array([rp.ekf_redo(motion, rng)["nees"][1:] for _ in range(n_runs)])
        run_means = nees.mean(axis=1)
        se = run_means.std(ddof=1) / math.sqrt(n_runs)
        assert abs(run_means.mean() - 3.0) < z * se, (run_means.mean(), se)
        lo, hi = chi2.ppf([P_FALSE / 2, 1 - P_FALSE / 2], 3 * n_runs) / n_runs
        per_step = nees.mean(axis=0)
        assert np.mean((per_step > lo) & (per_step < hi)) >= 0.9, per_step


def test_ekf_redo_jacobians_by_finite_differences():
    x = np.array([0.3, -1.2, 2.9])
    u = np.array([0.45, 1.1])
    fx, fu = kinematics.seed_step_jacobians(x, u)
    eps = 1e-6
    for j in range(3):
        dx = np.zeros(3)
        dx[j] = eps
        num = (kinematics.seed_step(x + dx, u) - kinematics.seed_step(x - dx, u)) / (2 * eps)
        np.testing.assert_allclose(fx[:, j], num, rtol=1e-5, atol=1e-8)
    for j in range(2):
        du = np.zeros(2)
        du[j] = eps
        num = (kinematics.seed_step(x, u + du) - kinematics.seed_step(x, u - du)) / (2 * eps)
        np.testing.assert_allclose(fu[:, j], num, rtol=1e-5, atol=1e-8)
