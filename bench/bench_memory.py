"""What the verdicts' model memory (tracker.estimation.memory) costs a run.

Usage:
  /work/venv/bin/python bench/bench_memory.py [--runs 10] [--steps 10000]
                                              [--filter invariant_ekf]

bench/bench_ideal.py's scenario (the ideal world, 2 landmarks: an observation every
control step or two, the most the memory logs), run alternately with the memory on (as
the tool runs) and off (its logging and its end-of-run evaluation replaced by no-ops) in
one process; prints CPU seconds per run (median, range) and the ratio off / on of the
medians (1.0: free). The memory is evaluated only for a mean NEES the data's memory calls
pessimistic, so the ratio also depends on how often that happens (``--force`` evaluates
it for every run and both blocks, the worst case).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "bench")]

import bench_ideal  # noqa: E402

from tracker.core import runner, scenario  # noqa: E402
from tracker.estimation import memory  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--steps", type=int, default=10_000)
    ap.add_argument("--filter", default="invariant_ekf")
    ap.add_argument("--force", action="store_true",
                    help="evaluate the model memory of both blocks in every run")
    args = ap.parse_args()
    sc = bench_ideal.bench_scenario(scenario, args.steps, filter_name=args.filter)
    runner.run(bench_ideal.bench_scenario(scenario, 200, filter_name=args.filter))  # warm
    observed, model = memory.ErrorMemory.observed, runner._memory

    def forced(estimator):
        out = model(estimator)
        if out is not None:
            out = {k: f() for k, f in out.items()}
        return out

    def on():
        memory.ErrorMemory.observed = observed
        runner._memory = forced if args.force else model

    def off():
        memory.ErrorMemory.observed = lambda self, *a, **k: None
        runner._memory = lambda estimator: None

    times = {"on": [], "off": []}
    try:
        for i in range(args.runs):
            for key, setup in (("on", on), ("off", off))[:: 1 if i % 2 == 0 else -1]:
                setup()
                t0 = time.process_time()
                runner.run(sc)
                times[key].append(time.process_time() - t0)
    finally:
        memory.ErrorMemory.observed, runner._memory = observed, model
    med = {k: statistics.median(v) for k, v in times.items()}
    print(f"{args.steps} control steps, filter {args.filter!r}, {args.runs} alternated runs each"
          + (" (memory evaluated in every run)" if args.force else ""))
    for k, v in times.items():
        print(f"  memory {k:3s}: {med[k]:.3f} s CPU per run (median; {min(v):.3f}-{max(v):.3f})")
    print(f"  off / on: {med['off'] / med['on']:.3f}")


if __name__ == "__main__":
    main()
