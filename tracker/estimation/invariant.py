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

Only this module and :mod:`tracker.estimation.ekf` import filterpy.
"""

from __future__ import annotations

import math

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter
from scipy.stats import chi2

from tracker.core.scenario import Scenario
from tracker.core.state import Pose2D, wrap_angle
from tracker.estimation.consistency import relative_covariance, rotate_to_body
from tracker.estimation.ekf import (
    ctrv_jacobian,
    ctrv_process_noise,
    ctrv_step,
    cv_process_noise,
    initial_estimate,
    measurement_noise,
)
from tracker.models import se2
from tracker.models.sensing import Observation

ROTATION = 2  # index of xi_th in the state layout


def _v_matrix(th: float) -> tuple[float, float]:
    """(A, B) of V(th) = A I + B J (SE(2) left Jacobian), with the series near 0."""
    if abs(th) < 1e-4:
        return 1.0 - th * th / 6.0, 0.5 * th - th**3 / 24.0
    return math.sin(th) / th, (1.0 - math.cos(th)) / th


def _frozen_array(value, n: int | None) -> np.ndarray:
    """A read-only float copy of ``value``, reshaped to (n, n) when n is given."""
    a = np.array(value, dtype=float)
    if n is not None:
        a = a.reshape(n, n)
    a.setflags(write=False)
    return a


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
        self._pf = self._prior_pf = self._post_pf = ()
        self._p_array = self._prior_array = self._post_array = None
        super().__init__(dim_x=dim_x, dim_z=2)
        self.vectors = vectors
        self.ctrv_heading = ctrv_heading
        self.x = np.zeros(dim_x)
        self._operator = se2.second_order_operator(dim_x, ROTATION, tuple(vectors))

    # P is kept as a flat tuple of floats (row-major, n * n): the cv predict works on it in
    # floats (:func:`_cv_covariance_step`), the recorder keeps it per row as is, and the
    # (read-only) array filterpy's name gives is formed only when something reads it.

    @property
    def P(self) -> np.ndarray:
        """(n, n) the covariance of xi, read-only (assign a new array to change it)."""
        a = self._p_array
        if a is None:
            a = self._p_array = _frozen_array(self._pf, self.dim_x)
        return a

    @P.setter
    def P(self, value) -> None:
        self._p_array = a = _frozen_array(value, None)
        self._pf = tuple(a.ravel().tolist())

    @property
    def P_prior(self) -> np.ndarray:
        a = self._prior_array
        if a is None:
            a = self._prior_array = _frozen_array(self._prior_pf, self.dim_x)
        return a

    @P_prior.setter
    def P_prior(self, value) -> None:
        self._prior_array = a = _frozen_array(value, None)
        self._prior_pf = tuple(a.ravel().tolist())

    @property
    def P_post(self) -> np.ndarray:
        a = self._post_array
        if a is None:
            a = self._post_array = _frozen_array(self._post_pf, self.dim_x)
        return a

    @P_post.setter
    def P_post(self, value) -> None:
        self._post_array = a = _frozen_array(value, None)
        self._post_pf = tuple(a.ravel().tolist())

    def set_prior_flat(self, pf: tuple[float, ...]) -> None:
        """P = P_prior = ``pf`` (n * n floats, row-major), without forming the array."""
        self._pf = self._prior_pf = pf
        self._p_array = self._prior_array = None

    def retract(self, delta) -> None:
        """X_hat <- exp(delta) X_hat, ``delta`` in xi coordinates (n,)."""
        x = self.x.tolist()
        d = delta.tolist() if isinstance(delta, np.ndarray) else list(delta)
        dth = d[ROTATION]
        c, s = math.cos(dth), math.sin(dth)
        a, b = _v_matrix(dth)
        v = self.vectors
        for i in range(0, len(v), 2):
            ix, iy = v[i], v[i + 1]
            px, py = x[ix], x[iy]
            ex, ey = d[ix], d[iy]
            x[ix] = c * px - s * py + a * ex - b * ey
            x[iy] = s * px + c * py + b * ex + a * ey
        x[ROTATION] = wrap_angle(x[ROTATION] + dth)
        if self.ctrv_heading is not None:
            h = self.ctrv_heading
            x[h] = wrap_angle(x[h] + dth + d[h])
            x[h + 1] += d[h + 1]
            x[h + 2] += d[h + 2]
        self.x = np.array(x)

    def predict_invariant(self, s: np.ndarray, m: np.ndarray) -> None:
        """P <- S + second-order noise of M (the mean is moved by the caller).

        :func:`tracker.models.se2.second_order_noise` as the operator of
        :func:`tracker.models.se2.second_order_operator`: the bracket once, its signed
        permutation by one ``take`` (the same matrix, a dozen numpy calls instead of
        thirty).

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
        self._prior_pf, self._prior_array = self._pf, self._p_array

    def update_invariant(self, y0: float, y1: float, ht: np.ndarray, s: tuple[float, ...],
                         gate: float) -> tuple[bool, float]:
        """Gate, then the update and the retraction. Returns (accepted, NIS).

        With M = P H^T (one product) and S = H M + R + the second-order term as 2 x 2
        scalars, its Cholesky factor L: NIS = |L^-1 y|^2; then W = M L^-T, the
        correction W L^-1 y = K y and P - W W^T, which is the Joseph form's
        (I - K H) P (I - K H)^T + K R K^T for this (optimal) gain K = M S^-1, exactly
        symmetric, in three products.

        Args:
          y0, y1: the innovation (range, wrapped bearing).
          ht: (n, 2) H^T, H the Jacobian of h with respect to xi.
          s: (s00, s01, s11) of S without the product H P H^T, i.e. R + the
            second-order term.
          gate: chi-square threshold on y^T S^-1 y.
        """
        p = self.P
        pht = np.dot(p, ht)
        s00, s01, s11 = s
        for (m0, m1), h0, h1 in zip(pht.tolist()[:5], ht[:5, 0].tolist(), ht[:5, 1].tolist(),
                                    strict=True):
            s00 += h0 * m0
            s01 += h0 * m1
            s11 += h1 * m1
        l00 = math.sqrt(s00)
        l10 = s01 / l00
        l11 = math.sqrt(s11 - l10 * l10)
        z0 = y0 / l00
        z1 = (y1 - l10 * z0) / l11
        nis = z0 * z0 + z1 * z1
        if not nis <= gate:
            return False, nis
        w = np.dot(pht, np.array(((1.0 / l00, -l10 / (l00 * l11)), (0.0, 1.0 / l11))))
        self.P = p - np.dot(w, w.T)
        self._post_pf, self._post_array = self._pf, self._p_array
        self.retract(np.dot(w, (z0, z1)))
        return True, nis


def _cv_covariance_step(pf: tuple[float, ...], z: tuple[float, ...], dt: float, qa: float,
                        qb: float, qc: float) -> tuple[float, ...]:
    """One cv predict of the error covariance in floats: P' = S + M + second-order terms.

    The same matrix as :meth:`RightInvariantEKF.predict_invariant` (and so as
    :func:`tracker.models.se2.second_order_noise`) for the 7-state cv layout
    (xi_p 0-1, xi_th 2, xi_T 3-4, xi_v 5-6), written out on the upper triangle:

    - S = F P F^T with F = I + dt on (3, 5) and (4, 6): only the entries on rows or
      columns 3-4 change;
    - M = Z Z^T + Q_cv, Q_cv = qa, qb, qc on (position, position), (position, velocity),
      (velocity, velocity) of each axis;
    - inner = S_rr M + M_rr S - M_r S_r^T - S_r M_r^T (r = 2, the rotation) on the vector
      rows and columns (its row and column r vanish identically: S_rr M_rb + M_rr S_rb -
      M_rr S_rb - S_rr M_rb), and P' = S + M + 1/4 JJ inner JJ^T - (mask_a + mask_b) / 12
      inner, i.e. on two vector indices a, b: S_ab + M_ab + 1/4 sign_a sign_b
      inner[perm a, perm b] - inner_ab / 6, and S + M on row and column r.

    Args:
      pf: P, n * n floats row-major (only the upper triangle is read).
      z: Z (7, 2) row-major, the body noise's square root in xi coordinates.
      dt: the control step (s); qa, qb, qc: the target noise's entries.

    Returns:
      P' as 49 floats, row-major, exactly symmetric.
    """
    (z00, z01, z10, z11, z20, z21, z30, z31, z40, z41, z50, z51, z60, z61) = z
    (p00, p01, p02, p03, p04, p05, p06, _, p11, p12, p13, p14, p15, p16, _, _, p22, p23,
     p24, p25, p26, _, _, _, p33, p34, p35, p36, _, _, _, _, p44, p45, p46, _, _, _, _, _,
     p55, p56, _, _, _, _, _, _, p66) = pf
    s03 = p03 + dt * p05
    s04 = p04 + dt * p06
    s13 = p13 + dt * p15
    s14 = p14 + dt * p16
    s23 = p23 + dt * p25
    s24 = p24 + dt * p26
    s33 = (p33 + dt * p35) + dt * (p35 + dt * p55)
    s34 = (p34 + dt * p45) + dt * (p36 + dt * p56)
    s35 = (p35 + dt * p55)
    s36 = (p36 + dt * p56)
    s44 = (p44 + dt * p46) + dt * (p46 + dt * p66)
    s45 = (p45 + dt * p56)
    s46 = (p46 + dt * p66)
    m00 = z00 * z00 + z01 * z01
    m01 = z00 * z10 + z01 * z11
    m02 = z00 * z20 + z01 * z21
    m03 = z00 * z30 + z01 * z31
    m04 = z00 * z40 + z01 * z41
    m05 = z00 * z50 + z01 * z51
    m06 = z00 * z60 + z01 * z61
    m11 = z10 * z10 + z11 * z11
    m12 = z10 * z20 + z11 * z21
    m13 = z10 * z30 + z11 * z31
    m14 = z10 * z40 + z11 * z41
    m15 = z10 * z50 + z11 * z51
    m16 = z10 * z60 + z11 * z61
    m22 = z20 * z20 + z21 * z21
    m23 = z20 * z30 + z21 * z31
    m24 = z20 * z40 + z21 * z41
    m25 = z20 * z50 + z21 * z51
    m26 = z20 * z60 + z21 * z61
    m33 = z30 * z30 + z31 * z31 + qa
    m34 = z30 * z40 + z31 * z41
    m35 = z30 * z50 + z31 * z51 + qb
    m36 = z30 * z60 + z31 * z61
    m44 = z40 * z40 + z41 * z41 + qa
    m45 = z40 * z50 + z41 * z51
    m46 = z40 * z60 + z41 * z61 + qb
    m55 = z50 * z50 + z51 * z51 + qc
    m56 = z50 * z60 + z51 * z61
    m66 = z60 * z60 + z61 * z61 + qc
    i00 = p22 * m00 + m22 * p00 - m02 * p02 - p02 * m02
    i01 = p22 * m01 + m22 * p01 - m02 * p12 - p02 * m12
    i03 = p22 * m03 + m22 * s03 - m02 * s23 - p02 * m23
    i04 = p22 * m04 + m22 * s04 - m02 * s24 - p02 * m24
    i05 = p22 * m05 + m22 * p05 - m02 * p25 - p02 * m25
    i06 = p22 * m06 + m22 * p06 - m02 * p26 - p02 * m26
    i11 = p22 * m11 + m22 * p11 - m12 * p12 - p12 * m12
    i13 = p22 * m13 + m22 * s13 - m12 * s23 - p12 * m23
    i14 = p22 * m14 + m22 * s14 - m12 * s24 - p12 * m24
    i15 = p22 * m15 + m22 * p15 - m12 * p25 - p12 * m25
    i16 = p22 * m16 + m22 * p16 - m12 * p26 - p12 * m26
    i33 = p22 * m33 + m22 * s33 - m23 * s23 - s23 * m23
    i34 = p22 * m34 + m22 * s34 - m23 * s24 - s23 * m24
    i35 = p22 * m35 + m22 * s35 - m23 * p25 - s23 * m25
    i36 = p22 * m36 + m22 * s36 - m23 * p26 - s23 * m26
    i44 = p22 * m44 + m22 * s44 - m24 * s24 - s24 * m24
    i45 = p22 * m45 + m22 * s45 - m24 * p25 - s24 * m25
    i46 = p22 * m46 + m22 * s46 - m24 * p26 - s24 * m26
    i55 = p22 * m55 + m22 * p55 - m25 * p25 - p25 * m25
    i56 = p22 * m56 + m22 * p56 - m25 * p26 - p25 * m26
    i66 = p22 * m66 + m22 * p66 - m26 * p26 - p26 * m26
    o00 = p00 + m00 + 0.25 * i11 - i00 / 6.0
    o01 = p01 + m01 - 0.25 * i01 - i01 / 6.0
    o02 = p02 + m02
    o03 = s03 + m03 + 0.25 * i14 - i03 / 6.0
    o04 = s04 + m04 - 0.25 * i13 - i04 / 6.0
    o05 = p05 + m05 + 0.25 * i16 - i05 / 6.0
    o06 = p06 + m06 - 0.25 * i15 - i06 / 6.0
    o11 = p11 + m11 + 0.25 * i00 - i11 / 6.0
    o12 = p12 + m12
    o13 = s13 + m13 - 0.25 * i04 - i13 / 6.0
    o14 = s14 + m14 + 0.25 * i03 - i14 / 6.0
    o15 = p15 + m15 - 0.25 * i06 - i15 / 6.0
    o16 = p16 + m16 + 0.25 * i05 - i16 / 6.0
    o22 = p22 + m22
    o23 = s23 + m23
    o24 = s24 + m24
    o25 = p25 + m25
    o26 = p26 + m26
    o33 = s33 + m33 + 0.25 * i44 - i33 / 6.0
    o34 = s34 + m34 - 0.25 * i34 - i34 / 6.0
    o35 = s35 + m35 + 0.25 * i46 - i35 / 6.0
    o36 = s36 + m36 - 0.25 * i45 - i36 / 6.0
    o44 = s44 + m44 + 0.25 * i33 - i44 / 6.0
    o45 = s45 + m45 - 0.25 * i36 - i45 / 6.0
    o46 = s46 + m46 + 0.25 * i35 - i46 / 6.0
    o55 = p55 + m55 + 0.25 * i66 - i55 / 6.0
    o56 = p56 + m56 - 0.25 * i56 - i56 / 6.0
    o66 = p66 + m66 + 0.25 * i55 - i66 / 6.0
    return (o00, o01, o02, o03, o04, o05, o06, o01, o11, o12, o13, o14, o15, o16, o02, o12,
            o22, o23, o24, o25, o26, o03, o13, o23, o33, o34, o35, o36, o04, o14, o24, o34,
            o44, o45, o46, o05, o15, o25, o35, o45, o55, o56, o06, o16, o26, o36, o46, o56,
            o66)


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
        self._eye = np.eye(n)
        # (qa, qb, qc): the cv noise's (position, position), (position, velocity) and
        # (velocity, velocity) entries of each axis
        self._q_cv_entries = ((float(self._q_cv[0, 0]), float(self._q_cv[0, 2]),
                               float(self._q_cv[2, 2])) if self._q_cv is not None else None)
        self._ht = np.zeros((n, 2))  # H^T of the observation being applied
        self._r_diag = (float(self._R[0, 0]), float(self._R[1, 1]))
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
        pf = self._f._pf
        # a sum of floats is finite only if every one is (an overflow of the sum itself
        # falls back to the element check)
        return math.isfinite(sum(pf)) or all(map(math.isfinite, pf))

    def keep_covariance_row(self) -> None:
        """Keep this instant's P for :meth:`covariance_rows` (a reference to the filter's
        flat tuple: every predict, update and restart makes a new one)."""
        self._kept.append(self._f._pf)

    def covariance_rows(self, start: int = 0, stop: int | None = None) -> np.ndarray:
        """The kept covariances of rows ``start:stop`` (n, dim_x, dim_x), in the filter's
        error coordinates."""
        kept = self._kept[start:stop]
        if not kept:
            return np.empty((0, self.dim_x, self.dim_x))
        return np.array(kept).reshape(len(kept), self.dim_x, self.dim_x)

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
        """
        f = self._f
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
        if self.ctrv:
            x[:3] = xs[:3]
            fj = self._eye.copy()
            fj[3:, 3:] = ctrv_jacobian(x[3:], dt)
            q_target = ctrv_process_noise(x[3:], dt, self._accel, self._yaw_accel)
            x[3:] = ctrv_step(x[3:], dt)
            xs = x.tolist()
            s = np.dot(np.dot(fj, f.P), fj.T)
        else:
            xs[3] += dt * xs[5]
            xs[4] += dt * xs[6]
            f.x = np.array(xs)
        # Z = Ad G sqrt(w): G the twist Jacobian of se2.twist_noise, columns (dR, dL)
        h = 0.5 * (d_right_m - d_left_m) / b
        ch, sh = math.cos(h), math.sin(h)
        a = ds / (2.0 * b)
        tr0, tr1 = 0.5 * ch - a * sh, 0.5 * sh + a * ch
        tl0, tl1 = 0.5 * ch + a * sh, 0.5 * sh - a * ch
        c2, s2 = math.cos(2.0 * h), math.sin(2.0 * h)
        wr = math.sqrt(self._k[1] * k_scale * abs(d_right_m))
        wl = math.sqrt(self._k[0] * k_scale * abs(d_left_m))
        g0r, g1r = (c2 * tr0 + s2 * tr1) * wr, (-s2 * tr0 + c2 * tr1) * wr
        g0l, g1l = (c2 * tl0 + s2 * tl1) * wl, (-s2 * tl0 + c2 * tl1) * wl
        gr, gl = wr / b, -wl / b
        c, sn = math.cos(xs[2]), math.sin(xs[2])
        x0, x1, x3, x4 = xs[0], xs[1], xs[3], xs[4]
        rows = [c * g0r - sn * g1r + x1 * gr, c * g0l - sn * g1l + x1 * gl,
                sn * g0r + c * g1r - x0 * gr, sn * g0l + c * g1l - x0 * gl,
                gr, gl, x4 * gr, x4 * gl, -x3 * gr, -x3 * gl]
        if not self.ctrv:
            x5, x6 = xs[5], xs[6]
            rows += [x6 * gr, x6 * gl, -x5 * gr, -x5 * gl]
            f.set_prior_flat(_cv_covariance_step(f._pf, rows, dt, *self._q_cv_entries))
            return
        rows += [-gr, -gl, 0.0, 0.0, 0.0, 0.0]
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
        (th, th) and +1/2 at (th, e_x).

        Returns:
          (h_range, h_bearing, (mean_r, mean_b, extra_rr, extra_rb, extra_bb)).
        """
        xs = self._f.x.tolist()
        p = self._f.P
        ht = self._ht
        target = point_xy is None
        if target:
            dx, dy = xs[3] - xs[0], xs[4] - xs[1]
            cx, cy = dx, dy
        else:
            dx, dy = point_xy[0] - xs[0], point_xy[1] - xs[1]
            cx, cy = -xs[0], -xs[1]
        r2 = dx * dx + dy * dy
        r = math.sqrt(r2)
        psi = math.atan2(dy, dx)
        hx1 = wrap_angle(psi - xs[2]) if self._robot_frame else psi
        # first order (H^T): range d^T delta d / r; bearing (J d)^T delta d / r^2
        ht[0, 0], ht[1, 0] = -dx / r, -dy / r
        ht[0, 1], ht[1, 1] = dy / r2, -dx / r2
        if target:
            ht[3, 0], ht[4, 0] = dx / r, dy / r
            ht[3, 1], ht[4, 1] = -dy / r2, dx / r2
            ht[2, 0] = 0.0
            ht[2, 1] = 0.0 if self._robot_frame else 1.0
        else:
            px, py = xs[0], xs[1]
            ht[3, 0] = ht[4, 0] = ht[3, 1] = ht[4, 1] = 0.0
            ht[2, 0] = -(dx * -py + dy * px) / r
            ht[2, 1] = -(dx * px + dy * py) / r2 - (1.0 if self._robot_frame else 0.0)
        # Pz = cov(e_x, e_y, xi_th)
        if target:
            b = p[:5, :5].tolist()
            exx = b[3][3] + b[0][0] - b[3][0] - b[0][3]
            exy = b[3][4] + b[0][1] - b[3][1] - b[0][4]
            eyy = b[4][4] + b[1][1] - b[4][1] - b[1][4]
            ext = b[3][2] - b[0][2]
            eyt = b[4][2] - b[1][2]
        else:
            b = p[:3, :3].tolist()
            exx, exy, eyy = b[0][0], b[0][1], b[1][1]
            ext, eyt = -b[0][2], -b[1][2]
        ttt = b[2][2]
        # Hz_i = Gz^T Hd_i Gz + g_ix Bz_x + g_iy Bz_y, Gz = [[1, 0, -cy], [0, 1, cx]]
        r3, r4 = r2 * r, r2 * r2
        hds = (((dy * dy / r3, -dx * dy / r3), (-dx * dy / r3, dx * dx / r3)),
               ((2 * dx * dy / r4, (dy * dy - dx * dx) / r4),
                ((dy * dy - dx * dx) / r4, -2 * dx * dy / r4)))
        grads = ((dx / r, dy / r), (-dy / r2, dx / r2))
        out = []  # A = Hz Pz for range, then bearing
        for ((h00, h01), (_, h11)), (gx, gy) in zip(hds, grads, strict=True):
            # Gz^T Hd Gz: columns e_x, e_y, th with the th column (-cy, cx)
            a02 = -cy * h00 + cx * h01
            a12 = -cy * h01 + cx * h11
            a22 = -cy * a02 + cx * a12
            k02, k12, k22 = a02 + 0.5 * gy, a12 - 0.5 * gx, a22 - gx * cx - gy * cy
            out.append(((h00 * exx + h01 * exy + k02 * ext,
                         h00 * exy + h01 * eyy + k02 * eyt,
                         h00 * ext + h01 * eyt + k02 * ttt),
                        (h01 * exx + h11 * exy + k12 * ext,
                         h01 * exy + h11 * eyy + k12 * eyt,
                         h01 * ext + h11 * eyt + k12 * ttt),
                        (k02 * exx + k12 * exy + k22 * ext,
                         k02 * exy + k12 * eyy + k22 * eyt,
                         k02 * ext + k12 * eyt + k22 * ttt)))
        ((a00, a01, a02), (a10, a11, a12), (a20, a21, a22)) = out[0]
        ((b00, b01, b02), (b10, b11, b12), (b20, b21, b22)) = out[1]
        m0 = 0.5 * (a00 + a11 + a22)
        m1 = 0.5 * (b00 + b11 + b22)
        # tr(A B) = sum_ij A_ij B_ji
        e00 = (a00 * a00 + a11 * a11 + a22 * a22
               + 2.0 * (a01 * a10 + a02 * a20 + a12 * a21))
        e11 = (b00 * b00 + b11 * b11 + b22 * b22
               + 2.0 * (b01 * b10 + b02 * b20 + b12 * b21))
        e01 = (a00 * b00 + a01 * b10 + a02 * b20 + a10 * b01 + a11 * b11 + a12 * b21
               + a20 * b02 + a21 * b12 + a22 * b22)
        return r, hx1, (m0, m1, 0.5 * e00, 0.5 * e01, 0.5 * e11)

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
        point = None if obs.landmark is None else self._landmarks[obs.landmark]
        hx0, hx1, (m0, m1, e00, e01, e11) = self._measurement(point)
        r0, r1 = self._r_diag
        ok, nis = self._f.update_invariant(
            obs.range_m - (hx0 + m0), wrap_angle(obs.bearing_rad - (hx1 + m1)), self._ht,
            (r0 + e00, e01, r1 + e11), self.gate)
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
        return ok, nis
