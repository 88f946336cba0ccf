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
in full view. So a mean below the dimension that the data's memory calls pessimistic is
tested again with the longer of the data's memory and the model's
(:func:`tracker.estimation.consistency.mean_test`, argument ``model_taus``; a longer
memory only raises p, so no other run's verdict could change, and the model's memory is
formed only then), a mean above it with the data's alone, whose power against an
optimistic filter it keeps (the model of an optimistic filter need not know how long its
errors last; judged by the longer memory on both sides, the plain EKF's inconsistent runs
are called optimistic 0.545 of the time instead of 0.835, both on the whole run
alone).

The model's memory
------------------
Under H0 (the filter's model is right, to first order) an error carries over as e_s =
Phi(s, t) e_t + (noise after t), Phi the product of the steps' error transitions: a
predict's error-state Jacobian F and an accepted update's I - K H, which for the gain K =
P H^T S^-1 is P+ P-^-1 whatever S holds (P - K S K^T = (I - K H) P), times the chart's
reset G where an update turns the coordinates (the aligned chart turns the target block
by the heading correction: G (I - K H) = P+ G P-^-1); a track restart keeps of the
target's past only what its new position inherits from the robot's error (the robot's
position, and the heading times the range with world-frame bearings or in the plain
EKF; nothing in the aligned chart), its velocity a fresh draw. So Cov(e_s, e_t) = Phi(s, t) P_t and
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

Measured on the whole run alone (before the test's windows; share of runs called honest,
robot NEES): ``tracker sweep
consistency_robot_frame --vary estimation.filter=ekf,invariant_ekf --trials 100`` 0.68 ->
0.91 (pessimistic 0.23 -> 0), ``consistency_world`` 0.95 -> 0.98, ``consistency_landmarks``
0.99 -> 0.99; ``bench/verdicts.py --trials 200``: issue 14's invariant case 0.94 -> 0.96,
the plain EKF with landmarks 0.985 -> 0.985, and the plain EKF's inconsistent runs called
optimistic 0.835 as before. ``bench/verdict_study.py`` (variants ``pess_model``, this
rule on a 0.5 s grid, and ``max_model``, the longer memory on both sides) gives the same
on its cached runs.
"""

from __future__ import annotations

import math

import numpy as np

#: Grid spacing of the model's memory, seconds of simulated time.
SPACING_S = 1.0
#: At most this many grid points (the cost is quadratic in them).
MAX_MARKS = 600


class ErrorMemory:
    """The error transitions of one filter, logged as it runs and chained on a grid at the
    end (module docstring).

    The filter calls :meth:`start` with its prior, counts its predicts in :attr:`steps`,
    calls :meth:`carry` with each transition that is not the cv target's step (a composed
    Phi, a ctrv step's F) and :meth:`observed` after every observation; nothing is
    multiplied while it runs (the log holds references to covariances the filter never
    changes in place). :meth:`autocorrelation_times` gives the model's memory of a block.

    Args:
      dim_x: the filter's error dimension.
      dt_s: the control step.
      cv: whether the steps between two carries have F = I + dt on the target's
        (position, velocity) pairs (the invariant charts' cv target); otherwise the
        filter carries its own F.
    """

    def __init__(self, dim_x: int, dt_s: float, *, cv: bool):
        self._n = dim_x
        self._dt = dt_s
        self._cv = cv
        self.steps = 0  # predicts so far (the row index)
        self._spacing = max(1, round(SPACING_S / dt_s))
        self._p0 = None
        # the raw log, in order (the hot path only appends; :meth:`_events` reads it):
        # ("carry", step, F), ("restart", step, A), ("obs", step, P-, P+, accepted, turn)
        self._log: list[tuple] = []
        self._grid = None  # (log length, grid()) once formed

    def start(self, p) -> None:
        """The first grid point: the prior's covariance at row 0."""
        self._p0 = np.array(p, dtype=float)

    def carry(self, a) -> None:
        """The transition ``a`` (not changed afterwards: pass a copy of a reused buffer)
        covers the steps predicted so far."""
        self._log.append(("carry", self.steps, a))

    def restarted(self, robot_rows=None) -> None:
        """A track restart: the new error is A times the old plus an independent part, A
        the identity on the robot's rows and on the target's ``robot_rows`` ((k, 3): the
        first k target rows' dependence on the robot's error, the position's and, in the
        ctrv chart, the course's; None where the new target inherits nothing of it) and
        zero elsewhere: none of the target's own past is kept."""
        a = np.eye(self._n)
        a[3:, :] = 0.0
        if robot_rows is not None:
            r = np.asarray(robot_rows, dtype=float)
            a[3:3 + r.shape[0], :3] = r
        self._log.append(("restart", self.steps, a))

    def observed(self, p_before, p_after, accepted: bool,
                 turn_rad: float | None = None) -> None:
        """After one observation: an accepted update (P+ G P-^-1, G the aligned chart's
        turn of the target's (3, 4) and (5, 6) pairs by ``turn_rad``); a grid point when
        the last one is :data:`SPACING_S` behind. The covariances (n, n), or flat
        (n * n,), are kept by reference."""
        self._log.append(("obs", self.steps, p_before, p_after, accepted, turn_rad))

    def _events(self) -> list[tuple]:
        """The raw log as transitions and grid points: ("F", matrix), ("cv", k) (k cv
        steps), ("update", P-, P+, turn), ("mark", row, P); updates at one instant
        without a turn merged ((P2 P1^-1)(P1 P0^-1) = P2 P0^-1)."""
        if self._p0 is None:
            return []
        out: list[tuple] = [("mark", 0, self._p0)]
        carried, last_mark, cv = 0, 0, self._cv
        for rec in self._log:
            kind, step = rec[0], rec[1]
            k = step - carried
            if kind == "carry":
                out.append(("F", rec[2]))
                carried = step
                continue
            if k and cv:
                out.append(("cv", k))
            carried = step
            if kind == "restart":
                out.append(("F", rec[2]))
                continue
            _, _, before, after, accepted, turn = rec
            if accepted:
                last = out[-1]
                if k == 0 and last[0] == "update" and last[3] is None and turn is None:
                    out[-1] = ("update", last[1], after, None)
                else:
                    out.append(("update", before, after, turn))
            if step - last_mark >= self._spacing:
                out.append(("mark", step, after))
                last_mark = step
        return out

    def _replay(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The log chained into grid points: rows (m,), P (m, n, n) and A (m, n, n), A[j]
        the transition from grid point j - 1 to j (A[0] = I). Every event becomes a
        matrix (the updates' P+ G P-^-1 in one batched solve) and each interval's product
        is formed by pairwise products across all intervals at once."""
        n, log = self._n, self._events()
        kinds = [ev[0] for ev in log]
        marks = [i for i, k in enumerate(kinds) if k == "mark"]
        rows = np.array([log[i][1] for i in marks], dtype=np.int64)
        ps = np.array([np.asarray(log[i][2], dtype=float).reshape(n, n) for i in marks])
        # each event's interval: the number of marks before it (events after the last
        # mark belong to no grid point and are dropped)
        interval = np.cumsum([k == "mark" for k in kinds])  # marks so far, inclusive
        ev_idx = [i for i, k in enumerate(kinds) if k != "mark" and interval[i] < len(marks)]
        m = len(marks)
        a = np.broadcast_to(np.eye(n), (m, n, n)).copy()
        if not ev_idx:
            return rows, ps, a
        mats = np.empty((len(ev_idx), n, n))
        ups = [j for j, i in enumerate(ev_idx) if kinds[i] == "update"]
        if ups:
            before = np.array([log[ev_idx[j]][1] for j in ups], dtype=float).reshape(-1, n, n)
            after = np.array([log[ev_idx[j]][2] for j in ups], dtype=float).reshape(-1, n, n)
            for q, j in enumerate(ups):
                turn = log[ev_idx[j]][3]
                if turn is not None:  # P+ G: G turns the target pairs' columns
                    c, s = math.cos(turn), math.sin(turn)
                    for ix in (3, 5):
                        x, y = after[q, :, ix].copy(), after[q, :, ix + 1].copy()
                        after[q, :, ix] = c * x + s * y
                        after[q, :, ix + 1] = -s * x + c * y
            # P+ G P-^-1 = (P-^-1 (P+ G)^T)^T, P- symmetric
            mats[ups] = np.swapaxes(np.linalg.solve(before, np.swapaxes(after, 1, 2)), 1, 2)
        cv = [j for j, i in enumerate(ev_idx) if kinds[i] == "cv"]
        if cv:
            mats[cv] = np.eye(n)
            h = np.array([log[ev_idx[j]][1] for j in cv], dtype=float) * self._dt
            mats[cv, 3, 5] = mats[cv, 4, 6] = h
        for j, i in enumerate(ev_idx):
            if kinds[i] == "F":
                mats[j] = log[i][1]
        # pad each interval's events to one length with identities, then multiply pairs
        # (later @ earlier) until one matrix per interval remains
        which = interval[ev_idx]  # interval j >= 1 ends at mark j
        counts = np.bincount(which, minlength=m)
        length = int(counts.max())
        stack = np.broadcast_to(np.eye(n), (m, length, n, n)).copy()
        order = np.argsort(which, kind="stable")
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        pos = np.arange(len(ev_idx)) - starts[which[order]]
        stack[which[order], pos] = mats[order]
        while stack.shape[1] > 1:
            if stack.shape[1] % 2:
                stack = np.concatenate([stack, np.broadcast_to(np.eye(n), (m, 1, n, n))],
                                       axis=1)
            stack = stack[:, 1::2] @ stack[:, 0::2]
        a = stack[:, 0]
        a[0] = np.eye(n)  # (nothing comes before the first grid point)
        return rows, ps, a

    def grid(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rows (m,), P (m, n, n), A (m, n, n)): A[j] the transition from grid point j - 1
        to j (A[0] = I), thinned to at most :data:`MAX_MARKS` points."""
        if self._grid is not None and self._grid[0] == len(self._log):
            return self._grid[1]
        rows, p, a = self._replay()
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
        self._grid = (len(self._log), (rows, p, a))
        return rows, p, a

    def autocorrelation_times(self, block: slice, first_row: int = 0
                              ) -> tuple[float, float] | None:
        """(tau, tau_spread) in rows of the jointly whitened errors of ``block`` under the
        model, the slowest component's (module docstring), over the grid points from row
        ``first_row`` on (a window of the single-run test); None with fewer than three
        grid points, a covariance that is not finite, or one the chain cannot invert
        (a verdict then rests on the data's memory alone)."""
        try:
            with np.errstate(all="ignore"):
                rows, p, a = self.grid()
        except (np.linalg.LinAlgError, ValueError):
            return None
        if first_row > 0:  # a[j] carries j - 1 to j: the window's first point needs none
            lo = int(np.searchsorted(rows, first_row))
            rows, p, a = rows[lo:], p[lo:], a[lo:]
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(a))):
            return None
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
        # columns t * d + j: Phi(s, t) P_t L_t^-T for t <= s, carried one grid step a time
        stack = np.empty((self._n, m * d))
        stack[:, :d] = q[0]
        sq = np.full(d, float(m))  # the diagonal s = t: C_ii = 1
        quad = np.full(d, float(m))
        for s in range(1, m):
            w = s * d
            stack[:, :w] = a[s] @ stack[:, :w]
            c = (li[s] @ stack[idx, :w]).reshape(d, s, d)  # C(s, t)[i, j] at [i, t, j]
            dg = np.einsum("iti->ti", c) ** 2
            sq += 2.0 * dg.sum(axis=0)
            quad += 2.0 * (dg * dg).sum(axis=0)
            stack[:, w:w + d] = q[s]
        if not (np.all(np.isfinite(sq)) and np.all(np.isfinite(quad))):
            return None
        spacing = (rows[-1] - rows[0]) / (m - 1)
        tau, spread = float(sq.max()) / m, float(quad.max()) / m
        return float(1.0 + spacing * (tau - 1.0)), float(1.0 + spacing * (spread - 1.0))
