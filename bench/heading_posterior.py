"""Is the aligned chart's heading excess the filter's, or the problem's? (docs/heading_split.md)

Usage:
  /work/venv/bin/python bench/heading_posterior.py rbpf [--trials 40] [--particles 2000]
                                                        [--sampling tool|fixed|bayes]
  /work/venv/bin/python bench/heading_posterior.py sampling [--trials 200]
  /work/venv/bin/python bench/heading_posterior.py course [--trials 40] [--particles 2000]
(``--workers 2`` processes for rbpf and sampling.)

All run ``consistency_robot_frame`` (robot-frame bearings, no landmarks, a cv target,
150 s; trial i has seed 1000 + i) with the default filter, record each run's filter
inputs (every wheel-travel step and observation, in order) and replay them offline; the
replay is checked to be the run (heading to 1e-9), so the controls guidance chose came
from the filter being scored. Heading NEES is printed per time window (0-10, 10-30,
30-150 s) and over the whole run, averaged over the run's rows, then over trials with
its standard error.

Samplings of truth and prior. "tool": the tool's own (the truth is the scenario's state,
the filter's prior mean the truth plus a draw of the prior's sigmas from the run's
estimator stream). "fixed": the same with the draw from default_rng(5000 + i). "bayes":
the truth is the scenario's state plus that draw, the prior mean the scenario's state.
Under "bayes" an exact posterior is calibrated by construction (E[e e^T | data] = P, so
its mean NEES is the dimension whatever the nonlinearity: the controls depend on the
truth only through the data, since the run's filter starts at the prior mean); under the
others it need not be.

rbpf      Beside the filter, a Rao-Blackwellised particle filter of the same model:
          particles over the wheel noise (so each carries its heading path), and per
          particle an EKF of the target in the robot's *true* axes, whose motion,
          d' = R(-dth)(d + dt u - Delta), u' = R(-dth) u, is linear given that path. It
          is close to the exact posterior while its particles stay diverse; they do not
          for long, because the target's world course is a static parameter in disguise
          (heading + course in the robot's axes is constant): its smallest effective
          sample size is printed. Under "bayes" it is calibrated over 0-10 s and no
          longer over 10-30 s (1.25 +- 0.11 on 200 trials): a reference for 10 s.
sampling  The filter under "fixed" and "bayes"; also the robot's and the target's NEES.
course    The target's world course (the robot's heading plus the course in its axes),
          which only the prior and the first seconds' dead reckoning tell: its sd and
          NEES at 2, 5, 10, 20 and 30 s in the filter and in the particle filter.
"""

from __future__ import annotations

import argparse
import math
import multiprocessing
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tracker.cli import SCENARIO_DIR  # noqa: E402
from tracker.core import runner, scenario  # noqa: E402
from tracker.core.state import Pose2D  # noqa: E402
from tracker.estimation import aligned  # noqa: E402
from tracker.estimation.ekf import initial_estimate  # noqa: E402

WINDOWS_S = ((0.0, 10.0), (10.0, 30.0), (30.0, 150.0))


def start_filter(est, sc, x0: np.ndarray) -> None:
    """Put the aligned filter ``est`` at prior mean ``x0`` with the scenario's sigmas."""
    f = est._f
    f.x[:] = x0
    tr = est._cartesian_to_xi(x0)
    f.P = tr @ np.diag(prior_sigmas(sc) ** 2) @ tr.T


def recorded_run(sc, prior_mean=None):
    """Run ``sc``; returns (result, inputs, prior mean): every predict ("p", d_left,
    d_right, k_scale) and update ("u", observation) in order, and the filter's x0. With
    ``prior_mean`` the run's filter starts there (not at the tool's draw about the truth),
    so the controls guidance chose depend on the truth only through the data."""
    log, start = [], {}
    make = runner._make_estimator

    def recording(scenario_, s0, rng):
        est = make(scenario_, s0, rng)
        if prior_mean is not None:
            start_filter(est, scenario_, prior_mean)
        start["x0"] = np.array(est.x)
        predict, update = est.predict, est.update

        def rec_predict(d_left, d_right, k_scale=1.0):
            log.append(("p", d_left, d_right, k_scale))
            predict(d_left, d_right, k_scale)

        def rec_update(obs):
            log.append(("u", obs))
            return update(obs)
        est.predict, est.update = rec_predict, rec_update
        return est

    runner._make_estimator = recording
    try:
        res = runner.run(sc)
    finally:
        runner._make_estimator = make
    return res, log, start["x0"]


def prior_sigmas(sc) -> np.ndarray:
    """The prior's sigmas the filter is built with (``initial_estimate``'s; its draw unused)."""
    t = sc.target
    return initial_estimate(sc, Pose2D(sc.robot.x_m, sc.robot.y_m, sc.robot.theta_rad),
                            Pose2D(t.x_m, t.y_m, t.theta_rad), t.speed_mps,
                            np.random.default_rng(0))[1]


def replay_filter(sc, log, x0) -> tuple[np.ndarray, np.ndarray]:
    """The default filter (aligned chart) from prior mean ``x0`` with the scenario's prior
    sigmas, on the recorded inputs: its state (m, 7) and chart covariance (m, 7, 7) per
    row (the heading is column 2 of both)."""
    t = sc.target
    est = aligned.make_estimator(sc, Pose2D(sc.robot.x_m, sc.robot.y_m, sc.robot.theta_rad),
                                 Pose2D(t.x_m, t.y_m, t.theta_rad), t.speed_mps,
                                 np.random.default_rng(0))
    start_filter(est, sc, x0)
    f = est._f
    xs, ps = [np.array(f.x)], [np.array(f.P)]
    for ev in log:
        if ev[0] == "p":
            est.predict(ev[1], ev[2], ev[3])
            xs.append(np.array(f.x))
            ps.append(np.array(f.P))
        else:
            est.update(ev[1])
            xs[-1], ps[-1] = np.array(f.x), np.array(f.P)
    return np.array(xs), np.array(ps)


def filter_course(xs: np.ndarray, ps: np.ndarray) -> np.ndarray:
    """The target's world course atan2(v_y, v_x) and its first-order variance per row,
    (m, 2), from the filter's states and chart covariances."""
    t = aligned.AlignedEstimator._to_cartesian(xs)
    cov = t @ ps @ t.transpose(0, 2, 1)
    vx, vy = xs[:, 5], xs[:, 6]
    g = np.stack([-vy, vx], axis=1) / (vx * vx + vy * vy)[:, None]
    return np.stack([np.arctan2(vy, vx), np.einsum("ni,nij,nj->n", g, cov[:, 5:7, 5:7], g)],
                    axis=1)


def truth_rows(sc, table) -> np.ndarray:
    """The true state [x, y, th, x_T, y_T, v_x, v_y] per row (m, 7) of a cv run."""
    th_t = np.asarray(table["target_theta_rad"])
    return np.stack([np.asarray(table[k]) for k in (
        "robot_x_m", "robot_y_m", "robot_theta_rad", "target_x_m", "target_y_m")]
        + [sc.target.speed_mps * np.cos(th_t), sc.target.speed_mps * np.sin(th_t)], axis=1)


def block_nees(xs, ps, truth) -> dict[str, np.ndarray]:
    """Robot (3 dof), heading (1) and target (4) NEES per row, in the chart."""
    e = aligned.AlignedEstimator._errors_rows(xs, truth)

    def nees(sl):
        return np.einsum("ni,ni->n", e[:, sl], np.linalg.solve(ps[:, sl, sl], e[:, sl, None])[
            :, :, 0])
    return {"robot": nees(slice(0, 3)), "heading": e[:, 2] ** 2 / ps[:, 2, 2],
            "target": nees(slice(3, 7))}


def rbpf(sc, log, x0, n, rng, course=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The Rao-Blackwellised particle filter (module docstring) from prior mean ``x0``:
    (heading mean, heading variance, effective sample size) per row; with a list
    ``course``, the world course's mixture mean and variance are appended per row (each
    particle's course th + atan2(u_y, u_x), its spread to first order in u)."""
    est = sc.estimation
    b, dt = sc.robot.wheelbase_m, sc.sim.control_dt_s
    kl, kr = sc.odometry.k_left_m, sc.odometry.k_right_m
    sr, sb = sc.sensor.range_sigma_m, sc.sensor.bearing_sigma_rad
    th = x0[2] + est.init_robot_theta_sigma_rad * rng.standard_normal(n)
    c, s = np.cos(th), np.sin(th)
    dxw, dyw = x0[3] - x0[0], x0[4] - x0[1]
    m = np.empty((n, 4))  # (d, u) in each particle's true robot axes
    m[:, 0], m[:, 1] = c * dxw + s * dyw, -s * dxw + c * dyw
    m[:, 2], m[:, 3] = c * x0[5] + s * x0[6], -s * x0[5] + c * x0[6]
    p = np.zeros((n, 4, 4))
    p[:, 0, 0] = p[:, 1, 1] = est.init_target_pos_sigma_m ** 2 + est.init_robot_pos_sigma_m ** 2
    p[:, 2, 2] = p[:, 3, 3] = est.init_target_vel_sigma_mps ** 2
    logw = np.zeros(n)
    out = []

    def circular(w, a, spread):
        ref = a[np.argmax(w)]
        d = np.angle(np.exp(1j * (a - ref)))
        mu = float(w @ d)
        return ref + mu, float(w @ ((d - mu) ** 2 + spread))

    def moments(new: bool):
        w = np.exp(logw - logw.max())
        w /= w.sum()
        if course is not None:
            u2 = m[:, 2] ** 2 + m[:, 3] ** 2
            g = np.stack([-m[:, 3], m[:, 2]], axis=1) / u2[:, None]
            spread = np.einsum("ni,nij,nj->n", g, p[:, 2:4, 2:4], g)
            phi = circular(w, th + np.arctan2(m[:, 3], m[:, 2]), spread)
            if new:
                course.append(phi)
            else:
                course[-1] = phi
        return (*circular(w, th, 0.0), 1.0 / float(w @ w))

    out.append(moments(True))
    a = np.zeros((n, 4, 4))
    for ev in log:
        if ev[0] == "p":
            _, dl, dr, k = ev
            d_r = dr + math.sqrt(kr * k * abs(dr)) * rng.standard_normal(n)
            d_l = dl + math.sqrt(kl * k * abs(dl)) * rng.standard_normal(n)
            ds, dth = 0.5 * (d_r + d_l), (d_r - d_l) / b
            ax, ay = ds * np.cos(0.5 * dth), ds * np.sin(0.5 * dth)
            cr, sn = np.cos(dth), np.sin(dth)  # R(-dth) = [[cr, sn], [-sn, cr]]
            px, py = m[:, 0] + dt * m[:, 2] - ax, m[:, 1] + dt * m[:, 3] - ay
            vx, vy = m[:, 2].copy(), m[:, 3].copy()
            m[:, 0], m[:, 1] = cr * px + sn * py, -sn * px + cr * py
            m[:, 2], m[:, 3] = cr * vx + sn * vy, -sn * vx + cr * vy
            a[:, 0, 0] = a[:, 1, 1] = a[:, 2, 2] = a[:, 3, 3] = cr
            a[:, 0, 1] = a[:, 2, 3] = sn
            a[:, 1, 0] = a[:, 3, 2] = -sn
            a[:, 0, 2], a[:, 0, 3], a[:, 1, 2], a[:, 1, 3] = dt * cr, dt * sn, -dt * sn, dt * cr
            p = a @ p @ a.transpose(0, 2, 1)
            th = th + dth
            out.append(moments(True))
            continue
        obs = ev[1]
        r = np.hypot(m[:, 0], m[:, 1])
        h = np.zeros((n, 2, 4))
        h[:, 0, 0], h[:, 0, 1] = m[:, 0] / r, m[:, 1] / r
        h[:, 1, 0], h[:, 1, 1] = -m[:, 1] / r ** 2, m[:, 0] / r ** 2
        y = np.stack([obs.range_m - r, np.angle(np.exp(1j * (
            obs.bearing_rad - np.arctan2(m[:, 1], m[:, 0]))))], axis=1)
        s_ = h @ p @ h.transpose(0, 2, 1)
        s_[:, 0, 0] += sr ** 2
        s_[:, 1, 1] += sb ** 2
        si = np.linalg.inv(s_)
        logw += (-0.5 * np.einsum("ni,nij,nj->n", y, si, y)
                 - 0.5 * np.log(np.linalg.det(s_)))
        k_ = p @ h.transpose(0, 2, 1) @ si
        m = m + np.einsum("nij,nj->ni", k_, y)
        p = p - k_ @ s_ @ k_.transpose(0, 2, 1)
        p = 0.5 * (p + p.transpose(0, 2, 1))
        out[-1] = moments(False)
        w = np.exp(logw - logw.max())
        w /= w.sum()
        if 1.0 / float(w @ w) < n / 2:  # systematic resampling
            idx = np.minimum(np.searchsorted(np.cumsum(w), (rng.random() + np.arange(n)) / n),
                             n - 1)
            th, m, p, logw = th[idx], m[idx], p[idx], np.zeros(n)
    o = np.array(out)
    return o[:, 0], o[:, 1], o[:, 2]


def windowed(t_s, series) -> list[float]:
    """``series`` averaged over each window's rows, then over the whole run."""
    return [float(np.mean(series[(t_s >= a) & (t_s < b)])) for a, b in WINDOWS_S] + [
        float(np.mean(series))]


def window_nees(t_s, truth, mean, var) -> list[float]:
    """Heading NEES of (mean, var) against ``truth``, :func:`windowed`."""
    return windowed(t_s, np.angle(np.exp(1j * (truth - mean))) ** 2 / var)


def summary(label: str, rows: list[list[float]], whole: int = -1) -> None:
    """Mean ± standard error over trials per column; the median of column ``whole``
    (the heading's whole run)."""
    o = np.array(rows)
    cells = "   ".join(f"{o[:, j].mean():.3f} ± {o[:, j].std(ddof=1) / math.sqrt(len(o)):.3f}"
                       for j in range(o.shape[1]))
    print(f"{label:26s} {cells}   (median of the whole run {np.median(o[:, whole]):.3f})")


COURSE_TIMES_S = (2.0, 5.0, 10.0, 20.0, 30.0)


def course_study(n: int, particles: int, how: str) -> None:
    """The target's world course: its sd and NEES at a few times, filter vs particles."""
    sd = {"filter": [], "particles": []}
    nees = {"filter": [], "particles": []}
    for i in range(n):
        sc, res, log, x0 = sampled_run(i, how)
        t_s = np.asarray(res.table["t_s"])
        rows = [int(np.searchsorted(t_s, t)) for t in COURSE_TIMES_S]
        truth = sc.target.theta_rad
        theirs = []
        ours = filter_course(*replay_filter(sc, log, x0))
        rbpf(sc, log, x0, particles, np.random.default_rng(i), course=theirs)
        for label, c in (("filter", ours), ("particles", theirs)):
            c = np.array(c)[rows]
            sd[label].append(np.sqrt(c[:, 1]))
            nees[label].append(np.angle(np.exp(1j * (truth - c[:, 0]))) ** 2 / c[:, 1])
        print(f"{i:3d}: sd filter " + " ".join(f"{x:.3f}" for x in sd["filter"][-1])
              + " | particles " + " ".join(f"{x:.3f}" for x in sd["particles"][-1]),
              flush=True)
    print("the target's world course at " + ", ".join(f"{t:.0f}" for t in COURSE_TIMES_S)
          + f" s ({n} trials): mean sd (rad); NEES (of 1) mean ± se")
    for label in sd:
        a, b = np.array(sd[label]), np.array(nees[label])
        print(f"{label:10s} sd " + " ".join(f"{x:.3f}" for x in a.mean(axis=0)) + "   NEES "
              + "  ".join(f"{m:.2f} ± {e:.2f}" for m, e in zip(
                  b.mean(axis=0), b.std(axis=0, ddof=1) / math.sqrt(n), strict=True)))


def sampled_run(i: int, how: str):
    """Trial ``i`` (seed 1000 + i) under sampling ``how``: "tool" (the tool's own draw
    about the truth), "fixed" or "bayes" (module docstring; the draw from
    default_rng(5000 + i), the run's filter started at the prior mean). Returns
    (scenario, result, inputs, prior mean); the replay is checked against the run."""
    sc0 = scenario.load(SCENARIO_DIR / "consistency_robot_frame.toml")
    if how == "tool":
        sc = scenario.with_overrides(sc0, {"seed": 1000 + i}, source="bench")
        res, log, prior = recorded_run(sc)
    else:
        tg = sc0.target
        nominal = np.array([sc0.robot.x_m, sc0.robot.y_m, sc0.robot.theta_rad, tg.x_m, tg.y_m,
                            tg.speed_mps * math.cos(tg.theta_rad),
                            tg.speed_mps * math.sin(tg.theta_rad)])
        draw = prior_sigmas(sc0) * np.random.default_rng(5000 + i).standard_normal(7)
        truth0, prior = ((nominal, nominal + draw) if how == "fixed"
                         else (nominal + draw, nominal))
        sc = scenario.with_overrides(sc0, {
            "seed": 1000 + i, "robot.x_m": float(truth0[0]), "robot.y_m": float(truth0[1]),
            "robot.theta_rad": float(truth0[2]), "target.x_m": float(truth0[3]),
            "target.y_m": float(truth0[4]),
            "target.speed_mps": float(math.hypot(truth0[5], truth0[6])),
            "target.theta_rad": float(math.atan2(truth0[6], truth0[5]))}, source="bench")
        res, log, _ = recorded_run(sc, prior)
    return sc, res, log, prior


def replayed(sc, res, log, prior):
    """The filter replayed on a run's inputs, checked to be the run: (states, covs)."""
    xs, ps = replay_filter(sc, log, prior)
    diff = float(np.max(np.abs(xs[:, 2] - np.asarray(res.table["est_robot_theta_rad"]))))
    assert diff < 1e-9, f"the replay is not the run (heading differs by {diff})"
    return xs, ps


def sampling_trial(i: int, how: str) -> list[float]:
    """One trial of ``sampling``: heading NEES per window and over the run, then the
    robot's and the target's NEES over the run."""
    sc, res, log, prior = sampled_run(i, how)
    xs, ps = replayed(sc, res, log, prior)
    t_s = np.asarray(res.table["t_s"])
    nees = block_nees(xs, ps, truth_rows(sc, res.table))
    return windowed(t_s, nees["heading"]) + [float(np.mean(nees[k])) for k in ("robot", "target")]


def rbpf_trial(i: int, how: str, particles: int) -> tuple[list[float], list[float], float]:
    """One trial of ``rbpf``: heading NEES per window and over the run for the filter and
    the particle filter, and the particles' smallest effective sample size."""
    sc, res, log, prior = sampled_run(i, how)
    xs, ps = replayed(sc, res, log, prior)
    t_s, truth = np.asarray(res.table["t_s"]), np.asarray(res.table["robot_theta_rad"])
    mu, pv, ess = rbpf(sc, log, prior, particles, np.random.default_rng(i))
    return (window_nees(t_s, truth, xs[:, 2], ps[:, 2, 2]), window_nees(t_s, truth, mu, pv),
            float(ess.min()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mode", choices=("rbpf", "sampling", "course"))
    ap.add_argument("--trials", type=int, default=None)
    ap.add_argument("--particles", type=int, default=2000)
    ap.add_argument("--samplings", default="fixed,bayes",
                    help="sampling: which samplings, comma-separated (fixed, bayes)")
    ap.add_argument("--sampling", default="tool", choices=("tool", "fixed", "bayes"),
                    help="rbpf, course: the sampling of truth and prior")
    ap.add_argument("--workers", type=int, default=2, help="rbpf, sampling: processes")
    args = ap.parse_args()
    head = ("heading NEES (of 1), windows " + ", ".join(f"{a:.0f}-{b:.0f} s" for a, b in WINDOWS_S)
            + ", whole run")
    if args.mode == "course":
        course_study(args.trials or 40, args.particles, args.sampling)
        return
    if args.mode == "rbpf":
        n = args.trials or 40
        with multiprocessing.Pool(args.workers) as pool:
            out = pool.starmap(rbpf_trial, [(i, args.sampling, args.particles)
                                            for i in range(n)])
        print(f"{head}; trial: filter | particle filter, its smallest ESS "
              f"({args.sampling} sampling)")
        for i, (ours, theirs, ess) in enumerate(out):
            print(f"{i:3d}: " + " ".join(f"{x:5.2f}" for x in ours) + " | "
                  + " ".join(f"{x:5.2f}" for x in theirs) + f"  {ess:.0f}")
        summary("filter", [o[0] for o in out])
        summary(f"particle filter ({args.particles})", [o[1] for o in out])
        return
    n = args.trials or 200
    hows = args.samplings.split(",")
    jobs = [(i, how) for i in range(n) for how in hows]
    with multiprocessing.Pool(args.workers) as pool:
        rows = pool.starmap(sampling_trial, jobs, chunksize=4)
    print(f"{head}; then robot (of 3) and target (of 4) NEES over the whole run "
          f"({n} trials each)")
    for how in hows:
        summary(f"{how} sampling", [r for (_, h), r in zip(jobs, rows, strict=True) if h == how],
                whole=len(WINDOWS_S))


if __name__ == "__main__":
    main()
