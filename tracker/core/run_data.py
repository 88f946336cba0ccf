"""What a run produced, as data: the table's columns, :class:`RunResult` and the metrics.

Sinks (files, report, video, recording) and studies read this module, never the loop's
(:mod:`tracker.core.runner`). The table holds one float array per column, one row per
control step, the initial state first; :func:`compute_metrics` turns a finished table into
``metrics.json``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from tracker.core import slip
from tracker.core.scenario import Scenario
from tracker.core.state import wrap_angle_array
from tracker.models import se2

#: The worlds a run can happen in, by name.
BACKENDS = ("ideal", "physics")

#: trajectory.csv columns, in order (the contract's, then extensions).
COLUMNS = (
    "t_s", "robot_x_m", "robot_y_m", "robot_theta_rad",
    "target_x_m", "target_y_m", "target_theta_rad",
    "est_robot_x_m", "est_robot_y_m", "est_robot_theta_rad",
    "est_target_x_m", "est_target_y_m",
    "est_robot_cov_xx_m2", "est_robot_cov_xy_m2", "est_robot_cov_yy_m2",
    "odo_x_m", "odo_y_m", "odo_theta_rad",
    "range_m", "los_rad", "cmd_v_mps", "cmd_omega_radps",
    # extensions
    "est_target_vx_mps", "est_target_vy_mps",
    "est_target_cov_xx_m2", "est_target_cov_xy_m2", "est_target_cov_yy_m2",
    "est_robot_cov_thth_rad2",
    "odo_cov_xx_m2", "odo_cov_xy_m2", "odo_cov_yy_m2",
    "meas_range_m", "meas_bearing_rad", "gate_accepted",
    "nees_robot", "nees_target", "nis",
    "cmd_wheel_left_radps", "cmd_wheel_right_radps",
    "wheel_speed_left_radps", "wheel_speed_right_radps", "gyro_z_radps",
    "encoder_left_ticks", "encoder_right_ticks",
    "odo_k_scale",  # the wheel-noise multiplier the filter used at this step (the odometry hook)
    # the rest of the dead-reckoning covariance, in the coordinates odometry.uncertainty
    # names (Cartesian for chong_kleeman, body exponential coordinates for se2)
    "odo_cov_xt_mrad", "odo_cov_yt_mrad", "odo_cov_tt_rad2",
    # covariance of p_T - p_R from the joint covariance, cross terms included
    # (tracker.estimation.consistency.relative_covariance)
    "est_rel_cov_xx_m2", "est_rel_cov_xy_m2", "est_rel_cov_yy_m2",
    # the same offset as the robot sees it, q = R(theta)^T (p_T - p_R), in the robot's
    # axes (forward, left): what robot-frame bearings observe, free of the heading's drift
    "est_rel_body_cov_xx_m2", "est_rel_body_cov_xy_m2", "est_rel_body_cov_yy_m2",
    # obstacles (tracker.core.outcome): contacts the world reported at the row, the
    # guidance's mode (0 tracking, 1 avoiding) and c at the row's command, and, filled in
    # after the loop from the truth columns, footprint clearances and the occlusion flag
    "collided", "target_collided", "guidance_mode", "guidance_c_rad",
    "clearance_m", "target_clearance_m", "target_occluded",
    # NEES of blocks, and the errors whitened jointly per block (w = L^-1 e, P = L L^T), in
    # the filter's own error coordinates (Cartesian for estimation.filter = "ekf", the
    # right-invariant xi for "invariant_ekf"; those of nees_robot): the robot's position
    # (2 dof) and heading (1 dof), the target's position (2 dof); the whitened target block
    # goes on after its position with the target's motion (nerr_target_v1..v3: cv velocity
    # x, y and NaN; ctrv heading, speed, turn rate), so that the target's verdict sees the
    # memory of every component of its NEES
    "nees_robot_position", "nees_robot_heading", "nees_target_position",
    "nerr_robot_x", "nerr_robot_y", "nerr_robot_theta", "nerr_target_x", "nerr_target_y",
    "nerr_target_v1", "nerr_target_v2", "nerr_target_v3",
)
#: The columns the physics world adds (it declares them: ``MujocoBackend.extra_columns``).
PHYSICS_COLUMNS = ("slip_left", "slip_right", "torque_left_Nm", "torque_right_Nm",
                   "skid_left_mps", "skid_right_mps", "sideslip_rad")


@dataclass
class RunResult:
    """Everything one run produced. ``table`` holds one array per column, rows = steps + 1."""

    scenario: Scenario
    backend: str
    table: dict[str, np.ndarray]
    metrics: dict
    failure: str | None = None
    qpos: np.ndarray | None = None
    extras: dict = field(default_factory=dict)
    #: What was written of this run, name -> path (filled by :func:`tracker.run` with ``out``).
    files: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.failure is None

    def frame(self):
        """The table as a pandas DataFrame (one row per control step; needs pandas)."""
        try:
            import pandas as pd
        except ImportError as exc:
            raise ImportError("RunResult.frame() needs pandas: pip install pandas") from exc
        return pd.DataFrame(self.table)


def batched_nees(errors: np.ndarray, covs: np.ndarray) -> np.ndarray:
    """e^T P^-1 e per row: errors (n, d), covs (n, d, d) -> (n,)."""
    sol = np.linalg.solve(covs, errors[:, :, None])
    return (errors[:, None, :] @ sol)[:, 0, 0]


def whiten(errors: np.ndarray, covs: np.ndarray) -> np.ndarray:
    """w = L^-1 e per row (P = L L^T, lower Cholesky), so that |w|^2 is the NEES; rows
    whose covariance is not positive definite give NaN. (n, d) errors, (n, d, d)."""
    out = np.full(errors.shape, np.nan)
    d = errors.shape[1]
    # Cholesky-Banachiewicz over all rows at once (d is 2 to 5 here)
    ell = np.zeros(covs.shape)
    ok = np.ones(errors.shape[0], dtype=bool)
    for j in range(d):
        s = covs[:, j, j] - np.sum(ell[:, j, :j] ** 2, axis=1)
        ok &= s > 0
        ell[:, j, j] = np.sqrt(np.where(s > 0, s, 1.0))
        for i in range(j + 1, d):
            ell[:, i, j] = (covs[:, i, j] - np.sum(ell[:, i, :j] * ell[:, j, :j], axis=1)
                            ) / ell[:, j, j]
    w = np.zeros(errors.shape)
    for i in range(d):  # forward substitution
        w[:, i] = (errors[:, i] - np.sum(ell[:, i, :i] * w[:, :i], axis=1)) / ell[:, i, i]
    out[ok] = w[ok]
    return out


def _min_range_between_steps(table: dict[str, np.ndarray]) -> float:
    """Closest approach, with the relative position moving linearly within each step
    (so a pass between two rows counts, as it does for capture)."""
    rx = table["target_x_m"] - table["robot_x_m"]
    ry = table["target_y_m"] - table["robot_y_m"]
    best = float(np.min(np.hypot(rx, ry)))
    if rx.size < 2:
        return best
    dx, dy = np.diff(rx), np.diff(ry)
    a = dx * dx + dy * dy
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.clip(-(rx[:-1] * dx + ry[:-1] * dy) / a, 0.0, 1.0)
    s = np.where(a > 0, s, 0.0)
    inner = np.hypot(rx[:-1] + s * dx, ry[:-1] + s * dy)
    return float(min(best, np.nanmin(inner)))


def _ellipse_coverage(table: dict[str, np.ndarray], who: str, ex: np.ndarray, ey: np.ndarray,
                      chi2_95: float) -> float | None:
    """Share of steps whose true position (error ex, ey) lies in the 95 % ellipse of
    ``est_{who}_cov_*``; None when no step has a positive-definite covariance."""
    sxx, sxy, syy = (table[f"est_{who}_cov_xx_m2"], table[f"est_{who}_cov_xy_m2"],
                     table[f"est_{who}_cov_yy_m2"])
    det = sxx * syy - sxy**2
    valid = det > 0
    if not np.any(valid):
        return None
    d2 = (syy * ex**2 - 2 * sxy * ex * ey + sxx * ey**2)[valid] / det[valid]
    return float(np.mean(d2 <= chi2_95))


def dead_reckoning_mahalanobis2(table: dict[str, np.ndarray], uncertainty: str) -> np.ndarray:
    """Per row, the true pose's squared Mahalanobis distance in the dead-reckoning model.

    chong_kleeman: e = truth - odo (heading wrapped), e^T P^-1 e; se2: xi =
    log(X_odo^-1 X_true), xi^T Sigma^-1 xi (tracker.models.se2). NaN where the
    covariance is not positive definite (e.g. row 0 without an estimator prior).
    """
    truth = np.stack([table["robot_x_m"], table["robot_y_m"], table["robot_theta_rad"]], 1)
    odo = np.stack([table["odo_x_m"], table["odo_y_m"], table["odo_theta_rad"]], 1)
    if uncertainty == "se2":
        err = se2.body_error(odo, truth)
    else:
        err = truth - odo
        err[:, 2] = wrap_angle_array(err[:, 2])
    xx, xy, xt = table["odo_cov_xx_m2"], table["odo_cov_xy_m2"], table["odo_cov_xt_mrad"]
    yy, yt, tt = table["odo_cov_yy_m2"], table["odo_cov_yt_mrad"], table["odo_cov_tt_rad2"]
    cov = np.stack([np.stack([xx, xy, xt], 1), np.stack([xy, yy, yt], 1),
                    np.stack([xt, yt, tt], 1)], 1)
    out = np.full(err.shape[0], np.nan)
    ok = np.all(np.isfinite(cov.reshape(-1, 9)), axis=1) & np.all(np.isfinite(err), axis=1)
    if np.any(ok):
        lam, vec = np.linalg.eigh(cov[ok])
        pd = lam[:, 0] > 1e-12 * np.maximum(lam[:, -1], 1e-300)
        proj = np.einsum("nij,ni->nj", vec, err[ok])  # error along the eigenvectors
        with np.errstate(divide="ignore", invalid="ignore"):
            d2 = np.sum(proj**2 / lam, axis=1)
        out[np.flatnonzero(ok)[pd]] = d2[pd]
    return out


def _nanmean_or_none(values: np.ndarray) -> float | None:
    finite = values[np.isfinite(values)]
    return float(finite.mean()) if finite.size else None


def compute_metrics(scenario: Scenario, table: dict[str, np.ndarray], *,
                    captured_at: float | None, wall_time_s: float, n_physics_steps: int,
                    chi2_95: float, extras: dict, has_estimate: bool,
                    memory: dict | None = None) -> dict:
    """metrics.json: the contract's keys, then extensions. ``memory``: the filter's model
    of its errors' memory for the verdicts
    (:func:`tracker.estimation.consistency.run_consistency`)."""
    n_rows = table["t_s"].size
    rx, ry = table["robot_x_m"], table["robot_y_m"]
    path = float(np.sum(np.hypot(np.diff(rx), np.diff(ry)))) if n_rows > 1 else 0.0
    sim_time = (n_rows - 1) * scenario.sim.control_dt_s
    odo_err = float(math.hypot(table["odo_x_m"][-1] - rx[-1], table["odo_y_m"][-1] - ry[-1]))
    m: dict = {
        "captured": captured_at is not None,
        "capture_time_s": captured_at,
        "min_range_m": _min_range_between_steps(table),
        "final_range_m": float(table["range_m"][-1]),
        "path_length_m": path,
        "robot_pos_rmse_m": None,
        "target_pos_rmse_m": None,
        "odometry_final_error_m": odo_err,
        "nees_robot_mean": None,
        "nis_mean": None,
        "ellipse95_coverage_robot": None,
        "n_control_steps": n_rows - 1,
        "n_physics_steps": int(n_physics_steps),
        "loop_wall_time_s": wall_time_s,
        "realtime_factor": sim_time / wall_time_s if wall_time_s > 0 else None,
        "sim_time_s": sim_time,
    }
    ex, ey = table["est_robot_x_m"] - rx, table["est_robot_y_m"] - ry
    m["robot_pos_rmse_m"] = float(np.sqrt(np.mean(ex**2 + ey**2)))
    m["robot_heading_rmse_rad"] = float(np.sqrt(np.mean(
        wrap_angle_array(table["est_robot_theta_rad"] - table["robot_theta_rad"]) ** 2)))
    odo_ex = table["odo_x_m"] - rx
    odo_ey = table["odo_y_m"] - ry
    m["odometry_pos_rmse_m"] = float(np.sqrt(np.mean(odo_ex**2 + odo_ey**2)))
    m["ellipse95_coverage_robot"] = _ellipse_coverage(table, "robot", ex, ey, chi2_95)
    from scipy.stats import chi2  # (scipy.stats costs a second to import: only when needed)

    d2_odo = dead_reckoning_mahalanobis2(table, scenario.odometry.uncertainty)
    valid = np.isfinite(d2_odo)
    m["dead_reckoning_coverage95"] = (float(np.mean(d2_odo[valid] <= chi2.ppf(0.95, 3)))
                                      if np.any(valid) else None)
    if has_estimate:
        tx = table["est_target_x_m"] - table["target_x_m"]
        ty = table["est_target_y_m"] - table["target_y_m"]
        m["target_pos_rmse_m"] = float(np.sqrt(np.mean(tx**2 + ty**2)))
        m["nees_robot_mean"] = _nanmean_or_none(table["nees_robot"])
        m["nees_target_mean"] = _nanmean_or_none(table["nees_target"])
        m["nis_mean"] = _nanmean_or_none(table["nis"])
        m["ellipse95_coverage_target"] = _ellipse_coverage(table, "target", tx, ty, chi2_95)
        # The filter's own 95 % regions, in its error coordinates (nees_* are): the robot
        # pose (3 dof) and the whole target state (4 dof cv, 5 ctrv).
        for key, col, dof in (("pose95_coverage_robot", "nees_robot", 3),
                              ("state95_coverage_target", "nees_target",
                               scenario.estimation.target_state_dim)):
            v = table[col][np.isfinite(table[col])]
            m[key] = float(np.mean(v <= chi2.ppf(0.95, dof))) if v.size else None
        m["n_observations"] = int(np.sum(np.isfinite(table["meas_range_m"])))
        # verdicts, per-component NEES, the relative ellipse (imported here: the estimation
        # package brings filterpy, which an ideal run without a filter never needs)
        from tracker.estimation.consistency import run_consistency

        m.update(run_consistency(table, target_dof=scenario.estimation.target_state_dim,
                                 memory=memory))
    m.update(slip.slip_metrics(table))  # physics only: {} without slip columns
    m.update(extras)
    return m
