"""How long a filter's errors remember, by the filter's own model: the autocorrelation
time its model implies for the single-run test
(:func:`tracker.estimation.consistency.mean_test`).

Why the model's memory
----------------------
The single-run test takes the memory of the NEES from the run itself: the
autocorrelation of the jointly whitened errors w = L^-1 e (P = L L^T). That sees a slow
component only as far as the run excites it. With robot-frame bearings and no landmark
(``consistency_robot_frame``) the robot's whitened errors are a slow part (what the prior
and the dead reckoning leave, which nothing observes) plus a fast part (the corrections
each observation makes through the target); in a run whose slow part happens to be small
the fast part is all the data shows, the estimated memory is a fraction of a second
(n_eff in the hundreds), and a run mean of 1 against 3 is called pessimistic with p below
1e-6 although, over trials, the filter's robot NEES averages 2.87 of 3: 20.5 % of 200
such runs were called pessimistic (``bench/verdict_study.py``). The bias is one-sided: a
run sits low *because* its slow part is small, and a run that sits high has its slow part
in full view. So a mean below the dimension is tested with the longer of the data's
memory and the model's (:func:`tracker.estimation.consistency.mean_test`, argument
``model_taus``), a mean above it with the data's alone, whose power against an
optimistic filter it keeps (the model of an optimistic filter need not know how long its
errors last; judged by the longer memory on both sides, the plain EKF's inconsistent runs
are called optimistic 0.545 of the time instead of 0.835).

The model's memory
------------------
Under H0 (the filter's model is right, to first order) an error carries over as e_s =
Phi(s, t) e_t + (noise after t), Phi the product of the steps' error transitions: a
predict's error-state Jacobian F and an accepted update's I - K H, which for the gain K =
P H^T S^-1 is P+ P-^-1 whatever S holds (P - K S K^T = (I - K H) P), times the chart's
reset G where an update turns the coordinates (the aligned chart turns the target block
by the heading correction: G (I - K H) = P+ G P-^-1); a track restart makes the target's
error independent of its past (its rows of Phi zero). So Cov(e_s, e_t) = Phi(s, t) P_t and
the whitened errors' lagged covariance is

    C(s, t) = L_s^-1 Phi(s, t) P_t L_t^-T,    C(t, t) = I.

For Gaussian components corr(w_s,i^2, w_t,i^2) = C_ii(s, t)^2, so component i's mean
square has the integrated autocorrelation time tau_i = (1/m) sum_s sum_t C_ii(s, t)^2
(that of :func:`tracker.estimation.consistency.autocorrelation_times`, in the model)
and its spread tau_spread,i = (1/m) sum C_ii^4; the slowest component's are taken, as
the data's are. They are evaluated on a grid of the update instants about every
:data:`SPACING_S` seconds (at most :data:`MAX_MARKS` points: a longer run's grid is
thinned, its transitions chained) and carried to rows as 1 + S (tau_grid - 1), S the
grid's mean spacing in rows (the sum over lags of a correlation that is slow on the grid
scales with the spacing; one that is fast on it gives tau_grid near 1 and so a time of
about one row, below the data's, which then decides).

Measured with ``bench/verdict_study.py`` (200 seeded runs per case, share called honest):
robot-frame study 150 s 0.72 -> 0.925 (pessimistic 0.205 -> 0), issue 14's invariant case
0.94 -> 0.96, plain EKF with landmarks 0.985 -> 0.985, and the plain EKF's inconsistent
runs called optimistic 0.835 as before.
"""

from __future__ import annotations

import numpy as np

#: Grid spacing of the model's memory, seconds of simulated time.
SPACING_S = 0.5
#: At most this many grid points (the cost is quadratic in them).
MAX_MARKS = 600


class ErrorMemory:
    """The error transitions of one filter, recorded on a grid (module docstring).

    The filter calls :meth:`step` every predict (and :meth:`carry` with the step's F where
    F is not the cv target's, or a composed Phi), :meth:`observed` after every
    observation; :meth:`autocorrelation_times` gives the model's memory of a block.

    Args:
      dim_x: the filter's error dimension.
      dt_s: the control step.
      cv: whether the pending steps' F is the cv target's with the identity elsewhere
        (the invariant charts: :meth:`flush` applies it); otherwise the filter carries
        its own F.
    """

    def __init__(self, dim_x: int, dt_s: float, *, cv: bool):
        self._n = dim_x
        self._dt = dt_s
        self._cv = cv
        self.steps = 0  # predicts so far (the row index)
        self._carried = 0  # predicts whose transition is in _acc
        self._acc = np.eye(dim_x)
        self._spacing = max(1, round(SPACING_S / dt_s))
        self._p: list[np.ndarray] = []
        self._a: list[np.ndarray] = []
        self._rows: list[int] = []

    def start(self, p) -> None:
        """The first grid point: the prior's covariance at row 0."""
        self._p, self._a, self._rows = [np.array(p, dtype=float)], [np.eye(self._n)], [0]

    def carry(self, a) -> None:
        """Left-multiply the transition since the last grid point by ``a`` (the steps
        predicted so far are in it)."""
        self._acc = np.dot(a, self._acc)
        self._carried = self.steps

    def flush(self) -> None:
        """The cv steps predicted since the last carry: F = I + k dt on the target's
        (position, velocity) pairs."""
        k = self.steps - self._carried
        if self._cv and k:
            h = k * self._dt
            acc = self._acc
            acc[3] += h * acc[5]
            acc[4] += h * acc[6]
        self._carried = self.steps

    def observed(self, p_before, p_after, accepted: bool, restarted: bool,
                 turn: np.ndarray | None = None) -> None:
        """After one observation: an accepted update's P+ G P-^-1, a restart's zeroed
        target rows; a grid point when the last one is :data:`SPACING_S` behind."""
        self.flush()
        if accepted:
            pa = np.asarray(p_after, dtype=float)
            if turn is not None:
                pa = pa @ turn
            # P+ G P-^-1 = (P-^-1 (P+ G)^T)^T, P- symmetric
            self._acc = np.linalg.solve(np.asarray(p_before, dtype=float), pa.T).T @ self._acc
        if restarted:
            self._acc[3:, :] = 0.0
        if self._rows and self.steps - self._rows[-1] >= self._spacing:
            self._p.append(np.array(p_after, dtype=float))
            self._a.append(self._acc)
            self._rows.append(self.steps)
            self._acc = np.eye(self._n)

    def grid(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rows (m,), P (m, n, n), A (m, n, n)): A[j] the transition from grid point j - 1
        to j (A[0] = I), thinned to at most :data:`MAX_MARKS` points."""
        rows, p, a = np.array(self._rows), np.array(self._p), np.array(self._a)
        m = rows.size
        k = -(-m // MAX_MARKS)  # ceil
        if k > 1:
            keep = np.arange(0, m, k)
            chained = [a[0]]
            for j in range(1, keep.size):
                acc = np.eye(self._n)
                for r in range(keep[j - 1] + 1, keep[j] + 1):
                    acc = a[r] @ acc
                chained.append(acc)
            rows, p, a = rows[keep], p[keep], np.array(chained)
        return rows, p, a

    def autocorrelation_times(self, block: slice) -> tuple[float, float] | None:
        """(tau, tau_spread) in rows of the jointly whitened errors of ``block`` under the
        model, the slowest component's (module docstring); None with fewer than three
        grid points or a block whose covariance is not positive definite."""
        rows, p, a = self.grid()
        m = rows.size
        if m < 3:
            return None
        idx = np.arange(self._n)[block]
        d = idx.size
        try:
            li = np.linalg.inv(np.linalg.cholesky(p[:, idx[:, None], idx]))
        except np.linalg.LinAlgError:
            return None
        q = p[:, :, idx] @ np.swapaxes(li, 1, 2)  # P_t L_t^-T, (m, n, d)
        stack = np.empty((m, self._n, d))
        stack[0] = q[0]
        sq = np.full(d, float(m))  # the diagonal s = t: C_ii = 1
        quad = np.full(d, float(m))
        for s in range(1, m):
            stack[:s] = a[s] @ stack[:s]  # Phi(s, t) P_t L_t^-T for t < s
            c = li[s] @ stack[:s, idx, :]  # C(s, t), (s, d, d)
            dg = np.diagonal(c, axis1=1, axis2=2) ** 2
            sq += 2.0 * dg.sum(axis=0)
            quad += 2.0 * (dg * dg).sum(axis=0)
            stack[s] = q[s]
        if not (np.all(np.isfinite(sq)) and np.all(np.isfinite(quad))):
            return None
        spacing = (rows[-1] - rows[0]) / (m - 1)
        tau, spread = float(sq.max()) / m, float(quad.max()) / m
        return float(1.0 + spacing * (tau - 1.0)), float(1.0 + spacing * (spread - 1.0))
