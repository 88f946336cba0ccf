"""The figures behind the single-run consistency verdict (tracker.estimation.consistency).

Usage:
  /work/venv/bin/python bench/verdicts.py [--trials N]

For N seeded runs (default 200) of each of
  kf_dead_reckoning  an honest linear Kalman filter without measurements (3 dof, 1000
                     steps): the errors are a random walk, the long-memory case;
  kf_observed        the same filter with a measurement every step (short memory);
  ekf_landmarks      the plain joint EKF on scenarios/landmarks.toml, 40 s, guidance on
                     truth (near honest);
  invariant_inconsistent_case  issue 14's inconsistent configuration (robot-frame
                     bearings, no landmarks, a randomly turning target, PN on the estimate,
                     k = 2e-4 / 3e-4 m^2/m, 40 s, not stopped at capture) with the
                     invariant EKF (the consistent filter: the honest case that matters);
  ekf_inconsistent   the same with the plain EKF;
it prints the share of runs each test calls honest / optimistic / pessimistic (robot
NEES; for the EKF cases also target NEES and NIS with the verdict):
  verdict        consistency.mean_test (spread at the honest level, n_eff from the
                 signed errors, Student's t with the spread's degrees of freedom, and for
                 a mean below the dimension the longer of that memory and the filter's
                 own model's: tracker.estimation.memory; for the Kalman cases an
                 ErrorMemory driven by their filter; the whole run and its last half,
                 quarter and eighth, Bonferroni's p): what the tool reports;
  whole_run      the same on the whole run alone (the tool before the windows);
  three_windows  the same on the whole run, its last half and quarter;
  five_windows   the same down to the last sixteenth;
  data_memory    the same with the data's memory alone (the tool before the model's);
  own_spread_t   the same n_eff and degrees of freedom, but the run's own spread
                 (the plain t-test);
  batch_means_B  Student's t on B batch means of the NEES (B = 4, 10);
  chi2_band      the mean against the chi-square band of n independent samples (what
                 the reports showed before).
Runs in about four minutes on one core.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
from scipy.stats import t as student_t

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from test_consistency import (  # noqa: E402
    inconsistent_case,
    kalman_memory,
    kalman_random_walk,
)

from tracker.cli import SCENARIO_DIR  # noqa: E402
from tracker.core import runner, scenario  # noqa: E402
from tracker.core.runner import run  # noqa: E402
from tracker.estimation import consistency as cons  # noqa: E402
from tracker.estimation.memory import SPACING_S  # noqa: E402


def call(p: float, above: bool) -> str:
    return "honest" if p >= 0.05 else ("optimistic" if above else "pessimistic")


def own_spread_t(x, dof, signed):
    r = cons.mean_test(x, dof, signed=signed)
    z = (r.mean - dof) / (r.cv * r.mean / math.sqrt(r.n_eff))
    return call(2 * student_t.sf(abs(z), r.dof), r.mean > dof)


def batch_means(x, dof, n_batches):
    x = x[np.isfinite(x)]
    n = x.size // n_batches * n_batches
    bm = x[x.size - n:].reshape(n_batches, -1).mean(axis=1)
    z = (bm.mean() - dof) / (bm.std(ddof=1) / math.sqrt(n_batches))
    return call(2 * student_t.sf(abs(z), n_batches - 1), bm.mean() > dof)


def chi2_band(x, dof):
    x = x[np.isfinite(x)]
    lo, hi = cons.nees_bounds(dof, x.size)
    m = x.mean()
    return "honest" if lo <= m <= hi else ("optimistic" if m > hi else "pessimistic")


TESTS = {
    "verdict": lambda x, d, w, mt: cons.mean_test(x, d, signed=w, model_taus=mt).verdict,
    "whole_run": lambda x, d, w, mt: cons.mean_test(x, d, signed=w, model_taus=mt,
                                                    windows=(1.0,)).verdict,
    "three_windows": lambda x, d, w, mt: cons.mean_test(x, d, signed=w, model_taus=mt,
                                                        windows=(1.0, 0.5, 0.25)).verdict,
    "five_windows": lambda x, d, w, mt: cons.mean_test(
        x, d, signed=w, model_taus=mt, windows=(1.0, 0.5, 0.25, 0.125, 0.0625)).verdict,
    "data_memory": lambda x, d, w, mt: cons.mean_test(x, d, signed=w).verdict,
    "own_spread_t": lambda x, d, w, mt: own_spread_t(x, d, w),
    "batch_means_4": lambda x, d, w, mt: batch_means(x, d, 4),
    "batch_means_10": lambda x, d, w, mt: batch_means(x, d, 10),
    "chi2_band": lambda x, d, w, mt: chi2_band(x, d),
}


def shares(series, dof):
    out = {}
    for name, test in TESTS.items():
        calls = [test(x, dof, w, mt) for x, w, mt in series]
        out[name] = tuple(calls.count(v) / len(calls) for v in cons.VERDICTS)
    return out


def robot_signed(t):
    """The signed errors the tool's own verdict uses: jointly whitened, in the filter's
    coordinates (the run's nerr_robot_* columns)."""
    if "nerr_robot_x" in t:
        return np.vstack([t["nerr_robot_x"], t["nerr_robot_y"], t["nerr_robot_theta"]])
    eth = np.angle(np.exp(1j * (t["robot_theta_rad"] - t["est_robot_theta_rad"])))
    return np.vstack([(t["robot_x_m"] - t["est_robot_x_m"]) / np.sqrt(t["est_robot_cov_xx_m2"]),
                      (t["robot_y_m"] - t["est_robot_y_m"]) / np.sqrt(t["est_robot_cov_yy_m2"]),
                      eth / np.sqrt(t["est_robot_cov_thth_rad2"])])


def landmarks_case(seed: int) -> scenario.Scenario:
    sc = scenario.load(SCENARIO_DIR / "landmarks.toml")
    return scenario.with_overrides(sc, {"duration_s": 40.0, "seed": seed,
                                        "estimation.filter": "ekf",
                                        "estimation.guidance_uses_estimate": False},
                                   source="bench")


def invariant_case(seed: int) -> scenario.Scenario:
    return scenario.with_overrides(inconsistent_case(seed),
                                   {"estimation.filter": "invariant_ekf"}, source="bench")


def ekf_case(make, n):
    series, metrics, memory = [], [], {}
    model = runner._memory

    def keep(estimator):
        memory["m"] = model(estimator)
        return memory["m"]

    runner._memory = keep  # the run's model memory, for the tests beside the tool's
    try:
        for seed in range(n):
            res = run(make(seed))
            series.append((res.table["nees_robot"], robot_signed(res.table),
                           memory["m"]["robot"]))
            metrics.append(res.metrics)
    finally:
        runner._memory = model
    return series, metrics


def report(name, series, dof, metrics=None):
    print(f"\n{name} ({len(series)} runs, robot NEES, {dof} dof): share honest / optimistic / "
          "pessimistic")
    for test, (h, o, p) in shares(series, dof).items():
        print(f"  {test:15s} {h:6.3f} {o:6.3f} {p:6.3f}")
    if metrics:
        for key in ("consistency_robot", "consistency_target", "consistency_nis"):
            calls = [m[key] for m in metrics]
            print(f"  metrics {key:20s}" + "".join(
                f" {v} {calls.count(v) / len(calls):.3f}" for v in cons.VERDICTS))
        means = np.array([m["nees_robot_mean"] for m in metrics])
        n_eff = np.array([m["consistency_robot_n_eff"] for m in metrics])
        print(f"  robot NEES run means: median {np.median(means):.2f}, 10-90 % "
              f"[{np.percentile(means, 10):.2f}, {np.percentile(means, 90):.2f}]; n_eff median "
              f"{np.median(n_eff):.1f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=200)
    n = ap.parse_args().trials
    t0 = time.perf_counter()
    for name, measured, seed in (("kf_dead_reckoning", False, 1), ("kf_observed", True, 2)):
        nees, signed = kalman_random_walk(n, 1000, 3, measured=measured, seed=seed)
        # the model's memory on a grid of 5 rows
        km = kalman_memory(1000, measured=measured, dt=SPACING_S / 5)
        times = {}  # one axis stands for each: the same memory for every run's window

        def mt(first_row=0, km=km, times=times):
            if first_row not in times:
                times[first_row] = km.autocorrelation_times(slice(0, 1), first_row)
            return times[first_row]

        report(name, [(x, w, mt) for x, w in zip(nees, signed, strict=True)], 3)
    for name, make in (("ekf_landmarks", landmarks_case),
                       ("invariant_inconsistent_case", invariant_case),
                       ("ekf_inconsistent", inconsistent_case)):
        series, metrics = ekf_case(make, n)
        report(name, series, 3, metrics)
    print(f"\n{time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
