"""A frozen copy of the right-invariant EKF as it was before its issue-12 optimisation
(tracker/estimation/invariant.py at commit c78c4bf, with the helpers it called from
tracker/estimation/ekf.py and tracker/models/se2.py -- including the corrected
se2.second_order_noise -- copied in), the reference the fast filter must reproduce to
1e-12. Do not edit."""
# ruff: noqa
from __future__ import annotations

import functools
import math

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from scipy.stats import chi2

from tracker.core.scenario import Scenario
from tracker.core.state import Pose2D, wrap_angle
from tracker.models.sensing import Observation

_CTRV_SMALL_TURN = 1e-6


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




def _v_coeffs(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A = sin(th)/th, B = (1 - cos(th))/th, with their series near 0, elementwise."""
    th = np.asarray(theta, dtype=float)
    small = np.abs(th) < 1e-4
    safe = np.where(small, 1.0, th)
    th2 = th * th
    a = np.where(small, 1.0 - th2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, th / 2.0 - th * th2 / 24.0, (1.0 - np.cos(safe)) / safe)
    return a, b




def twist_noise(d_left_m: float, d_right_m: float, *, wheelbase_m: float, k_left_m: float,
                k_right_m: float) -> np.ndarray:
    """Q (3x3): covariance of the body-twist error n of one step, U(d + delta) = U(d) exp(n).

    Q = G diag(kR |dR|, kL |dL|) G^T with G = [R(-dth) dt/d(dR, dL); d dth/d(dR, dL)],
    the derivative of U(d)^-1 U(d + delta) at delta = 0 (exp is the identity to first
    order there). Units m^2, m rad, rad^2.
    """
    b = wheelbase_m
    ds = 0.5 * (d_right_m + d_left_m)
    h = 0.5 * (d_right_m - d_left_m) / b
    ch, sh = math.cos(h), math.sin(h)
    a = ds / (2.0 * b)
    # d t / d(dR, dL) in the step's start frame (Chong-Kleeman's Fd at heading 0) ...
    t_r = (0.5 * ch - a * sh, 0.5 * sh + a * ch)
    t_l = (0.5 * ch + a * sh, 0.5 * sh - a * ch)
    # ... seen from the step's end frame, rotated by -dth = -2h.
    c2, s2 = math.cos(2.0 * h), math.sin(2.0 * h)
    g = np.array([[c2 * t_r[0] + s2 * t_r[1], c2 * t_l[0] + s2 * t_l[1]],
                  [-s2 * t_r[0] + c2 * t_r[1], -s2 * t_l[0] + c2 * t_l[1]],
                  [1.0 / b, -1.0 / b]])
    w = np.array([k_right_m * abs(d_right_m), k_left_m * abs(d_left_m)])
    return (g * w) @ g.T




@functools.lru_cache(maxsize=16)
def _structure(n: int, rotation: int, vectors: tuple[int, ...]
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """JJ = diag(J, ..., J) on the vector pairs (0 elsewhere) as a signed permutation:
    (JJ X JJ^T)[a, b] = sign[a] sign[b] X[perm[a], perm[b]]; and the 0/1 mask of the
    vector rows (n, 1)."""
    perm = np.arange(n)
    sign = np.zeros(n)
    for i in range(0, len(vectors), 2):
        ix, iy = vectors[i], vectors[i + 1]
        perm[ix], perm[iy] = iy, ix          # (J x)_x = -x_y, (J x)_y = x_x
        sign[ix], sign[iy] = -1.0, 1.0
    mask = (sign != 0.0).astype(float)[:, None]
    signs = sign[:, None] * sign[None, :]
    for arr in (perm, signs, mask):
        arr.setflags(write=False)
    return perm, signs, mask




def second_order_noise(s: np.ndarray, q: np.ndarray, *, rotation: int,
                       vectors: tuple[int, ...]) -> np.ndarray:
    """cov(log(exp(a) exp(n))) - S to order S Q: the step's noise with its second-order terms.

    log(exp(a) exp(n)) = a + n + 1/2 ad_a n + 1/12 ad_a^2 n + 1/12 ad_n^2 a + ... (BCH);
    the covariance terms of order S Q are Q + 1/4 E[ad_a Q ad_a^T] + 1/12 (E[ad_a^2] Q +
    Q E[ad_a^2]^T) + 1/12 (E[ad_n^2] S + S E[ad_n^2]^T) (module docstring).

    For a group SO(2) x| R^(2m) (x) R^p: one rotation coordinate, m planar vectors the
    rotation acts on, and p scalars it does not (SE(2) is m = 1, p = 0; the joint
    robot-target state of :mod:`tracker.estimation.invariant` has more). With a ~
    N(0, S) independent of the noise n ~ N(0, Q), ad_a n = (0, th_a J n_v - th_n J a_v),
    ad_a^2 n = (0, -th_a^2 n_v + th_a th_n a_v) on the vector part, so in closed form
    (V the vector indices, r the rotation's, JJ = diag(J, ..., J)):

      1/4 E[ad Q ad^T]_VV = 1/4 JJ (S_rr Q_VV - Q_Vr S_rV - S_Vr Q_rV + Q_rr S_VV) JJ^T,
      (E[ad_a^2] Q)_V. = -S_rr Q_V. + S_Vr Q_r.,
      (E[ad_n^2] S)_V. = -Q_rr S_V. + Q_Vr S_r.   (both zero outside the rows V).

    Args:
      s: (n, n) covariance of the accumulated error a.
      q: (n, n) covariance of the step's noise n (same coordinates).
      rotation: index of the rotation coordinate.
      vectors: indices of the vector coordinates, in (x, y) pairs.

    Returns:
      (n, n): Q plus the second-order terms (symmetric).
    """
    r = rotation
    perm, signs, mask = _structure(s.shape[0], r, tuple(vectors))
    s_r, q_r = s[:, r, None], q[:, r, None]
    # JJ zeroes every row and column outside V, so the full matrices can be used.
    qs = q_r * s_r.T
    inner = s[r, r] * q + q[r, r] * s - qs - qs.T
    e2 = mask * (s_r * q_r.T + q_r * s_r.T - s[r, r] * q - q[r, r] * s)
    return q + 0.25 * signs * inner[perm][:, perm] + (e2 + e2.T) / 12.0




ROTATION = 2  # index of xi_th in the state layout


def _v_matrix(th: float) -> tuple[float, float]:
    """(A, B) of V(th) = A I + B J (SE(2) left Jacobian), with the series near 0."""
    if abs(th) < 1e-4:
        return 1.0 - th * th / 6.0, 0.5 * th - th**3 / 24.0
    return math.sin(th) / th, (1.0 - math.cos(th)) / th


class RightInvariantEKF(ExtendedKalmanFilter):
    """filterpy's ExtendedKalmanFilter with a right-invariant error and a retraction.

    ``x`` holds the estimate in the Cartesian layout of the plain filter ([x, y, th,
    target...]); ``P`` the covariance of the right-invariant error xi (module
    docstring). :meth:`predict_invariant` and :meth:`update_invariant` replace
    filterpy's additive ``predict``/``update``; ``F``, ``Q``, ``K``, ``S``, ``SI``, ``y``
    and ``z`` are kept as filterpy names them, for inspection.

    Args:
      dim_x: 7 (cv target) or 8 (ctrv target).
      vectors: indices of the world-frame vector coordinates, in (x, y) pairs.
      ctrv_heading: index of the ctrv target heading (relative error), or None.
    """

    def __init__(self, dim_x: int, vectors: tuple[int, ...], ctrv_heading: int | None):
        super().__init__(dim_x=dim_x, dim_z=2)
        self.vectors = vectors
        self.ctrv_heading = ctrv_heading
        self.x = np.zeros(dim_x)

    def retract(self, delta: np.ndarray) -> None:
        """X_hat <- exp(delta) X_hat, ``delta`` in xi coordinates (n,)."""
        x = self.x
        dth = float(delta[ROTATION])
        c, s = math.cos(dth), math.sin(dth)
        a, b = _v_matrix(dth)
        v = self.vectors
        for i in range(0, len(v), 2):
            ix, iy = v[i], v[i + 1]
            px, py = x[ix], x[iy]
            ex, ey = delta[ix], delta[iy]
            x[ix] = c * px - s * py + a * ex - b * ey
            x[iy] = s * px + c * py + b * ex + a * ey
        x[ROTATION] = wrap_angle(x[ROTATION] + dth)
        if self.ctrv_heading is not None:
            h = self.ctrv_heading
            x[h] = wrap_angle(x[h] + dth + delta[h])
            x[h + 1] += delta[h + 1]
            x[h + 2] += delta[h + 2]

    def predict_invariant(self, s: np.ndarray, m: np.ndarray) -> None:
        """P <- S + second-order noise of M (the mean is moved by the caller).

        Args:
          s: (n, n) F P F^T, the error covariance carried through the step's dynamics.
          m: (n, n) the step's noise covariance in xi coordinates.
        """
        self.Q = second_order_noise(s, m, rotation=ROTATION, vectors=self.vectors)
        p = s + self.Q
        self.P = 0.5 * (p + p.T)
        self.x_prior = self.x.copy()
        self.P_prior = self.P

    def update_invariant(self, z: np.ndarray, hx: np.ndarray, h: np.ndarray,
                         r: np.ndarray, gate: float) -> tuple[bool, float]:
        """Gate, then the Joseph-form update and the retraction. Returns (accepted, NIS).

        Args:
          z, hx: (2,) measurement and its prediction; the bearing residual is wrapped.
          h: (2, n) Jacobian of h with respect to xi.
          r: (2, 2) measurement noise.
          gate: chi-square threshold on y^T S^-1 y.
        """
        y = z - hx
        y[1] = wrap_angle(y[1])
        p = self.P
        pht = p @ h.T
        s = h @ pht + r
        det = s[0, 0] * s[1, 1] - s[0, 1] * s[1, 0]
        si = np.array([[s[1, 1], -s[0, 1]], [-s[1, 0], s[0, 0]]]) / det
        nis = float(y @ si @ y)
        if not nis <= gate:
            return False, nis
        k = pht @ si
        # (I - K H) P (I - K H)^T + K R K^T, expanded (the same matrix, no n x n products
        # with I - K H): P - K (H P) - (P H^T) K^T + K S K^T.
        kpt = k @ pht.T
        p = p - kpt - kpt.T + k @ s @ k.T
        self.P = 0.5 * (p + p.T)
        self.y, self.S, self.SI, self.K, self.z = y, s, si, k, z.copy()
        self.retract(k @ y)
        self.x_post = self.x.copy()
        self.P_post = self.P
        return True, nis


class InvariantEstimator:
    """Robot pose and target state in one right-invariant EKF, built once from the scenario.

    The same interface as :class:`tracker.estimation.ekf.JointEstimator` (``x``, ``P``,
    ``predict``, ``update``, ``errors``, counters), with ``P`` and ``errors`` in the
    filter's own coordinates (module docstring) and :meth:`cartesian_cov` for plots.

    Args:
      scenario: the resolved scenario (estimation, odometry, sensor, robot blocks).
      robot0, target0: true initial poses; the initial estimate is drawn from them with
        the configured initial sigmas, in Cartesian coordinates, exactly as the plain
        filter draws it (same stream, same numbers), and the prior covariance is that
        Cartesian one mapped to xi to first order.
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
        self._vectors = (0, 1, 3, 4) if self.ctrv else (0, 1, 3, 4, 5, 6)

        # The prior: the same draw as the plain EKF's (same seed, same start).
        x0, sig = initial_estimate(scenario, robot0, target0, target_speed0_mps, rng)
        ts = est.init_target_vel_sigma_mps

        self._accel = est.target_accel_sigma_mps2
        self._yaw_accel = est.target_turn_accel_sigma_radps2
        self._q_cv = cv_process_noise(self._dt, self._accel) if not self.ctrv else None
        self._f = RightInvariantEKF(n, self._vectors, 5 if self.ctrv else None)
        self._f.x = x0
        self._f.R = self._R
        t = self._cartesian_to_xi(x0)
        self._f.P = t @ np.diag(sig**2) @ t.T
        self._init_vel_sigma = ts
        self._reinit_after = est.reinit_after_rejections
        self._consecutive_rejections = 0
        self.n_accepted = 0
        self.n_rejected = 0
        self.n_reinitialised = 0
        self.n_landmark_accepted = 0
        self.n_landmark_rejected = 0
        self._kept: list[np.ndarray] = []

    # -- coordinates ----------------------------------------------------------------

    def _cartesian_to_xi(self, x: np.ndarray) -> np.ndarray:
        """T (n, n): xi = T delta to first order, delta the Cartesian error (truth - est).

        delta x_i = xi_i + xi_th J x_i for each vector, so xi_i = delta x_i - delta th J x_i,
        J x = (-y, x); ctrv: e_thT = delta th_T - delta th.
        """
        n = self.dim_x
        t = np.eye(n)
        v = self._vectors
        for i in range(0, len(v), 2):
            ix, iy = v[i], v[i + 1]
            t[ix, ROTATION] = x[iy]
            t[iy, ROTATION] = -x[ix]
        if self.ctrv:
            t[5, ROTATION] = -1.0
        return t

    def cartesian_cov(self) -> np.ndarray:
        """The first-order Cartesian covariance of [x, y, th, target...] (n, n).

        delta = T^-1 xi, T^-1 = I with the rotation column negated off the diagonal.
        """
        t_inv = 2.0 * np.eye(self.dim_x) - self._cartesian_to_xi(self._f.x)
        return t_inv @ self._f.P @ t_inv.T

    # -- state access ----------------------------------------------------------------

    def covariance_finite(self) -> bool:
        return bool(np.isfinite(self._f.P).all())

    def keep_covariance_row(self) -> None:
        """Keep this instant's P for :meth:`covariance_rows` (a reference: every predict,
        update and restart makes a new array)."""
        self._kept.append(self._f.P)

    def covariance_rows(self, start: int = 0, stop: int | None = None) -> np.ndarray:
        """The kept covariances of rows ``start:stop`` (n, dim_x, dim_x), in the filter's
        error coordinates."""
        kept = self._kept[start:stop]
        if not kept:
            return np.empty((0, self.dim_x, self.dim_x))
        return np.array(kept)

    def estimate_rows(self, x_rows: np.ndarray, p_rows: np.ndarray, robot: np.ndarray,
                      target: np.ndarray, speed_mps: np.ndarray, turn_rate_radps: np.ndarray
                      ) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """A run's estimate columns and errors, all rows at once.

        As :meth:`tracker.estimation.ekf.JointEstimator.estimate_rows`, except that the
        errors are xi = log(X X_hat^-1) (the coordinates of ``p_rows``, so NEES is the
        filter's own) and the covariance columns, the relative robot-target one
        included, are the first-order Cartesian map of ``p_rows`` (:meth:`cartesian_cov`).

        Args:
          x_rows: (n, dim_x) states; p_rows: (n, dim_x, dim_x) covariances of xi.
          robot, target: (n, 3) true poses [x_m, y_m, theta_rad].
          speed_mps, turn_rate_radps: (n,) the target's true speed and turn rate.
        """
        x = x_rows
        n = x.shape[0]
        if self.ctrv:
            vx, vy = x[:, 6] * np.cos(x[:, 5]), x[:, 6] * np.sin(x[:, 5])
            truth = np.column_stack([robot, target[:, :3], speed_mps, turn_rate_radps])
        else:
            vx, vy = x[:, 5], x[:, 6]
            truth = np.column_stack([robot, target[:, :2], speed_mps * np.cos(target[:, 2]),
                                     speed_mps * np.sin(target[:, 2])])
        dth = (truth[:, 2] - x[:, 2] + math.pi) % (2.0 * math.pi) - math.pi
        c, s = np.cos(dth), np.sin(dth)
        a, b = _v_coeffs(dth)
        d = a * a + b * b
        err = np.empty_like(x)
        v = self._vectors
        t_inv = np.broadcast_to(np.eye(self.dim_x), (n, self.dim_x, self.dim_x)).copy()
        for i in range(0, len(v), 2):
            ix, iy = v[i], v[i + 1]
            ex = truth[:, ix] - (c * x[:, ix] - s * x[:, iy])
            ey = truth[:, iy] - (s * x[:, ix] + c * x[:, iy])
            err[:, ix] = (a * ex + b * ey) / d
            err[:, iy] = (-b * ex + a * ey) / d
            t_inv[:, ix, ROTATION], t_inv[:, iy, ROTATION] = -x[:, iy], x[:, ix]
        err[:, ROTATION] = dth
        if self.ctrv:
            err[:, 5] = (truth[:, 5] - x[:, 5] - dth + math.pi) % (2.0 * math.pi) - math.pi
            err[:, 6:] = truth[:, 6:] - x[:, 6:]
            t_inv[:, 5, ROTATION] = 1.0
        p = t_inv @ p_rows @ t_inv.transpose(0, 2, 1)
        columns = {
            "est_robot_x_m": x[:, 0], "est_robot_y_m": x[:, 1], "est_robot_theta_rad": x[:, 2],
            "est_target_x_m": x[:, 3], "est_target_y_m": x[:, 4],
            "est_target_vx_mps": vx, "est_target_vy_mps": vy,
            "est_robot_cov_xx_m2": p[:, 0, 0], "est_robot_cov_xy_m2": p[:, 0, 1],
            "est_robot_cov_yy_m2": p[:, 1, 1], "est_robot_cov_thth_rad2": p[:, 2, 2],
            "est_target_cov_xx_m2": p[:, 3, 3], "est_target_cov_xy_m2": p[:, 3, 4],
            "est_target_cov_yy_m2": p[:, 4, 4],
            "est_rel_cov_xx_m2": p[:, 3, 3] + p[:, 0, 0] - 2.0 * p[:, 3, 0],
            "est_rel_cov_xy_m2": p[:, 3, 4] + p[:, 0, 1] - p[:, 3, 1] - p[:, 0, 4],
            "est_rel_cov_yy_m2": p[:, 4, 4] + p[:, 1, 1] - 2.0 * p[:, 4, 1],
        }
        return columns, err

    @property
    def x(self) -> np.ndarray:
        return self._f.x

    @property
    def P(self) -> np.ndarray:
        return self._f.P

    def target_velocity(self) -> tuple[float, float]:
        x = self._f.x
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

    def errors(self, robot: Pose2D, target_truth: np.ndarray) -> np.ndarray:
        """xi = log(X X_hat^-1): the true state in the filter's error coordinates, (n,)."""
        x = self._f.x
        dth = wrap_angle(robot.theta_rad - x[2])
        c, s = math.cos(dth), math.sin(dth)
        a, b = _v_matrix(dth)
        d = a * a + b * b
        truth = np.empty(self.dim_x)
        truth[0], truth[1], truth[2] = robot.x_m, robot.y_m, robot.theta_rad
        truth[3:] = target_truth
        e = np.empty(self.dim_x)
        v = self._vectors
        for i in range(0, len(v), 2):
            ix, iy = v[i], v[i + 1]
            # e = x - R(dth) x_hat, then xi = V^-1 e, V^-1 = (A I - B J) / (A^2 + B^2)
            ex = truth[ix] - (c * x[ix] - s * x[iy])
            ey = truth[iy] - (s * x[ix] + c * x[iy])
            e[ix] = (a * ex + b * ey) / d
            e[iy] = (-b * ex + a * ey) / d
        e[ROTATION] = dth
        if self.ctrv:
            e[5] = wrap_angle(truth[5] - x[5] - dth)
            e[6] = truth[6] - x[6]
            e[7] = truth[7] - x[7]
        return e

    # -- predict --------------------------------------------------------------------

    def predict(self, d_left_m: float, d_right_m: float, k_scale: float = 1.0) -> None:
        """Propagate with one step of wheel travel; ``k_scale`` inflates the wheel noise."""
        f = self._f
        x, p, dt, b = f.x, f.P, self._dt, self._b
        n = self.dim_x
        # mean: the midpoint odometry step and the target model
        ds = 0.5 * (d_right_m + d_left_m)
        dth = (d_right_m - d_left_m) / b
        thm = x[2] + 0.5 * dth
        x[0] += ds * math.cos(thm)
        x[1] += ds * math.sin(thm)
        x[2] = wrap_angle(x[2] + dth)
        if self.ctrv:
            fj = np.eye(n)
            fj[3:, 3:] = ctrv_jacobian(x[3:], dt)
            q_target = ctrv_process_noise(x[3:], dt, self._accel, self._yaw_accel)
            x[3:] = ctrv_step(x[3:], dt)
            s = fj @ p @ fj.T
        else:
            x[3] += dt * x[5]
            x[4] += dt * x[6]
            q_target = self._q_cv
            s = p.copy()  # F = I + dt (position <- velocity), written as row and column ops
            s[3:5, :] += dt * s[5:7, :]
            s[:, 3:5] += dt * s[:, 5:7]
        f.F = None  # the dynamics are applied in place above (F is not formed for cv)
        # noise: body twist error of the wheel travel, mapped by Ad_{X_hat'} (robot rows:
        # the SE(2) adjoint; each world vector x_i gets -n_th J x_i; ctrv heading -n_th)
        qb = twist_noise(d_left_m, d_right_m, wheelbase_m=b,
                             k_left_m=self._k[0] * k_scale, k_right_m=self._k[1] * k_scale)
        g = np.zeros((n, 3))
        c, sn = math.cos(x[2]), math.sin(x[2])
        g[0, 0], g[0, 1], g[1, 0], g[1, 1] = c, -sn, sn, c
        g[0, 2], g[1, 2], g[2, 2] = x[1], -x[0], 1.0
        g[3, 2], g[4, 2] = x[4], -x[3]
        if self.ctrv:
            g[5, 2] = -1.0
        else:
            g[5, 2], g[6, 2] = x[6], -x[5]
        m = g @ qb @ g.T
        m[3:, 3:] += q_target
        f.predict_invariant(s, m)

    # -- update ---------------------------------------------------------------------

    def _jacobian(self, point_xy) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """h (2,), H (2, n) with respect to xi, and the second-order terms of the mean
        (2,) and of S (2, 2), to the target (None) or a landmark.

        The second-order term (Gelb's truncated second-order filter): with H2_i the
        Hessian of measurement i in xi, the predicted measurement gains 1/2 tr(H2_i P)
        and S gains 1/2 tr(H2_i P H2_j P). It matters at close range, where a first-order
        bearing update would turn the relative-position uncertainty into a confident (and
        wrong) heading correction. The Hessian is taken over the whole error, not over
        the line of sight's translation part alone: for the target, d = R(xi_th) d_hat +
        V(xi_th) (xi_T - xi_p), so to second order

            d = d_hat + xi_th J d_hat + e - xi_th^2 / 2 d_hat + xi_th / 2 J e,
            e = xi_T - xi_p,

        and H2_i = G^T Hd_i G + sum_k (dh_i/dd_k) B_k, with G = dd/dxi, Hd_i the Hessians
        of range and bearing in d (Hd_r = (I - u u^T)/r) and B_k the Hessians of d's
        components. The rotation's terms are not negligible: once world-frame bearings
        observe the heading, e carries -xi_th J d_hat (the Cartesian relative error is
        small, e and xi_th are not), and Hd_r on cov(e) alone predicted a range bias of
        tenths of a metre and a range variance several times the truth (the test
        checks both against a Monte Carlo of the exact h). For a landmark, d = l -
        R(xi_th) p_hat - V(xi_th) xi_p, the same with p_hat and xi_p.
        """
        x = self._f.x
        n = self.dim_x
        h = np.zeros((2, n))
        if point_xy is None:
            dx, dy = x[3] - x[0], x[4] - x[1]
        else:
            dx, dy = point_xy[0] - x[0], point_xy[1] - x[1]
        r2 = dx * dx + dy * dy
        r = math.sqrt(r2)
        psi = math.atan2(dy, dx)
        hx = np.array([r, wrap_angle(psi - x[2]) if self._robot_frame else psi])
        # range: d^T delta d / r; bearing: (J d)^T delta d / r^2 (- xi_th, robot frame)
        h[0, 0], h[0, 1] = -dx / r, -dy / r
        h[1, 0], h[1, 1] = dy / r2, -dx / r2
        if point_xy is None:
            h[0, 3], h[0, 4] = dx / r, dy / r
            h[1, 3], h[1, 4] = -dy / r2, dx / r2
            h[1, 2] = 0.0 if self._robot_frame else 1.0
        else:
            # delta d = -(xi_p + xi_th J p): J p = (-y, x)
            px, py = x[0], x[1]
            h[0, 2] = -(dx * -py + dy * px) / r
            h[1, 2] = -(dx * px + dy * py) / r2 - (1.0 if self._robot_frame else 0.0)
        # Second order: d = d_hat + G xi + 1/2 [xi^T B_k xi]_k + ..., so each measurement
        # has the Hessian H2_i = G^T Hg_i G + sum_k dg_i/dd_k B_k in xi (module docstring).
        g = np.zeros((2, n))
        b_x, b_y = np.zeros((n, n)), np.zeros((n, n))
        if point_xy is None:  # d = R(xi_th) d_hat + V(xi_th) (xi_T - xi_p) - d_hat
            g[0, 0] = g[1, 1] = -1.0
            g[0, 3] = g[1, 4] = 1.0
            g[0, 2], g[1, 2] = -dy, dx  # J d
            b_x[2, 2], b_y[2, 2] = -dx, -dy  # -xi_th^2 / 2 d
            # + xi_th / 2 J (xi_T - xi_p), J e = (-e_y, e_x)
            b_x[2, 4] = b_x[4, 2] = -0.5
            b_x[2, 1] = b_x[1, 2] = 0.5
            b_y[2, 3] = b_y[3, 2] = 0.5
            b_y[2, 0] = b_y[0, 2] = -0.5
        else:  # d = l - R(xi_th) p_hat - V(xi_th) xi_p
            px, py = x[0], x[1]
            g[0, 0] = g[1, 1] = -1.0
            g[0, 2], g[1, 2] = py, -px  # -J p
            b_x[2, 2], b_y[2, 2] = px, py  # + xi_th^2 / 2 p
            # - xi_th / 2 J xi_p
            b_x[2, 1] = b_x[1, 2] = 0.5
            b_y[2, 0] = b_y[0, 2] = -0.5
        r3, r4 = r2 * r, r2 * r2
        hess_d = (np.array([[dy * dy, -dx * dy], [-dx * dy, dx * dx]]) / r3,
                  np.array([[2 * dx * dy, dy * dy - dx * dx],
                            [dy * dy - dx * dx, -2 * dx * dy]]) / r4)
        grad_d = ((dx / r, dy / r), (-dy / r2, dx / r2))
        p = self._f.P
        hp = [(g.T @ hess_d[i] @ g + grad_d[i][0] * b_x + grad_d[i][1] * b_y) @ p
              for i in range(2)]
        mean = 0.5 * np.array([np.trace(hp[0]), np.trace(hp[1])])
        extra = np.empty((2, 2))
        for i in range(2):
            for j in range(2):
                extra[i, j] = 0.5 * float(np.sum(hp[i] * hp[j].T))  # 1/2 tr(Hi P Hj P)
        return hx, h, mean, extra

    def reinitialise_target(self, z: np.ndarray) -> None:
        """Restart a lost target track from one range/bearing observation.

        As :meth:`tracker.estimation.ekf.JointEstimator.reinitialise_target`, in xi
        coordinates: the new target position is p + r u(phi), phi = th + beta (robot
        frame) or psi; to first order its error is xi_p + J_z dz for robot-frame
        bearings (the robot's rotation error cancels) and xi_p - r xi_th J u + J_z dz for
        world-frame ones; the velocity (and ctrv heading, speed, turn rate) restart from
        the wide prior, independent of the rest.
        """
        f = self._f
        x, p = f.x, f.P
        r, bz = float(z[0]), float(z[1])
        phi = x[2] + bz if self._robot_frame else bz
        c, s = math.cos(phi), math.sin(phi)
        n = self.dim_x
        lin = np.zeros((n, 3))  # new error = lin @ xi_robot + independent terms
        lin[:3, :3] = np.eye(3)
        lin[3, 0] = lin[4, 1] = 1.0
        if not self._robot_frame:
            lin[3, 2], lin[4, 2] = r * s, -r * c  # -r J u = r (sin, -cos)
        j_z = np.array([[c, -r * s], [s, r * c]])
        new_p = lin @ p[:3, :3] @ lin.T
        new_p[3:5, 3:5] += j_z @ self._R @ j_z.T
        sv = self._init_vel_sigma
        x[3], x[4] = x[0] + r * c, x[1] + r * s
        if self.ctrv:
            # heading along the line of sight, wide prior; error relative to xi_th
            x[5], x[6], x[7] = wrap_angle(phi), 0.0, 0.0
            lin_h = np.zeros(3)
            lin_h[2] = -1.0
            new_p[5, :] = new_p[:, 5] = 0.0
            new_p[5, :3] = new_p[:3, 5] = lin_h @ p[:3, :3]
            new_p[5, 3:5] = new_p[3:5, 5] = lin[3:5] @ p[:3, :3] @ lin_h
            new_p[5, 5] = (math.pi / 2) ** 2 + p[2, 2]
            new_p[6, 6], new_p[7, 7] = sv**2, 0.3**2
        else:
            x[5] = x[6] = 0.0
            new_p[5, 5] = new_p[6, 6] = sv**2
        f.P = 0.5 * (new_p + new_p.T)
        self._consecutive_rejections = 0
        self.n_reinitialised += 1

    def update(self, obs: Observation) -> tuple[bool, float]:
        """Gate and apply one observation; returns (accepted, NIS before the update)."""
        z = np.array([obs.range_m, obs.bearing_rad])
        point = None if obs.landmark is None else self._landmarks[obs.landmark]
        hx, h, mean, extra = self._jacobian(point)
        ok, nis = self._f.update_invariant(z, hx + mean, h, self._R + extra, self.gate)
        if obs.landmark is None:
            if ok:
                self.n_accepted += 1
                self._consecutive_rejections = 0
            else:
                self.n_rejected += 1
                self._consecutive_rejections += 1
                if 0 < self._reinit_after <= self._consecutive_rejections:
                    self.reinitialise_target(z)
        elif ok:
            self.n_landmark_accepted += 1
        else:
            self.n_landmark_rejected += 1
        return ok, nis
