"""The aligned chart's heading excess, split into the target's world course and its course
in the robot's axes (docs/heading_split.md).

Usage:
  /work/venv/bin/python bench/course_split.py nees [--trials 100] [--workers 2]
  /work/venv/bin/python bench/course_split.py where [--trials 10]

Both run ``consistency_robot_frame`` with the default filter (the aligned chart) on the
trial seeds ``tracker sweep consistency_robot_frame --trials N`` uses. In the chart the
target's world velocity is v_T = R(xi_th) (v_hat + w_v), so to first order its world
course error is xi_th + u^T w_v, u = J v_hat / |v_hat|^2: the robot's heading error plus
the course error in the robot's axes. With robot-frame bearings the second is what the
sensor sees; the first moves alone under a rotation of the whole world about the robot
(which no single observation sees; the whole run's geometry does:
``heading_posterior.py marginal``).

nees   NEES (of 1) of the heading xi_th, the world course xi_th + u^T w_v, the course in
       the robot's axes u^T w_v and the speed error along v_hat, per window (0-10, 10-30,
       30-150 s, whole run; averaged over rows, then over trials with the standard
       error), and per window the filter's sd and the RMS error (root mean squares over
       rows and trials).
where  The change of the filter's world-course variance u^T P u (with xi_th) over each
       10 s window, summed over predicts and over updates, averaged over the trials.
"""

from __future__ import annotations

import argparse
import multiprocessing
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tracker.campaigns.sweep import trial_seed  # noqa: E402
from tracker.cli import SCENARIO_DIR  # noqa: E402
from tracker.core import runner, scenario  # noqa: E402
from tracker.estimation import aligned  # noqa: E402

WINDOWS_S = ((0.0, 10.0), (10.0, 30.0), (30.0, 150.0), (0.0, 150.1))
PARTS = ("heading", "world course", "course in robot axes", "speed")


def _scenario(i: int) -> scenario.Scenario:
    base = scenario.load(SCENARIO_DIR / "consistency_robot_frame.toml")
    return scenario.with_overrides(base, {"seed": trial_seed(base.seed, {}, i)}, source="bench")


def _directions(x: np.ndarray) -> dict[str, np.ndarray]:
    """Per row (m, 7) the linear functionals of the chart's error for each part."""
    vx, vy = x[:, 5], x[:, 6]
    v2 = vx * vx + vy * vy
    g = {k: np.zeros((x.shape[0], 7)) for k in PARTS}
    g["heading"][:, 2] = 1.0
    g["course in robot axes"][:, 5], g["course in robot axes"][:, 6] = -vy / v2, vx / v2
    g["world course"] = g["heading"] + g["course in robot axes"]
    g["speed"][:, 5], g["speed"][:, 6] = vx / np.sqrt(v2), vy / np.sqrt(v2)
    return g


def nees_trial(i: int):
    """Per part (NEES series, variance series) of trial i, and its times."""
    keep = {}
    model = runner._memory

    def grab(estimator):
        keep["est"] = estimator
        return model(estimator)

    runner._memory = grab  # the run's estimator, for its covariance rows
    try:
        sc = _scenario(i)
        res = runner.run(sc)
    finally:
        runner._memory = model
    t, est = res.table, keep["est"]
    n = t["t_s"].size
    p = est.covariance_rows(0, n)
    x = np.column_stack([t["est_robot_x_m"], t["est_robot_y_m"], t["est_robot_theta_rad"],
                         t["est_target_x_m"], t["est_target_y_m"], t["est_target_vx_mps"],
                         t["est_target_vy_mps"]])
    sp = sc.target.speed_mps
    truth = np.column_stack([t["robot_x_m"], t["robot_y_m"], t["robot_theta_rad"],
                             t["target_x_m"], t["target_y_m"], sp * np.cos(t["target_theta_rad"]),
                             sp * np.sin(t["target_theta_rad"])])
    e = aligned.AlignedEstimator._errors_rows(x, truth)
    out = {}
    for k, g in _directions(x).items():
        err = np.einsum("ti,ti->t", g, e)
        var = np.einsum("ti,tij,tj->t", g, p, g)
        out[k] = (err * err / var, var, err * err)
    return t["t_s"], out, res.metrics


def nees(n: int, workers: int) -> None:
    with multiprocessing.Pool(workers) as pool:
        res = pool.map(nees_trial, range(n))
    ts = res[0][0]
    masks = [(ts >= a) & (ts < b) for a, b in WINDOWS_S]
    print(f"consistency_robot_frame, {n} trials: NEES (of 1) per window "
          + ", ".join(f"{a:.0f}-{b:.0f} s" for a, b in WINDOWS_S[:-1]) + ", whole run; "
          "then the filter's sd and the RMS error (rad; speed m/s)")
    for k in PARTS:
        per = np.array([[r[1][k][0][m].mean() for m in masks] for r in res])
        sd = np.sqrt(np.array([[r[1][k][1][m].mean() for m in masks] for r in res]).mean(0))
        rms = np.sqrt(np.array([[r[1][k][2][m].mean() for m in masks] for r in res]).mean(0))
        mean, se = per.mean(0), per.std(0, ddof=1) / np.sqrt(n)
        print(f"  {k:21s}" + "  ".join(f"{a:.3f} ± {b:.3f}" for a, b in zip(mean, se, strict=True))
              + "   sd " + " ".join(f"{v:.4f}" for v in sd)
              + "   RMS " + " ".join(f"{v:.4f}" for v in rms))


def where(n: int) -> None:
    acc: dict[tuple[str, int], float] = {}
    step = {"k": 0}
    dt = _scenario(0).sim.control_dt_s

    def course_var(est) -> float:
        x, p = est._f.x, np.array(est._f.P)
        g = _directions(np.asarray(x)[None, :])["world course"][0]
        return float(g @ p @ g)

    def window() -> int:
        return min(int(step["k"] * dt // 10.0), 14)

    predict, update = aligned.AlignedEstimator.predict, aligned.AlignedEstimator.update

    def new_predict(self, *a, **kw):
        before = course_var(self)
        predict(self, *a, **kw)
        step["k"] += 1
        key = ("predicts", window())
        acc[key] = acc.get(key, 0.0) + course_var(self) - before

    def new_update(self, obs):
        before = course_var(self)
        out = update(self, obs)
        key = ("updates", window())
        acc[key] = acc.get(key, 0.0) + course_var(self) - before
        return out

    aligned.AlignedEstimator.predict, aligned.AlignedEstimator.update = new_predict, new_update
    try:
        for i in range(n):
            step["k"] = 0
            runner.run(_scenario(i))
    finally:
        aligned.AlignedEstimator.predict, aligned.AlignedEstimator.update = predict, update
    print(f"consistency_robot_frame, {n} trials: change of the filter's world-course variance "
          "(rad^2) over each 10 s window, mean over trials")
    for w in range(15):
        print(f"  {10 * w:3d}-{10 * w + 10:3d} s: predicts {acc.get(('predicts', w), 0) / n:+.5f}"
              f"  updates {acc.get(('updates', w), 0) / n:+.5f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mode", choices=("nees", "where"))
    ap.add_argument("--trials", type=int, default=None)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    if args.mode == "nees":
        nees(args.trials or 100, args.workers)
    else:
        where(args.trials or 10)


if __name__ == "__main__":
    main()
