"""The whole-trajectory estimate: a Gauss-Newton MAP smoother that re-anchors the filter.

Why
---
With robot-frame bearings and no landmark (``consistency_robot_frame``) the robot's
heading is pinned only by the target's world course, and the data keep telling that
course for a minute and more: the importance-sampled posterior of
``bench/heading_posterior.py marginal`` narrows from a heading sd of 0.108 rad at 30 s
to 0.072 at 60 s while every recursive Gaussian filter tried stays at 0.11 and drifts
from the posterior mean by about its own sd (docs/heading_split.md). A recursive filter
linearises each observation once, at the estimate of its time, and marginalises the
past; where an early observation's meaning depends on what later data say (here: the
early bearings, read against the target's line as the later data fix it, tell how far
the heading has turned since the start, which the prior knows), that linearisation is
wrong for good. A batch estimate re-linearises everything at one trajectory, the
current best, and keeps the information.

What
----
The maximum a posteriori trajectory given every input so far, in *shooting*
coordinates: the unknowns are the initial state x_0 (prior N(m_0, P_0)) and each
control step's noise w_k (the wheel-travel errors, N(0, k |d| k_scale) as the filter's
Chong-Kleeman model has them, and with a target acceleration sigma the cv target's
process noise as standard normals through the Cholesky factor of its discrete Q); the
trajectory x_{k+1} = f(x_k, u_k + w_k) is simulated from them, so it obeys the model
exactly, and the cost is

    J = 1/2 |x_0 - m_0|^2_{P_0} + 1/2 sum_k |w_k|^2_{Q_w} + 1/2 sum_j |z_j - h(x_{k_j})|^2_R

(bearing residuals wrapped). Its Gauss-Newton step is the linearised problem's
minimiser, which a Kalman filter run about the current trajectory and the modified
Bryson-Frazier backward pass give in O(n) (the iterated Kalman smoother is Gauss-Newton:
Bell 1994, "The iterated Kalman smoother as a Gauss-Newton method"; the backward pass
needs no inverse of a predicted covariance: Bierman 1973): with the adjoint lambda
carried back through each update (lambda <- H^T S^-1 y + (I - K H)^T lambda) and each
step (lambda <- F^T lambda), w_k = Q_w G_k^T lambda_{k+1} and x_0 = m_0 + P_0 lambda_0.
A backtracking line search keeps J decreasing. The forward filter of the converged
trajectory ends with the covariance of x_N to first order there (the Laplace
approximation of the posterior's last marginal), which is what the filter is handed.

Online (:class:`SmoothingEstimator`): the filter runs as always; every
``estimation.smoother_period_s`` the smoother solves again over the whole history,
warm-started at its last solution (new steps with zero noise), a few iterations, and
the filter is re-anchored at the solution's last state and covariance (mapped to the
filter's chart). The smoother uses the observations the filter accepted (its gate),
except target observations nearer than ``estimation.smoother_min_range_m`` (4 m), which
stay the filter's alone, and a period that had one is not re-anchored: near the target
the bearing's Gaussian linearisation fails (issue 14's 40 s case, where every run passes
within 2 m of the target: robot NEES 4.55 over 100 runs with every observation, 3.08
with this rule in a scratch patch, the filter alone 2.87). A track restart starts the
history anew from the filter's state. A solution is taken only
if the line search made progress and it lies inside the filter's own 99.99 % region (so
a run where the batch has lost the target, as it can in a close pass, keeps the
filter); ``n_smoother_solves`` and ``n_smoother_kept`` count them (metrics.json).

Cost: about 3 us per history step per iteration compiled (numba), so a 150 s run
re-solved every 2 s with 3 iterations costs a few seconds (4 s against the filter's 1 s
on the 150 s studies).

Where it is honest (100 trials each, ``tracker sweep <study> --vary
estimation.smoother=none,map --trials 100``; README, "The filter"): with robot-frame
bearings and no landmark, the configuration it is for, every part of the robot's NEES
comes right (heading 1.15, position 1.99, robot 3.00, target 4.00) and the robot's RMSE
halves; with landmarks it is as honest as the filter (3.00, 4.08). With world-frame
bearings and no landmark it is *optimistic* (robot 4.60, position 3.42 of 2, target
5.43; 82 % of the runs honest): its covariance is first order in the wheel noise and
Cartesian, so the dead reckoning's curved region is taken as its tangent ellipse, and
with world-frame bearings the robot's translation is what only the dead reckoning
carries (at 60 s the heading's sd is 0.13 rad, and the along-track shortening over the
60 m driven, about 0.5 m, is of the order of the solution's position sd). (The
invariant filter's own second-order recursion run along the solution's trajectory,
tried in a scratch patch, went the other way, 0.87 of 2 for the position at 60 s over
20 runs, at 7 to 25 times the filter's cost; not taken.) Around close passes it adds
nothing: in issue 14's 40 s case the near-range rule above keeps it about where the
filter is.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from scipy.stats import chi2

from tracker.core.state import wrap_angle
from tracker.estimation.ekf import cv_process_noise, measurement_noise

#: Gauss-Newton iterations per re-solve (warm-started, so a few suffice).
ITERATIONS = 3
#: The filter's estimate must lie inside this region of the solution's last marginal.
KEEP_PROBABILITY = 0.9999

_NW = 6  # noise per step: wheel (right, left) travel, target (x-axis 2, y-axis 2)


@numba.njit(cache=True)
def _simulate(x0, w, steps, b, dt, lt):
    """The trajectory (n + 1, 7) from x0 and the noises w (n, 6); steps (n, 4): measured
    left and right travel and their variances (right, left)."""
    n = steps.shape[0]
    out = np.empty((n + 1, 7))
    for i in range(7):
        out[0, i] = x0[i]
    px, py, th = x0[0], x0[1], x0[2]
    tx, ty, vx, vy = x0[3], x0[4], x0[5], x0[6]
    for k in range(n):
        dl = steps[k, 0] + w[k, 1]
        dr = steps[k, 1] + w[k, 0]
        ds = 0.5 * (dr + dl)
        dth = (dr - dl) / b
        thm = th + 0.5 * dth
        px += ds * math.cos(thm)
        py += ds * math.sin(thm)
        th += dth
        ntx = tx + dt * vx + lt[0, 0] * w[k, 2]
        nvx = vx + lt[1, 0] * w[k, 2] + lt[1, 1] * w[k, 3]
        nty = ty + dt * vy + lt[0, 0] * w[k, 4]
        nvy = vy + lt[1, 0] * w[k, 4] + lt[1, 1] * w[k, 5]
        tx, vx, ty, vy = ntx, nvx, nty, nvy
        out[k + 1, 0], out[k + 1, 1], out[k + 1, 2] = px, py, th
        out[k + 1, 3], out[k + 1, 4], out[k + 1, 5], out[k + 1, 6] = tx, ty, vx, vy
    return out


@numba.njit(cache=True)
def _wrap(a):
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@numba.njit(cache=True)
def _measure(x, o, robot_frame, h, hm):
    """h(x) (2,) and H (2, 7) of observation row o (row, range, bearing, landmark?, lx, ly)."""
    for i in range(2):
        for j in range(7):
            hm[i, j] = 0.0
    lm = o[3] > 0.5
    px, py = (o[4], o[5]) if lm else (x[3], x[4])
    dx, dy = px - x[0], py - x[1]
    r2 = dx * dx + dy * dy
    r = math.sqrt(r2)
    h[0] = r
    h[1] = math.atan2(dy, dx) - (x[2] if robot_frame else 0.0)
    hm[0, 0], hm[0, 1] = -dx / r, -dy / r
    hm[1, 0], hm[1, 1] = dy / r2, -dx / r2
    if robot_frame:
        hm[1, 2] = -1.0
    if not lm:
        hm[0, 3], hm[0, 4] = dx / r, dy / r
        hm[1, 3], hm[1, 4] = -dy / r2, dx / r2


@numba.njit(cache=True)
def _cost(x0, w, steps, obs, m0, p0i, qw_t, r_diag, b, dt, lt, robot_frame):
    """J (module docstring) and the trajectory it was evaluated on."""
    xs = _simulate(x0, w, steps, b, dt, lt)
    d = x0 - m0
    c = 0.5 * (d @ p0i @ d)
    n = steps.shape[0]
    for k in range(n):
        for j in range(2):
            v = steps[k, 2 + j]
            if v > 0.0:
                c += 0.5 * w[k, j] * w[k, j] / v
        if qw_t > 0.0:
            for j in range(2, _NW):
                c += 0.5 * w[k, j] * w[k, j]
    h = np.empty(2)
    hm = np.empty((2, 7))
    for i in range(obs.shape[0]):
        o = obs[i]
        _measure(xs[int(o[0])], o, robot_frame, h, hm)
        e0 = o[1] - h[0]
        e1 = _wrap(o[2] - h[1])
        c += 0.5 * (e0 * e0 / r_diag[0] + e1 * e1 / r_diag[1])
    return c, xs


@numba.njit(cache=True)
def _step_matrices(x, w, st, b, dt, lt, f, g):
    """F (7, 7) and G (7, 6) of the step from x with noise w and inputs st."""
    dl = st[0] + w[1]
    dr = st[1] + w[0]
    ds = 0.5 * (dr + dl)
    dth = (dr - dl) / b
    thm = x[2] + 0.5 * dth
    c, s = math.cos(thm), math.sin(thm)
    for i in range(7):
        for j in range(7):
            f[i, j] = 1.0 if i == j else 0.0
        for j in range(_NW):
            g[i, j] = 0.0
    f[0, 2], f[1, 2] = -ds * s, ds * c
    f[3, 5] = dt
    f[4, 6] = dt
    h2b = 0.5 / b
    g[0, 0], g[0, 1] = 0.5 * c - ds * s * h2b, 0.5 * c + ds * s * h2b
    g[1, 0], g[1, 1] = 0.5 * s + ds * c * h2b, 0.5 * s - ds * c * h2b
    g[2, 0], g[2, 1] = 1.0 / b, -1.0 / b
    g[3, 2] = lt[0, 0]
    g[5, 2], g[5, 3] = lt[1, 0], lt[1, 1]
    g[4, 4] = lt[0, 0]
    g[6, 4], g[6, 5] = lt[1, 0], lt[1, 1]


@numba.njit(cache=True)
def _gauss_newton_step(x0, w, xs, steps, obs, m0, p0, qw_t, r_diag, b, dt, lt, robot_frame):
    """(x0 + dx0, w + dw): the linearised problem's minimiser about the trajectory xs,
    by a Kalman filter and the modified Bryson-Frazier pass; and the forward filter's
    last mean and covariance."""
    n = steps.shape[0]
    m_obs = obs.shape[0]
    m = m0.copy()
    p = p0.copy()
    eye = np.eye(7)
    hk = np.empty((m_obs, 2, 7))
    siy = np.empty((m_obs, 2))
    ikh = np.empty((m_obs, 7, 7))
    h = np.empty(2)
    hm = np.empty((2, 7))
    f = np.empty((7, 7))
    g = np.empty((7, _NW))
    qw = np.empty(_NW)
    j = 0
    for k in range(n + 1):
        while j < m_obs and int(obs[j, 0]) == k:
            _measure(xs[k], obs[j], robot_frame, h, hm)
            pred = h + hm @ (m - xs[k])
            y = np.empty(2)
            y[0] = obs[j, 1] - pred[0]
            y[1] = _wrap(obs[j, 2] - pred[1])
            ph = p @ hm.T
            s = hm @ ph
            s[0, 0] += r_diag[0]
            s[1, 1] += r_diag[1]
            si = np.linalg.inv(s)
            kg = ph @ si
            m = m + kg @ y
            a = eye - kg @ hm
            p = a @ p @ a.T
            for r in range(7):
                p[r, r] += kg[r, 0] * kg[r, 0] * r_diag[0] + kg[r, 1] * kg[r, 1] * r_diag[1]
                for q in range(r):
                    v = kg[r, 0] * kg[q, 0] * r_diag[0] + kg[r, 1] * kg[q, 1] * r_diag[1]
                    p[r, q] += v
                    p[q, r] += v
            hk[j] = hm
            siy[j] = si @ y
            ikh[j] = a
            j += 1
        if k == n:
            break
        _step_matrices(xs[k], w[k], steps[k], b, dt, lt, f, g)
        qw[0], qw[1] = steps[k, 2], steps[k, 3]
        for i in range(2, _NW):
            qw[i] = qw_t
        m = xs[k + 1] + f @ (m - xs[k]) - g @ w[k]
        gq = g * qw
        p = f @ p @ f.T + gq @ g.T
    m_last, p_last = m, p
    lam = np.zeros(7)
    w_new = np.zeros_like(w)
    j = m_obs - 1
    for k in range(n, -1, -1):
        while j >= 0 and int(obs[j, 0]) == k:
            lam = hk[j].T @ siy[j] + ikh[j].T @ lam
            j -= 1
        if k == 0:
            break
        _step_matrices(xs[k - 1], w[k - 1], steps[k - 1], b, dt, lt, f, g)
        gl = g.T @ lam
        w_new[k - 1, 0] = steps[k - 1, 2] * gl[0]
        w_new[k - 1, 1] = steps[k - 1, 3] * gl[1]
        for i in range(2, _NW):
            w_new[k - 1, i] = qw_t * gl[i]
        lam = f.T @ lam
    x0_new = m0 + p0 @ lam
    return x0_new, w_new, m_last, p_last


class TrajectoryMAP:
    """The whole-history MAP (module docstring) of one track: its inputs, its last
    solution, and :meth:`solve`.

    Args:
      m0, p0: the prior of the initial state (7,) and (7, 7), Cartesian
        [x, y, theta, x_T, y_T, v_x, v_y].
      scenario: for the wheelbase, the control step, the sensor's noise and frame, the
        wheel noise and the target's acceleration sigma.
    """

    def __init__(self, m0, p0, scenario):
        self.m0 = np.array(m0, dtype=float)
        self.p0 = np.array(p0, dtype=float)
        self._p0i = np.linalg.inv(self.p0)
        self._b = scenario.robot.wheelbase_m
        self._dt = scenario.sim.control_dt_s
        self._k = (scenario.odometry.k_left_m, scenario.odometry.k_right_m)
        self._robot_frame = scenario.sensor.bearing_frame == "robot"
        self._r = np.diag(measurement_noise(scenario)).copy()  # (range, bearing) variances
        a = scenario.estimation.target_accel_sigma_mps2
        self._qw_t = 1.0 if a > 0.0 else 0.0
        q = cv_process_noise(self._dt, a)[0::2, 0::2]  # one axis: (position, velocity)
        self._lt = np.linalg.cholesky(q) if a > 0.0 else np.zeros((2, 2))
        self._steps: list[tuple[float, float, float, float]] = []
        self._obs: list[tuple[float, ...]] = []
        self._x0 = self.m0.copy()
        self._w = np.zeros((0, _NW))
        self.cost = math.nan

    def add_step(self, d_left_m: float, d_right_m: float, k_scale: float) -> None:
        kl, kr = self._k
        self._steps.append((d_left_m, d_right_m, kr * k_scale * abs(d_right_m),
                            kl * k_scale * abs(d_left_m)))

    def add_observation(self, range_m: float, bearing_rad: float, point=None) -> None:
        """An accepted observation at the current step (of the target, or of a landmark
        at ``point``)."""
        lx, ly = point if point is not None else (0.0, 0.0)
        self._obs.append((float(len(self._steps)), range_m, bearing_rad,
                          1.0 if point is not None else 0.0, lx, ly))

    @property
    def n_steps(self) -> int:
        return len(self._steps)

    @property
    def n_observations(self) -> int:
        return len(self._obs)

    def _arrays(self):
        steps = np.array(self._steps, dtype=float).reshape(-1, 4)
        obs = np.array(self._obs, dtype=float).reshape(-1, 6)
        w = np.zeros((steps.shape[0], _NW))
        w[: self._w.shape[0]] = self._w
        return steps, obs, w

    def solve(self, iterations: int = ITERATIONS, tol: float = 1e-9):
        """Gauss-Newton with a backtracking line search from the last solution.

        Returns:
          (last state (7,), its covariance (7, 7), whether a step was taken), the
          state's heading unwrapped.
        """
        steps, obs, w = self._arrays()
        x0 = self._x0
        model = (self._qw_t, self._r, self._b, self._dt, self._lt, self._robot_frame)
        args = (steps, obs, self.m0, self._p0i, *model)
        c, xs = _cost(x0, w, *args)
        progressed = False
        for _ in range(iterations):
            x0n, wn, _, _ = _gauss_newton_step(x0, w, xs, steps, obs, self.m0, self.p0,
                                               *model)
            dx0, dw = x0n - x0, wn - w
            alpha, accepted = 1.0, False
            while alpha >= 1e-3:
                nx0, nw = x0 + alpha * dx0, w + alpha * dw
                nc, nxs = _cost(nx0, nw, *args)
                if nc <= c:
                    accepted = True
                    break
                alpha *= 0.5
            if not accepted:
                break
            progressed = True
            done = c - nc < tol * max(1.0, abs(c))
            x0, w, xs, c = nx0, nw, nxs, nc
            if done:
                break
        _, _, m_last, p_last = _gauss_newton_step(x0, w, xs, steps, obs, self.m0, self.p0,
                                                  *model)
        self._x0, self._w, self.cost = x0, w, c
        return xs[-1].copy(), 0.5 * (p_last + p_last.T), progressed


class SmoothingEstimator:
    """A filter (the plain EKF or the invariant one) re-anchored at the whole-history
    MAP every ``estimation.smoother_period_s`` (module docstring). The filter's interface
    and attributes, with ``predict`` and ``update`` recorded."""

    def __init__(self, inner, scenario):
        if scenario.estimation.target_model != "cv":
            raise ValueError("the smoother is for the cv target model")
        self._inner = inner
        self._scenario = scenario
        self._every = max(1, round(scenario.estimation.smoother_period_s
                                   / scenario.sim.control_dt_s))
        self._min_range = scenario.estimation.smoother_min_range_m
        self._near = False  # a target observation nearer than that since the last solve
        self._keep = float(chi2.ppf(KEEP_PROBABILITY, inner.dim_x))
        self.n_smoother_solves = 0
        self.n_smoother_kept = 0
        self._restarts = inner.n_reinitialised
        self._start_track()

    def __getattr__(self, name):
        if name == "_inner":  # (before __init__ has set it: copy, pickle)
            raise AttributeError(name)
        return getattr(self._inner, name)

    def _cartesian(self) -> tuple[np.ndarray, np.ndarray]:
        inner = self._inner
        cov = inner.cartesian_cov() if hasattr(inner, "cartesian_cov") else inner.P
        return np.array(inner.x, dtype=float), np.array(cov, dtype=float)

    def _start_track(self) -> None:
        x, p = self._cartesian()
        self._map = TrajectoryMAP(x, p, self._scenario)

    def predict(self, d_left_m: float, d_right_m: float, k_scale: float = 1.0) -> None:
        self._inner.predict(d_left_m, d_right_m, k_scale)
        self._map.add_step(d_left_m, d_right_m, k_scale)
        if self._map.n_steps % self._every == 0:
            self._resolve()

    def update(self, obs):
        ok, nis = self._inner.update(obs)
        if self._inner.n_reinitialised != self._restarts:
            self._restarts = self._inner.n_reinitialised
            self._start_track()  # a new track: its history starts at the restart
        elif obs.landmark is None and obs.range_m < self._min_range:
            self._near = True  # the filter's alone; this period is not re-anchored
        elif ok:
            point = None if obs.landmark is None else self._inner._landmarks[obs.landmark]
            self._map.add_observation(obs.range_m, obs.bearing_rad, point)
        return ok, nis

    def _resolve(self) -> None:
        near, self._near = self._near, False
        if near:
            return  # near the target: the filter's (estimation.smoother_min_range_m)
        if self._map.n_observations == 0:
            return  # dead reckoning alone: nothing to re-read, and the filter's is second order
        x_map, p_map, progressed = self._map.solve()
        self.n_smoother_solves += 1
        x_f, p_f = self._cartesian()
        d = x_f - x_map
        d[2] = wrap_angle(float(d[2]))
        try:
            inside = float(d @ np.linalg.solve(p_f, d)) <= self._keep
        except np.linalg.LinAlgError:
            inside = False
        if not (progressed and inside and np.all(np.isfinite(p_map))):
            return
        self.n_smoother_kept += 1
        x_map[2] = wrap_angle(float(x_map[2]))
        self._inner.anchor(x_map, p_map)
