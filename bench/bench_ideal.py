"""Ideal-world loop throughput with sensing and the filter on and off, and where the time goes.

Usage:
  /work/venv/bin/python bench/bench_ideal.py [--steps N] [--pairs P] [--profile]
                                             [--tree DIR] [--json]

The scenario: the ideal backend, the plain EKF ("ekf", or ``--filter invariant_ekf``; CV
target model, robot-frame bearing, 10 Hz sensor, two landmarks), a weaving target not caught within the
run, 200 s (10,000 control steps of 0.02 s) by default. "Off" is the same run with
``sensor.enabled`` and ``estimation.enabled`` false (guidance on truth either way).

P interleaved pairs are run (on then off, off then on, alternately, so that machine
load hits both alike); each run's rate is control steps per CPU second of this process
spent in ``tracker.core.runner.run`` (set-up and metrics included, insensitive to the
other processes' share of the cores). Printed: the median rate of each, the ratio
on/off of every pair, its median and range (the noise), and the load average.
Issue 12's target is a ratio of at least 0.6.

``--profile`` adds one cProfile run split into the loop's stages (read the split as
shares: the profiler inflates call-heavy stages). ``--tree DIR`` imports ``tracker``
from another source tree (a checkout of an older commit, say) so that
bench/ab_trees.py can measure before against after, interleaved; ``--json`` prints one
JSON line instead of text.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import statistics
import sys
import time
from pathlib import Path


def _import_tracker(tree: str | None):
    sys.path.insert(0, str(Path(tree).resolve() if tree else Path(__file__).resolve().parents[1]))
    from tracker.core import runner, scenario

    return runner, scenario


#: (stage, [(file suffix, function name), ...]) -- cumulative times are summed.
STAGES = (
    ("guidance", [("guidance.py", "command"), ("wheel_control.py", "twist_to_wheel_speeds")]),
    ("backend", [("backend.py", "step")]),
    ("odometry", [("odometry.py", "advance")]),
    ("filter", [("ekf.py", "predict"), ("ekf.py", "update"), ("invariant.py", "predict"),
                ("invariant.py", "update")]),
    ("sensing", [("sensing.py", "measure"), ("sensing.py", "due")]),
    ("recording", [("recorder.py", "state"), ("recorder.py", "observation"),
                   ("recorder.py", "command")]),
)


def bench_scenario(scenario, n_steps: int, *, filter_on: bool = True, filter_name: str = "ekf"):
    dt = 0.02
    estimation = {"enabled": filter_on,
                  "landmarks": [{"x_m": 5.0, "y_m": 0.0}, {"x_m": 0.0, "y_m": 8.0}]}
    if "filter" in getattr(scenario.EstimationConfig, "__dataclass_fields__", {}):
        estimation["filter"] = filter_name  # (older trees have the plain EKF only)
    return scenario.from_dict({
        "name": "bench_ideal",
        "duration_s": n_steps * dt,
        "seed": 7,
        "sim": {"control_dt_s": dt, "stop_on_capture": False},
        # A weaving target far enough and fast enough not to be caught: every step is
        # a full step (no post-capture orbiting, where the gate rejects most updates).
        "target": {"maneuver": "weave", "x_m": 60.0, "y_m": 40.0, "speed_mps": 0.95,
                   "theta_rad": 0.588},  # moving away from the robot
        "sensor": {"enabled": filter_on},
        "estimation": estimation,
    }, "bench")


def split(stats: pstats.Stats) -> dict[str, float]:
    cum = {}
    for (file, _line, func), (_cc, _nc, _tt, ct, _callers) in stats.stats.items():
        for stage, keys in STAGES:
            for suffix, name in keys:
                if func == name and file.endswith(os.sep + suffix):
                    cum[stage] = cum.get(stage, 0.0) + ct
    return cum


def cpu_rate(runner, sc) -> tuple[float, object]:
    """Control steps per CPU second of one ``run``, and its result."""
    c0 = time.process_time()
    result = runner.run(sc)
    return result.metrics["n_control_steps"] / (time.process_time() - c0), result


def measure(runner, scenario, n_steps: int, pairs: int, filter_name: str = "ekf") -> dict:
    on_sc = bench_scenario(scenario, n_steps, filter_on=True, filter_name=filter_name)
    off_sc = bench_scenario(scenario, n_steps, filter_on=False)
    # warm imports (filterpy, scipy) and, for the invariant filter, load its compiled kernels
    runner.run(bench_scenario(scenario, 200, filter_name=filter_name))
    on, off = [], []
    for k in range(pairs):
        order = ((on, on_sc), (off, off_sc)) if k % 2 == 0 else ((off, off_sc), (on, on_sc))
        for rates, sc in order:
            rate, result = cpu_rate(runner, sc)
            rates.append(rate)
            if rates is on:
                last_on = result
    ratios = [a / b for a, b in zip(on, off, strict=True)]
    return {"steps": n_steps, "pairs": pairs, "on": on, "off": off, "ratios": ratios,
            "on_median": statistics.median(on), "off_median": statistics.median(off),
            "ratio_median": statistics.median(ratios),
            "target_accepted": last_on.extras.get("n_target_accepted"),
            "landmark_accepted": last_on.extras.get("n_landmark_accepted"),
            "load": os.getloadavg()[0]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=10_000, help="control steps per run")
    ap.add_argument("--pairs", type=int, default=7, help="interleaved on/off pairs")
    ap.add_argument("--profile", action="store_true", help="add a cProfile cost split")
    ap.add_argument("--tree", help="import tracker from this source tree")
    ap.add_argument("--json", action="store_true", help="one JSON line of results")
    ap.add_argument("--filter", default="ekf", help="estimation.filter (ekf, invariant_ekf)")
    args = ap.parse_args(argv)
    runner, scenario = _import_tracker(args.tree)
    res = measure(runner, scenario, args.steps, args.pairs, args.filter)
    if args.json:
        print(json.dumps(res))
        return 0
    r = res["ratios"]
    print(f"ideal backend, {args.steps} control steps of 0.02 s, filter {args.filter!r} on: "
          f"{res['target_accepted']} target and {res['landmark_accepted']} landmark updates "
          f"accepted; {args.pairs} interleaved pairs, load average {res['load']:.1f} on "
          f"{os.cpu_count()} cores")
    print(f"  sensing + filter on : {res['on_median']:8,.0f} control steps/s (median; "
          f"{min(res['on']):,.0f}-{max(res['on']):,.0f})")
    print(f"  sensing + filter off: {res['off_median']:8,.0f} control steps/s (median; "
          f"{min(res['off']):,.0f}-{max(res['off']):,.0f})")
    print(f"  ratio on/off        : {res['ratio_median']:.2f} (median of pairs; range "
          f"{min(r):.2f}-{max(r):.2f}); issue 12's target >= 0.6")
    if args.profile:
        sc = bench_scenario(scenario, args.steps, filter_name=args.filter)
        prof = cProfile.Profile()
        prof.enable()
        runner.run(sc)
        prof.disable()
        stats = pstats.Stats(prof)
        loop = next(ct for (file, _l, func), (_c, _n, _t, ct, _cl) in stats.stats.items()
                    if func == "run" and file.endswith(os.sep + "runner.py"))
        cum = split(stats)
        n = args.steps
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
