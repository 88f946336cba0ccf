"""``tracker reproduce``: the seed thesis's figures 6-14, regenerated and corrected.

For each figure this writes the numbers (CSV and ``reproduce.json``), a PNG and a
section of ``report.html`` that sets the project's figure beside what the seed
describes and says plainly where the seed's MATLAB code is wrong and what the
project does instead:

- figs 6-8: Monte Carlo of the range/bearing sensor (r = 10 m, psi = 45 deg,
  sigma_psi = 0.4 rad, sigma_r = 0.5 m) against the exact densities and means,
  E[x] = r cos(psi) exp(-sigma_psi^2 / 2);
- figs 9-10: the linear navigation law theta_R = N psi + c through the project's own
  loop (:func:`tracker.core.runner.run`, ``sim.integrator = "seed"``);
- fig 11: the appendix's linear Kalman filter with one-sigma error ellipses by the
  correct formula (:func:`tracker.estimation.ekf.error_ellipse`);
- figs 12-14: the appendix's "Kalman filter for path planning" ported literally
  (:mod:`tracker.studies._seed_code`) and redone with an extended Kalman filter on the same
  motion, with the covariance evolution and the ellipses at steps 1 and 15.
"""

from __future__ import annotations

import html
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from tracker.core import safe_io
from tracker.core.state import wrap_angle, wrap_angle_array
from tracker.models import kinematics
from tracker.studies import _seed_code

# ---- the seed's numbers ------------------------------------------------------------

NAVLAW_RUNS: tuple[tuple[int, int], ...] = ((1, 0), (3, 0), (10, 0), (3, 10), (3, -25))
NAVLAW_DT_S = 0.25
NAVLAW_DURATION_S = 100.0
NAVLAW_ROBOT_SPEED_MPS = 4.0
NAVLAW_GOAL_SPEED_MPS = 2.0
NAVLAW_GOAL0_M = (20.0, 20.0)
NAVLAW_GOAL_THETA_RAD = math.pi / 2
NAVLAW_COLUMNS = ("t_s", "target_x_m", "target_y_m", "robot_x_m", "robot_y_m")

MC_RANGE_M = 10.0
MC_BEARING_RAD = math.radians(45.0)
MC_SIGMA_BEARING_RAD = 0.4   # v1
MC_SIGMA_RANGE_M = 0.5       # v2

ONE_SIGMA_PROBABILITY = 1.0 - math.exp(-0.5)  # k = 1 exactly (the seed's "39.4 %")

KF_ELLIPSE_COLUMNS = ("step", "true_x1", "true_x2", "est_x1", "est_x2", "P11", "P12", "P22",
                      "semi_major", "semi_minor", "angle_rad")

# The EKF redo of figs 12-14: what the seed leaves unsaid, chosen here and reported.
EKF_STEP_SIGMA_M = 0.05          # odometry noise on each step's length
EKF_TURN_SIGMA_RAD = 0.05        # and on each step's heading change
EKF_MEAS_VARIANCE = _seed_code.PP_X_W  # the seed's X_W = 0.3*eye(3), now real noise
EKF_P0_DIAG = 0.93               # the seed's X_C(:,:,2) = X_CD(:,:,2) = 0.93*eye(3)
ELLIPSE_STEPS = (1, 15)

SEED_CODE_ERRORS = (
    ("ellipse_angle_squares_variances",
     "Fig. 11 listing: phi = 0.5*atan2(2*n(1,2), n(1,1)^2 - n(2,2)^2) squares the variances; "
     "the orientation of the major axis is 0.5*atan2(2*s_xy, s_xx - s_yy). The listing also "
     "draws sqrt of the smaller eigenvalue along phi (MATLAB's eig is ascending), and centres "
     "the updated covariance's ellipse on the prediction xhat1 instead of the update xhat11."),
    ("covariance_update_adds",
     "Figs 12-14 listing: the 'updated' covariance is P + P H'(H P H' + X_W)^-1 H P; the "
     "Kalman update subtracts that term, P - K H P (the project uses the Joseph form "
     "(I - K H) P (I - K H)' + K R K')."),
    ("scale_factor_called_state_transition",
     "Figs 12-14 listing: H = 0.492*eye(3) and HD = 0.5*eye(3) are called 'state transition "
     "matrices' but are a step-length scale factor (x += H(1,1)*v*cos(theta)); the same "
     "matrices then serve as the observation matrix in the update (innovation Y - H X). The "
     "project's transition is the unicycle step and its Jacobian; the observation matrix is "
     "what the sensor sees."),
    ("covariance_recomputed_from_three_states",
     "Figs 12-14 listing: each step the covariance is thrown away and recomputed as MATLAB "
     "cov() of the last three state columns, which takes the rows x, y, w (metres and "
     "'angular' units mixed) as three observations of three time-step variables; the "
     "prediction H P H' + P adds the old covariance as if it were process noise. The "
     "project propagates P recursively, P = F P F' + Q."),
    ("observation_is_a_constant_offset",
     "Figs 12-14 listing: the 'observation' is the state plus the constant [0.2; 0.1; 0.1], a "
     "bias, not noise; the updated estimates are stored but the motion continues from the "
     "un-updated arrays, so the filter never feeds back. The project draws Gaussian "
     "measurement noise with the listing's X_W = 0.3 I as its covariance."),
    ("navlaw_typo",
     "Navigation-law listing: 'xR=xG0; yR=yG0' puts the robot on the goal; the text's "
     "figures start it at the origin, as the project does."),
)


def _log(progress: bool, message: str) -> None:
    if progress:
        print(f"[reproduce] {message}", file=sys.stderr, flush=True)


# ---- ellipses ------------------------------------------------------------------------

def _error_ellipse(cov_2x2: np.ndarray, probability: float) -> tuple[float, float, float]:
    from tracker.estimation.ekf import error_ellipse

    return error_ellipse(cov_2x2, probability)


def ellipse_points(center: np.ndarray, semi_major_m: float, semi_minor_m: float,
                   angle_rad: float, n: int = 181) -> np.ndarray:
    """(n, 2) points of the ellipse with the major semi-axis at ``angle_rad`` from +x."""
    t = np.linspace(0.0, 2.0 * math.pi, n)
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    u, v = semi_major_m * np.cos(t), semi_minor_m * np.sin(t)
    return np.column_stack([center[0] + c * u - s * v, center[1] + s * u + c * v])


# ---- figs 6-8: the measurement PDFs ---------------------------------------------------

def measurement_moments(range_m: float = MC_RANGE_M, bearing_rad: float = MC_BEARING_RAD,
                        sigma_range_m: float = MC_SIGMA_RANGE_M,
                        sigma_bearing_rad: float = MC_SIGMA_BEARING_RAD) -> dict[str, float]:
    """Exact mean, std and covariance of x = r~ cos(psi~), y = r~ sin(psi~).

    With r~ = r + v2, psi~ = psi + v1, v1 ~ N(0, s_psi^2), v2 ~ N(0, s_r^2) independent:
    E[x] = r cos(psi) e^{-s_psi^2/2}, E[x^2] = (r^2 + s_r^2)(1 + cos(2 psi) e^{-2 s_psi^2})/2,
    E[xy] = (r^2 + s_r^2) sin(2 psi) e^{-2 s_psi^2}/2 (and y likewise with sin).
    The first-order (linearised) values are r cos(psi) and
    cos^2(psi) s_r^2 + r^2 sin^2(psi) s_psi^2.
    """
    r, p, sr, sp = range_m, bearing_rad, sigma_range_m, sigma_bearing_rad
    damp = math.exp(-0.5 * sp**2)
    damp4 = math.exp(-2.0 * sp**2)
    er2 = r**2 + sr**2
    mx, my = r * math.cos(p) * damp, r * math.sin(p) * damp
    ex2 = 0.5 * er2 * (1.0 + math.cos(2 * p) * damp4)
    ey2 = 0.5 * er2 * (1.0 - math.cos(2 * p) * damp4)
    exy = 0.5 * er2 * math.sin(2 * p) * damp4
    lin_x = math.cos(p) ** 2 * sr**2 + r**2 * math.sin(p) ** 2 * sp**2
    lin_y = math.sin(p) ** 2 * sr**2 + r**2 * math.cos(p) ** 2 * sp**2
    return {
        "x_mean_m": mx, "y_mean_m": my,
        "x_std_m": math.sqrt(ex2 - mx**2), "y_std_m": math.sqrt(ey2 - my**2),
        "xy_cov_m2": exy - mx * my,
        "x_mean_first_order_m": r * math.cos(p), "y_mean_first_order_m": r * math.sin(p),
        "x_std_first_order_m": math.sqrt(lin_x), "y_std_first_order_m": math.sqrt(lin_y),
    }


def measurement_samples(n_samples: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """The seed's Monte Carlo: v1, v2, r~, psi~, x, y, each (n_samples,)."""
    v1 = rng.normal(0.0, MC_SIGMA_BEARING_RAD, n_samples)
    v2 = rng.normal(0.0, MC_SIGMA_RANGE_M, n_samples)
    r = MC_RANGE_M + v2
    psi = MC_BEARING_RAD + v1
    return {"v1": v1, "v2": v2, "r": r, "psi": psi, "x": r * np.cos(psi), "y": r * np.sin(psi)}


def position_density(grid_m: np.ndarray, axis: str, n_psi: int = 4001) -> np.ndarray:
    """Exact density of x = r~ cos(psi~) (axis "x") or y = r~ sin(psi~) on ``grid_m``.

    By quadrature over psi~ of the CDF, P(r~ cos psi~ <= x | psi~) = Phi((x/cos psi~ - r)/s_r)
    for cos psi~ > 0 (and 1 - Phi(...) for cos psi~ < 0), then differentiated on the grid.
    The integrand is bounded, so a plain trapezoid rule over +-8 sigma is accurate.
    """
    from scipy.special import ndtr

    offset = 0.0 if axis == "x" else math.pi / 2  # sin(psi) = cos(psi - pi/2)
    sp = MC_SIGMA_BEARING_RAD
    psi = np.linspace(MC_BEARING_RAD - 8 * sp, MC_BEARING_RAD + 8 * sp, n_psi)
    w = np.exp(-0.5 * ((psi - MC_BEARING_RAD) / sp) ** 2) / (sp * math.sqrt(2 * math.pi))
    c = np.cos(psi - offset)
    c = np.where(np.abs(c) < 1e-12, 1e-12, c)
    z = (grid_m[:, None] / c[None, :] - MC_RANGE_M) / MC_SIGMA_RANGE_M
    cond = np.where(c[None, :] > 0, ndtr(z), 1.0 - ndtr(z))
    cdf = np.trapezoid(cond * w[None, :], psi, axis=1)
    return np.gradient(cdf, grid_m)


def measurement_pdf(n_samples: int, rng: np.random.Generator
                    ) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Figs 6-8: the Monte Carlo numbers (for reproduce.json) and the samples."""
    samples = measurement_samples(n_samples, rng)
    exact = measurement_moments()
    x, y = samples["x"], samples["y"]
    n = n_samples
    # The sample mean is normal to within the CLT with std sigma/sqrt(n); the pair
    # (x_mean, y_mean) has covariance Sigma/n, so n d^T Sigma^-1 d ~ chi^2(2).
    cov = np.array([[exact["x_std_m"] ** 2, exact["xy_cov_m2"]],
                    [exact["xy_cov_m2"], exact["y_std_m"] ** 2]])
    d = np.array([x.mean() - exact["x_mean_m"], y.mean() - exact["y_mean_m"]])
    out = {
        "x_mean_m": float(x.mean()), "y_mean_m": float(y.mean()),
        "x_std_m": float(x.std(ddof=1)), "y_std_m": float(y.std(ddof=1)),
        "xy_cov_m2": float(np.cov(x, y)[0, 1]),
        "n_samples": int(n),
        "v1_std_rad": float(samples["v1"].std(ddof=1)),
        "v2_std_m": float(samples["v2"].std(ddof=1)),
        "r_mean_m": float(samples["r"].mean()), "psi_mean_rad": float(samples["psi"].mean()),
        "mean_standard_error_x_m": exact["x_std_m"] / math.sqrt(n),
        "mean_standard_error_y_m": exact["y_std_m"] / math.sqrt(n),
        "mean_mahalanobis2": float(n * d @ np.linalg.solve(cov, d)),
        "range_m": MC_RANGE_M, "bearing_rad": MC_BEARING_RAD,
        "sigma_range_m": MC_SIGMA_RANGE_M, "sigma_bearing_rad": MC_SIGMA_BEARING_RAD,
    }
    for q in ("x", "y"):
        out[f"{q}_mean_analytic_m"] = exact[f"{q}_mean_m"]
        out[f"{q}_std_analytic_m"] = exact[f"{q}_std_m"]
        out[f"{q}_mean_first_order_m"] = exact[f"{q}_mean_first_order_m"]
        out[f"{q}_std_first_order_m"] = exact[f"{q}_std_first_order_m"]
    out["xy_cov_analytic_m2"] = exact["xy_cov_m2"]
    return out, samples


# ---- figs 9-10: the navigation law ---------------------------------------------------

def navlaw_scenario(N: float, c_rad: float):
    """The seed's navigation-law case as a project scenario (seed integrator)."""
    from tracker.core import scenario

    return scenario.from_dict({
        "name": f"seed_navlaw_N{N:g}_c{c_rad:g}",
        "description": "Seed figs 9-10: linear navigation law, the seed's Euler order.",
        "duration_s": NAVLAW_DURATION_S,
        "seed": 0,
        "sim": {"control_dt_s": NAVLAW_DT_S, "stop_on_capture": False, "integrator": "seed"},
        "robot": {"x_m": 0.0, "y_m": 0.0, "theta_rad": 0.0,
                  "speed_mps": NAVLAW_ROBOT_SPEED_MPS, "max_turn_rate_radps": math.inf},
        "target": {"x_m": NAVLAW_GOAL0_M[0], "y_m": NAVLAW_GOAL0_M[1],
                   "theta_rad": NAVLAW_GOAL_THETA_RAD, "speed_mps": NAVLAW_GOAL_SPEED_MPS,
                   "maneuver": "straight"},
        "guidance": {"law": "linear", "N": float(N), "c_rad": float(c_rad)},
        "sensor": {"enabled": False, "rate_hz": 1.0 / NAVLAW_DT_S},
        "estimation": {"enabled": False},
    }, "<seed navlaw>")


def navlaw_table(N: float, c_rad: float) -> dict[str, np.ndarray]:
    """One navigation-law run through the project's loop; the navlaw CSV's columns."""
    from tracker.core import runner

    result = runner.run(navlaw_scenario(N, c_rad), backend="ideal")
    if not result.ok:
        raise RuntimeError(f"navigation-law run N={N}, c={c_rad} failed: {result.failure}")
    return {k: np.asarray(result.table[k], dtype=float) for k in NAVLAW_COLUMNS}


def pure_pursuit_capture_time_s() -> float:
    """Closed-form pure-pursuit capture time T = r0 (vP + vT cos phi0) / (vP^2 - vT^2)."""
    dx, dy = NAVLAW_GOAL0_M
    r0 = math.hypot(dx, dy)
    phi0 = NAVLAW_GOAL_THETA_RAD - math.atan2(dy, dx)
    vp, vt = NAVLAW_ROBOT_SPEED_MPS, NAVLAW_GOAL_SPEED_MPS
    return r0 * (vp + vt * math.cos(phi0)) / (vp**2 - vt**2)


def roundoff_horizon_s(N: float, c_rad: float, eps: float = 1e-15, tol: float = 1e-9,
                       seed: int = 0) -> float | None:
    """When the seed's loop stops being reproducible under rounding (None: never).

    The seed's loop is run twice, once with a relative perturbation of size ``eps``
    (rounding) on every heading; the first time the robot positions differ by more
    than ``tol`` is returned. After capture without a stop the robot circles the goal
    at a range below one step, where psi's sensitivity 1/r times N amplifies rounding
    by more than 1 per step.
    """
    rng = np.random.default_rng(seed)
    xg, yg = NAVLAW_GOAL0_M
    a = np.zeros(2)
    b = np.zeros(2)
    vh = NAVLAW_ROBOT_SPEED_MPS * NAVLAW_DT_S
    for k in range(1, int(round(NAVLAW_DURATION_S / NAVLAW_DT_S)) + 1):
        xg += NAVLAW_GOAL_SPEED_MPS * math.cos(NAVLAW_GOAL_THETA_RAD) * NAVLAW_DT_S
        yg += NAVLAW_GOAL_SPEED_MPS * math.sin(NAVLAW_GOAL_THETA_RAD) * NAVLAW_DT_S
        for p, noise in ((a, 0.0), (b, eps * rng.standard_normal())):
            th = N * math.atan2(yg - p[1], xg - p[0]) + c_rad
            th *= 1.0 + noise
            p += (vh * math.cos(th), vh * math.sin(th))
        if math.hypot(*(a - b)) > tol:
            return k * NAVLAW_DT_S
    return None


def navlaw_summary(table: dict[str, np.ndarray], N: float, c_rad: float) -> dict[str, Any]:
    t = table["t_s"]
    rng = np.hypot(table["target_x_m"] - table["robot_x_m"],
                   table["target_y_m"] - table["robot_y_m"])
    step_m = NAVLAW_ROBOT_SPEED_MPS * NAVLAW_DT_S
    within = np.flatnonzero(rng <= step_m)
    seg = np.hypot(np.diff(table["robot_x_m"]), np.diff(table["robot_y_m"]))
    first = int(within[0]) if within.size else None
    # The project's loop against the listing's, up to a conservative rounding horizon
    # (1e-13 relative differences grown to 1e-9, earlier than machine rounding's).
    horizon_s = roundoff_horizon_s(N, c_rad)
    compare_s = roundoff_horizon_s(N, c_rad, eps=1e-13)
    ref = _seed_code.navlaw(N, c_rad, n_steps=t.size - 1)
    upto = t.size if compare_s is None else int(round(compare_s / NAVLAW_DT_S))
    dev = max(float(np.max(np.abs(table[k][:upto] - ref[k][:upto])))
              for k in NAVLAW_COLUMNS[1:])
    # The first closest approach: from the first step within one step's travel, on
    # while the range still shrinks.
    closest = int(np.argmin(rng)) if first is None else first
    while first is not None and closest + 1 < rng.size and rng[closest + 1] < rng[closest]:
        closest += 1
    return {
        "N": N, "c_rad": c_rad,
        "n_rows": int(t.size),
        "initial_range_m": float(rng[0]),
        "min_range_m": float(rng.min()), "t_min_range_s": float(t[int(np.argmin(rng))]),
        "final_range_m": float(rng[-1]),
        "first_within_one_step_s": None if first is None else float(t[first]),
        "first_closest_approach_s": float(t[closest]),
        "first_closest_approach_m": float(rng[closest]),
        "path_length_to_first_within_one_step_m":
            None if first is None else float(seg[:first].sum()),
        "roundoff_horizon_s": horizon_s,
        "compared_with_listing_until_s": None if compare_s is None else compare_s,
        "max_deviation_from_listing_before_horizon_m": dev,
        "initial_heading_rad": float(math.atan2(table["robot_y_m"][1] - table["robot_y_m"][0],
                                                table["robot_x_m"][1] - table["robot_x_m"][0])),
    }


# ---- fig 11: the linear Kalman filter ------------------------------------------------

def kf_ellipses() -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """The appendix's linear KF and its one-sigma ellipses by the correct formula.

    Returns:
      (columns of kf_ellipses.csv, the raw filter arrays of :func:`_seed_code.linear_kf`)
    """
    kf = _seed_code.linear_kf()
    n = kf["P"].shape[0]
    rows = np.array([_error_ellipse(P, ONE_SIGMA_PROBABILITY) for P in kf["P"]])
    cols = {
        "step": np.arange(1, n + 1, dtype=float),
        "true_x1": kf["true"][:, 0], "true_x2": kf["true"][:, 1],
        "est_x1": kf["est"][:, 0], "est_x2": kf["est"][:, 1],
        "P11": kf["P"][:, 0, 0], "P12": kf["P"][:, 0, 1], "P22": kf["P"][:, 1, 1],
        "semi_major": rows[:, 0], "semi_minor": rows[:, 1], "angle_rad": rows[:, 2],
    }
    assert tuple(cols) == KF_ELLIPSE_COLUMNS
    return cols, kf


def _axis_angle_diff(a: float, b: float) -> float:
    """|a - b| for axis directions (mod pi), in [0, pi/2]."""
    d = (a - b) % math.pi
    return min(d, math.pi - d)


def kf_summary(cols: dict[str, np.ndarray], kf: dict[str, np.ndarray]) -> dict[str, Any]:
    seed = np.array([_seed_code.seed_ellipse(P) for P in kf["P"]])
    # The listing draws sqrt(lambda_min) along phi, so its drawn major axis is phi + pi/2.
    drawn_major = seed[:, 2] + math.pi / 2
    angle_err = [_axis_angle_diff(a, b) for a, b in zip(cols["angle_rad"], seed[:, 2],
                                                        strict=True)]
    drawn_err = [_axis_angle_diff(a, b) for a, b in zip(cols["angle_rad"], drawn_major,
                                                        strict=True)]
    err = kf["est"] - kf["true"]
    return {
        "n_steps": int(cols["step"].size),
        "final_P": kf["P"][-1].tolist(),
        "final_semi_major": float(cols["semi_major"][-1]),
        "final_semi_minor": float(cols["semi_minor"][-1]),
        "final_angle_rad": float(cols["angle_rad"][-1]),
        "seed_formula_final_phi_rad": float(seed[-1, 2]),
        "seed_formula_angle_error_max_rad": float(max(angle_err)),
        "seed_drawn_major_axis_error_max_rad": float(max(drawn_err)),
        "est_error_rms": np.sqrt(np.mean(err**2, axis=0)).tolist(),
        "est_error_final": err[-1].tolist(),
    }


# ---- figs 12-14: the path-planning filter, literal and redone ------------------------

def _pose_residual(z: np.ndarray, hx: np.ndarray) -> np.ndarray:
    y = np.asarray(z, dtype=float) - hx
    y[2] = wrap_angle(y[2])
    return y


def ekf_redo(motion: np.ndarray, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """An extended Kalman filter on the seed's motion, done the textbook way.

    Truth is the listing's motion (x, y, heading) from its second, user-defined point
    on; the prior is N(truth, 0.93 I), the initial estimate drawn from it. Each step
    the filter gets the step length and heading change with Gaussian noise (sigma
    EKF_STEP_SIGMA_M, EKF_TURN_SIGMA_RAD) and a pose observation
    z = truth + N(0, X_W), X_W = 0.3 I (the listing's "measurement noise", now real).

    Predict: x = f(x, u) (turn, then move), P = F P F^T + G Sigma_u G^T.
    Update: y = z - x (heading wrapped), S = P + R, K = P S^-1, Joseph form, via
    filterpy's ExtendedKalmanFilter.

    Args:
      motion: (n, 3) true [x, y, heading] per step, n >= 2; the filter starts at row 1.
      rng: the measurement and odometry noise stream.

    Returns:
      ``x`` (n-1, 3) estimates and ``P`` (n-1, 3, 3) covariances at rows 1..n-1 of
      ``motion`` (index 0 is the prior at row 1, index k the posterior after k steps),
      ``z`` (n-1, 3) observations (row 0: nan), ``nees`` (n-1,) (index 0: prior).
    """
    from tracker.estimation.ekf import ModelEKF

    truth = motion.copy()
    truth[:, 2] = wrap_angle_array(truth[:, 2])
    R = EKF_MEAS_VARIANCE * np.eye(3)
    ekf = ModelEKF(3, 3, kinematics.seed_step)
    sigma_u = np.diag([EKF_STEP_SIGMA_M**2, EKF_TURN_SIGMA_RAD**2])
    # An honest prior: the initial estimate is drawn from N(truth, P0).
    ekf.x = truth[1] + math.sqrt(EKF_P0_DIAG) * rng.standard_normal(3)
    ekf.x[2] = wrap_angle(ekf.x[2])
    ekf.P = EKF_P0_DIAG * np.eye(3)
    ekf.R = R
    eye = np.eye(3)
    xs, ps, zs = [ekf.x.copy()], [ekf.P.copy()], [np.full(3, np.nan)]
    for k in range(1, truth.shape[0] - 1):
        d = truth[k + 1, :2] - truth[k, :2]
        u_true = np.array([math.hypot(*d), wrap_angle(truth[k + 1, 2] - truth[k, 2])])
        u = u_true + rng.standard_normal(2) * (EKF_STEP_SIGMA_M, EKF_TURN_SIGMA_RAD)
        fx, fu = kinematics.seed_step_jacobians(ekf.x, u)
        ekf.F, ekf.Q = fx, fu @ sigma_u @ fu.T
        ekf.predict(u=u)
        z = truth[k + 1] + rng.standard_normal(3) * math.sqrt(EKF_MEAS_VARIANCE)
        z[2] = wrap_angle(z[2])
        ekf.update(z, HJacobian=lambda _x: eye, Hx=lambda x: x, R=R, residual=_pose_residual)
        ekf.x[2] = wrap_angle(ekf.x[2])
        xs.append(ekf.x.copy())
        ps.append(ekf.P.copy())
        zs.append(z)
    xs, ps = np.array(xs), np.array(ps)
    err = truth[1:] - xs
    err[:, 2] = wrap_angle_array(err[:, 2])
    nees = np.einsum("ni,ni->n", err, np.linalg.solve(ps, err[:, :, None])[:, :, 0])
    return {"x": xs, "P": ps, "z": np.array(zs), "nees": nees, "truth": truth[1:]}


def ekf_consistency(motion: np.ndarray, rng: np.random.Generator, n_runs: int
                    ) -> dict[str, Any]:
    """Seeded Monte Carlo of :func:`ekf_redo`: is its covariance honest?

    NEES e^T P^-1 e (heading wrapped) averages 3 for an honest filter. Runs are
    independent, so at each step the run average times n_runs is chi^2(3 n_runs); the
    share of steps inside that 95 % band should be about 0.95. Steps within a run are
    correlated, so the per-run means are judged by their spread across runs.
    """
    from tracker.estimation.consistency import nees_bounds

    nees = np.array([ekf_redo(motion, rng)["nees"][1:] for _ in range(n_runs)])
    per_step = nees.mean(axis=0)
    lo, hi = nees_bounds(3, n_runs)
    run_means = nees.mean(axis=1)
    return {
        "n_runs": int(n_runs),
        "nees_mean": float(nees.mean()),
        "nees_mean_standard_error": float(run_means.std(ddof=1) / math.sqrt(n_runs)),
        "per_step_95_band": [float(lo), float(hi)],
        "share_of_steps_in_band": float(np.mean((per_step >= lo) & (per_step <= hi))),
    }


def kf_path(rng: np.random.Generator) -> dict[str, Any]:
    """Figs 12-14: the literal port and the EKF redo for robot and destination."""
    lit = _seed_code.path_planning()
    robot = ekf_redo(lit["robot_motion"], rng)
    dest = ekf_redo(lit["dest_motion"], rng)
    return {"literal": lit, "robot": robot, "dest": dest}


def kf_path_summary(path: dict[str, Any]) -> dict[str, Any]:
    lit = path["literal"]
    out: dict[str, Any] = {"n_steps": int(lit["X_C"].shape[0]),
                           "ellipse_steps": list(ELLIPSE_STEPS)}
    for body, motion_key, state_key, cov_key in (("robot", "robot_motion", "X_R", "X_C"),
                                                ("dest", "dest_motion", "X_D", "X_CD")):
        motion = lit[motion_key]
        lit_err = lit[state_key][2:, :2] - motion[2:, :2]
        ekf = path[body]
        e = ekf["x"][1:, :2] - ekf["truth"][1:, :2]
        ellipses = {}
        for k in ELLIPSE_STEPS:
            lit_cov = lit[cov_key][k - 1][:2, :2]
            ellipses[str(k)] = {
                "literal_cov_2x2": lit_cov.tolist(),
                "literal_semi_axes_m": [math.sqrt(lit_cov[0, 0]), math.sqrt(lit_cov[1, 1])],
                "ekf_cov_2x2": ekf["P"][k][:2, :2].tolist(),
                "ekf_ellipse_1sigma": list(_error_ellipse(ekf["P"][k][:2, :2],
                                                          ONE_SIGMA_PROBABILITY)),
            }
        out[body] = {
            "literal_position_error_rms_m": float(np.sqrt(np.mean(np.sum(lit_err**2, 1)))),
            "literal_final_variance_diag": np.diag(lit[cov_key][-1]).tolist(),
            "ekf_position_error_rms_m": float(np.sqrt(np.mean(np.sum(e**2, 1)))),
            "measurement_position_error_rms_m": float(np.sqrt(np.mean(np.sum(
                (ekf["z"][1:, :2] - ekf["truth"][1:, :2]) ** 2, 1)))),
            "ekf_final_variance_diag": np.diag(ekf["P"][-1]).tolist(),
            "ekf_nees_mean_this_run": float(ekf["nees"][1:].mean()),
            "ellipses": ellipses,
        }
    final_heading = float(lit["dest_motion"][-1, 2])
    out["final_heading_unwrapped_rad"] = final_heading
    return out


# ---- files -----------------------------------------------------------------------------

def _write_csv(path: Path, columns: dict[str, np.ndarray]) -> None:
    names = list(columns)
    data = np.column_stack([np.asarray(columns[k], dtype=float) for k in names])
    np.savetxt(path, data, delimiter=",", header=",".join(names), comments="", fmt="%.17g")


def navlaw_filename(N: int, c: int) -> str:
    return f"navlaw_N{int(N)}_c{int(c)}.csv"


# ---- plots -----------------------------------------------------------------------------

def _plt():
    """The plotting toolkit, whose ``subplots`` makes bare Figures (no pyplot state)."""
    from tracker.sinks import plotting

    return plotting


def _save(fig, path: Path) -> None:
    with safe_io.atomic_path(path) as tmp:
        fig.savefig(tmp, format=Path(path).suffix.lstrip(".") or "png", dpi=110)


def _hist(ax, data: np.ndarray, bins: int, **kw) -> None:
    h, edges = np.histogram(data, bins=bins, density=True)
    ax.stairs(h, edges, fill=True, alpha=0.35, **kw)


def _normal_pdf(x: np.ndarray, mean: float, std: float) -> np.ndarray:
    return np.exp(-0.5 * ((x - mean) / std) ** 2) / (std * math.sqrt(2 * math.pi))


def plot_noise(samples: dict[str, np.ndarray], path: Path) -> None:
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), layout="constrained")
    for ax, key, sd, unit, label in ((axes[0], "v1", MC_SIGMA_BEARING_RAD, "rad", "bearing"),
                                     (axes[1], "v2", MC_SIGMA_RANGE_M, "m", "range")):
        x = np.linspace(-4.5 * sd, 4.5 * sd, 400)
        _hist(ax, samples[key], 120, label=f"Monte Carlo ({samples[key].size:,})")
        ax.plot(x, _normal_pdf(x, 0.0, sd), "k", lw=1.5, label=f"N(0, {sd}²)")
        ax.axvline(samples[key].mean(), color="C3", ls="--", lw=1,
                   label=f"MC mean {samples[key].mean():+.4f} (analytic 0)")
        ax.set_xlabel(f"{key} ({label} noise, {unit})")
        ax.set_ylabel("density")
        ax.set_title(f"Fig. 6: PDF of {key}, σ = {sd} {unit}")
        ax.legend(fontsize=7, loc="upper right")
    _save(fig, path)


def plot_range_bearing(samples: dict[str, np.ndarray], path: Path) -> None:
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), layout="constrained")
    ax = axes[0]
    x = np.linspace(MC_RANGE_M - 4.5 * MC_SIGMA_RANGE_M, MC_RANGE_M + 4.5 * MC_SIGMA_RANGE_M, 400)
    _hist(ax, samples["r"], 120, label="Monte Carlo")
    ax.plot(x, _normal_pdf(x, MC_RANGE_M, MC_SIGMA_RANGE_M), "k", lw=1.5,
            label=f"N({MC_RANGE_M:g}, {MC_SIGMA_RANGE_M}²)")
    ax.axvline(samples["r"].mean(), color="C3", ls="--", lw=1, label="MC mean")
    ax.set_xlabel("measured range r̃ (m)")
    ax.set_title("Fig. 7: PDF of r̃ = r + v2")
    ax.legend(fontsize=8)
    ax = axes[1]
    deg = np.degrees(samples["psi"])
    sd_deg = math.degrees(MC_SIGMA_BEARING_RAD)
    mean_deg = math.degrees(MC_BEARING_RAD)
    x = np.linspace(mean_deg - 4.5 * sd_deg, mean_deg + 4.5 * sd_deg, 400)
    _hist(ax, deg, 120, label="Monte Carlo")
    ax.plot(x, _normal_pdf(x, mean_deg, sd_deg), "k", lw=1.5,
            label=f"N(45°, ({sd_deg:.1f}°)²)")
    ax.axvline(deg.mean(), color="C3", ls="--", lw=1, label="MC mean")
    ax.set_xlabel("measured bearing ψ̃ (deg)")
    ax.set_title("Fig. 7: PDF of ψ̃ = ψ + v1")
    ax.legend(fontsize=8)
    _save(fig, path)


def plot_positions(samples: dict[str, np.ndarray], numbers: dict[str, Any], path: Path) -> None:
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.0), layout="constrained")
    for ax, key in zip(axes, ("x", "y"), strict=True):
        grid = np.linspace(-4.0, 16.0, 501)
        dens = position_density(grid, key)
        _hist(ax, samples[key], 160, label="Monte Carlo")
        ax.plot(grid, dens, "k", lw=1.5, label="exact density (quadrature)")
        m1 = numbers[f"{key}_mean_first_order_m"]
        s1 = numbers[f"{key}_std_first_order_m"]
        ax.plot(grid, _normal_pdf(grid, m1, s1), color="0.5", ls=":", lw=1.3,
                label="first-order Gaussian")
        ax.axvline(numbers[f"{key}_mean_m"], color="C3", lw=1.2,
                   label=f"MC mean {numbers[f'{key}_mean_m']:.3f} m")
        ax.axvline(numbers[f"{key}_mean_analytic_m"], color="k", ls="--", lw=1,
                   label=f"r·{'cos' if key == 'x' else 'sin'}ψ·e^(−σψ²/2) = "
                         f"{numbers[f'{key}_mean_analytic_m']:.3f} m")
        ax.axvline(m1, color="0.5", ls=":", lw=1, label=f"r·{'cos' if key == 'x' else 'sin'}ψ"
                   f" = {m1:.3f} m")
        ax.set_xlim(grid[0], grid[-1])
        ax.set_xlabel(f"{key} = r̃ {'cos' if key == 'x' else 'sin'} ψ̃ (m)")
        ax.set_ylabel("density")
        ax.set_title(f"Fig. 8: PDF of {key} (r = 10 m, ψ = 45°)")
        ax.legend(fontsize=7, loc="upper left")
    _save(fig, path)


def plot_navlaw(tables: dict[tuple[int, int], dict[str, np.ndarray]],
                runs: tuple[tuple[int, int], ...], title: str, path: Path,
                after_capture_s: float = 10.0) -> None:
    """Paths up to the first approach within one step (dots, as the seed), then
    ``after_capture_s`` of the post-capture motion (faint line)."""
    plt = _plt()
    fig, axes = plt.subplots(1, len(runs), figsize=(3.7 * len(runs) + 0.6, 6.4),
                             layout="constrained")
    for ax, (N, c) in zip(np.atleast_1d(axes), runs, strict=True):
        t = tables[(N, c)]
        rng = np.hypot(t["target_x_m"] - t["robot_x_m"], t["target_y_m"] - t["robot_y_m"])
        within = np.flatnonzero(rng <= NAVLAW_ROBOT_SPEED_MPS * NAVLAW_DT_S)
        end = int(within[0]) + 1 if within.size else rng.size
        tail = min(rng.size, end + int(round(after_capture_s / NAVLAW_DT_S)))
        ax.plot(t["target_x_m"][:end], t["target_y_m"][:end], "b.", ms=3, label="goal")
        ax.plot(t["robot_x_m"][:end], t["robot_y_m"][:end], "r.", ms=3, label="robot")
        if tail > end:
            ax.plot(t["robot_x_m"][end - 1:tail], t["robot_y_m"][end - 1:tail], color="r",
                    lw=0.5, alpha=0.6, label=f"robot, next {after_capture_s:g} s")
            ax.plot(t["target_x_m"][end - 1:tail], t["target_y_m"][end - 1:tail], color="b",
                    lw=0.5, alpha=0.6)
        ax.plot(t["robot_x_m"][0], t["robot_y_m"][0], "ko", mfc="none")
        ax.plot(t["target_x_m"][0], t["target_y_m"][0], "ko", mfc="none")
        if within.size:
            ax.plot(t["robot_x_m"][end - 1], t["robot_y_m"][end - 1], "k*", ms=9,
                    label="first within 1 m (one step)")
            ax.text(0.03, 0.97, f"within 1 m at t = {t['t_s'][end - 1]:.2f} s",
                    transform=ax.transAxes, va="top", fontsize=8)
        xs = np.concatenate([t["robot_x_m"][:end], t["target_x_m"][:end]])
        ys = np.concatenate([t["robot_y_m"][:end], t["target_y_m"][:end]])
        ax.set_xlim(xs.min() - 3, xs.max() + 3)
        ax.set_ylim(ys.min() - 3, ys.max() + 8)
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title(f"N = {N}, c = {c} rad")
    handles, labels = np.atleast_1d(axes)[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=4, fontsize=8)
    fig.suptitle(title)
    _save(fig, path)


def plot_kf(cols: dict[str, np.ndarray], kf: dict[str, np.ndarray], path: Path) -> None:
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.8), layout="constrained",
                             gridspec_kw={"width_ratios": [1.6, 1.0]})
    ax = axes[0]
    steps = range(1, 6)  # steps 2-6 as the seed's zoom (x1 from 6 to 22)
    for j, k in enumerate(steps):
        center = kf["est"][k]
        pts = ellipse_points(center, cols["semi_major"][k], cols["semi_minor"][k],
                             cols["angle_rad"][k])
        ax.plot(pts[:, 0], pts[:, 1], "k", lw=1.2, label="1σ ellipse (correct)" if j == 0
                else None)
        a, b, phi = _seed_code.seed_ellipse(kf["P"][k])
        spts = ellipse_points(kf["pred"][k], a, b, phi)
        ax.plot(spts[:, 0], spts[:, 1], color="C3", ls="--", lw=1,
                label="seed's ellipse (as coded)" if j == 0 else None)
    idx = list(steps)
    ax.plot(kf["true"][idx, 0], kf["true"][idx, 1], "r.", ms=9, label="true state")
    ax.plot(kf["est"][idx, 0], kf["est"][idx, 1], "kv", mfc="none", label="estimate x[k|k]")
    ax.plot(kf["pred"][idx, 0], kf["pred"][idx, 1], "x", color="C3", ms=6,
            label="prediction x[k|k−1]")
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    ax.set_xlabel("x1")
    ax.set_ylabel("x2")
    ax.set_title("Fig. 11: linear KF, steps 2–6 (the seed's zoom)")
    ax.legend(fontsize=7, loc="upper left")
    ax = axes[1]
    seed = np.array([_seed_code.seed_ellipse(P) for P in kf["P"]])
    s = cols["step"]
    ax.plot(s, np.degrees(cols["angle_rad"]), "k", label="½·atan2(2σxy, σx² − σy²) (correct)")
    ax.plot(s, np.degrees(seed[:, 2]), color="C3", ls="--",
            label="seed: ½·atan2(2σxy, (σx²)² − (σy²)²)")
    drawn = np.mod(seed[:, 2] + math.pi / 2 + math.pi / 2, math.pi) - math.pi / 2
    ax.plot(s, np.degrees(drawn), color="C1", ls=":",
            label="seed's drawn major axis (minor along φ)")
    ax.set_xlabel("step")
    ax.set_ylabel("major-axis angle (deg)")
    ax.set_title("ellipse orientation over the 91 steps")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    _save(fig, path)


def plot_kf_path(path_data: dict[str, Any], path: Path) -> None:
    plt = _plt()
    lit = path_data["literal"]
    fig, axes = plt.subplots(1, 2, figsize=(12, 5.2), layout="constrained")
    ax = axes[0]
    ax.plot(lit["X_R"][:, 0], lit["X_R"][:, 1], "r", lw=0.8)
    ax.plot(lit["X_R"][:, 0], lit["X_R"][:, 1], "+", color="r", label="robot X_R (seed, +)")
    ax.plot(lit["X_D"][:, 0], lit["X_D"][:, 1], "g", lw=0.8)
    ax.plot(lit["X_D"][:, 0], lit["X_D"][:, 1], "*", color="g", ms=4,
            label="destination X_D (seed, *)")
    ax.plot(lit["robot_motion"][:, 0], lit["robot_motion"][:, 1], color="0.4", lw=0.8,
            ls="--", label="robot motion xr, yr")
    ax.plot(lit["dest_motion"][:, 0], lit["dest_motion"][:, 1], color="0.7", lw=0.8,
            ls="--", label="destination motion xd, yd")
    ax.plot(lit["X_R"][0, 0], lit["X_R"][0, 1], "ko", mfc="none", ms=10)
    ax.plot(lit["X_D"][0, 0], lit["X_D"][0, 1], "ko", mfc="none", ms=10)
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    ax.set_title("Fig. 12, literal port: 'updated' states vs the motion")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(fontsize=7)
    ax = axes[1]
    for body, color, name in (("robot", "r", "robot"), ("dest", "g", "destination")):
        e = path_data[body]
        ax.plot(e["truth"][:, 0], e["truth"][:, 1], color=color, lw=1.5, label=f"{name} truth")
        ax.plot(e["x"][:, 0], e["x"][:, 1], color="k" if body == "robot" else "b", lw=0.9,
                ls="--", marker=".", ms=3, label=f"{name} EKF estimate")
        ax.plot(e["z"][1:, 0], e["z"][1:, 1], ".", color=color, alpha=0.35, ms=4,
                label=f"{name} observations")
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    ax.set_title("Fig. 12 redone: EKF on the same motion")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(fontsize=7)
    _save(fig, path)


def plot_covariance(path_data: dict[str, Any], path: Path) -> None:
    plt = _plt()
    lit = path_data["literal"]
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.4), layout="constrained")
    steps = np.arange(1, lit["X_C"].shape[0] + 1)
    labels = ("x", "y", "w / θ")
    ax = axes[0]
    for key, ls, name in (("X_C", "-", "robot X_C"), ("X_CD", "--", "destination X_CD")):
        d = np.diagonal(lit[key], axis1=1, axis2=2)
        for j in range(3):
            ax.semilogy(steps, d[:, j], color=f"C{j}", ls=ls, label=f"{name}({j + 1},{j + 1}) "
                        f"[{labels[j]}]")
    ax.set_xlabel("step (page arr)")
    ax.set_ylabel("diagonal entry")
    ax.set_title("Fig. 13, literal port: the 'covariance' pages")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, ncol=2)
    ax = axes[1]
    for body, ls, name in (("robot", "-", "robot"), ("dest", "--", "destination")):
        d = np.diagonal(path_data[body]["P"], axis1=1, axis2=2)
        for j, unit in enumerate(("σx² (m²)", "σy² (m²)", "σθ² (rad²)")):
            ax.semilogy(np.arange(d.shape[0]), d[:, j], color=f"C{j}", ls=ls,
                        label=f"{name} {unit}")
    ax.axhline(EKF_MEAS_VARIANCE, color="0.5", lw=0.8, ls=":", label="measurement variance")
    ax.set_xlabel("step (0 = prior)")
    ax.set_ylabel("variance")
    ax.set_title("Fig. 13 redone: EKF covariance P (diagonal)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, ncol=2)
    _save(fig, path)


def plot_step_ellipses(path_data: dict[str, Any], path: Path) -> None:
    plt = _plt()
    lit = path_data["literal"]
    fig, axes = plt.subplots(2, len(ELLIPSE_STEPS), figsize=(11, 9.5), layout="constrained")
    for col, k in enumerate(ELLIPSE_STEPS):
        ax = axes[0, col]
        for key, cov_key, color, name in (("X_R", "X_C", "r", "robot"),
                                          ("X_D", "X_CD", "g", "destination")):
            center = lit[key][k + 1, :2]
            P = lit[cov_key][k - 1][:2, :2]
            a, b, phi = _seed_code.seed_ellipse(P)
            pts = ellipse_points(center, a, b, phi)
            ax.plot(pts[:, 0], pts[:, 1], color=color, label=f"{name}: σ = "
                    f"{math.sqrt(P[0, 0]):.2f}, {math.sqrt(P[1, 1]):.2f} m")
            ax.plot(*center, "+", color=color, ms=10)
            truth = lit["robot_motion" if key == "X_R" else "dest_motion"][k + 1, :2]
            ax.plot(*truth, "o", color=color, mfc="none")
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
        ax.set_title(f"literal port, step {k}: diag of X_C / X_CD")
        ax.legend(fontsize=7, loc="lower right")
        ax = axes[1, col]
        for body, color, name in (("robot", "r", "robot"), ("dest", "g", "destination")):
            e = path_data[body]
            P = e["P"][k][:2, :2]
            sa, sb, ang = _error_ellipse(P, ONE_SIGMA_PROBABILITY)
            pts = ellipse_points(e["x"][k], sa, sb, ang)
            ax.plot(pts[:, 0], pts[:, 1], color=color,
                    label=f"{name}: 1σ {sa:.2f} × {sb:.2f} m at {math.degrees(ang):.0f}°")
            s2, t2, _ = _error_ellipse(P, 0.95)
            pts = ellipse_points(e["x"][k], s2, t2, ang)
            ax.plot(pts[:, 0], pts[:, 1], color=color, ls=":", lw=0.8)
            ax.plot(*e["x"][k, :2], "+", color=color, ms=10)
            ax.plot(*e["truth"][k, :2], "o", color=color, mfc="none")
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
        ax.set_title(f"EKF redo, step {k}: 1σ (solid) and 95 % (dotted)")
        ax.legend(fontsize=7)
        for a in axes[:, col]:
            a.set_xlabel("x (m)")
            a.set_ylabel("y (m)")
    fig.suptitle("Fig. 14: error ellipses at steps 1 and 15 (+ estimate, o truth)")
    _save(fig, path)


# ---- report ----------------------------------------------------------------------------

def _img(path: Path) -> str:
    from tracker.sinks import html as page

    return page.embed_png(path, path.name)


def _fmt(x: Any, digits: int = 4) -> str:
    """A number for the page (tracker.sinks.html.fmt), escaped."""
    from tracker.sinks import html as page

    return page.esc(page.fmt(x, digits=digits))


def _said(m: dict) -> str:
    """A run's outcome in words, for the obstacle table."""
    if m["outcome"] == "captured":
        return f"caught at {m['capture_time_s']:.2f} s"
    if m["outcome"] == "collided":
        return f"hits the pillar at {m['collision_time_s']:.2f} s"
    return str(m["outcome"])


def write_report(out_dir: Path, plots: dict[str, Path], numbers: dict[str, Any]) -> Path:
    mp = numbers["measurement_pdf"]
    nav = numbers["navlaw"]
    kfs = numbers["linear_kf"]
    kp = numbers["kf_path"]
    errors = dict(SEED_CODE_ERRORS)
    s: list[str] = []
    add = s.append
    from tracker.sinks import html as page

    add("<!doctype html><html lang='en'><head><meta charset='utf-8'>"
        "<meta name='viewport' content='width=device-width, initial-scale=1'>"
        "<title>tracker reproduce: the seed's figures 6–14</title>"
        f"<style>{page.STYLESHEET}</style></head><body>")
    add("<h1>The seed's figures 6–14, regenerated</h1>")
    add("<p>Seed: <i>Robot path planning and tracking of a moving target using Kalman filter"
        "</i> (2010). Each section sets the project's figure beside what the seed describes, "
        "then says where the seed's code is wrong and what the project does instead. Numbers "
        "are in <code>reproduce.json</code>; the data behind each figure are the CSV files "
        "beside this report.</p>")
    add("<h2>Where the seed's code is wrong, in short</h2><ol>")
    for key, text in SEED_CODE_ERRORS:
        add(f"<li><b>{html.escape(key.replace('_', ' '))}</b>: {html.escape(text)}</li>")
    add("</ol>")

    # figs 6-8
    add("<h2>Figures 6–8: the sensor's noise and the PDFs of r, ψ, x, y</h2>")
    add("<div class='seed'>Seed: ψ̃ = ψ + v1, r̃ = r + v2, σ(v1) = 0.4, σ(v2) = 0.5, and "
        "'PDFs obtained using Monte Carlo simulation for r = 10 and ψ = 45°' of "
        "x = r cos ψ and y = r sin ψ (figs 6, 7, 8). The seed gives no numbers.</div>")
    for key in ("fig06", "fig07", "fig08"):
        add(_img(plots[key]))
    add("<table><tr><th></th><th>Monte Carlo</th><th>exact</th><th>first order (r cos ψ)"
        "</th></tr>")
    for q in ("x", "y"):
        add(f"<tr><th>E[{q}] (m)</th><td>{_fmt(mp[f'{q}_mean_m'], 6)}</td>"
            f"<td>{_fmt(mp[f'{q}_mean_analytic_m'], 6)}</td>"
            f"<td>{_fmt(mp[f'{q}_mean_first_order_m'], 6)}</td></tr>")
        add(f"<tr><th>std {q} (m)</th><td>{_fmt(mp[f'{q}_std_m'], 6)}</td>"
            f"<td>{_fmt(mp[f'{q}_std_analytic_m'], 6)}</td>"
            f"<td>{_fmt(mp[f'{q}_std_first_order_m'], 6)}</td></tr>")
    add(f"<tr><th>cov(x, y) (m²)</th><td>{_fmt(mp['xy_cov_m2'], 5)}</td>"
        f"<td>{_fmt(mp['xy_cov_analytic_m2'], 5)}</td><td>0</td></tr></table>")
    add(f"<p>{mp['n_samples']:,} samples; the standard error of each mean is "
        f"{mp['mean_standard_error_x_m']:.2g} m, and n·dᵀΣ⁻¹d for the pair of means is "
        f"{mp['mean_mahalanobis2']:.2f} (χ²(2): 99.9 % below 13.8).</p>")
    add("<div class='ours'>The project: the seed's Monte Carlo reproduced and checked "
        "against the exact moments. Because ψ̃ is noisy, the mean position is pulled "
        "towards the sensor by the factor e^(−σψ²/2) = "
        f"{math.exp(-0.5 * MC_SIGMA_BEARING_RAD ** 2):.4f}: the first-order value r cos ψ "
        "overstates it by "
        f"{mp['x_mean_first_order_m'] - mp['x_mean_analytic_m']:.3f} m, and x, y are "
        "negatively correlated along the arc. The densities of x and y are not Gaussian "
        "(skewed towards the sensor); the solid curves are the exact densities, "
        "by quadrature.</div>")

    # figs 9-10
    add("<h2>Figures 9–10: the linear navigation law θR = Nψ + c</h2>")
    add("<div class='seed'>Seed: robot from the origin at 4 m/s, goal from (20, 20) at 2 m/s "
        "heading π/2, h = 0.25 s, 100 s; fig. 9 N = 1, 3, 10 with c = 0; fig. 10 N = 3 with "
        "c = 10 and c = −25. 'Larger the value of N more is the initial curve'. The "
        "listing's c is in radians (c = 10 rad is 10 − 2π·2 = −2.57 rad; −25 rad is "
        "0.13 rad).</div>")
    add(_img(plots["fig09"]))
    add(_img(plots["fig10"]))
    add("<table class='wide'><tr><th>N</th><th>c (rad)</th><th>first within one step (1 m), s</th>"
        "<th>path to it (m)</th><th>min range (m)</th><th>at t (s)</th>"
        "<th>first closest approach (m at s)</th><th>first heading (deg)</th>"
        "<th>final range (m)</th><th>rounding horizon (s; — never)</th></tr>")
    for v in nav.values():
        if not isinstance(v, dict):
            continue
        add(f"<tr><td>{v['N']}</td><td>{v['c_rad']}</td>"
            f"<td>{_fmt(v['first_within_one_step_s'])}</td>"
            f"<td>{_fmt(v['path_length_to_first_within_one_step_m'])}</td>"
            f"<td>{_fmt(v['min_range_m'], 3)}</td><td>{_fmt(v['t_min_range_s'])}</td>"
            f"<td>{v['first_closest_approach_m']:.3f} at {v['first_closest_approach_s']:g}</td>"
            f"<td>{math.degrees(v['initial_heading_rad']):.0f}</td>"
            f"<td>{_fmt(v['final_range_m'], 3)}</td><td>{_fmt(v['roundoff_horizon_s'])}</td>"
            "</tr>")
    add("</table>")
    add(f"<p>Closed-form pure-pursuit capture time for this geometry: "
        f"{nav['pure_pursuit_capture_time_s']:.3f} s; the N = 1 run (explicit Euler, "
        f"h = 0.25 s) makes its first closest approach at "
        f"{nav['N1_c0']['first_closest_approach_s']:g} s. How much a run curves at the "
        "start is set by the first heading N ψ0 + c taken modulo 2π (ψ0 ≈ 45.7°), not by N "
        "alone: N = 10 starts at 10·45.7° ≡ 97°, almost along the goal's path, while N = 3 "
        "starts at 137°, away from it.</p>")
    add("<div class='wrong'>" + html.escape(errors["navlaw_typo"]) + " The seed's loop has no "
        "capture test and no turn limit: after capture the robot keeps moving 1 m per step "
        "and circles the goal at a range below one step, where the heading Nψ + c amplifies "
        "any difference (even rounding) by N/r per step. From the 'rounding horizon' on, a "
        "path depends on the order of floating-point operations; the figures show the first "
        "10 s after capture faintly.</div>")
    add("<div class='ours'>The project runs these cases through its own loop "
        "(<code>tracker.core.runner.run</code>) with <code>sim.integrator = \"seed\"</code>: goal "
        "moves first, ψ from the old robot position to the new goal position, heading set "
        "instantly, explicit Euler; ψ unwrapped before multiplying by N. Its own scenarios "
        "default to an exact unicycle integrator, a saturated turn rate and a stop at "
        "capture.</div>")

    obst = numbers.get("obstacle_c")
    if obst is not None:
        add("<h2>Beyond the seed: its ch. 6 obstacle claim, built</h2>")
        add("<div class='seed'>Seed, ch. 6: the formulation \"allows an easy integration "
            "between the navigation-tracking and obstacle avoidance modes ... by tuning the "
            "control variables of the proportional navigation law\" — never built.</div>")
        add(_img(plots["fig10_obstacle"]))
        add("<table><tr><th>c (rad)</th><th>plain law</th><th>avoiding</th>"
            "<th>closest approach, avoiding (m)</th><th>mode switches</th>"
            "<th>largest heading step at a switch (rad)</th></tr>")
        for c, plain in obst["plain"].items():
            av = obst["avoiding"][c]
            add(f"<tr><td>{c}</td><td>{_said(plain)}</td><td>{_said(av)}</td>"
                f"<td>{_fmt(av['min_clearance_m'], 3)}</td><td>{av['guidance_mode_switches']}"
                f"</td><td>{_fmt(av['max_switch_jump_rad'], 3)}</td></tr>")
        add("</table>")
        add("<div class='ours'>The seed's geometry and law (θ = 3ψ + c in the world frame, "
            "4 m/s against 2 m/s) with a 2 m pillar in the way, through the project's loop "
            "(exact integrator, dt = 0.05 s, bundled scenario <code>navlaw_obstacle</code>). "
            "With <code>guidance.avoid_obstacles</code> the guidance switches to avoidance "
            "while its course points into the pillar's collision cone (pillar grown by the "
            "footprint's 0.2 m bounding radius and a 0.3 m margin): c is retuned so the "
            "heading is the cone's edge, and given back once the course leaves the cone "
            "through that edge, so the heading command is continuous at both switches "
            "(<code>tracker.models.guidance</code>). Closest approach with avoidance is the "
            "margin.</div>")

    # fig 11
    add("<h2>Figure 11: the linear Kalman filter and its error ellipses</h2>")
    add("<div class='seed'>Seed: T = 0.5, A = [[1, T], [0, 1]], B = [0, T]ᵀ, C = I, "
        "Q = [[0.2, 0.05], [0.05, 0.1]], R = 0.5 I, u = 1.5, 91 steps; 'zoomed view of the "
        "error ellipses showing 5 recurring steps'; red dot the true value, inverted triangle "
        "the estimate. Ellipse axes from sqrt of the eigenvalues, orientation from "
        "½ atan2(2σne, σn² − σe²) in the text.</div>")
    add(_img(plots["fig11"]))
    add(f"<p>{kfs['n_steps']} steps. Final P = {np.round(kfs['final_P'], 4).tolist()}; "
        f"1σ ellipse {kfs['final_semi_major']:.4f} × {kfs['final_semi_minor']:.4f} at "
        f"{math.degrees(kfs['final_angle_rad']):.2f}° (seed's formula: "
        f"{math.degrees(kfs['seed_formula_final_phi_rad']):.2f}°). Over the run the seed's "
        f"angle is off by up to {math.degrees(kfs['seed_formula_angle_error_max_rad']):.1f}°,"
        f" and the axis it draws as major by up to "
        f"{math.degrees(kfs['seed_drawn_major_axis_error_max_rad']):.1f}°.</p>")
    add("<div class='wrong'>" + html.escape(errors["ellipse_angle_squares_variances"]) +
        " The plant is also noise-free and observed exactly (the randn seed is never used), "
        "so the filter tracks a deterministic trajectory.</div>")
    add("<div class='ours'>The project: <code>tracker.estimation.ekf.error_ellipse</code>, "
        "semi-axes k√λ₁ ≥ k√λ₂ with the major one at ½ atan2(2σxy, σx² − σy²), centred on "
        "the updated estimate; k = 1 here (39.4 %). <code>kf_ellipses.csv</code> holds every "
        "step.</div>")

    # figs 12-14
    add("<h2>Figures 12–14: the 'Kalman filter for path planning'</h2>")
    add("<div class='seed'>Seed: robot (v = 1) and destination (v = 0.9) each with state "
        "(x, y, w); 'the robot follows the target path by following its orientation angle'; "
        "fig. 12 the paths, fig. 13 the 'covariance matrix distribution' (surfc of the pages "
        "X_CD), fig. 14 the error ellipses at the first and the 15th step. 'Successful "
        "implementation of the Kalman filter is also shown'.</div>")
    add(_img(plots["fig12"]))
    add(_img(plots["fig13"]))
    add(_img(plots["fig14"]))
    add("<table><tr><th></th><th>literal: ‖X − motion‖ rms (m)</th>"
        "<th>EKF: position error rms (m)</th><th>observation error rms (m)</th>"
        "<th>EKF mean NEES: this run; Monte Carlo ± s.e. (runs)</th>"
        "<th>steps in the 95 % NEES band</th><th>literal final diag</th>"
        "<th>EKF final diag</th></tr>")
    for body in ("robot", "dest"):
        b = kp[body]
        mc = b["ekf_consistency"]
        add(f"<tr><th>{'robot' if body == 'robot' else 'destination'}</th>"
            f"<td>{_fmt(b['literal_position_error_rms_m'])}</td>"
            f"<td>{_fmt(b['ekf_position_error_rms_m'])}</td>"
            f"<td>{_fmt(b['measurement_position_error_rms_m'])}</td>"
            f"<td>{b['ekf_nees_mean_this_run']:.2f}; {mc['nees_mean']:.3f} ± "
            f"{mc['nees_mean_standard_error']:.3f} ({mc['n_runs']})</td>"
            f"<td>{100 * mc['share_of_steps_in_band']:.0f} %</td>"
            f"<td>{', '.join(f'{v:.3g}' for v in b['literal_final_variance_diag'])}</td>"
            f"<td>{', '.join(f'{v:.3g}' for v in b['ekf_final_variance_diag'])}</td></tr>")
    add("</table>")
    add("<p>Every page of X_C and X_CD is diagonal (<code>.*eye(3)</code> keeps only the "
        "diagonal, and H, HD, X_W are multiples of I), so the seed's surfc shows three "
        "spikes per page; fig. 13 plots those diagonals over the steps instead.</p>")
    add(f"<p>The listing's headings grow geometrically (td(i+1) = 1.225·td(i) once "
        f"w = 2θ): the destination's heading reaches {kp['final_heading_unwrapped_rad']:.4g} "
        "rad by step 49, so after the first few steps the path is a walk in "
        "pseudo-random directions — which is the motion both filters see.</p>")
    for key in ("covariance_update_adds", "scale_factor_called_state_transition",
                "covariance_recomputed_from_three_states", "observation_is_a_constant_offset"):
        add("<div class='wrong'>" + html.escape(errors[key]) + "</div>")
    add("<div class='wrong'>Also: the initial covariances X_C(:,:,1) = 0.84 I, X_CD(:,:,1) = "
        "0.74 I and the pages 2 are overwritten before use; the closing "
        "<code>for p=1:1:arr surfc(X_CD(:,:,p))</code> asks for page 50 of 49; "
        "<code>wr = vr·tr</code> and then <code>wr = 2·tr</code> give 'w' two meanings.</div>")
    add("<div class='ours'>The project's redo: the same motion (turn, then step 0.492 m or "
        f"0.45 m) as truth; a pose EKF per body with state (x, y, θ); the step length and "
        f"turn as noisy odometry inputs (σ = {EKF_STEP_SIGMA_M} m, {EKF_TURN_SIGMA_RAD} rad); "
        "the prediction x = f(x, u), P = F P Fᵀ + G Σu Gᵀ with the unicycle Jacobians; "
        "observations truth + N(0, 0.3 I) with the heading residual wrapped; the Joseph-form "
        "update (filterpy's ExtendedKalmanFilter); P starts at 0.93 I as the listing's page 2. "
        "Its covariance settles within a few steps below the measurement variance, its mean "
        "NEES is checked by seeded Monte Carlo against the χ² band, and its ellipses are tilted because the "
        "heading couples into position. In the project's own runs robot and target share one "
        "joint EKF (<code>tracker.estimation.ekf.JointEstimator</code>) driven by wheel odometry "
        "and range/bearing observations.</div>")
    add(f"<hr><p><small>Generated by <code>tracker reproduce</code> "
        f"(<code>tracker.studies.reproduce.reproduce</code>), seed {numbers['seed']}, "
        f"{mp['n_samples']:,} Monte Carlo samples, "
        f"{kp['robot']['ekf_consistency']['n_runs']} EKF runs per body for the NEES.</small></p>")
    add("</body></html>")
    out = out_dir / "report.html"
    safe_io.write_text(out, "\n".join(s))
    return out


# ---- the whole job -----------------------------------------------------------------------

def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def reproduce(out_dir: Path, *, progress: bool = True, n_samples: int = 1_000_000,
              n_ekf_runs: int = 200, seed: int = 2010) -> dict:
    """Regenerate the seed's figures 6-14 into ``out_dir``.

    Writes ``navlaw_N{N}_c{c}.csv`` (five runs), ``kf_ellipses.csv``,
    ``kf_path_literal_robot.csv``, ``kf_path_literal_target.csv`` (x, y, w per step),
    ``reproduce.json``, ``plots/fig06_*.png`` ... ``plots/fig14_*.png``,
    ``plots/fig10b_navlaw_obstacle_vary_c.png`` (the seed's ch. 6 obstacle claim, built:
    :mod:`tracker.studies.obstacle_paths`) and a self-contained ``report.html``.

    Args:
      out_dir: created if missing.
      progress: one line per stage on stderr.
      n_samples: Monte Carlo samples for figs 6-8.
      n_ekf_runs: seeded runs of the figs 12-14 EKF redo for its NEES check.
      seed: seeds numpy's default_rng (Monte Carlo and the EKF redo's noise streams).

    Returns:
      The contents of ``reproduce.json``.
    """
    out_dir = Path(out_dir)
    plot_dir = out_dir / "plots"
    plot_dir.mkdir(parents=True, exist_ok=True)
    mc_rng, ekf_rng, nees_rng = (np.random.default_rng(s)
                                 for s in np.random.SeedSequence(seed).spawn(3))
    plots: dict[str, Path] = {}

    _log(progress, f"figs 6-8: Monte Carlo of the sensor, {n_samples:,} samples")
    mp, samples = measurement_pdf(n_samples, mc_rng)
    plots["fig06"] = plot_dir / "fig06_noise_pdf.png"
    plots["fig07"] = plot_dir / "fig07_range_bearing_pdf.png"
    plots["fig08"] = plot_dir / "fig08_position_pdf.png"
    plot_noise(samples, plots["fig06"])
    plot_range_bearing(samples, plots["fig07"])
    plot_positions(samples, mp, plots["fig08"])
    del samples

    _log(progress, "figs 9-10: navigation law through the project's loop (seed integrator)")
    tables = {}
    nav: dict[str, Any] = {}
    for N, c in NAVLAW_RUNS:
        tables[(N, c)] = navlaw_table(N, c)
        _write_csv(out_dir / navlaw_filename(N, c), tables[(N, c)])
        nav[f"N{N}_c{c}"] = navlaw_summary(tables[(N, c)], N, c)
        nav[f"N{N}_c{c}"]["file"] = navlaw_filename(N, c)
    nav["pure_pursuit_capture_time_s"] = pure_pursuit_capture_time_s()
    plots["fig09"] = plot_dir / "fig09_navlaw_vary_N.png"
    plots["fig10"] = plot_dir / "fig10_navlaw_vary_c.png"
    plot_navlaw(tables, ((1, 0), (3, 0), (10, 0)), "Fig. 9: linear navigation law, c = 0",
                plots["fig09"])
    plot_navlaw(tables, ((3, 10), (3, -25)), "Fig. 10: linear navigation law, N = 3",
                plots["fig10"])

    _log(progress, "beyond the seed: ch. 6's obstacle claim, paths for several c")
    from tracker.studies import obstacle_paths

    obst_base, obst_runs = obstacle_paths.c_study()
    plots["fig10_obstacle"] = plot_dir / "fig10b_navlaw_obstacle_vary_c.png"
    obstacle_paths.plot(obst_base, obst_runs, plots["fig10_obstacle"])
    obstacle_c = obstacle_paths.summary(obst_runs)

    _log(progress, "fig 11: the appendix's linear Kalman filter and its ellipses")
    cols, kf = kf_ellipses()
    _write_csv(out_dir / "kf_ellipses.csv", cols)
    kfs = kf_summary(cols, kf)
    plots["fig11"] = plot_dir / "fig11_linear_kf_ellipses.png"
    plot_kf(cols, kf, plots["fig11"])

    _log(progress, "figs 12-14: the path-planning filter, literal and as an EKF")
    path_data = kf_path(ekf_rng)
    lit = path_data["literal"]
    for name, key in (("robot", "X_R"), ("target", "X_D")):
        _write_csv(out_dir / f"kf_path_literal_{name}.csv",
                   {"x": lit[key][:, 0], "y": lit[key][:, 1], "w": lit[key][:, 2]})
    kps = kf_path_summary(path_data)
    for body, key in (("robot", "robot_motion"), ("dest", "dest_motion")):
        kps[body]["ekf_consistency"] = ekf_consistency(lit[key], nees_rng, n_ekf_runs)
    plots["fig12"] = plot_dir / "fig12_kf_path.png"
    plots["fig13"] = plot_dir / "fig13_covariance.png"
    plots["fig14"] = plot_dir / "fig14_ellipses_steps_1_15.png"
    plot_kf_path(path_data, plots["fig12"])
    plot_covariance(path_data, plots["fig13"])
    plot_step_ellipses(path_data, plots["fig14"])

    numbers = {
        "seed": seed,
        "measurement_pdf": mp,
        "navlaw": nav,
        "obstacle_c": obstacle_c,
        "linear_kf": kfs,
        "kf_path": kps,
        "ekf_redo_settings": {"step_sigma_m": EKF_STEP_SIGMA_M,
                              "turn_sigma_rad": EKF_TURN_SIGMA_RAD,
                              "measurement_variance": EKF_MEAS_VARIANCE,
                              "P0_diag": EKF_P0_DIAG},
        "seed_code_errors": {k: v for k, v in SEED_CODE_ERRORS},
        "plots": {k: str(p.relative_to(out_dir)) for k, p in plots.items()},
    }
    numbers = _jsonable(numbers)
    _log(progress, "report.html")
    write_report(out_dir, plots, numbers)
    safe_io.write_text(out_dir / "reproduce.json", json.dumps(numbers, indent=2) + "\n")
    _log(progress, f"done: {out_dir}")
    return numbers
