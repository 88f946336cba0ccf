"""The invariant filter's chart for robot-frame bearings without landmarks: the target's
errors in the robot's estimated axes.

Why another chart
-----------------
With robot-frame bearings and no landmark, nothing observes the robot's heading: after
150 s of dead reckoning its standard deviation is near a radian. In the right-invariant
error xi of :mod:`tracker.estimation.invariant` the target's coordinates are turned by
that heading error about the world origin (x_T = R(xi_th) x_T_hat + V(xi_th) xi_T), so
what the sensor sees, the target relative to the robot in the robot's axes,

    q = R(th)^T (p_T - p) = R(th_hat)^T R(xi_th)^T V(xi_th) (xi_T - xi_p),

is the xi block turned by about xi_th / 2, a rotation of tenths of a radian that a
filter linearised at xi_th = 0 cannot follow; and each step's heading noise enters the
target's xi along J R(xi_th / 2) v_hat rather than J v_hat, which the second-order term
1/4 E[ad_a M ad_a^T] spreads over both directions as if it were independent noise. The
measured result was a pessimistic target block (NEES 3.12 of 4 over 100 trials of
``consistency_robot_frame``, 0.69 of 1 along the target's velocity).

The chart
---------
The robot keeps its right-invariant error (xi_p, xi_th): its dead reckoning is the
second-order SE(2) propagation, honest as it is. The target's errors are taken in the
robot's *estimated* axes, turned back by the heading error:

    w_T = R(xi_th)^T (p_T - p) - (p_T_hat - p_hat),     w_v = R(xi_th)^T v_T - v_T_hat,

i.e. p_T = p + R(xi_th) (d_hat + w_T), v_T = R(xi_th) (v_hat + w_v), d_hat = p_T_hat -
p_hat. (An earlier candidate turned the robot's own position back the same way, about
the world origin; that makes the robot's error a banana about the origin, and its tail
was optimistic. The robot's coordinates here are origin-free as the right-invariant ones
are, and the target's are relative.) Three properties follow exactly:

- the observation is free of the robot's errors: q = R(th_hat)^T (d_hat + w_T), so H is
  non-zero on w_T only and the bearing's curvature is the range-bearing one in w_T;
- the target's dynamics are free of xi and of the world origin. With the step's body
  increment (Delta, phi), its noise (eps, dth) and the CV target,

      w_T' = R(-dth) (d_hat' + F w - R(th_hat) eps) - d_hat',   w_v' = R(-dth) (v_hat + w_v) - v_hat,

  d_hat' the predicted offset and F w = w_T + dt w_v: only the step's own heading
  noise turns them, never the accumulated heading error;
- a heading correction d_th does not move the robot-frame estimate: the retraction sets
  d_hat <- R(d_th) (d_hat + d_w), v_hat <- R(d_th) (v_hat + d_v), and the error after it
  is exactly R(d_th) (w - d_w), so the covariance is reset by that rotation.

Propagation to order S Q (S = F P F^T, M the first-order noise covariance, M_rr its robot
block, c = M_r,th, JJ = diag(J, J) on w; Gaussian errors independent of the noise):

- robot block: S_rr + :func:`tracker.models.se2.second_order_noise` (S_rr, M_rr), the BCH
  terms of log(exp(a) exp(m)) as the invariant filter has them;
- target block: S_ww + M_ww + M_thth (JJ S_ww JJ^T - S_ww) (from -dth J F w and
  -dth^2 / 2 F w);
- cross block: S_rw + M_rw - 1/2 M_thth S_rw + 1/2 ad_c S_rw JJ^T + 1/12 E[ad_m^2] S_rw
  + 1/12 E[ad_a^2] M_rw (the products of the robot's 1/2 ad_a m, 1/12 ad_m^2 a and
  1/12 ad_a^2 m with the target's terms), E[ad_a^2] = [[-S_thth I, S_p,th], [0, 0]];
- the mean: E[w_T'] = -1/2 M_thth d_hat' + J E[dth R(th_hat) eps], E[w_v'] = -1/2 M_thth
  v_hat (the mean of a vector turned by a random angle), added to the estimate so that
  the error stays centred.

``tests/test_aligned.py`` checks these against a Monte Carlo of the exact step, the
Jacobians against finite differences and the retraction's reset exactly.
"""

from __future__ import annotations

import math

import numpy as np

from tracker.core.state import Pose2D, wrap_angle
from tracker.estimation import kernels
from tracker.estimation.consistency import rotate_to_body
from tracker.estimation.invariant import (
    ROTATION,
    InvariantEstimator,
    RightInvariantEKF,
    _v_matrix,
    wheel_noise_columns,
)
from tracker.models import se2

_ROBOT = (0, 1)


def _turn_pairs(a: np.ndarray, c: float, s: float) -> None:
    """Rows 3-4 and 5-6 of ``a`` (n, k) turned by the rotation (c, s), in place."""
    for ix in (3, 5):
        x, y = a[ix].copy(), a[ix + 1].copy()
        a[ix] = c * x - s * y
        a[ix + 1] = s * x + c * y


class AlignedEKF(RightInvariantEKF):
    """The right-invariant filter with the target block in the robot's estimated axes:
    its own update, retraction and reset (module docstring), in numpy (the reference of
    :func:`tracker.estimation.kernels.aligned_update`, which the estimator calls)."""

    def retract(self, delta) -> None:
        """Robot: X_hat <- exp(delta_r) X_hat; target: d_hat <- R(d_th) (d_hat + d_w),
        v_hat <- R(d_th) (v_hat + d_v); then P <- G P G^T with G turning w by d_th."""
        x = self.x
        d = delta.tolist() if isinstance(delta, np.ndarray) else list(delta)
        xs = x.tolist()
        dth = d[ROTATION]
        c, s = math.cos(dth), math.sin(dth)
        a, b = _v_matrix(dth)
        px, py = xs[0], xs[1]
        x0 = c * px - s * py + a * d[0] - b * d[1]
        x1 = s * px + c * py + b * d[0] + a * d[1]
        rx, ry = xs[3] - px + d[3], xs[4] - py + d[4]
        vx, vy = xs[5] + d[5], xs[6] + d[6]
        x[:] = (x0, x1, wrap_angle(xs[2] + dth), x0 + c * rx - s * ry, x1 + s * rx + c * ry,
                c * vx - s * vy, s * vx + c * vy)
        g = np.eye(self.dim_x)
        _turn_pairs(g, c, s)
        p = g @ self.P @ g.T
        self.P = 0.5 * (p + p.T)
        self._post_row = self._row

    def update_aligned(self, y: np.ndarray, h: np.ndarray, extra: np.ndarray,
                       gate: float) -> tuple[bool, float]:
        """Gate y^T S^-1 y, then P - K S K^T (the Joseph form's value for the optimal
        gain K = P H^T S^-1) and the retraction of K y. Returns (accepted, NIS).

        Args:
          y: (2,) innovation; h: (2, n) H; extra: (2, 2) R plus the second-order term.
        """
        p = self.P
        pht = p @ h.T
        s = h @ pht + extra
        si = np.linalg.inv(s)
        nis = float(y @ si @ y)
        if not nis <= gate:
            return False, nis
        k = pht @ si
        self.y, self.S, self.SI, self.K = y, s, si, k
        post = p - k @ s @ k.T
        self.P = 0.5 * (post + post.T)
        self._post_row = self._row
        self.retract(k @ y)
        return True, nis


class AlignedEstimator(InvariantEstimator):
    """:class:`tracker.estimation.invariant.InvariantEstimator` in the aligned chart
    (module docstring): robot-frame bearings to a CV target, no landmarks.

    The same interface; ``P`` and :meth:`errors` are in (xi_p, xi_th, w_T, w_v).
    """

    _filter_class = AlignedEKF

    def __init__(self, scenario, robot0, target0, target_speed0_mps, rng):
        super().__init__(scenario, robot0, target0, target_speed0_mps, rng)
        if self.ctrv or self._landmarks or not self._robot_frame:
            raise ValueError("the aligned chart is for robot-frame bearings to a cv target "
                             "without landmarks")

    # -- coordinates ----------------------------------------------------------------

    def _cartesian_to_xi(self, x: np.ndarray) -> np.ndarray:
        """T (7, 7): the chart's error = T delta to first order (delta Cartesian).

        xi_p = delta p - delta th J p_hat; w_T = delta p_T - delta p - delta th J d_hat;
        w_v = delta v - delta th J v_hat (J x = (-y, x)).
        """
        t = np.eye(self.dim_x)
        t[0, ROTATION], t[1, ROTATION] = x[1], -x[0]
        t[3, 0] = t[4, 1] = -1.0
        t[3, ROTATION], t[4, ROTATION] = x[4] - x[1], -(x[3] - x[0])
        t[5, ROTATION], t[6, ROTATION] = x[6], -x[5]
        return t

    @staticmethod
    def _to_cartesian(x: np.ndarray) -> np.ndarray:
        """T^-1 for states ``x`` (m, 7): delta p_T = xi_p + xi_th J p_T_hat + w_T,
        delta v = xi_th J v_hat + w_v, delta p = xi_p + xi_th J p_hat."""
        m = x.shape[0]
        t = np.broadcast_to(np.eye(7), (m, 7, 7)).copy()
        t[:, 0, ROTATION], t[:, 1, ROTATION] = -x[:, 1], x[:, 0]
        t[:, 3, 0] = t[:, 4, 1] = 1.0
        t[:, 3, ROTATION], t[:, 4, ROTATION] = -x[:, 4], x[:, 3]
        t[:, 5, ROTATION], t[:, 6, ROTATION] = -x[:, 6], x[:, 5]
        return t

    def cartesian_cov(self) -> np.ndarray:
        """The first-order Cartesian covariance of [x, y, th, target...] (7, 7)."""
        x0, x1, _, x3, x4, x5, x6 = self._f.x.tolist()
        t = np.eye(7)
        t[0, ROTATION], t[1, ROTATION] = -x1, x0
        t[3, 0] = t[4, 1] = 1.0
        t[3, ROTATION], t[4, ROTATION] = -x4, x3
        t[5, ROTATION], t[6, ROTATION] = -x6, x5
        return t @ self._f.P @ t.T

    def estimate_rows(self, x_rows, p_rows, robot, target, speed_mps, turn_rate_radps):
        """As :meth:`InvariantEstimator.estimate_rows`, in this chart."""
        x = x_rows
        truth = np.column_stack([robot, target[:, :2], speed_mps * np.cos(target[:, 2]),
                                 speed_mps * np.sin(target[:, 2])])
        err = self._errors_rows(x, truth)
        t = self._to_cartesian(x)
        p = t @ p_rows @ t.transpose(0, 2, 1)
        columns = {
            "est_robot_x_m": x[:, 0], "est_robot_y_m": x[:, 1], "est_robot_theta_rad": x[:, 2],
            "est_target_x_m": x[:, 3], "est_target_y_m": x[:, 4],
            "est_target_vx_mps": x[:, 5], "est_target_vy_mps": x[:, 6],
            "est_robot_cov_xx_m2": p[:, 0, 0], "est_robot_cov_xy_m2": p[:, 0, 1],
            "est_robot_cov_yy_m2": p[:, 1, 1], "est_robot_cov_thth_rad2": p[:, 2, 2],
            "est_target_cov_xx_m2": p[:, 3, 3], "est_target_cov_xy_m2": p[:, 3, 4],
            "est_target_cov_yy_m2": p[:, 4, 4],
            "est_rel_cov_xx_m2": p[:, 3, 3] + p[:, 0, 0] - 2.0 * p[:, 3, 0],
            "est_rel_cov_xy_m2": p[:, 3, 4] + p[:, 0, 1] - p[:, 3, 1] - p[:, 0, 4],
            "est_rel_cov_yy_m2": p[:, 4, 4] + p[:, 1, 1] - 2.0 * p[:, 4, 1],
        }
        # q = R(th_hat)^T (d_hat + w_T): its covariance is the w_T block in the robot's axes
        body = rotate_to_body(np.ascontiguousarray(p_rows[:, 3:5, 3:5]), x[:, 2])
        columns["est_rel_body_cov_xx_m2"] = body[:, 0, 0]
        columns["est_rel_body_cov_xy_m2"] = body[:, 0, 1]
        columns["est_rel_body_cov_yy_m2"] = body[:, 1, 1]
        return columns, err

    @staticmethod
    def _errors_rows(x: np.ndarray, truth: np.ndarray) -> np.ndarray:
        """(xi_p, xi_th, w_T, w_v) of true states ``truth`` (m, 7) about ``x`` (m, 7)."""
        dth = (truth[:, 2] - x[:, 2] + math.pi) % (2.0 * math.pi) - math.pi
        c, s = np.cos(dth), np.sin(dth)
        a, b = se2._v_coeffs(dth)
        d = a * a + b * b
        err = np.empty_like(x)
        ex = truth[:, 0] - (c * x[:, 0] - s * x[:, 1])
        ey = truth[:, 1] - (s * x[:, 0] + c * x[:, 1])
        err[:, 0] = (a * ex + b * ey) / d
        err[:, 1] = (-b * ex + a * ey) / d
        err[:, ROTATION] = dth
        rx, ry = truth[:, 3] - truth[:, 0], truth[:, 4] - truth[:, 1]
        err[:, 3] = c * rx + s * ry - (x[:, 3] - x[:, 0])
        err[:, 4] = -s * rx + c * ry - (x[:, 4] - x[:, 1])
        err[:, 5] = c * truth[:, 5] + s * truth[:, 6] - x[:, 5]
        err[:, 6] = -s * truth[:, 5] + c * truth[:, 6] - x[:, 6]
        return err

    def errors(self, robot: Pose2D, target_truth: np.ndarray) -> np.ndarray:
        """(xi_p, xi_th, w_T, w_v): the true state in the chart's coordinates, (7,)."""
        truth = np.concatenate([[robot.x_m, robot.y_m, robot.theta_rad], target_truth])
        return self._errors_rows(self._f.x[None, :], truth[None, :])[0]

    # -- predict --------------------------------------------------------------------

    def predict(self, d_left_m: float, d_right_m: float, k_scale: float = 1.0) -> None:
        """One step of wheel travel (:meth:`predict_numpy`, compiled: one call)."""
        f = self._f
        self.memory.steps += 1
        dst = f._new_row()
        self._finite = kernels.aligned_predict(f.x, f._buf, f._row, dst, self._cv_cfg, d_left_m,
                                       d_right_m, k_scale)
        f._row = f._prior_row = self._finite_row = dst
        self._finite_buf = f._buf
        f._p_array = None

    def predict_numpy(self, d_left_m: float, d_right_m: float, k_scale: float = 1.0) -> None:
        """One step of wheel travel: the mean as the invariant filter moves it, then the
        chart's mean shift and covariance (module docstring). The reference the compiled
        :meth:`predict` is checked against."""
        f = self._f
        self.memory.steps += 1
        dt, b = self._dt, self._b
        ds = 0.5 * (d_right_m + d_left_m)
        dth = (d_right_m - d_left_m) / b
        xs = f.x.tolist()
        thm = xs[2] + 0.5 * dth
        xs[0] += ds * math.cos(thm)
        xs[1] += ds * math.sin(thm)
        xs[2] = wrap_angle(xs[2] + dth)
        xs[3] += dt * xs[5]
        xs[4] += dt * xs[6]
        z, g, gth = self._noise_columns(xs, d_left_m, d_right_m, k_scale)
        dx, dy = xs[3] - xs[0], xs[4] - xs[1]
        vx, vy = xs[5], xs[6]
        m = z @ z.T
        m[3:, 3:] += self._q_cv
        mth = m[2, 2]
        # the mean: -1/2 M_thth (d_hat', v_hat) + J E[dth R eps]
        ex, ey = float(gth @ g[0]), float(gth @ g[1])
        xs[3] += -0.5 * mth * dx - ey
        xs[4] += -0.5 * mth * dy + ex
        xs[5] -= 0.5 * mth * vx
        xs[6] -= 0.5 * mth * vy
        f.x[:] = xs
        # S = F P F^T, F = I + dt on (3, 5) and (4, 6)
        s = np.array(f.P)
        s[3:5, :] += dt * s[5:7, :]
        s[:, 3:5] += dt * s[:, 5:7]
        f.P = self._covariance_step(s, m)
        f._prior_row = f._row

    def _noise_columns(self, xs, d_left_m: float, d_right_m: float, k_scale: float):
        """Z (7, 2): the step's first-order noise per unit wheel noise (columns: right,
        left wheel, each scaled by its sd), so that M = Z Z^T (+ the target's noise); with
        g = R(th_hat') eps and gth = dth per unit noise, for the mean shift. ``xs`` is the
        predicted state."""
        b = self._b
        g0r, g1r, g0l, g1l, wr, wl = wheel_noise_columns(d_left_m, d_right_m, b, self._k,
                                                         k_scale)
        c, sn = math.cos(xs[2]), math.sin(xs[2])
        g = np.array([[c * g0r - sn * g1r, c * g0l - sn * g1l],
                      [sn * g0r + c * g1r, sn * g0l + c * g1l]])  # R(th_hat') eps
        gth = np.array([wr / b, -wl / b])
        dx, dy = xs[3] - xs[0], xs[4] - xs[1]
        z = np.empty((7, 2))
        z[0] = g[0] + xs[1] * gth  # xi_p: R eps - dth J p_hat'
        z[1] = g[1] - xs[0] * gth
        z[2] = gth
        z[3] = -g[0] + dy * gth  # w_T: -R eps - dth J d_hat'
        z[4] = -g[1] - dx * gth
        z[5] = xs[6] * gth  # w_v: -dth J v_hat
        z[6] = -xs[5] * gth
        return z, g, gth

    @staticmethod
    def _covariance_step(s: np.ndarray, m: np.ndarray) -> np.ndarray:
        """P' from S = F P F^T and the first-order noise M (module docstring)."""
        p = np.empty_like(s)
        r = ROTATION
        s_rr, m_rr = s[:3, :3], m[:3, :3]
        p[:3, :3] = s_rr + se2.second_order_noise(s_rr, m_rr, rotation=r, vectors=_ROBOT)
        mth = m[r, r]
        s_ww = s[3:, 3:]
        jsj = np.empty_like(s_ww)  # JJ S JJ^T: (J A J^T) = [[a11, -a10], [-a01, a00]] per block
        for i in (0, 2):
            for j in (0, 2):
                blk = s_ww[i:i + 2, j:j + 2]
                jsj[i:i + 2, j:j + 2] = ((blk[1, 1], -blk[1, 0]), (-blk[0, 1], blk[0, 0]))
        p[3:, 3:] = s_ww + m[3:, 3:] + mth * (jsj - s_ww)
        s_rw, m_rw = s[:3, 3:], m[:3, 3:]
        # ad_c S_rw for c = M_r,th: rows p: c_th J S_p - J c_p S_th (row th: 0)
        cp, cth = m_rr[:2, r], m_rr[r, r]
        ad = np.zeros_like(s_rw)
        ad[0] = -cth * s_rw[1] + cp[1] * s_rw[r]
        ad[1] = cth * s_rw[0] - cp[0] * s_rw[r]
        # (.) JJ^T on the right: each (x, y) column pair (a, b) -> (-b, a)
        adj = np.empty_like(ad)
        adj[:, 0], adj[:, 1] = -ad[:, 1], ad[:, 0]
        adj[:, 2], adj[:, 3] = -ad[:, 3], ad[:, 2]
        e_m = np.zeros_like(s_rw)  # E[ad_m^2] S_rw, rows p: -M_thth S_p + M_p,th S_th
        e_m[:2] = -cth * s_rw[:2] + np.outer(cp, s_rw[r])
        e_a = np.zeros_like(m_rw)  # E[ad_a^2] M_rw, rows p: -S_thth M_p + S_p,th M_th
        e_a[:2] = -s_rr[r, r] * m_rw[:2] + np.outer(s_rr[:2, r], m_rw[r])
        p[:3, 3:] = (s_rw + m_rw - 0.5 * mth * s_rw + 0.5 * adj + e_m / 12.0 + e_a / 12.0)
        p[3:, :3] = p[:3, 3:].T
        return 0.5 * (p + p.T)

    # -- update ---------------------------------------------------------------------

    def _measurement(self, point_xy) -> tuple[float, float, tuple[float, ...]]:
        """h, H^T (into ``self._ht``; non-zero on w_T only) and Gelb's second-order
        terms: the range and bearing Hessians Hd_i in d = d_hat + w_T, with P_ww."""
        if point_xy is not None:
            raise ValueError("the aligned chart has no landmarks")
        xs = self._f.x.tolist()
        p = self._f.P
        ht = self._ht
        dx, dy = xs[3] - xs[0], xs[4] - xs[1]
        r2 = dx * dx + dy * dy
        r = math.sqrt(r2)
        hx1 = wrap_angle(math.atan2(dy, dx) - xs[2])
        ht[:] = 0.0
        ht[3, 0], ht[4, 0] = dx / r, dy / r
        ht[3, 1], ht[4, 1] = -dy / r2, dx / r2
        pw = p[3:5, 3:5]
        r3, r4 = r2 * r, r2 * r2
        hr = np.array([[dy * dy / r3, -dx * dy / r3], [-dx * dy / r3, dx * dx / r3]])
        hb = np.array([[2 * dx * dy / r4, (dy * dy - dx * dx) / r4],
                       [(dy * dy - dx * dx) / r4, -2 * dx * dy / r4]])
        a, bb = hr @ pw, hb @ pw
        return r, hx1, (0.5 * float(np.trace(a)), 0.5 * float(np.trace(bb)),
                        0.5 * float(np.sum(a * a.T)), 0.5 * float(np.sum(a * bb.T)),
                        0.5 * float(np.sum(bb * bb.T)))

    def update(self, obs) -> tuple[bool, float]:
        """Gate and apply one observation of the target; (accepted, NIS before it).
        :meth:`update_numpy` compiled (:func:`tracker.estimation.kernels.aligned_update`)."""
        if obs.landmark is not None:
            raise ValueError("the aligned chart has no landmarks")
        f = self._f
        if f._next == f._buf.shape[0]:
            f._grow()
        before, th0 = f._buf[f._row], f.x.item(2)
        dst = f._next  # (taken only if the observation is accepted)
        ok, nis = kernels.aligned_update(f.x, f._buf, f._row, dst, self._update_cfg,
                                         obs.range_m, obs.bearing_rad)
        if ok:
            f._next = dst + 1
            f._row = f._post_row = dst
            f._p_array = None
        return self._count(ok, nis, obs, before, self._turn(th0) if ok else None)

    def _turn(self, th0: float) -> float:
        """The retraction's turn of the target block (module docstring): the heading
        correction since ``th0``, for the error transition P+ G P-^-1."""
        return wrap_angle(float(self._f.x[2]) - th0)

    def update_numpy(self, obs) -> tuple[bool, float]:
        """:meth:`update` in numpy (the reference the compiled one is checked against):
        h, H and Gelb's terms (:meth:`_measurement`), then :meth:`AlignedEKF.update_aligned`."""
        hx0, hx1, (m0, m1, e00, e01, e11) = self._measurement(
            None if obs.landmark is None else self._landmarks[obs.landmark])
        y = np.array([obs.range_m - (hx0 + m0), wrap_angle(obs.bearing_rad - (hx1 + m1))])
        extra = self._R + np.array([[e00, e01], [e01, e11]])
        before, th0 = self._f._buf[self._f._row], self._f.x.item(2)
        ok, nis = self._f.update_aligned(y, self._ht.T, extra, self.gate)
        return self._count(ok, nis, obs, before, self._turn(th0) if ok else None)

    def reinitialise_target(self, z: np.ndarray) -> None:
        """Restart the target from one observation: w_T's error is the sensor's alone
        (J_z dz, independent of the robot's), the velocity the wide prior."""
        f = self._f
        x, p = f.x, np.array(f.P)
        r, bz = float(z[0]), float(z[1])
        phi = x[2] + bz
        c, s = math.cos(phi), math.sin(phi)
        j_z = np.array([[c, -r * s], [s, r * c]])
        new_p = np.zeros((7, 7))
        new_p[:3, :3] = p[:3, :3]
        new_p[3:5, 3:5] = j_z @ self._R @ j_z.T
        sv = self._init_vel_sigma
        new_p[5, 5] = new_p[6, 6] = sv**2
        x[3], x[4] = x[0] + r * c, x[1] + r * s
        x[5] = x[6] = 0.0
        f.P = 0.5 * (new_p + new_p.T)
        self.memory.restarted()  # w_T's new error is the sensor's alone
        self._consecutive_rejections = 0
        self.n_reinitialised += 1


def make_estimator(scenario, robot0, target0, target_speed0_mps, rng):
    """The invariant filter for ``scenario``: in the aligned chart where robot-frame
    bearings to a cv target are all there is (module docstring), in xi elsewhere."""
    est = scenario.estimation
    aligned = (scenario.sensor.bearing_frame == "robot" and not est.landmarks
               and est.target_model == "cv")
    cls = AlignedEstimator if aligned else InvariantEstimator
    return cls(scenario, robot0, target0, target_speed0_mps, rng)

