"""The numbers behind the test suite's closed-form and consistency checks, printed.

Usage:
  /work/venv/bin/python bench/validation_figures.py

Prints (a) pure-pursuit capture times against the closed form, (b) PN capture times
between the collision-course bound and the pursuit time, (c) the Chong-Kleeman
straight-line covariance by propagation and by Monte Carlo of the ideal encoder noise,
(d) mean NEES and NIS of the joint EKF against their chi-square bounds on the honest
case of tests/test_estimation.py, and the long-run robot-frame case. It reuses the
tests' own helpers, so the figures are those the tests assert on. About a minute.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

import test_estimation as te  # noqa: E402
import test_guidance as tg  # noqa: E402
import test_odometry as to  # noqa: E402

from tracker.models import odometry  # noqa: E402


def capture_times() -> None:
    print("pure pursuit, dt = 0.002 s, capture radius 0.01 m (closed form with the final range)")
    for name, geom in zip(("crossing", "tail", "head_on", "seed", "oblique"), tg.GEOMETRIES,
                          strict=True):
        r0, psi0, v_p, v_t, th_t = geom
        res = tg.chase(*geom, dt=0.002, rc=0.01)
        t = res.table
        want = tg.pursuit_time(r0, th_t - psi0, v_p, v_t, rc=t["range_m"][-1],
                               phi_c=t["target_theta_rad"][-1] - t["los_rad"][-1])
        got = res.metrics["capture_time_s"]
        print(f"  {name:<9} T = {tg.pursuit_time(r0, th_t - psi0, v_p, v_t):8.4f} s (r = 0)  "
              f"T_rc = {want:8.4f} s  run {got:8.4f} s  error {got - want:+.4f} s "
              f"({(got - want) / 0.002:+.2f} dt)")
    print("PN, dt = 0.01 s, capture radius 0.05 m: collision-course bound <= T_PN <= pursuit T")
    for geom in (tg.GEOMETRIES[0], tg.GEOMETRIES[3], tg.GEOMETRIES[4]):
        r0, psi0, v_p, v_t, th_t = geom
        lo, hi = tg.collision_course_bound(*geom, 0.05), tg.pursuit_time(r0, th_t - psi0, v_p, v_t)
        line = []
        for law, N in (("rate", 3.0), ("linear", 3.0), ("rate", 5.0)):
            c = (1 - N) * psi0 if law == "linear" else 0.0
            res = tg.chase(*geom, dt=0.01, rc=0.05, law=law, N=N, c=c)
            line.append(f"{law} N={N:g}: {res.metrics['capture_time_s']:.2f}")
        print(f"  bound {lo:.2f} s <= " + ", ".join(line) + f" <= {hi:.2f} s")


def covariance() -> None:
    k, D, n, b = 1e-5, 20.0, 400, 0.3
    pose, cov = np.zeros(3), np.zeros((3, 3))
    for _ in range(n):
        pose, cov = odometry.propagate(pose, cov, D / n, D / n, wheelbase_m=b, k_left_m=k,
                                       k_right_m=k)
    cf = to.chong_kleeman_straight(k, D, b)
    print(f"Chong-Kleeman straight line, k = {k:g} m^2/m, D = {D:g} m, {n} steps of propagate:")
    for key, (i, j) in (("xx", (0, 0)), ("yy", (1, 1)), ("tt", (2, 2)), ("yt", (1, 2))):
        print(f"  P{key}: closed form {cf[key]:.6e}, propagated {cov[i, j]:.6e}, "
              f"relative error {cov[i, j] / cf[key] - 1:+.2e}")
    k, D, n, M = 1e-6, 1.0, 25, 1500
    end = to.monte_carlo_odometry(D / n, D / n, n, k, M, seed=20261212)
    s = np.cov(end.T)
    cf = to.chong_kleeman_straight(k, D, b)
    print(f"  Monte Carlo of EncoderModel noise, k = {k:g}, D = {D:g} m, M = {M} "
          f"(1-sigma of a sample variance: {math.sqrt(2 / (M - 1)):.1%}):")
    for key, (i, j) in (("xx", (0, 0)), ("yy", (1, 1)), ("tt", (2, 2)), ("yt", (1, 2))):
        print(f"  P{key}: sample {s[i, j]:.4e} vs {cf[key]:.4e}: {s[i, j] / cf[key] - 1:+.1%}")


def consistency() -> None:
    M = 30
    mc = te.monte_carlo(M, te.HONEST)
    print(f"joint EKF, honest case (world-frame bearing, CV target, k = 1e-8), M = {M} runs, "
          f"{mc['nees_robot'].shape[1] - 1} steps:")
    for name, dof in (("nees_robot", 3), ("nees_target", 4), ("nis", 2)):
        lo, hi = te.anees_bounds(M, dof, 0.95)
        avg = np.nanmean(mc[name], axis=0)
        avg = avg[np.isfinite(avg)]
        inside = np.mean((avg > lo) & (avg < hi))
        print(f"  {name:<12} mean over time and runs {avg.mean():.3f} (dof {dof}); per-instant "
              f"M-run averages inside the 95 % band [{lo:.2f}, {hi:.2f}]: {inside:.0%}")
    M = 10
    data = {**te.HONEST, "duration_s": 150.0, "odometry": {"k_left_m": 1e-6, "k_right_m": 1e-6},
            "sensor": {**te.HONEST["sensor"], "bearing_frame": "robot"},
            "estimation": {"target_accel_sigma_mps2": 0.3}}
    lo, hi = te.anees_bounds(M, 3, 0.99)
    print(f"long run, 150 s, k = 1e-6, target accel 0.3, M = {M} (99 % band [{lo:.2f}, {hi:.2f}]):")
    for frame in ("robot", "world"):
        mc = te.monte_carlo(M, {**data, "sensor": {**data["sensor"], "bearing_frame": frame}},
                            first_seed=100)
        a = mc["nees_robot"]
        per = a[:, -100:].mean(axis=1)
        print(f"  {frame}-frame bearing: robot NEES first 30 s {a[:, :300].mean():.2f}, last 10 s "
              f"{a[:, -100:].mean():.2f} (median run {np.median(per):.2f}, worst {per.max():.1f}); "
              f"dead-reckoning position NEES (2 dof) last 10 s "
              f"{np.nanmean(mc['nees_odo_pos'][:, -100:]):.2f}")


if __name__ == "__main__":
    capture_times()
    covariance()
    consistency()
