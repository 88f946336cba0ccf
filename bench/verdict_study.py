"""Study of model-based single-run verdicts (not used by the tool; the figures the
docstring of tracker/estimation/consistency.py quotes for the tests it did not take).

Usage:
  /work/venv/bin/python bench/verdict_study.py cache CASE N [--stride S] [--out DIR]
  /work/venv/bin/python bench/verdict_study.py eval CASE [--sub K] [--runs N] [--out DIR]
  /work/venv/bin/python bench/verdict_study.py kf

``cache`` runs N seeded runs of CASE (ekf_landmarks, invariant_inconsistent_case,
ekf_inconsistent as in bench/verdicts.py, or robot_frame_150: consistency_robot_frame,
150 s, invariant_ekf, the sweep's trial seeds) with the filters' update and predict
wrapped (monkeypatched here; no source changes) to record each row's closed-loop error
transition A (e_{i} = A_i e_{i-1} + noise, in the filter's error coordinates):
predict F (plain EKF: the odometry Jacobian and the CV target; invariant: I and the CV
target), accepted update P_after G P_before^-1 (= G (I - K H) for the optimal gain; G the
aligned chart's turn of the target block by the heading correction, I elsewhere), a
target restart zeroes the target rows. It stores the robot NEES, the jointly whitened
signed errors, and on a grid of every S rows the covariances and the products of A.

``eval`` compares, on the cached runs, the tool's verdict (as cached: the data's memory
alone, before tracker/estimation/memory.py) with
  pess_model      the tool's rule today: a mean below d judged with the longer of the
                  data's memory and the model's (this module's grid, 1 + S (tau - 1));
  max_model       the longer memory on both sides;
  model_tau       tau and tau_spread from the model's lagged correlation (H0: Cov(e_s, e_t)
                  = Phi(s, t) P_t), spread (CV) from the series;
  bonf_model_tau  one such test per whitened component, Bonferroni;
  gls_model       the GLS (score) combination of the components' mean squares;
  traj_whitened   the whole robot error trajectory whitened by its H0 covariance
                  (prediction-error decomposition), mean_test on |v_t|^2;
  kl_lam1         the trajectory's projections on the H0 covariance's eigenvectors with
                  eigenvalue >= 1 (in whitened units), u_k^2 / lambda_k, mean_test
                  against 1 with their own autocorrelation.
``kf`` the same (where they apply) on the linear Kalman cases of tests/test_consistency.py.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import scipy.linalg as sl
from scipy.stats import t as student_t

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "tests"), str(ROOT / "bench")]

from tracker.estimation import consistency as cons  # noqa: E402

OUT = Path("/tmp/verdict")


# ---- recording the transitions (monkeypatch) -----------------------------------------


def _install_recorders():
    from tracker.core.state import wrap_angle
    from tracker.estimation import aligned as almod
    from tracker.estimation import ekf as ekfmod
    from tracker.estimation import invariant as invmod

    current = {}

    def track(cls):
        init, keep = cls.__init__, cls.keep_covariance_row

        def new_init(self, *a, **k):
            init(self, *a, **k)
            self._acc, self._trans = np.eye(self.dim_x), []
            current["est"] = self

        def new_keep(self):
            keep(self)
            self._trans.append(self._acc)
            self._acc = np.eye(self.dim_x)

        cls.__init__, cls.keep_covariance_row = new_init, new_keep

    for cls in (ekfmod.JointEstimator, invmod.InvariantEstimator):
        track(cls)

    ekf_predict = ekfmod.JointEstimator.predict

    def predict_ekf(self, dl, dr, k_scale=1.0):
        assert not self.ctrv
        x = self.x
        ds, dth = 0.5 * (dr + dl), (dr - dl) / self._b
        thm = x[2] + 0.5 * dth
        f = np.eye(self.dim_x)
        f[0, 2], f[1, 2] = -ds * math.sin(thm), ds * math.cos(thm)
        f[3, 5] = f[4, 6] = self._dt
        self._acc = f @ self._acc
        ekf_predict(self, dl, dr, k_scale)

    ekfmod.JointEstimator.predict = predict_ekf

    def wrap_predict(cls):
        orig = cls.predict

        def predict(self, dl, dr, k_scale=1.0):
            assert not self.ctrv
            f = np.eye(self.dim_x)
            f[3, 5] = f[4, 6] = self._dt
            self._acc = f @ self._acc
            orig(self, dl, dr, k_scale)

        cls.predict = predict

    wrap_predict(invmod.InvariantEstimator)
    wrap_predict(almod.AlignedEstimator)

    def wrap_update(cls, aligned):
        orig = cls.update

        def update(self, obs):
            before, th0, restarts = np.array(self.P, copy=True), float(self.x[2]), \
                self.n_reinitialised
            ok, nis = orig(self, obs)
            n = self.dim_x
            if self.n_reinitialised != restarts:
                a = np.eye(n)
                a[3:, :] = 0.0
                self._acc = a @ self._acc
            elif ok:
                g = np.eye(n)
                if aligned:
                    d = wrap_angle(float(self.x[2]) - th0)
                    almod._turn_pairs(g, math.cos(d), math.sin(d))
                self._acc = np.array(self.P) @ g @ np.linalg.inv(before) @ self._acc
            return ok, nis

        cls.update = update

    wrap_update(ekfmod.JointEstimator, False)
    wrap_update(almod.AlignedEstimator, True)
    wrap_update(invmod.InvariantEstimator, False)
    return current


def _chain(a: np.ndarray, lo: int, hi: int) -> np.ndarray:
    """a[hi] ... a[lo + 1]: the error transition from row (or grid point) lo to hi."""
    acc = np.eye(a.shape[1])
    for r in range(lo + 1, hi + 1):
        acc = a[r] @ acc
    return acc


def _cases():
    import verdicts as v

    from tracker.campaigns.sweep import trial_seed
    from tracker.core import scenario

    def robot_frame_150(i):
        base = scenario.load(v.SCENARIO_DIR / "consistency_robot_frame.toml")
        vals = {"estimation.filter": "invariant_ekf"}
        return scenario.with_overrides(base, {**vals, "seed": trial_seed(base.seed, vals, i)},
                                       source="bench")

    return {"ekf_landmarks": v.landmarks_case, "invariant_inconsistent_case": v.invariant_case,
            "ekf_inconsistent": v.inconsistent_case, "robot_frame_150": robot_frame_150}


def cache(name: str, n: int, stride: int, out: Path) -> None:
    import verdicts as v

    from tracker.core.runner import run

    current = _install_recorders()
    make = _cases()[name]
    nees, w, ps, trans, calls = [], [], [], [], []
    t0 = time.perf_counter()
    for seed in range(n):
        res = run(make(seed))
        est, t = current["est"], res.table
        rows = len(t["nees_robot"])
        p, a = est.covariance_rows(0, rows), np.array(est._trans[:rows])
        grid = np.arange(0, rows, stride)
        prod = [np.eye(p.shape[1])] + [_chain(a, grid[j - 1], grid[j])
                                       for j in range(1, grid.size)]
        nees.append(t["nees_robot"])
        w.append(v.robot_signed(t))
        ps.append(p[grid])
        trans.append(np.array(prod))
        calls.append(res.metrics["consistency_robot"])
    rows = min(x.size for x in nees)
    g = (rows - 1) // stride + 1
    out.mkdir(parents=True, exist_ok=True)
    np.savez(out / f"{name}.npz", nees=np.array([x[:rows] for x in nees]),
             w=np.array([x[:, :rows] for x in w]), P=np.array([x[:g] for x in ps]),
             A=np.array([x[:g] for x in trans]), verdict=np.array(calls), stride=stride)
    print(f"{name}: {n} runs, {rows} rows, {time.perf_counter() - t0:.0f} s")


# ---- the model's correlations ---------------------------------------------------------


def whitened_lagged(p: np.ndarray, a: np.ndarray, d: int = 3) -> np.ndarray:
    """C[s, t] = Cov(w_s, w_t) (m, m, d, d) of the jointly whitened first d components
    under H0, from grid covariances p (m, n, n) and transitions a (m, n, n), a[s] from
    grid point s - 1 to s: Cov(e_s, e_t) = a[s] ... a[t + 1] P_t."""
    m = p.shape[0]
    li = np.linalg.inv(np.linalg.cholesky(p[:, :d, :d]))
    q = p[:, :, :d] @ np.swapaxes(li, 1, 2)
    c = np.zeros((m, m, d, d))
    c[np.arange(m), np.arange(m)] = np.eye(d)
    stack = q[:1].copy()
    for s in range(1, m):
        stack = a[s] @ stack
        cs = li[s] @ stack[:, :d, :]
        c[s, :s], c[:s, s] = cs, np.swapaxes(cs, 1, 2)
        stack = np.concatenate([stack, q[s:s + 1]])
    return c


def _t_verdict(mean, cv, n_eff, dof, expected):
    z = (mean - expected) / (expected * cv / math.sqrt(n_eff))
    p = min(1.0, 2.0 * student_t.sf(abs(z), max(dof, 1.0)))
    return "honest" if p >= 0.05 else ("optimistic" if z > 0 else "pessimistic")


def v_model_tau(x, wg, c):
    m = c.shape[0]
    rho = np.sum(c * c, axis=(2, 3)) / c.shape[2]
    tau, ts = rho.sum() / m, (rho * rho).sum() / m
    x = x[np.isfinite(x)]
    return _t_verdict(x.mean(), x.std(ddof=1) / x.mean(), m / tau, m / ts - 1, 3.0)


def v_bonf_model_tau(x, wg, c):
    m, best = c.shape[0], (2.0, 0.0)
    for i in range(c.shape[2]):
        y = wg[i] ** 2
        rho = c[:, :, i, i] ** 2
        tau, ts = rho.sum() / m, (rho * rho).sum() / m
        z = (y.mean() - 1) / (y.std(ddof=1) / y.mean() / math.sqrt(m / tau))
        p = min(1.0, 2.0 * student_t.sf(abs(z), max(m / ts - 1, 1.0)))
        best = min(best, (p, z))
    return "honest" if 3 * best[0] >= 0.05 else ("optimistic" if best[1] > 0 else "pessimistic")


def v_gls_model(x, wg, c):
    m, c2 = c.shape[0], c ** 2
    a = np.maximum(np.linalg.solve(c2.sum(axis=(0, 1)) / m, np.ones(c.shape[2])), 0.0)
    a /= a.sum()
    y = (a[:, None] * wg ** 2).sum(0)
    rho = np.einsum("i,j,stij->st", a, a, c2) / (a @ a)
    return _t_verdict(y.mean(), y.std(ddof=1) / y.mean(), m / (rho.sum() / m),
                      m / ((rho * rho).sum() / m) - 1, 1.0)


def _sigma(c):
    m, d = c.shape[0], c.shape[2]
    return np.transpose(c, (0, 2, 1, 3)).reshape(m * d, m * d)


def v_traj_whitened(x, wg, c, p=None, a=None):
    """Prediction-error decomposition of the raw robot trajectory under the Gauss-Markov
    model with the one-step noise P_s - A_s P_{s-1} A_s^T (its negative part clipped)."""
    m, d = p.shape[0], 3
    pt = p.copy()
    for s in range(1, m):
        u = p[s] - a[s] @ p[s - 1] @ a[s].T
        ev, vec = np.linalg.eigh(0.5 * (u + u.T))
        pt[s] = a[s] @ pt[s - 1] @ a[s].T + (vec * np.maximum(ev, 1e-6 * ev.max())) @ vec.T
    big = np.zeros((m, d, m, d))
    stack = pt[:1, :, :d].copy()
    big[0, :, 0, :] = pt[0, :d, :d]
    for s in range(1, m):
        stack = a[s] @ stack
        big[s, :, :s, :] = np.transpose(stack[:, :d, :], (1, 0, 2))
        big[:s, :, s, :] = np.transpose(stack[:, :d, :], (0, 2, 1))
        big[s, :, s, :] = pt[s, :d, :d]
        stack = np.concatenate([stack, pt[s:s + 1, :, :d]])
    e = np.einsum("tij,jt->ti", np.linalg.cholesky(p[:, :d, :d]), wg)
    v = sl.solve_triangular(np.linalg.cholesky(big.reshape(m * d, m * d)), e.reshape(-1),
                            lower=True).reshape(m, d).T
    r = cons.mean_test(np.sum(v * v, axis=0), 3, signed=v)
    return r.verdict


def kl_modes(wg, sigma):
    lam, vec = np.linalg.eigh(sigma)
    order = np.argsort(lam)[::-1]
    lam, vec = lam[order], vec[:, order]
    return lam, vec.T @ wg.T.reshape(-1)


def v_kl_lam1(x, wg, c):
    lam, u = kl_modes(wg, _sigma(c))
    k = int((lam >= 1.0).sum())
    r = cons.mean_test(u[:k] ** 2 / lam[:k], 1.0) if k >= cons.MIN_SAMPLES else None
    return r.verdict if r else "none"


def model_taus(c):
    """(tau, tau_spread) on the grid from the H0 lagged correlation c (m, m, d, d): the
    slowest whitened component's, as the tool's data-driven estimate takes."""
    m = c.shape[0]
    taus, spreads = [], []
    for i in range(c.shape[2]):
        r2 = c[:, :, i, i] ** 2
        taus.append(r2.sum() / m)
        spreads.append((r2 * r2).sum() / m)
    return max(taus), max(spreads)


def v_pess_model(x, wg, c, w_full=None, stride=1, both=False):
    """The tool's test, but a mean below d (or any mean, ``both``) is judged with the
    longer of the two memories (the data's and the model's under H0, per component,
    slowest; the grid's tau carried to rows as 1 + stride (tau_grid - 1))."""
    x = np.asarray(x, float)
    keep = np.isfinite(x) & np.all(np.isfinite(w_full), axis=0)
    x, wf = x[keep], w_full[:, keep]
    m = x.mean()
    tau, ts = cons.autocorrelation_times(x, wf)
    if m < 3.0 or both:
        tm, tsm = model_taus(c)
        tau, ts = max(tau, 1 + (tm - 1) * stride), max(ts, 1 + (tsm - 1) * stride)
    return _t_verdict(m, x.std(ddof=1) / m, x.size / tau, x.size / ts - 1, 3.0)


VARIANTS = {"pess_model": v_pess_model, "max_model": v_pess_model, "model_tau": v_model_tau,
            "bonf_model_tau": v_bonf_model_tau, "gls_model": v_gls_model,
            "traj_whitened": v_traj_whitened, "kl_lam1": v_kl_lam1}


def evaluate(name: str, sub: int, runs: int | None, out: Path) -> None:
    z = np.load(out / f"{name}.npz")
    nees, w, ps, trans, stride = z["nees"], z["w"], z["P"], z["A"], int(z["stride"])
    n = len(nees) if runs is None else min(runs, len(nees))
    calls = {"verdict (tool)": Counter(z["verdict"][:n].tolist())}
    calls.update({k: Counter() for k in VARIANTS})
    for i in range(n):
        p = ps[i][::sub]
        a = np.array([np.eye(p.shape[1])] + [_chain(trans[i], (j - 1) * sub, j * sub)
                                             for j in range(1, p.shape[0])])
        c = whitened_lagged(p, a)
        wg = w[i][:, ::stride * sub]
        for k, f in VARIANTS.items():
            try:
                if k == "traj_whitened":
                    v = f(nees[i], wg, c, p, a)
                elif k in ("pess_model", "max_model"):
                    v = f(nees[i], wg, c, w[i], stride * sub, k == "max_model")
                else:
                    v = f(nees[i], wg, c)
            except np.linalg.LinAlgError:
                v = "failed"
            calls[k][v] += 1
    print(f"{name}: {n} runs, grid every {stride * sub} rows; share honest / optimistic / "
          "pessimistic (other)")
    for k, cnt in calls.items():
        other = {v: c / n for v, c in cnt.items() if v not in cons.VERDICTS}
        print(f"  {k:16s}" + "".join(f" {cnt[v] / n:6.3f}" for v in cons.VERDICTS)
              + (f"  {other}" if other else ""))


def kf() -> None:
    from test_consistency import kalman_random_walk

    for name, measured, seed in (("kf_dead_reckoning", False, 1), ("kf_observed", True, 2)):
        nees, signed = kalman_random_walk(200, 1000, 3, measured=measured, seed=seed)
        p, ps, gains = 1e-2, [], [1.0]
        for _ in range(1000):
            ps.append(p)
            p += 1e-4
            g = p / (p + 0.1) if measured else 0.0
            p *= 1.0 - g
            gains.append(1.0 - g)
        ps, a = np.array(ps), np.array(gains[:1000])
        for stride in (1, 5):
            grid = np.arange(0, 1000, stride)
            la = np.concatenate([[0.0], np.cumsum(np.log(a[1:]))])[grid]
            corr = np.exp(la[:, None] - la[None, :]) * np.sqrt(ps[grid][None, :] / ps[grid][:, None])
            corr = np.tril(corr)
            corr = corr + corr.T - np.diag(np.diag(corr))
            c = np.einsum("st,ij->stij", corr, np.eye(3))
            calls = {k: Counter() for k in ("verdict (tool)", "model_tau", "bonf_model_tau",
                                            "traj_whitened", "kl_lam1")}
            lam, vec = np.linalg.eigh(corr)
            order = np.argsort(lam)[::-1]
            lam, vec = lam[order], vec[:, order]
            kk = int((lam >= 1).sum())
            u_noise = ps.copy()
            u_noise[1:] = ps[1:] - a[1:] ** 2 * ps[:-1]
            for i in range(200):
                calls["verdict (tool)"][cons.mean_test(nees[i], 3, signed=signed[i]).verdict] += 1
                wg = signed[i][:, grid]
                calls["model_tau"][v_model_tau(nees[i][grid], wg, c)] += 1
                calls["bonf_model_tau"][v_bonf_model_tau(None, wg, c)] += 1
                e = signed[i] * np.sqrt(ps)
                inc = e.copy()
                inc[:, 1:] = e[:, 1:] - a[1:] * e[:, :-1]
                v = inc / np.sqrt(u_noise)
                calls["traj_whitened"][cons.mean_test((v * v).sum(0), 3, signed=v).verdict] += 1
                u = vec.T @ wg.T
                calls["kl_lam1"][cons.mean_test((u[:kk] ** 2 / lam[:kk, None]).reshape(-1),
                                                1.0).verdict] += 1
            print(f"{name}: 200 runs, grid every {stride} steps (traj_whitened on every step); "
                  "share honest / optimistic / pessimistic")
            for k, cnt in calls.items():
                print(f"  {k:16s}" + "".join(f" {cnt[v] / 200:6.3f}" for v in cons.VERDICTS))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=("cache", "eval", "kf"))
    ap.add_argument("case", nargs="?")
    ap.add_argument("n", nargs="?", type=int, default=200)
    ap.add_argument("--stride", type=int, default=5)
    ap.add_argument("--sub", type=int, default=1)
    ap.add_argument("--runs", type=int)
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    if args.what == "cache":
        cache(args.case, args.n, args.stride, args.out)
    elif args.what == "eval":
        evaluate(args.case, args.sub, args.runs, args.out)
    else:
        kf()


if __name__ == "__main__":
    main()
