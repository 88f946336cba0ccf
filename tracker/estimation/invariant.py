"""The consistent filter: a right-invariant EKF with second-order odometry propagation.

``estimation.filter = "invariant_ekf"`` (the default; ``"ekf"`` is the plain joint EKF of
:mod:`tracker.estimation.ekf`, kept for the seed and for side-by-side studies).

Why the plain EKF lies here
---------------------------
Range and bearing to a target that itself moves are unchanged if the whole scene
(robot, target, target velocity) is translated, and, with robot-frame bearings, if it
is rotated about any point: three directions of the joint state nothing observes
(two with world-frame bearings). The plain EKF linearises the bearing at the current
estimate, H = [..., dy/r^2, -dx/r^2, -1, -dy/r^2, dx/r^2, ...], and that estimate
moves between updates, so the H of successive updates span a rotation direction that
no single true H contains: the filter "observes" the unobservable rotation and its
robot heading (and with it the position) shrinks below the truth. Huang, Mourikis &
Roumeliotis (2008, 2010) show this for EKF-SLAM and repair it by freezing the
linearisation points (FEJ) or projecting H (OC-EKF). Barrau & Bonnabel ("An
EKF-SLAM algorithm with consistency properties", 2015; "The invariant extended
Kalman filter as a stable observer", 2017) repair it by choosing error coordinates in
which the unobservable directions do not depend on the estimate at all. We use
theirs: no bookkeeping of first estimates, and exact for the target's CV motion.

The state as a group, and its error
-----------------------------------
X = (R(th), p, p_T, v_T): the robot pose and the target's position and velocity as
world-frame vectors, an element of SE_3(2) = SO(2) x| R^6 with
(R1, x1_i)(R2, x2_i) = (R1 R2, x1_i + R1 x2_i). The right-invariant error is

    eta = X X_hat^-1 = exp(xi),   xi = (xi_p, xi_th, xi_T, xi_v)  laid out as the state,
    so  th = th_hat + xi_th,  x_i = R(xi_th) x_hat_i + V(xi_th) xi_i  for each vector,

with V the SE(2) left Jacobian (V(0) = I). ``P`` is the covariance of xi; NEES and the
3-dof coverage this project reports for this filter are in these coordinates
(:meth:`InvariantEstimator.errors`); :meth:`InvariantEstimator.cartesian_cov` maps
``P`` to first-order Cartesian (x, y, th, ...) for the ellipses the sinks draw.

For ``target_model = "ctrv"`` the target is (p_T, th_T, v, w): p_T a vector as above;
the heading error is taken relative to the robot's rotation error,
e_thT = th_T - th_T_hat - xi_th, and v, w are plain differences.

Propagation (why it is estimate-free)
-------------------------------------
Odometry is right multiplication by the body increment U of the wheel travel,
X' = X U exp(n), X_hat' = X_hat U, so eta' = eta exp(Ad_{X_hat'} n): with no noise the
error does not move, F = I on the robot block, whatever the estimate. The CV target,
p_T' = p_T + dt v_T, gives xi_T' = xi_T + dt xi_v exactly (group-affine dynamics): F
is the same constant matrix along any trajectory, and F maps the unobservable
directions (a common translation xi_p = xi_T = c; a rotation about the world origin,
xi_th = 1) onto themselves. In the measurement Jacobians below the rotation
direction has coefficient exactly 0 for robot-frame bearings and the translation
direction 0 for every target observation, at any estimate. Hence the unobservable
subspace of the linearised filter is the system's, and the filter cannot gain
information along it. (ctrv: d p_T'/d th_T depends on the estimate, but the robot's
rotation error drops out of the target rows because e_thT is relative, so the
rotation direction is still preserved.)

Second order in the odometry step
---------------------------------
With no absolute reference the robot block is dead reckoning, whose along-track error
is second order (:mod:`tracker.models.se2`): a first-order robot block cannot be
honest there. With m = Ad_{X_hat'} n ~ N(0, M) and the accumulated error a = F xi ~
N(0, S),

    xi' = log(exp(a) exp(m)) = a + m + 1/2 ad_a m + 1/12 ad_a^2 m + 1/12 ad_m^2 a + ...,
    P'  = S + M + 1/4 E[ad_a M ad_a^T] + 1/12 (E[ad_a^2] M + M E[ad_a^2]^T)
            + 1/12 (E[ad_m^2] S + S E[ad_m^2]^T),

in closed form by :func:`tracker.models.se2.second_order_noise` over the whole joint
state (the rotation acts on every world vector, so heading noise spreads into the
target's coordinates too). The target's white-acceleration noise enters the same way.

Updates
-------
z = (range, bearing) to the target, h = (|d|, atan2(d) [- th]), d = p_T - p. To first
order in xi, delta d = xi_th J d + xi_T - xi_p (J the 90-degree rotation), so

    H_range   = [-d^T/r, 0, d^T/r, 0],
    H_bearing = [(J d)^T / r^2 on -xi_p and +xi_T; 1 on xi_th for world-frame bearings,
                 0 for robot-frame ones]

(to a known landmark l, d = l - p: delta d = -(xi_p + xi_th J p)). Gate and update as
the plain EKF (chi-square gate on y^T S^-1 y, Joseph-form covariance, 2x2 inverses in
closed form); the correction delta = K y is applied on the group,
X_hat <- exp(delta) X_hat (the retraction), not added to the Cartesian state.

Robot-frame bearings to a cv target without landmarks
-----------------------------------------------------
There nothing observes the robot's heading, whose error grows to about a radian, and in xi
the target's coordinates are turned by it about the world origin: the sensor sees them
through a rotation by about xi_th / 2 that the linearised update cannot follow, and the
filter was pessimistic on the target (NEES 3.12 of 4 over 100 trials). That configuration
(the default sensor) takes the target's errors in the robot's estimated axes instead
(:mod:`tracker.estimation.aligned`, chosen by :func:`tracker.estimation.aligned.make_estimator`);
every other configuration keeps xi.

Only this module and :mod:`tracker.estimation.ekf` import filterpy.
"""

from __future__ import annotations

import math

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from scipy.stats import chi2

from tracker.core.scenario import Scenario
from tracker.core.state import Pose2D, wrap_angle
from tracker.estimation import kernels
from tracker.estimation.consistency import relative_covariance, rotate_to_body
from tracker.estimation.ekf import (
    ctrv_jacobian,
    ctrv_process_noise,
    ctrv_step,
    cv_process_noise,
    initial_estimate,
    measurement_noise,
)
from tracker.estimation.memory import ErrorMemory
from tracker.models import se2
from tracker.models.sensing import Observation

ROTATION = 2  # index of xi_th in the state layout


def _v_matrix(th: float) -> tuple[float, float]:
    """(A, B) of V(th) = A I + B J (SE(2) left Jacobian), with the series near 0."""
    if abs(th) < 1e-4:
        return 1.0 - th * th / 6.0, 0.5 * th - th**3 / 24.0
    return math.sin(th) / th, (1.0 - math.cos(th)) / th


def wheel_noise_columns(d_left_m: float, d_right_m: float, b: float,
                        k: tuple[float, float], k_scale: float) -> tuple[float, ...]:
    """The body-translation columns of one step's twist noise per wheel (the G of
    :func:`tracker.models.se2.twist_noise`, each column times its wheel's sd), and the
    sds: (g0r, g1r, g0l, g1l, wr, wl); ``k`` = (k_left, k_right). The heading's are
    wr / b and -wl / b. (:func:`tracker.estimation.kernels.cv_predict` writes the same
    expressions out compiled.)"""
    ds = 0.5 * (d_right_m + d_left_m)
    h = 0.5 * (d_right_m - d_left_m) / b
    ch, sh = math.cos(h), math.sin(h)
    a = ds / (2.0 * b)
    tr0, tr1 = 0.5 * ch - a * sh, 0.5 * sh + a * ch
    tl0, tl1 = 0.5 * ch + a * sh, 0.5 * sh - a * ch
    c2, s2 = math.cos(2.0 * h), math.sin(2.0 * h)
    wr = math.sqrt(k[1] * k_scale * abs(d_right_m))
    wl = math.sqrt(k[0] * k_scale * abs(d_left_m))
    return ((c2 * tr0 + s2 * tr1) * wr, (-s2 * tr0 + c2 * tr1) * wr,
            (c2 * tl0 + s2 * tl1) * wl, (-s2 * tl0 + c2 * tl1) * wl, wr, wl)


def _frozen_view(buf: np.ndarray, row: int, n: int) -> np.ndarray:
    """Row ``row`` of the covariance history as a read-only (n, n) view."""
    a = buf[row].reshape(n, n)
    a.flags.writeable = False
    return a


class RightInvariantEKF(ExtendedKalmanFilter):
    """filterpy's ExtendedKalmanFilter with a right-invariant error and a retraction.

    ``x`` holds the estimate in the Cartesian layout of the plain filter ([x, y, th,
    target...]); ``P`` the covariance of the right-invariant error xi (module
    docstring). :meth:`predict_cv`, :meth:`predict_invariant` and :meth:`update_invariant`
    replace filterpy's additive ``predict``/``update``; ``x`` and ``P`` (and ``P_prior``,
    ``P_post``) are valid after each of them, as filterpy names them.

    Args:
      dim_x: 7 (cv target) or 8 (ctrv target).
      vectors: indices of the world-frame vector coordinates, in (x, y) pairs.
      ctrv_heading: index of the ctrv target heading (relative error), or None.
    """

    # The covariance lives in a history of rows (``_buf``, n * n floats each): every
    # predict, accepted update or assignment writes a new row and never changes an old
    # one, so the compiled kernels (:mod:`tracker.estimation.kernels`) read the current
    # row and write the next in one call, the recorder keeps a row by its index (no copy
    # a step), and ``P`` (a read-only view of the current row, formed when read) stays
    # what it was when read. ``x`` is moved in place.

    _INITIAL_ROWS = 1024

    def __init__(self, dim_x: int, vectors: tuple[int, ...], ctrv_heading: int | None):
        self._buf = np.empty((self._INITIAL_ROWS, dim_x * dim_x))
        self._next = 0  # the first unwritten row
        self._row = self._prior_row = self._post_row = -1
        self._p_array = None  # the view of row _row, once formed
        self.kept: list[int] = []  # rows kept for the recorder (renumbered by _grow)
        self._n = dim_x
        super().__init__(dim_x=dim_x, dim_z=2)
        self.vectors = vectors
        self.ctrv_heading = ctrv_heading
        self._vector_index = np.array(vectors, dtype=np.int64)
        self._heading_index = -1 if ctrv_heading is None else ctrv_heading
        self.x = np.zeros(dim_x)
        self._operator = se2.second_order_operator(dim_x, ROTATION, tuple(vectors))

    def _grow(self) -> None:
        """Room for new rows: the rows nothing refers to any more (neither kept by
        :attr:`kept` nor the current, prior or posterior one: a predict's row that an
        update superseded) are dropped, into a buffer of the same size if the rest fills
        at most half of it, of twice the size otherwise; every index is renumbered.
        (Views of old rows keep the old buffer alive, unchanged.)"""
        refs = (self._row, self._prior_row, self._post_row)
        live = np.unique(np.array([*self.kept, *(i for i in refs if i >= 0)], dtype=np.int64))
        r = self._buf.shape[0]
        grown = np.empty((r if 2 * live.size <= r else 2 * r, self._buf.shape[1]))
        grown[:live.size] = self._buf[live]
        where = np.full(r, -1, dtype=np.int64)
        where[live] = np.arange(live.size)
        if self.kept:
            self.kept = where[np.array(self.kept, dtype=np.int64)].tolist()
        self._row, self._prior_row, self._post_row = (int(where[i]) if i >= 0 else -1
                                                      for i in refs)
        self._next = int(live.size)
        self._buf = grown
        self._p_array = None

    def _new_row(self) -> int:
        """The index of a fresh row of ``_buf``."""
        if self._next == self._buf.shape[0]:
            self._grow()
        r = self._next
        self._next = r + 1
        return r

    def _write_row(self, value) -> int:
        a = np.asarray(value, dtype=float)
        r = self._new_row()
        self._buf[r] = a.reshape(-1)
        return r

    @property
    def P(self) -> np.ndarray:
        """(n, n) the covariance of xi, read-only (assign a new array to change it)."""
        a = self._p_array
        if a is None:
            a = self._p_array = _frozen_view(self._buf, self._row, self._n)
        return a

    @P.setter
    def P(self, value) -> None:
        self._row = self._write_row(value)
        self._p_array = None

    @property
    def P_prior(self) -> np.ndarray:
        return _frozen_view(self._buf, self._prior_row, self._n)

    @P_prior.setter
    def P_prior(self, value) -> None:
        self._prior_row = self._write_row(value)

    @property
    def P_post(self) -> np.ndarray:
        return _frozen_view(self._buf, self._post_row, self._n)

    @P_post.setter
    def P_post(self, value) -> None:
        self._post_row = self._write_row(value)

    def covariance_history(self, rows) -> np.ndarray:
        """The covariances of the given history rows (len(rows), n, n), a copy."""
        return self._buf[rows].reshape(len(rows), self._n, self._n)

    def covariance_row_finite(self) -> bool:
        return bool(np.isfinite(self._buf[self._row]).all())

    def retract(self, delta) -> None:
        """X_hat <- exp(delta) X_hat in place, ``delta`` in xi coordinates (n,)."""
        kernels.retract(self.x, np.asarray(delta, dtype=float), self._vector_index,
                        self._heading_index)

    def predict_cv(self, cfg: np.ndarray, d_left_m: float, d_right_m: float,
                   k_scale: float) -> bool:
        """The cv predict of mean and covariance (:func:`kernels.cv_predict`, whose
        docstring gives the algebra). Returns whether P is still finite."""
        if self._next == self._buf.shape[0]:  # (_new_row, inline: this runs every step)
            self._grow()
        dst = self._next
        self._next = dst + 1
        finite = kernels.cv_predict(self.x, self._buf, self._row, dst, cfg, d_left_m,
                                    d_right_m, k_scale)
        self._row = self._prior_row = dst
        self._p_array = None
        return finite

    def predict_invariant(self, s: np.ndarray, m: np.ndarray) -> None:
        """P <- S + second-order noise of M (the mean is moved by the caller).

        :func:`tracker.models.se2.second_order_noise` as the operator of
        :func:`tracker.models.se2.second_order_operator`: the bracket once, its signed
        permutation by one ``take`` (the same matrix, a dozen numpy calls instead of
        thirty). (The ctrv predict; the cv one is :meth:`predict_cv`.)

        Args:
          s: (n, n) F P F^T, the error covariance carried through the step's dynamics.
          m: (n, n) the step's noise covariance in xi coordinates.
        """
        flat, c1, c2 = self._operator
        r = ROTATION
        qs = m[:, r, None] * s[:, r, None].T
        inner = s[r, r] * m
        inner += m[r, r] * s
        inner -= qs
        inner -= qs.T
        k = inner.take(flat).reshape(inner.shape)
        k *= c1
        inner *= c2
        p = s + m
        p += k
        p -= inner
        p += p.T
        p *= 0.5
        self.P = p
        self._prior_row = self._row

    def update_invariant(self, ht: np.ndarray, cfg: np.ndarray, point_xy, range_m: float,
                         bearing_rad: float) -> tuple[bool, float]:
        """Gate, then the update and the retraction of one observation; (accepted, NIS).

        :func:`kernels.update`: h and the second-order terms (:func:`kernels.measurement`),
        M = P H^T, S = H M + R + the second-order term as 2 x 2 scalars and its Cholesky
        factor L: NIS = |L^-1 y|^2; then W = M L^-T, the correction W L^-1 y = K y and
        P - W W^T, which is the Joseph form's (I - K H) P (I - K H)^T + K R K^T for this
        (optimal) gain K = M S^-1, exactly symmetric, in three products.

        Args:
          ht: (n, 2) scratch, left holding H^T (H the Jacobian of h in xi).
          cfg: (R_rr, R_bb, gate, 1.0 for robot-frame bearings else 0.0).
          point_xy: a landmark's (x, y), or None for the target.
          range_m, bearing_rad: the observation.
        """
        if self._next == self._buf.shape[0]:
            self._grow()
        dst = self._next  # (taken only if the observation is accepted)
        if point_xy is None:
            ok, nis = kernels.update(self.x, self._buf, self._row, dst, ht, self._vector_index,
                                     self._heading_index, cfg, True, 0.0, 0.0, range_m,
                                     bearing_rad)
        else:
            ok, nis = kernels.update(self.x, self._buf, self._row, dst, ht, self._vector_index,
                                     self._heading_index, cfg, False, point_xy[0], point_xy[1],
                                     range_m, bearing_rad)
        if ok:
            self._next = dst + 1
            self._row = self._post_row = dst
            self._p_array = None
        return ok, nis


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

    _filter_class = RightInvariantEKF  # (a subclass changes the chart: tracker.estimation.aligned)

    def __init__(self, scenario: Scenario, robot0: Pose2D, target0: Pose2D,
                 target_speed0_mps: float, rng: np.random.Generator):
        est = scenario.estimation
        self._dt = scenario.sim.control_dt_s
        self._b = scenario.robot.wheelbase_m
        self._k = (scenario.odometry.k_left_m, scenario.odometry.k_right_m)
        self._robot_frame = scenario.sensor.bearing_frame == "robot"
        self._landmarks = tuple((float(lm.x_m), float(lm.y_m)) for lm in est.landmarks)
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
        self._f = self._filter_class(n, self._vectors, 5 if self.ctrv else None)
        self._eye = np.eye(n)
        # (qa, qb, qc): the cv noise's (position, position), (position, velocity) and
        # (velocity, velocity) entries of each axis
        self._q_cv_entries = ((float(self._q_cv[0, 0]), float(self._q_cv[0, 2]),
                               float(self._q_cv[2, 2])) if self._q_cv is not None else None)
        self._ht = np.zeros((n, 2))  # H^T of the observation being applied
        self._r_diag = (float(self._R[0, 0]), float(self._R[1, 1]))
        # the compiled kernels' constants (tracker.estimation.kernels)
        self._cv_cfg = (np.array([self._b, self._k[0], self._k[1], self._dt,
                                  *self._q_cv_entries]) if not self.ctrv else None)
        self._update_cfg = np.array([*self._r_diag, self.gate,
                                     1.0 if self._robot_frame else 0.0])
        self._finite_row = -1  # the covariance row the last predict checked (of _finite_buf:
        self._finite_buf = None  # the filter renumbers its rows into a new buffer as it grows)
        self._finite = True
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
        # the error transitions, for the model's memory (tracker.estimation.memory): F is
        # the identity on the robot's xi and the cv target's on a cv target
        self.memory = ErrorMemory(n, self._dt, cv=not self.ctrv)
        self.memory.start(self._f.P)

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
        f = self._f
        if f._row == self._finite_row and f._buf is self._finite_buf:  # (the cv predict
            # checked it as it wrote it)
            return self._finite
        return f.covariance_row_finite()

    def keep_covariance_row(self) -> None:
        """Keep this instant's P for :meth:`covariance_rows`: the index of the filter's
        current covariance row (every predict, update and restart writes a new one)."""
        f = self._f
        f.kept.append(f._row)

    def covariance_rows(self, start: int = 0, stop: int | None = None) -> np.ndarray:
        """The kept covariances of rows ``start:stop`` (n, dim_x, dim_x), in the filter's
        error coordinates."""
        kept = self._f.kept[start:stop]
        if not kept:
            return np.empty((0, self.dim_x, self.dim_x))
        return self._f.covariance_history(kept)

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
        a, b = se2._v_coeffs(dth)
        d = a * a + b * b
        err = np.empty_like(x)
        v = self._vectors
        for i in range(0, len(v), 2):
            ix, iy = v[i], v[i + 1]
            ex = truth[:, ix] - (c * x[:, ix] - s * x[:, iy])
            ey = truth[:, iy] - (s * x[:, ix] + c * x[:, iy])
            err[:, ix] = (a * ex + b * ey) / d
            err[:, iy] = (-b * ex + a * ey) / d
        err[:, ROTATION] = dth
        if self.ctrv:
            err[:, 5] = (truth[:, 5] - x[:, 5] - dth + math.pi) % (2.0 * math.pi) - math.pi
            err[:, 6:] = truth[:, 6:] - x[:, 6:]
        # the Cartesian covariance T^-1 P T^-T, the entries the columns read (compiled: the
        # same fma chains as numpy's stacked t_inv @ p_rows @ t_inv^T, a tenth of its cost)
        e = np.empty((n, len(kernels.CARTESIAN_ENTRIES)))
        kernels.cartesian_entries(np.ascontiguousarray(x), np.ascontiguousarray(p_rows),
                                  self._f._vector_index, self._f._heading_index, e)
        (cxx, cxy, cyy, ctt, txx, txy, tyy, tx_rx, tx_ry, rx_ty, ty_ry) = e.T
        columns = {
            "est_robot_x_m": x[:, 0], "est_robot_y_m": x[:, 1], "est_robot_theta_rad": x[:, 2],
            "est_target_x_m": x[:, 3], "est_target_y_m": x[:, 4],
            "est_target_vx_mps": vx, "est_target_vy_mps": vy,
            "est_robot_cov_xx_m2": cxx, "est_robot_cov_xy_m2": cxy,
            "est_robot_cov_yy_m2": cyy, "est_robot_cov_thth_rad2": ctt,
            "est_target_cov_xx_m2": txx, "est_target_cov_xy_m2": txy,
            "est_target_cov_yy_m2": tyy,
            "est_rel_cov_xx_m2": txx + cxx - 2.0 * tx_rx,
            "est_rel_cov_xy_m2": txy + cxy - tx_ry - rx_ty,
            "est_rel_cov_yy_m2": tyy + cyy - 2.0 * ty_ry,
        }
        # q = R(th)^T (p_T - p_R): to first order delta q = R(th_hat)^T (xi_T - xi_p), the
        # rotation error cancels (it turns robot and offset alike), so its covariance is
        # the xi blocks' relative one turned into the robot's axes
        body = rotate_to_body(relative_covariance(p_rows), x[:, 2])
        columns["est_rel_body_cov_xx_m2"] = body[:, 0, 0]
        columns["est_rel_body_cov_xy_m2"] = body[:, 0, 1]
        columns["est_rel_body_cov_yy_m2"] = body[:, 1, 1]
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
        """Propagate with one step of wheel travel; ``k_scale`` inflates the wheel noise.

        The mean moves by the midpoint odometry step and the target model (the same
        floating-point operations as ever). The error covariance: S = F P F^T (two
        products; F constant for cv), the step's noise M = Ad n n^T Ad^T + Q_target with
        n the body-twist error, and P = S + second-order noise of M
        (:meth:`RightInvariantEKF.predict_invariant`). The body noise
        Q_b = G diag(kR |dR|, kL |dL|) G^T (:func:`tracker.models.se2.twist_noise`) has
        rank 2, so Ad Q_b Ad^T = Z Z^T with Z = Ad G diag(kR |dR|, kL |dL|)^(1/2) (n, 2),
        written on floats: Ad's rows are the SE(2) adjoint on the robot and
        -n_th J x_i on each world vector x_i (ctrv heading -n_th).

        The cv target's predict, mean and covariance, is one compiled call
        (:meth:`RightInvariantEKF.predict_cv`, the same expressions as below and as the
        closed-form covariance step described there, which also reports whether P is
        finite); the ctrv one stays here, in numpy.
        """
        f = self._f
        self.memory.steps += 1
        if not self.ctrv:
            self._finite = f.predict_cv(self._cv_cfg, d_left_m, d_right_m, k_scale)
            self._finite_row, self._finite_buf = f._row, f._buf
            return
        x, dt, b = f.x, self._dt, self._b
        # mean: the midpoint odometry step and the target model (on floats: the same
        # operations as on the array's elements, the same bits)
        ds = 0.5 * (d_right_m + d_left_m)
        dth = (d_right_m - d_left_m) / b
        xs = x.tolist()
        thm = xs[2] + 0.5 * dth
        xs[0] += ds * math.cos(thm)
        xs[1] += ds * math.sin(thm)
        xs[2] = wrap_angle(xs[2] + dth)
        x[:3] = xs[:3]
        fj = self._eye.copy()
        fj[3:, 3:] = ctrv_jacobian(x[3:], dt)
        q_target = ctrv_process_noise(x[3:], dt, self._accel, self._yaw_accel)
        x[3:] = ctrv_step(x[3:], dt)
        xs = x.tolist()
        s = np.dot(np.dot(fj, f.P), fj.T)
        self.memory.carry(fj)
        # Z = Ad G sqrt(w): G the twist Jacobian of se2.twist_noise, columns (dR, dL)
        g0r, g1r, g0l, g1l, wr, wl = wheel_noise_columns(d_left_m, d_right_m, b, self._k,
                                                         k_scale)
        gr, gl = wr / b, -wl / b
        c, sn = math.cos(xs[2]), math.sin(xs[2])
        x0, x1, x3, x4 = xs[0], xs[1], xs[3], xs[4]
        rows = [c * g0r - sn * g1r + x1 * gr, c * g0l - sn * g1l + x1 * gl,
                sn * g0r + c * g1r - x0 * gr, sn * g0l + c * g1l - x0 * gl,
                gr, gl, x4 * gr, x4 * gl, -x3 * gr, -x3 * gl, -gr, -gl, 0.0, 0.0, 0.0, 0.0]
        z = np.array(rows).reshape(self.dim_x, 2)
        m = np.dot(z, z.T)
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
        hx0, hx1, (m0, m1, e00, e01, e11) = self._measurement(point_xy)
        return (np.array([hx0, hx1]), self._ht.T.copy(), np.array([m0, m1]),
                np.array([[e00, e01], [e01, e11]]))

    def _measurement(self, point_xy) -> tuple[float, float, tuple[float, ...]]:
        """h, H (written into ``self._ht`` as H^T) and the second-order terms on floats.

        :meth:`_jacobian`'s terms in closed form. The Hessians H2_i are non-zero on
        (xi_p, xi_th, xi_T) only, through z = (e, xi_th) with e = xi_T - xi_p (target) or
        -xi_p (landmark): H2_i = T^T Hz_i T, z = T xi, so tr(H2_i P) = tr(Hz_i Pz) and
        tr(H2_i P H2_j P) = tr(Hz_i Pz Hz_j Pz) with Pz = T P T^T = cov(z), 3 x 3. In z,
        d = d_hat + e + z_th J c - z_th^2 / 2 c + z_th / 2 J e with c = d_hat (target)
        or -p_hat (landmark), so Hz_i = Gz^T Hd_i Gz + sum_k (dh_i/dd_k) Bz_k,
        Gz = [I, J c], Bz_x = -c_x at (th, th) and -1/2 at (th, e_y); Bz_y = -c_y at
        (th, th) and +1/2 at (th, e_x). Written out on floats in
        :func:`tracker.estimation.kernels.measurement` (compiled; the update calls it from
        :func:`tracker.estimation.kernels.update` without coming back to Python).

        Returns:
          (h_range, h_bearing, (mean_r, mean_b, extra_rr, extra_rb, extra_bb)).
        """
        f = self._f
        p = f._buf[f._row].reshape(self.dim_x, self.dim_x)
        if point_xy is None:
            r, hx1, m0, m1, e00, e01, e11 = kernels.measurement(f.x, p, self._ht, True, 0.0, 0.0,
                                                                self._robot_frame)
        else:
            r, hx1, m0, m1, e00, e01, e11 = kernels.measurement(
                f.x, p, self._ht, False, float(point_xy[0]), float(point_xy[1]),
                self._robot_frame)
        return r, hx1, (m0, m1, e00, e01, e11)

    def anchor(self, x: np.ndarray, p: np.ndarray) -> None:
        """Put the filter at state ``x`` with Cartesian covariance ``p`` (mapped to this
        chart to first order): the whole-history smoother's solution
        (:mod:`tracker.estimation.smoother`). The model's memory logs it as an update
        (P+ G P-^-1, G the chart's turn where it has one)."""
        f = self._f
        before, th0 = np.array(f.P), f.x.item(2)
        x = np.array(x, dtype=float)
        t = self._cartesian_to_xi(x)
        q = t @ p @ t.T
        f.x[:] = x
        f.P = 0.5 * (q + q.T)
        self.memory.observed(before, np.array(f.P), True, self._turn(th0))

    def _turn(self, th0: float) -> float | None:
        """The chart's turn of the target block by a heading change since ``th0``, for
        the error transition P+ G P-^-1: none in xi (the aligned chart has one)."""
        return None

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
        self.memory.restarted(np.vstack([lin[3:5], lin_h]) if self.ctrv else lin[3:5])
        self._consecutive_rejections = 0
        self.n_reinitialised += 1

    def update(self, obs: Observation) -> tuple[bool, float]:
        """Gate and apply one observation; returns (accepted, NIS before the update)."""
        point = None if obs.landmark is None else self._landmarks[obs.landmark]
        f = self._f
        before = f._buf[f._row]  # (the history's rows never change: a flat view will do)
        ok, nis = f.update_invariant(self._ht, self._update_cfg, point, obs.range_m,
                                     obs.bearing_rad)
        return self._count(ok, nis, obs, before)

    def _count(self, ok: bool, nis: float, obs: Observation, before,
               turn_rad: float | None = None) -> tuple[bool, float]:
        """The counters after an observation, a track restart after too many target
        rejections in a row, and the error transition (``before``: the covariance before
        the update; ``turn_rad``: the aligned chart's turn of its target block, if any);
        returns (ok, nis)."""
        if obs.landmark is None:
            if ok:
                self.n_accepted += 1
                self._consecutive_rejections = 0
            else:
                self.n_rejected += 1
                self._consecutive_rejections += 1
                if 0 < self._reinit_after <= self._consecutive_rejections:
                    self.reinitialise_target(np.array([obs.range_m, obs.bearing_rad]))
        elif ok:
            self.n_landmark_accepted += 1
        else:
            self.n_landmark_rejected += 1
        f = self._f
        self.memory.observed(before, f._buf[f._row], ok, turn_rad)
        return ok, nis
