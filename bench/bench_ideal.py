"""Ideal-world loop throughput with the filter on, and where the time goes.

Usage:
  /work/venv/bin/python bench/bench_ideal.py [--steps N] [--repeats R]

Prints control steps per second of ``tracker.core.runner.run`` on the ideal backend
(EKF on, robot-frame bearing, 10 Hz sensor, two landmarks, CV target model, a
weaving target that is not caught within the run), best of R repeats
without any profiler, then one cProfile run whose cumulative times are split into
the loop's stages: guidance (law + wheel mapping), backend (world step and
encoders), odometry (dead-reckoning track with its Chong-Kleeman covariance),
filter (EKF predict and gated updates), sensing (simulated measurements),
recording (the per-step row: truth, estimate, covariance, NEES), and the rest
(the loop itself). The profiler inflates call-heavy stages, so read the split as
shares, and the throughput from the unprofiled runs.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from tracker.core import runner, scenario  # noqa: E402

#: (stage, [(file suffix, function name), ...]) -- cumulative times are summed.
STAGES = (
    ("guidance", [("guidance.py", "command"), ("wheel_control.py", "twist_to_wheel_speeds")]),
    ("backend", [("backend.py", "step")]),
    ("odometry", [("odometry.py", "propagate")]),
    ("filter", [("ekf.py", "predict"), ("ekf.py", "update")]),
    ("sensing", [("sensing.py", "measure"), ("sensing.py", "due")]),
    ("recording", [("runner.py", "record")]),
)


def bench_scenario(n_steps: int) -> scenario.Scenario:
    dt = 0.02
    return scenario.from_dict({
        "name": "bench_ideal",
        "duration_s": n_steps * dt,
        "seed": 7,
        "sim": {"control_dt_s": dt, "stop_on_capture": False},
        # A weaving target far enough and fast enough not to be caught: every step is
        # a full step (no post-capture orbiting, where the gate rejects most updates).
        "target": {"maneuver": "weave", "x_m": 60.0, "y_m": 40.0, "speed_mps": 0.95,
                   "theta_rad": 0.588},  # moving away from the robot
        "estimation": {"landmarks": [{"x_m": 5.0, "y_m": 0.0}, {"x_m": 0.0, "y_m": 8.0}]},
    }, "bench")


def split(stats: pstats.Stats) -> dict[str, float]:
    cum = {}
    for (file, _line, func), (_cc, _nc, _tt, ct, _callers) in stats.stats.items():
        for stage, keys in STAGES:
            for suffix, name in keys:
                if func == name and file.endswith(os.sep + suffix):
                    # Keep the outermost entry: recursion does not occur here.
                    cum[stage] = cum.get(stage, 0.0) + ct
    return cum


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=20_000, help="control steps per run")
    ap.add_argument("--repeats", type=int, default=3, help="unprofiled runs (best is reported)")
    args = ap.parse_args(argv)
    sc = bench_scenario(args.steps)
    runner.run(bench_scenario(200))  # warm imports (filterpy, scipy)

    rates, cpu_rates = [], []
    for _ in range(args.repeats):
        c0 = time.process_time()
        result = runner.run(sc)
        cpu = time.process_time() - c0
        n = result.metrics["n_control_steps"]
        rates.append(n / result.metrics["loop_wall_time_s"])
        cpu_rates.append(n / cpu)
    print(f"ideal backend, EKF on ({result.extras['n_target_accepted']} target and "
          f"{result.extras['n_landmark_accepted']} landmark updates accepted), "
          f"{n} control steps of {sc.sim.control_dt_s} s, load average "
          f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print(f"  loop, wall clock: {max(rates):,.0f} control steps/s (best of {args.repeats}; "
          f"all: {', '.join(f'{r:,.0f}' for r in rates)})")
    print(f"  whole run() per CPU second of this process (setup and metrics included, "
          f"insensitive to other processes): {max(cpu_rates):,.0f} steps/s")
    print(f"  real-time factor: {max(rates) * sc.sim.control_dt_s:,.0f}x")

    prof = cProfile.Profile()
    prof.enable()
    runner.run(sc)
    prof.disable()
    stats = pstats.Stats(prof)
    loop = next(ct for (file, _l, func), (_c, _n, _t, ct, _cl) in stats.stats.items()
                if func == "run" and file.endswith(os.sep + "runner.py"))
    cum = split(stats)
    print(f"  cost split (cProfile, {loop / n * 1e6:.1f} us/step under the profiler):")
    rest = loop
    for stage, _ in STAGES:
        t = cum.get(stage, 0.0)
        rest -= t
        print(f"    {stage:<10} {100 * t / loop:5.1f} %  {t / n * 1e6:6.1f} us/step")
    print(f"    {'loop/rest':<10} {100 * rest / loop:5.1f} %  {rest / n * 1e6:6.1f} us/step")
    return 0


if __name__ == "__main__":
    sys.exit(main())
