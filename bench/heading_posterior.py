"""Is the aligned chart's heading excess the filter's, or the problem's? (docs/heading_split.md)

Usage:
  /work/venv/bin/python bench/heading_posterior.py rbpf [--trials 40] [--particles 2000]
                                                        [--sampling tool|fixed|bayes]
  /work/venv/bin/python bench/heading_posterior.py sampling [--trials 200]
  /work/venv/bin/python bench/heading_posterior.py course [--trials 40] [--particles 2000]
  /work/venv/bin/python bench/heading_posterior.py marginal [--trials 40] [--particles 4000]
                                                            [--drop-before S] [--save F]
  /work/venv/bin/python bench/heading_posterior.py batch [--trials 30]
(``--workers 2`` processes for rbpf, sampling and marginal.)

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
course    The target's world course (the robot's heading plus the course in its axes):
          its sd and NEES at 2, 5, 10, 20 and 30 s in the filter and in the particle
          filter.
marginal  A reference that does not collapse: the target moves straight, so its path is
          four static numbers (position at t = 0, velocity), and given them the robot is
          a well-observed EKF (range and bearing to a known moving point) whose
          innovations give the data's likelihood. The whole state at a time t is drawn
          (``--particles`` samples a pass, three adaptive passes) in the filter's chart
          and mapped to the world, weighted by prior x likelihood x the robot's
          conditional; the posterior of the world course and the heading at 10, 30, 60
          and 100 s against the filter's, with the truth drawn from the prior ("bayes"),
          so that the reference's own calibration (its RMS error against its sd) is
          printed beside. Its estimate is a function of the data alone: where its RMS
          error is below the filter's, the data hold the information the filter lost.
          Beside it a batch estimate (the four numbers at the posterior's mode).
batch     That batch estimate alone, with its Laplace variance: how accurate and how
          honest a smoother's heading would be, against the filter's (fast: no sampling).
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
    """Put the filter ``est`` at prior mean ``x0`` with the scenario's sigmas, its
    covariance in its own coordinates (the invariant charts' through their first-order
    map, the plain EKF's Cartesian)."""
    f = est._f if hasattr(est, "_f") else est._ekf
    f.x[:] = x0
    p0 = np.diag(prior_sigmas(sc) ** 2)
    if hasattr(est, "_cartesian_to_xi"):
        tr = est._cartesian_to_xi(x0)
        p0 = tr @ p0 @ tr.T
    f.P = p0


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


def replay_filter(sc, log, x0, cls=None) -> tuple[np.ndarray, np.ndarray]:
    """The default filter (aligned chart), or another (``cls``: the xi chart's
    InvariantEstimator, the plain JointEstimator), from prior mean ``x0`` with the
    scenario's prior sigmas, on the recorded inputs: its state (m, 7) and covariance in
    its own coordinates (m, 7, 7) per row (the heading is column 2 of both)."""
    t = sc.target
    make = aligned.make_estimator if cls is None else cls
    est = make(sc, Pose2D(sc.robot.x_m, sc.robot.y_m, sc.robot.theta_rad),
               Pose2D(t.x_m, t.y_m, t.theta_rad), t.speed_mps, np.random.default_rng(0))
    start_filter(est, sc, x0)
    xs, ps = [np.array(est.x)], [np.array(est.P)]
    for ev in log:
        if ev[0] == "p":
            est.predict(ev[1], ev[2], ev[3])
            xs.append(np.array(est.x))
            ps.append(np.array(est.P))
        else:
            est.update(ev[1])
            xs[-1], ps[-1] = np.array(est.x), np.array(est.P)
    return np.array(xs), np.array(ps)


def filter_course(xs: np.ndarray, ps: np.ndarray) -> np.ndarray:
    """The target's world course atan2(v_y, v_x) and its first-order variance per row,
    (m, 2), from the filter's states and chart covariances."""
    t = aligned.AlignedEstimator._to_cartesian(xs)
    cov = t @ ps @ t.transpose(0, 2, 1)
    vx, vy = xs[:, 5], xs[:, 6]
    with np.errstate(invalid="ignore", divide="ignore"):  # NaN where a restart zeroed v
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


MARGINAL_TIMES_S = (10.0, 30.0, 60.0, 100.0)


def _robot_ekf_given_target(sc, log, x0, p0v, n_rows):
    """Per sample of the target's static parameters ``p0v`` (n, 4: its position at t = 0 and
    its velocity; the target moves straight), the robot's EKF given that target, over the
    inputs of rows 0..n_rows (the updates of row n_rows included): the robot's mean (n, 3),
    covariance (n, 3, 3) and the data's log-likelihood (n,)."""
    b, dt = sc.robot.wheelbase_m, sc.sim.control_dt_s
    kl, kr = sc.odometry.k_left_m, sc.odometry.k_right_m
    r_cov = np.diag([sc.sensor.range_sigma_m ** 2, sc.sensor.bearing_sigma_rad ** 2])
    sig = prior_sigmas(sc)[:3]
    n = p0v.shape[0]
    m = np.tile(np.asarray(x0[:3], float), (n, 1))
    p = np.tile(np.diag(sig ** 2), (n, 1, 1))
    loglik = np.zeros(n)
    rows = 0
    f = np.tile(np.eye(3), (n, 1, 1))
    g = np.zeros((n, 3, 2))
    for ev in log:
        if ev[0] == "p":
            if rows == n_rows:
                break
            rows += 1
            _, dl, dr, k = ev
            ds, dth = 0.5 * (dr + dl), (dr - dl) / b
            thm = m[:, 2] + 0.5 * dth
            c, s = np.cos(thm), np.sin(thm)
            m[:, 0] += ds * c
            m[:, 1] += ds * s
            m[:, 2] += dth
            f[:, 0, 2], f[:, 1, 2] = -ds * s, ds * c
            h2b = 0.5 / b
            g[:, 0, 0], g[:, 0, 1] = 0.5 * c - ds * s * h2b, 0.5 * c + ds * s * h2b
            g[:, 1, 0], g[:, 1, 1] = 0.5 * s + ds * c * h2b, 0.5 * s - ds * c * h2b
            g[:, 2, 0], g[:, 2, 1] = 1.0 / b, -1.0 / b
            q = np.array([kr * k * abs(dr), kl * k * abs(dl)])
            p = f @ p @ f.transpose(0, 2, 1) + (g * q) @ g.transpose(0, 2, 1)
            continue
        obs = ev[1]
        t = rows * dt
        dx = p0v[:, 0] + t * p0v[:, 2] - m[:, 0]
        dy = p0v[:, 1] + t * p0v[:, 3] - m[:, 1]
        r2 = dx * dx + dy * dy
        r = np.sqrt(r2)
        h = np.zeros((n, 2, 3))
        h[:, 0, 0], h[:, 0, 1] = -dx / r, -dy / r
        h[:, 1, 0], h[:, 1, 1], h[:, 1, 2] = dy / r2, -dx / r2, -1.0
        y = np.stack([obs.range_m - r, np.angle(np.exp(1j * (
            obs.bearing_rad - np.arctan2(dy, dx) + m[:, 2])))], axis=1)
        s_ = h @ p @ h.transpose(0, 2, 1) + r_cov
        si = np.linalg.inv(s_)
        loglik += -0.5 * np.einsum("ni,nij,nj->n", y, si, y) - 0.5 * np.log(np.linalg.det(s_))
        k_ = p @ h.transpose(0, 2, 1) @ si
        m += np.einsum("nij,nj->ni", k_, y)
        p = p - k_ @ s_ @ k_.transpose(0, 2, 1)
        p = 0.5 * (p + p.transpose(0, 2, 1))
    return m, p, loglik


def marginal_reference(sc, log, x0, xs, ps, n_rows, n, rng, passes=3, nu=5.0):
    """The posterior at row ``n_rows`` by importance sampling of the whole state there
    (robot pose and target), drawn in the filter's chart and mapped to the world: the
    target density is p(target) p(data | target) p(robot | data, target), the target's
    four static parameters (its position at t = 0 and its velocity) entering through
    the robot's EKF given them (:func:`_robot_ekf_given_target`: well observed, so near
    exact). The chart's curvature (the target turned with the heading about the robot) is
    the posterior's, so a Student t (``nu``) there fits it; the first pass is about the
    filter's own estimate with twice its covariance, each later one about the previous
    pass's weighted mean and covariance (1.5 times), so that the last does not lean on the
    filter's covariance. Returns a dict: the world course's and the heading's posterior
    (mean, variance), the last pass's effective sample size."""
    from tracker.models import se2

    dt = sc.sim.control_dt_s
    t = n_rows * dt
    xh = xs[n_rows]
    mu, cov = np.zeros(7), 2.0 * ps[n_rows]
    sig = prior_sigmas(sc)[3:7]
    for k in range(passes):
        ell = np.linalg.cholesky(cov)
        z = rng.standard_normal((n, 7))
        scale = np.sqrt(nu / rng.chisquare(nu, n))
        dlt = mu + (z @ ell.T) * scale[:, None]
        u = np.linalg.solve(ell, (dlt - mu).T).T
        log_q = -0.5 * (nu + 7.0) * np.log1p(np.sum(u * u, axis=1) / nu)
        # the chart's map: p = R(xi_th) p_hat + V(xi_th) xi_p, th = th_hat + xi_th,
        # p_T = p + R(xi_th) (d_hat + w_T), v = R(xi_th) (v_hat + w_v)
        xt = dlt[:, 2]
        c, s = np.cos(xt), np.sin(xt)
        a, b = se2._v_coeffs(xt)
        px = c * xh[0] - s * xh[1] + a * dlt[:, 0] - b * dlt[:, 1]
        py = s * xh[0] + c * xh[1] + b * dlt[:, 0] + a * dlt[:, 1]
        rx, ry = xh[3] - xh[0] + dlt[:, 3], xh[4] - xh[1] + dlt[:, 4]
        ux, uy = xh[5] + dlt[:, 5], xh[6] + dlt[:, 6]
        vx, vy = c * ux - s * uy, s * ux + c * uy
        target = np.stack([px + c * rx - s * ry - t * vx, py + s * rx + c * ry - t * vy,
                           vx, vy], axis=1)
        log_q -= np.log(a * a + b * b)  # |det| of the map (V(xi_th) on the robot's position)
        log_prior = -0.5 * np.sum(((target - x0[3:7]) / sig) ** 2, axis=1)
        m, p, loglik = _robot_ekf_given_target(sc, log, x0, target, n_rows)
        e = np.stack([px - m[:, 0], py - m[:, 1],
                      np.angle(np.exp(1j * (xh[2] + xt - m[:, 2])))], axis=1)
        log_robot = (-0.5 * np.einsum("ni,nij,nj->n", e, np.linalg.inv(p), e)
                     - 0.5 * np.log(np.linalg.det(p)))
        logw = log_prior + loglik + log_robot - log_q
        w = np.exp(logw - logw.max())
        w /= w.sum()
        if k < passes - 1:
            # refit, keeping a twentieth of the last proposal so that a pass dominated by
            # a few samples cannot collapse the next
            mu = w @ dlt
            d = dlt - mu
            cov = 1.5 * (d.T * w) @ d + 0.05 * cov

    def circular(angles, ref):
        dev = np.angle(np.exp(1j * (angles - ref)))
        mean = float(w @ dev)
        return ref + mean, float(w @ (dev - mean) ** 2)

    course = circular(np.arctan2(target[:, 3], target[:, 2]), math.atan2(xh[6], xh[5]))
    heading = circular(xh[2] + xt, xh[2])
    return {"course": course, "heading": heading, "ess": 1.0 / float(w @ w)}


def batch_heading(sc, log, x0, xs, n_rows, variance: bool = True) -> tuple[float, float, bool]:
    """The heading at row ``n_rows`` of a batch estimate: the target's four static numbers
    at the mode of prior x likelihood (BFGS from the filter's estimate, central-difference
    gradients; the likelihood the robot's EKF given them, :func:`_robot_ekf_given_target`)
    and the robot's heading given that target. A smoother's answer, for comparison with
    the filter's and the posterior mean's. Returns (heading, its Laplace variance,
    whether the Hessian there is positive definite; NaN and True without ``variance``):
    the variance is the robot's given the
    mode plus g^T H^-1 g (H the negative log posterior's Hessian in the four numbers, g the
    heading's gradient in them; finite differences)."""
    from scipy.optimize import minimize

    t = n_rows * sc.sim.control_dt_s
    a = np.eye(4)
    a[0, 2] = a[1, 3] = -t
    start = a @ xs[n_rows, 3:7]
    scale = np.array([1.0, 1.0, 0.05, 0.05])
    sig = prior_sigmas(sc)[3:7]

    def negative_log_posterior(z):
        pts = start + z * scale
        m, p, loglik = _robot_ekf_given_target(sc, log, x0, pts, n_rows)
        return -(loglik - 0.5 * np.sum(((pts - x0[3:7]) / sig) ** 2, axis=1)), m, p

    def value_and_gradient(z, h=1e-3):
        steps = np.vstack([z] + [z + h * e for e in np.eye(4)] + [z - h * e for e in np.eye(4)])
        f = negative_log_posterior(steps)[0]
        return f[0], (f[1:5] - f[5:9]) / (2.0 * h)

    z0 = minimize(value_and_gradient, np.zeros(4), jac=True, method="BFGS",
                  options={"gtol": 1e-4, "maxiter": 100}).x
    if not variance:
        return float(negative_log_posterior(z0[None, :])[1][0, 2]), math.nan, True
    h, e = 0.02, np.eye(4)
    pairs = [(i, j) for i in range(4) for j in range(i + 1, 4)]
    pts = ([z0] + [z0 + h * e[i] for i in range(4)] + [z0 - h * e[i] for i in range(4)]
           + [z0 + h * (si * e[i] + sj * e[j]) for i, j in pairs
              for si, sj in ((1, 1), (1, -1), (-1, 1), (-1, -1))])
    f, m, p = negative_log_posterior(np.array(pts))
    hess = np.diag((f[1:5] - 2.0 * f[0] + f[5:9]) / h ** 2)
    for k, (i, j) in enumerate(pairs):
        fpp, fpm, fmp, fmm = f[9 + 4 * k:13 + 4 * k]
        hess[i, j] = hess[j, i] = (fpp - fpm - fmp + fmm) / (4.0 * h * h)
    g = (m[1:5, 2] - m[5:9, 2]) / (2.0 * h)
    definite = bool(np.all(np.linalg.eigvalsh(hess) > 0.0))
    var = float(p[0, 2, 2] + g @ np.linalg.solve(hess, g)) if definite else math.nan
    return float(m[0, 2]), var, definite


BATCH_TIMES_S = (10.0, 30.0, 60.0, 100.0)


def batch_trial(i: int) -> np.ndarray:
    """One trial of ``batch`` ("bayes" sampling): per time of BATCH_TIMES_S, the batch
    estimate's squared heading error, its Laplace variance, whether that is defined, and
    the filter's squared error and variance."""
    sc, res, log, prior = sampled_run(i, "bayes")
    xs, ps = replayed(sc, res, log, prior)
    truth = np.asarray(res.table["robot_theta_rad"])
    out = []
    for t in BATCH_TIMES_S:
        row = int(round(t / sc.sim.control_dt_s))
        h, var, definite = batch_heading(sc, log, prior, xs, row)
        out.append([_wrap(truth[row] - h) ** 2, var, float(definite),
                    _wrap(truth[row] - xs[row, 2]) ** 2, ps[row, 2, 2]])
    return np.array(out)


def batch_study(n: int, workers: int) -> None:
    """``batch``: the batch estimate's heading, accuracy and honesty, against the filter's."""
    with multiprocessing.Pool(workers) as pool:
        out = np.array(pool.map(batch_trial, range(n)))
    print(f"{n} trials (bayes sampling): heading sd / RMS / NEES (of 1) per time, batch "
          "estimate (Laplace) | filter, over the trials whose Hessian is positive definite")
    for k, t in enumerate(BATCH_TIMES_S):
        ok = out[:, k, 2] > 0
        o = out[ok, k]
        print(f"  {t:5.0f} s ({ok.sum():2d} trials)  batch {math.sqrt(o[:, 1].mean()):.3f} / "
              f"{math.sqrt(o[:, 0].mean()):.3f} / {np.mean(o[:, 0] / o[:, 1]):.2f} | filter "
              f"{math.sqrt(o[:, 4].mean()):.3f} / {math.sqrt(o[:, 3].mean()):.3f} / "
              f"{np.mean(o[:, 3] / o[:, 4]):.2f}")


def _drop_early(log, dt: float, before_s: float) -> list:
    """The inputs without the observations made before ``before_s``."""
    rows, kept = 0, []
    for ev in log:
        if ev[0] == "p":
            rows += 1
        elif rows * dt < before_s:
            continue
        kept.append(ev)
    return kept


def marginal_trial(i: int, how: str, n: int, drop_before_s: float = 0.0) -> np.ndarray:
    """One trial of ``marginal``: per time of MARGINAL_TIMES_S (rows), for the world
    course and then the heading: filter variance, its squared error, reference variance,
    its squared error, the two means' squared difference; then the reference's ESS; then
    the heading's squared error and variance in the xi chart's filter and the plain EKF
    on the same inputs; then the squared heading error of the batch estimate
    (:func:`batch_heading`). With ``drop_before_s`` every filter and the reference see the
    run's inputs without the observations made before then (the controls stay the
    run's)."""
    from tracker.estimation.ekf import JointEstimator
    from tracker.estimation.invariant import InvariantEstimator

    sc, res, log, prior = sampled_run(i, how)
    dt = sc.sim.control_dt_s
    if drop_before_s > 0.0:
        log = _drop_early(log, dt, drop_before_s)
        xs, ps = replay_filter(sc, log, prior)
    else:
        xs, ps = replayed(sc, res, log, prior)
    fc = filter_course(xs, ps)
    truth_th = np.asarray(res.table["robot_theta_rad"])
    others = [replay_filter(sc, log, prior, cls) for cls in (InvariantEstimator,
                                                              JointEstimator)]
    rng = np.random.default_rng(9000 + i)
    out = []
    for t in MARGINAL_TIMES_S:
        row = int(round(t / dt))
        ref = marginal_reference(sc, log, prior, xs, ps, row, n, rng)
        cells = []
        for (fm, fv), (rm, rv), truth in (
                (fc[row], ref["course"], sc.target.theta_rad),
                ((xs[row, 2], ps[row, 2, 2]), ref["heading"], float(truth_th[row]))):
            cells += [fv, _wrap(truth - fm) ** 2, rv, _wrap(truth - rm) ** 2,
                      _wrap(fm - rm) ** 2]
        cells.append(ref["ess"])
        for oxs, ops in others:
            cells += [_wrap(float(truth_th[row]) - oxs[row, 2]) ** 2, ops[row, 2, 2]]
        batch = batch_heading(sc, log, prior, xs, row, variance=False)[0]
        cells.append(_wrap(float(truth_th[row]) - batch) ** 2)
        out.append(cells)
    return np.array(out)


def _marginal_job(args) -> np.ndarray:
    return marginal_trial(*args)


def _wrap(a: float) -> float:
    return float(np.angle(np.exp(1j * a)))


def marginal_study(n: int, how: str, samples: int, workers: int,
                   drop_before_s: float = 0.0, save: str | None = None) -> None:
    """``marginal``: filter against the importance-sampled posterior, per time."""
    rows = []
    if drop_before_s > 0.0:
        print(f"(every filter and the reference without the observations before "
              f"{drop_before_s:g} s)")
    jobs = [(i, how, samples, drop_before_s) for i in range(n)]
    with multiprocessing.Pool(workers) as pool:
        for i, o in enumerate(pool.imap(_marginal_job, jobs)):
            rows.append(o)
            print(f"trial {i}: course sd filter | reference " + "  ".join(
                f"{math.sqrt(r[0]):.3f} | {math.sqrt(r[2]):.3f}" for r in o) + "   ESS "
                + " ".join(f"{r[10]:.0f}" for r in o), flush=True)
    out = np.array(rows)
    if save is not None:
        np.save(save, out)
        print(f"(the trials' rows saved to {save}: marginal_summary(np.load(...)) prints "
              "the table again)")
    marginal_summary(out, how, samples)


#: A trial's reference at a time counts only with at least this effective sample size.
MIN_ESS = 50


def marginal_summary(out: np.ndarray, how: str, samples: int) -> None:
    """Print ``marginal``'s table from the trials' rows (:func:`marginal_trial`)."""
    n = out.shape[0]
    print(f"{n} trials ({how} sampling), {samples} samples a pass; per time, over the "
          f"trials whose reference has ESS >= {MIN_ESS}: the rms of the sd and the RMS "
          "error, filter | reference, and the mean of (filter - reference mean)^2 / filter "
          "variance")
    ess = out[:, :, 10]
    for j, part in ((0, "world course"), (5, "heading")):
        print(part)
        for k, t in enumerate(MARGINAL_TIMES_S):
            ok = ess[:, k] >= MIN_ESS
            o = out[ok, k, j:j + 5]
            print(f"  {t:5.0f} s ({ok.sum():2d} trials)  filter sd {math.sqrt(o[:, 0].mean()):.3f}"
                  f" RMS {math.sqrt(o[:, 1].mean()):.3f} | reference sd "
                  f"{math.sqrt(o[:, 2].mean()):.3f} RMS {math.sqrt(o[:, 3].mean()):.3f}"
                  f" | gap {np.mean(o[:, 4] / o[:, 0]):.2f}")
    for j, name in ((11, "xi chart"), (13, "plain EKF")):
        print(f"heading in the {name} (same runs and trials): sd / RMS " + ", ".join(
            f"{math.sqrt(out[ess[:, k] >= MIN_ESS, k, j + 1].mean()):.3f} / "
            f"{math.sqrt(out[ess[:, k] >= MIN_ESS, k, j].mean()):.3f}"
            for k in range(len(MARGINAL_TIMES_S))))
    print("heading of the batch estimate (the target's four numbers at the posterior's mode, "
          "the robot given them): RMS " + ", ".join(
              f"{math.sqrt(out[ess[:, k] >= MIN_ESS, k, 15].mean()):.3f}"
              for k in range(len(MARGINAL_TIMES_S))))
    print("ESS median (min) per time: " + ", ".join(
        f"{np.median(ess[:, k]):.0f} ({ess[:, k].min():.0f})"
        for k in range(len(MARGINAL_TIMES_S))))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mode", choices=("rbpf", "sampling", "course", "marginal", "batch"))
    ap.add_argument("--trials", type=int, default=None)
    ap.add_argument("--particles", type=int, default=2000)
    ap.add_argument("--samplings", default="fixed,bayes",
                    help="sampling: which samplings, comma-separated (fixed, bayes)")
    ap.add_argument("--sampling", default="tool", choices=("tool", "fixed", "bayes"),
                    help="rbpf, course: the sampling of truth and prior")
    ap.add_argument("--workers", type=int, default=2, help="rbpf, sampling: processes")
    ap.add_argument("--drop-before", type=float, default=0.0,
                    help="marginal: leave out the observations made before this time (s)")
    ap.add_argument("--save", default=None, help="marginal: save the trials' rows (.npy)")
    args = ap.parse_args()
    head = ("heading NEES (of 1), windows " + ", ".join(f"{a:.0f}-{b:.0f} s" for a, b in WINDOWS_S)
            + ", whole run")
    if args.mode == "batch":
        batch_study(args.trials or 30, args.workers)
        return
    if args.mode == "marginal":
        marginal_study(args.trials or 40, args.sampling if args.sampling != "tool" else "bayes",
                       args.particles if args.particles != 2000 else 4000, args.workers,
                       args.drop_before, args.save)
        return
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
