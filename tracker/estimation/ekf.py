"""Joint EKF over the robot pose and the target state, with gating and consistency.

State (one vector, so the robot-target cross-covariance is kept):
  robot  [x_R, y_R, theta_R]                     (m, m, rad)
  target cv:   [x_T, y_T, vx_T, vy_T]             (m, m, m/s, m/s)
         ctrv: [x_T, y_T, theta_T, v_T, omega_T]  (m, m, rad, m/s, rad/s)

Predict (seed ch. 4): x = f(x, u), P = F P F^T + Q. The robot block is driven by
wheel odometry (u = wheel travels), with the Chong-Kleeman noise Fd diag(kR|dsR|,
kL|dsL|) Fd^T; the target block is its motion model with white-acceleration noise.

Update: innovation y = z - h(x) with the bearing wrapped, S = H P H^T + R; the
observation is accepted only if y^T S^-1 y is inside the chi-square gate
(predict-match-update, seed ch. 3); then the Joseph-form update
P = (I - K H) P (I - K H)^T + K R K^T, K = P H^T S^-1. NEES and NIS are computed
here with angles wrapped (filterpy's do not wrap).

Cost (issue 12). The state lives in filterpy's ExtendedKalmanFilter (``x``, ``P``,
``F``, ``Q``, ``R``, and ``K``, ``S``, ``y`` of the last update), but the filter's
arithmetic is written here for its structure, because at n = 7 numpy's per-call
overhead, not arithmetic, is the cost: the predict is one pair of BLAS products
F P F^T (two calls: cheaper than any block-wise or scalar form in CPython, measured
3.9 against 17 us for the unrolled scalar blocks) with F changed in its two
odometry entries only and the noise written into Q's robot block; the robot/target
structure enters where it saves calls: h and H on floats, S = H (P H^T) + R and
its inverse as 2 x 2 scalars (no inv, no solve), one S for the gate and the
update, the gain K = (P H^T) S^-1 and the Joseph form in five BLAS calls with the
diagonal R as a column scale. filterpy's own predict/update add copies, deep copies
and a general inverse per call (~75 % of their time here). The same estimates as
filterpy's update to 1e-12 (tests/test_estimation.py against a frozen copy).

Only this module imports filterpy.
"""

from __future__ import annotations

import array
import math

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from scipy.stats import chi2

from tracker.core.scenario import Scenario
from tracker.core.state import Pose2D, wrap_angle, wrap_angle_array
from tracker.estimation.consistency import relative_body_covariance
from tracker.estimation.memory import ErrorMemory
from tracker.models import odometry
from tracker.models.sensing import Observation

ROBOT = slice(0, 3)
TARGET_POS = slice(3, 5)
_CTRV_SMALL_TURN = 1e-6


def ellipse_scale(probability: float) -> float:
    """k such that the k-sigma ellipse holds ``probability`` of a 2-D Gaussian."""
    if not 0.0 < probability < 1.0:
        raise ValueError(f"probability must be in (0, 1), got {probability}")
    return math.sqrt(-2.0 * math.log(1.0 - probability))


def error_ellipse(cov_2x2, probability: float) -> tuple[float, float, float]:
    """Semi-axes and orientation of the ``probability`` error ellipse (seed ch. 8).

    Semi-axes are k sqrt(lambda_1), k sqrt(lambda_2) for the eigenvalues of the 2x2
    position covariance, k = sqrt(-2 ln(1 - p)); the major axis makes the angle
    (1/2) atan2(2 s_xy, s_xx - s_yy) with +x (the seed squares the variances here:
    that is a bug).

    Args:
      cov_2x2: (2, 2) symmetric positive semi-definite covariance (m^2).
      probability: in (0, 1); 0.394 -> k = 1, 0.865 -> 2, 0.95 -> 2.447, 0.989 -> 3.

    Returns:
      (semi_major_m, semi_minor_m, angle_rad), angle in (-pi/2, pi/2].

    Raises:
      ValueError: bad probability, or a covariance that is not 2x2 symmetric PSD.
    """
    k = ellipse_scale(probability)
    c = np.asarray(cov_2x2, dtype=float)
    if c.shape != (2, 2) or not np.all(np.isfinite(c)):
        raise ValueError(f"cov_2x2 must be a finite 2x2 matrix, got shape {c.shape}")
    sxx, sxy, syy = c[0, 0], 0.5 * (c[0, 1] + c[1, 0]), c[1, 1]
    if abs(c[0, 1] - c[1, 0]) > 1e-9 * max(1.0, abs(sxx) + abs(syy)):
        raise ValueError("cov_2x2 must be symmetric")
    mean = 0.5 * (sxx + syy)
    half_diff = math.hypot(0.5 * (sxx - syy), sxy)
    lam1, lam2 = mean + half_diff, mean - half_diff
    if lam2 < -1e-12 * max(1.0, lam1):
        raise ValueError(f"cov_2x2 must be positive semi-definite (eigenvalue {lam2:g})")
    angle = 0.5 * math.atan2(2.0 * sxy, sxx - syy)
    return k * math.sqrt(lam1), k * math.sqrt(max(lam2, 0.0)), angle


def nees(error: np.ndarray, cov: np.ndarray) -> float:
    """Normalised estimation error squared e^T P^-1 e (angles already wrapped in e)."""
    return float(error @ np.linalg.solve(cov, error))


# ---- target motion models: f and its Jacobian beside it ---------------------------


def cv_transition(dt_s: float) -> np.ndarray:
    """Constant velocity: F for [x, y, vx, vy]."""
    f = np.eye(4)
    f[0, 2] = f[1, 3] = dt_s
    return f


def cv_process_noise(dt_s: float, accel_sigma_mps2: float) -> np.ndarray:
    """Continuous white-noise acceleration, integrated over one step.

    The acceleration is white with intensity q = sigma^2 * 1 s (m^2/s^3), so that
    sigma is the standard deviation of the velocity change over one second whatever
    the control step: per axis Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]] for (position,
    velocity). (A per-step discrete sigma would make the noise depend on dt.)
    """
    q = np.zeros((4, 4))
    a, b, c = dt_s**3 / 3.0, dt_s**2 / 2.0, dt_s
    for i in (0, 1):
        q[i, i], q[i, i + 2], q[i + 2, i], q[i + 2, i + 2] = a, b, b, c
    return q * accel_sigma_mps2**2


def ctrv_step(x: np.ndarray, dt_s: float) -> np.ndarray:
    """Constant turn rate and velocity, exact along the arc: [x, y, theta, v, omega]."""
    px, py, th, v, w = x
    if abs(w) > _CTRV_SMALL_TURN:
        th1 = th + w * dt_s
        px += v / w * (math.sin(th1) - math.sin(th))
        py += v / w * (math.cos(th) - math.cos(th1))
    else:
        px += v * dt_s * math.cos(th) - 0.5 * v * w * dt_s**2 * math.sin(th)
        py += v * dt_s * math.sin(th) + 0.5 * v * w * dt_s**2 * math.cos(th)
    return np.array([px, py, wrap_angle(th + w * dt_s), v, w])


def ctrv_jacobian(x: np.ndarray, dt_s: float) -> np.ndarray:
    """d ctrv_step / d x, (5, 5)."""
    _, _, th, v, w = x
    f = np.eye(5)
    f[2, 4] = dt_s
    if abs(w) > _CTRV_SMALL_TURN:
        th1 = th + w * dt_s
        s0, c0, s1, c1 = math.sin(th), math.cos(th), math.sin(th1), math.cos(th1)
        f[0, 2] = v / w * (c1 - c0)
        f[0, 3] = (s1 - s0) / w
        f[0, 4] = v / w**2 * (s0 - s1) + v * dt_s * c1 / w
        f[1, 2] = v / w * (s1 - s0)
        f[1, 3] = (c0 - c1) / w
        f[1, 4] = v / w**2 * (c1 - c0) + v * dt_s * s1 / w
    else:
        s0, c0 = math.sin(th), math.cos(th)
        f[0, 2] = -v * dt_s * s0
        f[0, 3] = dt_s * c0
        f[0, 4] = -0.5 * v * dt_s**2 * s0
        f[1, 2] = v * dt_s * c0
        f[1, 3] = dt_s * s0
        f[1, 4] = 0.5 * v * dt_s**2 * c0
    return f


def ctrv_process_noise(x: np.ndarray, dt_s: float, accel_sigma_mps2: float,
                       yaw_accel_sigma_radps2: float) -> np.ndarray:
    """White longitudinal and yaw acceleration, intensities sigma^2 * 1 s, mapped
    through G = d x'/d(a, alpha) for an acceleration held over the step.

    The speed and turn-rate variances grow by sigma^2 dt per step, as in
    :func:`cv_process_noise`, whatever the control step.
    """
    th = x[2]
    g = np.array([
        [0.5 * dt_s**2 * math.cos(th), 0.0],
        [0.5 * dt_s**2 * math.sin(th), 0.0],
        [0.0, 0.5 * dt_s**2],
        [dt_s, 0.0],
        [0.0, dt_s],
    ])
    return g @ np.diag([accel_sigma_mps2**2 / dt_s, yaw_accel_sigma_radps2**2 / dt_s]) @ g.T


# ---- measurement model ----------------------------------------------------------


def range_bearing(x: np.ndarray, point_xy: tuple[float, float] | None,
                  robot_frame: bool) -> tuple[np.ndarray, np.ndarray]:
    """h(x) = [range, bearing] to the target (point_xy None) or a fixed point, and H.

    Bearing is psi - theta_R in the robot frame, psi in the world frame.
    Returns (h (2,), H (2, n)).
    """
    n = x.shape[0]
    if point_xy is None:
        dx, dy = x[3] - x[0], x[4] - x[1]
    else:
        dx, dy = point_xy[0] - x[0], point_xy[1] - x[1]
    r2 = dx * dx + dy * dy
    r = math.sqrt(r2)
    psi = math.atan2(dy, dx)
    h = np.array([r, wrap_angle(psi - x[2]) if robot_frame else psi])
    # Built from two lists in one call (cheaper than element-wise writes into zeros).
    tail = [0.0] * (n - 5)
    if point_xy is None:
        row_r = [-dx / r, -dy / r, 0.0, dx / r, dy / r, *tail]
        row_b = [dy / r2, -dx / r2, -1.0 if robot_frame else 0.0, -dy / r2, dx / r2, *tail]
    else:
        row_r = [-dx / r, -dy / r, 0.0, 0.0, 0.0, *tail]
        row_b = [dy / r2, -dx / r2, -1.0 if robot_frame else 0.0, 0.0, 0.0, *tail]
    return h, np.array([row_r, row_b])


def _residual(z: np.ndarray, hx: np.ndarray) -> np.ndarray:
    y = z - hx
    y[1] = wrap_angle(y[1])
    return y


class ModelEKF(ExtendedKalmanFilter):
    """filterpy's ExtendedKalmanFilter whose prediction is a plain function.

    ``predict_x`` applies ``step(x, u) -> x'``; the caller sets ``F`` and ``Q`` (the
    Jacobian and process noise at the current estimate) before each ``predict``, and
    updates through filterpy's Joseph-form ``update``. Other modules build their
    filters with this, so that filterpy is imported here only.
    """

    def __init__(self, dim_x: int, dim_z: int, step):
        super().__init__(dim_x=dim_x, dim_z=dim_z)
        self._step = step

    def predict_x(self, u=0):
        self.x = self._step(self.x, u)


def measurement_noise(scenario: Scenario) -> np.ndarray:
    """R (2x2): range (m^2) and bearing (rad^2) variances the filters assume.

    A zero sigma is allowed in a scenario but would make S singular: floored at 1e-6.
    """
    sr, sb = scenario.sensor.range_sigma_m, scenario.sensor.bearing_sigma_rad
    return np.diag([max(sr, 1e-6) ** 2, max(sb, 1e-6) ** 2])


def initial_estimate(scenario: Scenario, robot0: Pose2D, target0: Pose2D,
                     target_speed0_mps: float, rng: np.random.Generator
                     ) -> tuple[np.ndarray, np.ndarray]:
    """The filter's prior: the true initial state plus a draw of the configured sigmas.

    Both filters start from it, so the prior is honest and the same for the same seed.

    Returns:
      (x0, sigma): (n,) initial estimate [robot x, y, theta, target block] and (n,) the
      prior's standard deviations (n = 7 for cv, 8 for ctrv).
    """
    est = scenario.estimation
    ctrv = est.target_model == "ctrv"
    ps, ts = est.init_target_pos_sigma_m, est.init_target_vel_sigma_mps
    robot_sig = [est.init_robot_pos_sigma_m] * 2 + [est.init_robot_theta_sigma_rad]
    vx, vy = (target_speed0_mps * math.cos(target0.theta_rad),
              target_speed0_mps * math.sin(target0.theta_rad))
    if ctrv:
        truth = [target0.x_m, target0.y_m, target0.theta_rad, target_speed0_mps, 0.0]
        speed = max(target_speed0_mps, 0.1)
        target_sig = [ps, ps, min(ts / speed, math.pi / 2), ts, 0.3]
    else:
        truth = [target0.x_m, target0.y_m, vx, vy]
        target_sig = [ps, ps, ts, ts]
    sig = np.array(robot_sig + target_sig)
    x0 = np.array([robot0.x_m, robot0.y_m, robot0.theta_rad, *truth])
    x0 = x0 + sig * rng.standard_normal(est.ROBOT_STATE_DIM + est.target_state_dim)
    x0[2] = wrap_angle(x0[2])
    if ctrv:
        x0[5] = wrap_angle(x0[5])
    return x0, sig


class JointEstimator:
    """Robot pose and target state in one EKF, built once from the scenario.

    Args:
      scenario: the resolved scenario (estimation, odometry, sensor, robot blocks).
      robot0, target0: true initial poses; the initial estimate is drawn from them
        with the configured initial sigmas (so the prior is honest).
      target_speed0_mps: the target's true initial speed (for the prior's mean).
      rng: the estimator's own random stream (initial-estimate draw only).
    """

    def __init__(self, scenario: Scenario, robot0: Pose2D, target0: Pose2D,
                 target_speed0_mps: float, rng: np.random.Generator):
        est = scenario.estimation
        self._dt = scenario.sim.control_dt_s
        self._b = scenario.robot.wheelbase_m
        self._k = (scenario.odometry.k_left_m, scenario.odometry.k_right_m)
        self._robot_frame = scenario.sensor.bearing_frame == "robot"
        self._landmarks = tuple((lm.x_m, lm.y_m) for lm in est.landmarks)
        self._R = measurement_noise(scenario)
        self.gate = float(chi2.ppf(est.gate_probability, 2))
        self.ctrv = est.target_model == "ctrv"
        n = est.ROBOT_STATE_DIM + est.target_state_dim
        self.dim_x = n

        x0, sig = initial_estimate(scenario, robot0, target0, target_speed0_mps, rng)
        ts = est.init_target_vel_sigma_mps

        self._accel = est.target_accel_sigma_mps2
        self._yaw_accel = est.target_turn_accel_sigma_radps2
        self._F = np.eye(n)
        self._Q = np.zeros((n, n))
        if not self.ctrv:
            self._F[3:, 3:] = cv_transition(self._dt)
            self._Q[3:, 3:] = cv_process_noise(self._dt, self._accel)
        self._ekf = ModelEKF(n, 2, self._step)
        self._ekf.x = x0
        self._ekf.P = np.diag(sig**2)
        self._ekf.F, self._ekf.Q, self._ekf.R = self._F, self._Q, self._R
        # CV: the covariance is propagated lazily (see :meth:`predict`): ekf.P is the
        # last materialised one (the anchor), and since then ``_pending`` steps with
        # sum(Fp[0, 2]) = _sum_a, sum(Fp[1, 2]) = _sum_b and accumulated robot noise
        # _noise = (xx, xy, xt, yy, yt, tt).
        self._lazy = not self.ctrv
        self._pending, self._sum_a, self._sum_b = 0, 0.0, 0.0
        self._noise = (0.0,) * 6
        self._phi = np.eye(n)
        self._q_acc = np.zeros((n, n))
        self._cv_noise: dict[int, np.ndarray] = {}
        self._anchors: list[np.ndarray] = []  # covariances the kept rows refer to
        self._checked: tuple[np.ndarray | None, bool] = (None, True)  # (last checked P, finite)
        # per kept row: anchor, steps, sum_a, sum_b, noise (10 doubles, 80 bytes a row)
        self._kept = array.array("d")
        self._r_diag = (float(self._R[0, 0]), float(self._R[1, 1]))
        self._r_col = np.array(self._r_diag)
        self._identity = np.eye(n)
        self._ht = np.zeros((n, 2))  # H^T of the observation being applied
        self._init_vel_sigma = ts
        self._reinit_after = est.reinit_after_rejections
        self._consecutive_rejections = 0
        self.n_accepted = 0
        self.n_rejected = 0
        self.n_reinitialised = 0
        self.n_landmark_accepted = 0
        self.n_landmark_rejected = 0
        # the error transitions, for the model's memory (tracker.estimation.memory)
        self.memory = ErrorMemory(n, self._dt, cv=False)
        self.memory.start(self._ekf.P)

    # -- state access ----------------------------------------------------------------

    @property
    def x(self) -> np.ndarray:
        return self._ekf.x

    @property
    def P(self) -> np.ndarray:
        """The covariance now, (dim_x, dim_x) (materialised if propagation is pending)."""
        self._materialise()
        return self._ekf.P

    def covariance_finite(self) -> bool:
        """Whether the covariance is finite, without materialising it (the last formed
        covariance is checked once, the pending propagation on floats)."""
        p = self._ekf.P
        if self._checked[0] is not p:
            self._checked = (p, bool(np.isfinite(p).all()))
        return self._checked[1] and math.isfinite(self._sum_a + self._sum_b + sum(self._noise))

    def keep_covariance_row(self) -> None:
        """Keep the covariance of this instant for :meth:`covariance_rows` (cheap: a
        reference to the last materialised covariance and the pending propagation)."""
        p = self._ekf.P
        if not self._anchors or self._anchors[-1] is not p:
            self._anchors.append(p)
        self._kept.extend((len(self._anchors) - 1, self._pending, self._sum_a, self._sum_b,
                           *self._noise))

    @property
    def n_kept_rows(self) -> int:
        """How many rows :meth:`keep_covariance_row` has kept."""
        return len(self._kept) // 10

    def covariance_rows(self, start: int = 0, stop: int | None = None) -> np.ndarray:
        """The covariances of kept rows ``start:stop``, (n, dim_x, dim_x), all at once:
        P = Phi P_anchor Phi^T + blockdiag(noise, Q_cv(steps dt)) (see :meth:`predict`)."""
        stop = self.n_kept_rows if stop is None else stop
        rows = np.frombuffer(self._kept, dtype=float).reshape(-1, 10)[start:stop]
        if rows.shape[0] == 0:
            return np.empty((0, self.dim_x, self.dim_x))
        first, last = int(rows[0, 0]), int(rows[-1, 0])
        anchors = np.array(self._anchors[first:last + 1])[rows[:, 0].astype(int) - first]
        n = rows.shape[0]
        phi = np.broadcast_to(np.eye(self.dim_x), (n, self.dim_x, self.dim_x)).copy()
        t = rows[:, 1] * self._dt
        phi[:, 0, 2], phi[:, 1, 2] = rows[:, 2], rows[:, 3]
        if self._lazy:
            phi[:, 3, 5] = phi[:, 4, 6] = t
        p = phi @ anchors @ phi.transpose(0, 2, 1)
        xx, xy, xt, yy, yt, tt = rows[:, 4:10].T
        p[:, 0, 0] += xx
        p[:, 1, 1] += yy
        p[:, 2, 2] += tt
        p[:, 0, 1] += xy
        p[:, 1, 0] += xy
        p[:, 0, 2] += xt
        p[:, 2, 0] += xt
        p[:, 1, 2] += yt
        p[:, 2, 1] += yt
        if self._lazy:
            q = self._accel**2
            a, b = q * t**3 / 3.0, q * t**2 / 2.0
            for i in (3, 4):
                p[:, i, i] += a
                p[:, i, i + 2] += b
                p[:, i + 2, i] += b
                p[:, i + 2, i + 2] += q * t
        return p

    def _materialise(self) -> None:
        """Apply the pending propagation: P = Phi P Phi^T + blockdiag(noise, Q_cv)."""
        k = self._pending
        if k == 0:
            return
        ekf, phi, q = self._ekf, self._phi, self._q_acc
        phi[0, 2], phi[1, 2] = self._sum_a, self._sum_b
        phi[3, 5] = phi[4, 6] = k * self._dt
        xx, xy, xt, yy, yt, tt = self._noise
        q[:3, :3] = ((xx, xy, xt), (xy, yy, yt), (xt, yt, tt))
        target = self._cv_noise.get(k)
        if target is None:
            target = self._cv_noise[k] = cv_process_noise(k * self._dt, self._accel)
        q[3:, 3:] = target
        ekf.P = ekf.P_prior = np.dot(np.dot(phi, ekf.P), phi.T) + q
        self.memory.carry(phi.copy())
        self._pending, self._sum_a, self._sum_b = 0, 0.0, 0.0
        self._noise = (0.0,) * 6

    def target_velocity(self) -> tuple[float, float]:
        x = self._ekf.x
        if self.ctrv:
            return x[6] * math.cos(x[5]), x[6] * math.sin(x[5])
        return x[5], x[6]

    def target_truth_vector(self, target: Pose2D, speed_mps: float,
                            turn_rate_radps: float) -> np.ndarray:
        """The true target state laid out as this filter's target block."""
        if self.ctrv:
            return np.array([target.x_m, target.y_m, target.theta_rad, speed_mps,
                             turn_rate_radps])
        return np.array([target.x_m, target.y_m, speed_mps * math.cos(target.theta_rad),
                         speed_mps * math.sin(target.theta_rad)])

    def estimate_rows(self, x_rows: np.ndarray, p_rows: np.ndarray, robot: np.ndarray,
                      target: np.ndarray, speed_mps: np.ndarray, turn_rate_radps: np.ndarray
                      ) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """A run's estimate columns and errors, from its states and covariances, all rows
        at once (what :meth:`target_velocity`, :meth:`target_truth_vector` and
        :meth:`errors` give row by row).

        Args:
          x_rows: (n, dim_x) the filter's state at each row.
          p_rows: (n, dim_x, dim_x) its covariance.
          robot, target: (n, 3) true poses [x_m, y_m, theta_rad].
          speed_mps, turn_rate_radps: (n,) the target's true speed and turn rate.

        Returns:
          (columns, errors): the trajectory's ``est_*`` columns by name, and the true
          minus estimated state (n, dim_x), angles wrapped, for NEES against ``p_rows``.
        """
        x, p = x_rows, p_rows
        if self.ctrv:
            vx, vy = x[:, 6] * np.cos(x[:, 5]), x[:, 6] * np.sin(x[:, 5])
            truth = np.column_stack([target[:, :3], speed_mps, turn_rate_radps])
        else:
            vx, vy = x[:, 5], x[:, 6]
            truth = np.column_stack([target[:, :2], speed_mps * np.cos(target[:, 2]),
                                     speed_mps * np.sin(target[:, 2])])
        errors = np.empty_like(x)
        errors[:, :3] = robot - x[:, :3]
        errors[:, 2] = wrap_angle_array(errors[:, 2])
        errors[:, 3:] = truth - x[:, 3:]
        if self.ctrv:
            errors[:, 5] = wrap_angle_array(errors[:, 5])
        columns = {
            "est_robot_x_m": x[:, 0], "est_robot_y_m": x[:, 1], "est_robot_theta_rad": x[:, 2],
            "est_target_x_m": x[:, 3], "est_target_y_m": x[:, 4],
            "est_target_vx_mps": vx, "est_target_vy_mps": vy,
            "est_robot_cov_xx_m2": p[:, 0, 0], "est_robot_cov_xy_m2": p[:, 0, 1],
            "est_robot_cov_yy_m2": p[:, 1, 1], "est_robot_cov_thth_rad2": p[:, 2, 2],
            "est_target_cov_xx_m2": p[:, 3, 3], "est_target_cov_xy_m2": p[:, 3, 4],
            "est_target_cov_yy_m2": p[:, 4, 4],
        }
        body = relative_body_covariance(p, x)
        columns["est_rel_body_cov_xx_m2"] = body[:, 0, 0]
        columns["est_rel_body_cov_xy_m2"] = body[:, 0, 1]
        columns["est_rel_body_cov_yy_m2"] = body[:, 1, 1]
        return columns, errors

    def errors(self, robot: Pose2D, target_truth: np.ndarray) -> np.ndarray:
        """True minus estimated state, angles wrapped, (n,)."""
        x = self._ekf.x
        e = np.empty(self.dim_x)
        e[0], e[1] = robot.x_m - x[0], robot.y_m - x[1]
        e[2] = wrap_angle(robot.theta_rad - x[2])
        e[3:] = target_truth - x[3:]
        if self.ctrv:
            e[5] = wrap_angle(e[5])
        return e

    # -- predict ------------------------------------------------------------------

    def _step(self, x: np.ndarray, u) -> np.ndarray:
        d_left, d_right = u
        if self.ctrv:
            out = np.empty_like(x)
            out[:3] = odometry.step_pose(x[:3], d_left, d_right, self._b)
            out[3:] = ctrv_step(x[3:], self._dt)
            return out
        # CV: odometry.step_pose's midpoint update written out in scalars (the same
        # floating-point operations, so the same bits) with the CV target step; the hot path.
        ds = 0.5 * (d_right + d_left)
        dth = (d_right - d_left) / self._b
        th = x[2]
        thm = th + 0.5 * dth
        dt = self._dt
        vx, vy = x[5], x[6]
        return np.array([x[0] + ds * math.cos(thm), x[1] + ds * math.sin(thm),
                         wrap_angle(th + dth), x[3] + dt * vx, x[4] + dt * vy, vx, vy])

    def predict(self, d_left_m: float, d_right_m: float,
                k_scale: float = 1.0) -> None:
        """Propagate with one step of wheel travel; ``k_scale`` inflates the wheel noise.

        x = f(x, u) and P = F P F^T + Q, F = blockdiag(Fp, F_target) where the
        odometry Jacobian Fp differs from I in (0, 2) and (1, 2) only, and Q =
        blockdiag(Fd diag(kR|dsR|, kL|dsL|) Fd^T, Q_target) (see module docstring).

        With the CV target the covariance is propagated lazily, at the sensor rate:
        such F compose as Phi = blockdiag(I + (sum Fp[0, 2]) e0 e2^T + (sum Fp[1, 2])
        e1 e2^T, F_cv(k dt)) (products of the odometry parts only add their two
        entries), and the noise as blockdiag(N, Q_cv(k dt)) with N <- Fp N Fp^T + Q_robot
        per step (3 x 3, on floats) and Q_cv exact for white acceleration; so after k
        steps P = Phi P0 Phi^T + blockdiag(N, Q_cv(k dt)), the same matrix as k
        products F P F^T + Q, formed when it is needed (an observation, or ``P``).
        """
        ekf = self._ekf
        x = ekf.x
        b = self._b
        self.memory.steps += 1
        ds = 0.5 * (d_right_m + d_left_m)
        dth = (d_right_m - d_left_m) / b
        f, q = self._F, self._Q
        if self.ctrv:
            theta = x.item(2)
            f[3:, 3:] = ctrv_jacobian(x[3:], self._dt)
            q[3:, 3:] = ctrv_process_noise(x[3:], self._dt, self._accel, self._yaw_accel)
            x_new = self._step(x, (d_left_m, d_right_m))
        else:
            # The CV step of :meth:`_step` on floats (the same operations, the same bits).
            px, py, theta, tx, ty, vx, vy = x.tolist()
            dt = self._dt
        thm = theta + 0.5 * dth
        c, s = math.cos(thm), math.sin(thm)
        fa, fb = -ds * s, ds * c
        xx, xy, xt, yy, yt, tt = odometry._wheel_noise_terms(
            c, s, ds, d_left_m, d_right_m, b, self._k[0] * k_scale, self._k[1] * k_scale)
        if self._lazy:
            ekf.x = ekf.x_prior = np.array((px + ds * c, py + ds * s, wrap_angle(theta + dth),
                                            tx + dt * vx, ty + dt * vy, vx, vy))
            # N <- Fp N Fp^T + Q_robot (Fp = I + fa e0 e2^T + fb e1 e2^T), as odometry does.
            nxx, nxy, nxt, nyy, nyt, ntt = self._noise
            r0x, r0y, r0t = nxx + fa * nxt, nxy + fa * nyt, nxt + fa * ntt
            r1y, r1t = nyy + fb * nyt, nyt + fb * ntt
            self._noise = (r0x + fa * r0t + xx, r0y + fb * r0t + xy, r0t + xt,
                           r1y + fb * r1t + yy, r1t + yt, ntt + tt)
            self._sum_a += fa
            self._sum_b += fb
            self._pending += 1
            return
        f[0, 2], f[1, 2] = fa, fb
        q[:3, :3] = ((xx, xy, xt), (xy, yy, yt), (xt, yt, tt))
        ekf.x = ekf.x_prior = x_new
        ekf.P = ekf.P_prior = np.dot(np.dot(f, ekf.P), f.T) + q
        self.memory.carry(f.copy())

    # -- update -------------------------------------------------------------------

    def _update(self, range_m: float, bearing_rad: float, point_xy) -> tuple[bool, float]:
        """Gate and apply one range/bearing observation (to the target or a fixed point).

        h and H on floats (H is non-zero in the robot and target-position columns
        only); M = P H^T in one product; S = H M + R and its Cholesky factor L as 2 x 2
        scalars; NIS = |L^-1 y|^2 gates; then with W = M L^-T (7 x 2, one product):
        x += W L^-1 y (angles wrapped) and P -= W W^T. That is K = M S^-1 and
        P - K S K^T, the Joseph form's matrix for this (optimal) gain, exactly
        symmetric and in three products where the Joseph form takes seven.
        """
        self._materialise()
        ekf = self._ekf
        p = ekf.P
        xs = ekf.x.tolist()
        rx, ry, rth = xs[0], xs[1], xs[2]
        if point_xy is None:
            dx, dy = xs[3] - rx, xs[4] - ry
        else:
            dx, dy = point_xy[0] - rx, point_xy[1] - ry
        r2 = dx * dx + dy * dy
        r = math.sqrt(r2)
        psi = math.atan2(dy, dx)
        robot_frame = self._robot_frame
        y0 = range_m - r
        y1 = wrap_angle(bearing_rad - (wrap_angle(psi - rth) if robot_frame else psi))
        a, b, c, d = -dx / r, -dy / r, dy / r2, -dx / r2
        e = -1.0 if robot_frame else 0.0
        # H^T, (n, 2): the robot's columns, and the target position's (minus the robot's).
        target = point_xy is None
        ht = self._ht
        ht[0, 0], ht[0, 1], ht[1, 0], ht[1, 1], ht[2, 1] = a, c, b, d, e
        if target:
            ht[3, 0], ht[3, 1], ht[4, 0], ht[4, 1] = -a, -c, -b, -d
        else:
            ht[3, 0] = ht[3, 1] = ht[4, 0] = ht[4, 1] = 0.0
        m = np.dot(p, ht)
        rows = m.tolist()
        (m00, m01), (m10, m11), (_, m21), (m30, m31), (m40, m41) = rows[:5]
        if target:
            s00 = a * (m00 - m30) + b * (m10 - m40)
            s01 = a * (m01 - m31) + b * (m11 - m41)
            s11 = c * (m01 - m31) + d * (m11 - m41) + e * m21
        else:
            s00 = a * m00 + b * m10
            s01 = a * m01 + b * m11
            s11 = c * m01 + d * m11 + e * m21
        r0, r1 = self._r_diag
        l00 = math.sqrt(s00 + r0)
        l10 = s01 / l00
        l11 = math.sqrt(s11 + r1 - l10 * l10)
        z0 = y0 / l00
        z1 = (y1 - l10 * z0) / l11
        nis = z0 * z0 + z1 * z1
        if nis > self.gate:
            return False, nis
        # W = M L^-T: w0 = m0 / l00, w1 = (m1 - l10 w0) / l11 (columns); x += W z.
        w_rows, x_new = [], []
        for (mi0, mi1), xi in zip(rows, xs, strict=True):
            w0 = mi0 / l00
            w1 = (mi1 - l10 * w0) / l11
            w_rows.append((w0, w1))
            x_new.append(xi + w0 * z0 + w1 * z1)
        x_new[2] = wrap_angle(x_new[2])
        if self.ctrv:
            x_new[5] = wrap_angle(x_new[5])
        w = np.array(w_rows)
        ekf.P = p - np.dot(w, w.T)
        ekf.x = np.array(x_new)
        return True, nis

    def reinitialise_target(self, z: np.ndarray) -> None:
        """Restart a lost target track from one range/bearing observation.

        After ``reinit_after_rejections`` observations in a row fall outside the gate
        the track is lost (e.g. after a close pass, where the bearing swings faster
        than the filter can follow). The target position becomes the robot estimate
        plus the observation, with the covariance of that transformation and its
        cross-covariance with the robot; the velocity is reset to the prior
        (zero mean, ``init_target_vel_sigma_mps``), uncorrelated with the rest.
        """
        self._materialise()
        ekf = self._ekf
        x, p = ekf.x, ekf.P
        r, b = float(z[0]), float(z[1])
        phi = x[2] + b if self._robot_frame else b
        c, s = math.cos(phi), math.sin(phi)
        j_robot = np.array([[1.0, 0.0, -r * s if self._robot_frame else 0.0],
                            [0.0, 1.0, r * c if self._robot_frame else 0.0]])
        j_z = np.array([[c, -r * s], [s, r * c]])
        p_rr = p[:3, :3]
        n = self.dim_x
        new_p = np.zeros((n, n))
        new_p[:3, :3] = p_rr
        new_p[3:5, 3:5] = j_robot @ p_rr @ j_robot.T + j_z @ self._R @ j_z.T
        new_p[3:5, :3] = j_robot @ p_rr
        new_p[:3, 3:5] = new_p[3:5, :3].T
        sv = self._init_vel_sigma
        x = x.copy()
        x[3], x[4] = x[0] + r * c, x[1] + r * s
        if self.ctrv:
            # Heading unknown: aim it along the line of sight, with a wide prior.
            x[5], x[6], x[7] = wrap_angle(phi), 0.0, 0.0
            new_p[5, 5], new_p[6, 6], new_p[7, 7] = (math.pi / 2) ** 2, sv**2, 0.3**2
        else:
            x[5] = x[6] = 0.0
            new_p[5, 5] = new_p[6, 6] = sv**2
        ekf.x = x
        ekf.P = new_p
        self.memory.restarted(j_robot)
        self._consecutive_rejections = 0
        self.n_reinitialised += 1

    def anchor(self, x: np.ndarray, p: np.ndarray) -> None:
        """Put the filter at state ``x`` with covariance ``p`` (Cartesian): the whole-history
        smoother's solution (:mod:`tracker.estimation.smoother`). The model's memory logs
        it as an update (P+ P-^-1: the smoother's correction, to first order)."""
        self._materialise()
        ekf = self._ekf
        before = np.array(ekf.P)
        ekf.x = np.array(x, dtype=float)
        ekf.P = np.array(p, dtype=float)
        self.memory.observed(before, np.array(ekf.P), True)

    def update(self, obs: Observation) -> tuple[bool, float]:
        """Gate and apply one observation; returns (accepted, NIS before the update)."""
        before = self.P
        ok, nis = self._observe(obs)
        self.memory.observed(before, self._ekf.P, ok)
        return ok, nis

    def _observe(self, obs: Observation) -> tuple[bool, float]:
        if obs.landmark is None:
            ok, nis = self._update(obs.range_m, obs.bearing_rad, None)
            if ok:
                self.n_accepted += 1
                self._consecutive_rejections = 0
            else:
                self.n_rejected += 1
                self._consecutive_rejections += 1
                if 0 < self._reinit_after <= self._consecutive_rejections:
                    self.reinitialise_target(np.array([obs.range_m, obs.bearing_rad]))
        else:
            ok, nis = self._update(obs.range_m, obs.bearing_rad,
                                   self._landmarks[obs.landmark])
            if ok:
                self.n_landmark_accepted += 1
            else:
                self.n_landmark_rejected += 1
        return ok, nis
