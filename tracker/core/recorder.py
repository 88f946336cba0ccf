"""The per-step table writer: what the loop saw at each control step, one row each.

The loop (:mod:`tracker.core.runner`) hands the recorder what it has — the backend's
report, dead reckoning, the filter, the command, an observation — and the recorder
writes it into preallocated columns (:data:`tracker.core.run_data.COLUMNS` plus the
backend's ``extra_columns``). The filter's state is kept whole, one row each, and the
filter keeps its covariance of each row (``keep_covariance_row``, ``covariance_rows``:
the plain EKF propagates it at the sensor rate and forms the rows in between at the
end); the estimate columns, the errors against the truth and NEES are computed for all
rows at once at the end, by the filter's own ``estimate_rows`` (the same numbers as row
by row, at a fraction of the per-call cost).
"""

from __future__ import annotations

import operator

import numpy as np

from tracker.core.run_data import COLUMNS, batched_nees, whiten
from tracker.core.state import BackendStep
from tracker.models import kinematics

_BLOCK_ROWS = 8192  # rows of estimate columns formed at a time at the end of a run
# The columns :meth:`Recorder.state` writes, in its row's order (then the backend's own).
_STATE_COLUMNS = (
    "t_s", "robot_x_m", "robot_y_m", "robot_theta_rad", "target_x_m", "target_y_m",
    "target_theta_rad", "range_m", "los_rad", "odo_x_m", "odo_y_m", "odo_theta_rad",
    "odo_cov_xx_m2", "odo_cov_xy_m2", "odo_cov_yy_m2", "odo_cov_xt_mrad", "odo_cov_yt_mrad",
    "odo_cov_tt_rad2", "wheel_speed_left_radps", "wheel_speed_right_radps", "gyro_z_radps",
    "encoder_left_ticks", "encoder_right_ticks", "collided", "target_collided")
_RANGE = _STATE_COLUMNS.index("range_m")
# The columns :meth:`Recorder.decision` writes, in its row's order.
_DECISION_COLUMNS = ("cmd_v_mps", "cmd_omega_radps", "cmd_wheel_left_radps",
                     "cmd_wheel_right_radps", "guidance_mode", "guidance_c_rad")
# Without a filter the estimate columns hold dead reckoning (x, y, theta, xx, xy, yy, tt).
_ODO_AS_ESTIMATE = ("est_robot_x_m", "est_robot_y_m", "est_robot_theta_rad",
                    "est_robot_cov_xx_m2", "est_robot_cov_xy_m2", "est_robot_cov_yy_m2",
                    "est_robot_cov_thth_rad2")


class Recorder:
    """Preallocated columns for ``n_rows`` rows; rows are written in place, trimmed at the end.

    Args:
      n_rows: the most rows the run can have (control steps + 1).
      control_dt_s: the control step (s); row i is at ``i * control_dt_s``.
      extra_columns: the backend's own columns, each the name of a
        :class:`~tracker.core.state.BackendStep` field.
      estimator: the filter, or None (the estimate columns then hold dead reckoning).
    """

    def __init__(self, n_rows: int, control_dt_s: float, extra_columns: tuple[str, ...] = (),
                 estimator=None):
        self.columns = COLUMNS + tuple(extra_columns)
        self._extra = tuple(extra_columns)
        self._est = estimator
        # What :meth:`state` writes, one row of a 2-D block per call (one numpy call a
        # step instead of one per column); split into columns by :meth:`table`. With a
        # filter the row ends with the filter's state and the target's true twist (speed,
        # turn rate), kept for the estimate columns formed at the end.
        self._state_names = _STATE_COLUMNS + self._extra + (
            () if estimator is not None else _ODO_AS_ESTIMATE)
        n_kept = 0 if estimator is None else estimator.dim_x + 2
        self._kept0 = len(self._state_names)  # where the filter's state starts in a row
        self._block = np.full((n_rows, self._kept0 + n_kept), np.nan)
        self._decisions = np.full((n_rows, len(_DECISION_COLUMNS)), np.nan)  # :meth:`decision`
        state_names = set(self._state_names) | set(_DECISION_COLUMNS)
        self.cols = {c: np.full(n_rows, np.nan) for c in self.columns if c not in state_names}
        self.n = 0
        self._los = (-1, 0.0, 0.0)  # (row, range, angle) of the last row written
        self._dt = control_dt_s
        self._extra_values = operator.attrgetter(*self._extra) if self._extra else None
        self._x = self._target_twist = None  # (from the block, at the end)

    def line_of_sight(self, i: int) -> tuple[float, float]:
        """Range (m) and line-of-sight angle (rad) of row i (truth)."""
        if i == self._los[0]:  # the row just written, as the loop asks
            return self._los[1], self._los[2]
        return float(self._block[i, _RANGE]), float(self._block[i, _RANGE + 1])

    def decision(self, i: int, twist, wheels, mode: int, c_rad: float) -> None:
        """What was decided at row i (it acts over the step from i to i + 1): the command's
        twist and wheel speeds, the guidance's mode (0 tracking, 1 avoiding) and deviation
        constant."""
        self._decisions[i] = (twist.v_mps, twist.omega_radps, wheels.left_radps,
                              wheels.right_radps, mode, c_rad)

    def k_scale(self, i: int, scale: float) -> None:
        self.cols["odo_k_scale"][i] = scale

    def observation(self, i: int, obs, nis: float | None = None,
                    accepted: bool | None = None) -> None:
        """A target observation at row i, and the filter's NIS and gate verdict if any."""
        c = self.cols
        c["meas_range_m"][i], c["meas_bearing_rad"][i] = obs.range_m, obs.bearing_rad
        if nis is not None:
            c["nis"][i] = nis
            c["gate_accepted"][i] = 1.0 if accepted else 0.0

    def state(self, i: int, s: BackendStep, dead_reckoning, target_twist) -> None:
        """Row i's truth, sensors, dead reckoning and estimate; the table then has i + 1 rows."""
        r, g = s.robot, s.target
        rng_m, psi = kinematics.line_of_sight(r, g)
        self._los = (i, rng_m, psi)
        odo = dead_reckoning.values()  # x, y, theta, cov xx, xy, yy, xt, yt, tt
        row = (i * self._dt, r.x_m, r.y_m, r.theta_rad, g.x_m, g.y_m, g.theta_rad, rng_m, psi,
               *odo, s.wheel_speed_left_radps, s.wheel_speed_right_radps, s.gyro_z_radps,
               s.encoder_left_ticks, s.encoder_right_ticks, s.collided, s.target_collided)
        if self._extra_values is not None:
            values = self._extra_values(s)
            row += (values,) if len(self._extra) == 1 else values
        est = self._est
        if est is not None:
            row += (*est.x.tolist(), target_twist.v_mps, target_twist.omega_radps)
            est.keep_covariance_row()
        else:
            row += odo[:6] + odo[8:]  # x, y, theta, cov xx, xy, yy, tt
        self._block[i] = row
        self.n = i + 1

    def _estimate_block(self, lo: int, hi: int) -> None:
        """Rows lo:hi of the estimate columns and NEES, from the kept states and covariances."""
        c, rows = self.cols, slice(lo, hi)
        robot = np.column_stack([c["robot_x_m"][rows], c["robot_y_m"][rows],
                                 c["robot_theta_rad"][rows]])
        target = np.column_stack([c["target_x_m"][rows], c["target_y_m"][rows],
                                  c["target_theta_rad"][rows]])
        p = self._est.covariance_rows(lo, hi)
        columns, errors = self._est.estimate_rows(
            self._x[rows], p, robot, target, self._target_twist[rows, 0],
            self._target_twist[rows, 1])
        for name, values in columns.items():
            c[name][rows] = values
        if "est_rel_cov_xx_m2" not in columns:  # (a filter in its own coordinates gives them)
            # P_TT + P_RR - P_TR - P_RT over the position blocks
            # (tracker.estimation.consistency.relative_cov_elements, all rows at once)
            c["est_rel_cov_xx_m2"][rows] = p[:, 3, 3] + p[:, 0, 0] - 2.0 * p[:, 3, 0]
            c["est_rel_cov_xy_m2"][rows] = p[:, 3, 4] + p[:, 0, 1] - p[:, 3, 1] - p[:, 0, 4]
            c["est_rel_cov_yy_m2"][rows] = p[:, 4, 4] + p[:, 1, 1] - 2.0 * p[:, 4, 1]
        c["nees_robot"][rows] = batched_nees(errors[:, :3], p[:, :3, :3])
        c["nees_target"][rows] = batched_nees(errors[:, 3:], p[:, 3:, 3:])
        c["nees_robot_position"][rows] = batched_nees(errors[:, :2], p[:, :2, :2])
        c["nees_target_position"][rows] = batched_nees(errors[:, 3:5], p[:, 3:5, 3:5])
        var = np.diagonal(p, axis1=1, axis2=2)
        with np.errstate(invalid="ignore", divide="ignore"):
            c["nees_robot_heading"][rows] = np.where(var[:, 2] > 0, errors[:, 2] ** 2 / var[:, 2],
                                                     np.nan)
        # the target block whitened as a whole: its first two components are the position
        # block's own (L is lower triangular), the rest its motion's
        w = np.column_stack([whiten(errors[:, :3], p[:, :3, :3]),
                             whiten(errors[:, 3:], p[:, 3:, 3:])])
        for j, name in enumerate(("nerr_robot_x", "nerr_robot_y", "nerr_robot_theta",
                                  "nerr_target_x", "nerr_target_y", "nerr_target_v1",
                                  "nerr_target_v2", "nerr_target_v3")[:w.shape[1]]):
            c[name][rows] = w[:, j]

    def table(self) -> dict[str, np.ndarray]:
        """The finished table: NEES filled in, every column trimmed to the rows written."""
        n = self.n
        if self._block is not None:  # the state block, split into its columns (once)
            for j, name in enumerate(self._state_names):
                self.cols[name] = self._block[:n, j].copy()
            for j, name in enumerate(_DECISION_COLUMNS):
                self.cols[name] = self._decisions[:n, j].copy()
            if self._est is not None:
                k0, d = self._kept0, self._est.dim_x
                self._x = self._block[:n, k0:k0 + d]
                self._target_twist = self._block[:n, k0 + d:k0 + d + 2]
            self._block = self._decisions = None
            self.cols = {c: self.cols[c] for c in self.columns}
        if self._est is not None:
            # In blocks of rows, so that a long run's temporaries stay small.
            for lo in range(0, n, _BLOCK_ROWS):
                self._estimate_block(lo, min(n, lo + _BLOCK_ROWS))
        # (a run that used every row hands its columns over; a shorter one copies them,
        # so the unused rows are freed)
        return {c: v if n == v.size else v[:n].copy() for c, v in self.cols.items()}
