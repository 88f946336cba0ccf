"""Cost that grows as the work grows: control steps/s against run length, memory per
simulated hour, and a sweep's trials/s on 1 and 2 workers.

  /work/venv/bin/python bench/bench_scaling.py [--rounds 3] [--trials 4] [--no-sweep]
                                             [--filter invariant_ekf|ekf]

1. Throughput against run length: the ideal-world bench scenario of bench/bench_ideal.py
   (``--filter``: invariant_ekf, the default filter, or ekf; 10 Hz sensor, two
   landmarks, a weaving target never caught) for 10, 100 and 1,000 s
   of simulated time (500, 5,000 and 50,000 control steps), in interleaved
   rounds; control steps per CPU second of ``runner.run`` (set-up and metrics included),
   median of the rounds. Flat means the cost of a step does not grow with the run
   (preallocated columns, batched NEES, no per-step history search).
2. Memory per simulated hour: the peak of Python allocations during ``runner.run``
   (tracemalloc) for 100 s and 1,000 s; the growth between them, per simulated hour,
   is what a longer run costs (the table's columns, the filter's kept rows); the
   100 s peak is the fixed part. Also the RunResult's own arrays per simulated hour.
3. A sweep's trials/s: the campaign of bench/bench_sweep.py (sweep_pn_random_target,
   guidance.N = 1, 3 x guidance.c_rad = -0.5, 0, 0.5, ``--trials`` per cell, ideal
   world) end to end by ``tracker.campaigns.sweep.run_campaign`` on 1 and 2 local
   workers, interleaved rounds, median; the ratio is against 1 worker.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))  # this tree, not an install
sys.path.insert(0, str(HERE))

import bench_ideal  # noqa: E402
import bench_sweep  # noqa: E402

from tracker.campaigns import sweep  # noqa: E402
from tracker.core import runner, scenario  # noqa: E402

LENGTHS_S = (10.0, 100.0, 1000.0)
DT_S = 0.02


def steps_per_s(sc) -> float:
    c0 = time.process_time()
    result = runner.run(sc)
    return result.metrics["n_control_steps"] / (time.process_time() - c0)


def peak_bytes(sc) -> tuple[int, int]:
    """Peak traced allocation during run(), and the RunResult's table bytes."""
    tracemalloc.start()
    result = runner.run(sc)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    table = sum(v.nbytes for v in result.table.values())
    return peak, table


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--trials", type=int, default=4, help="sweep trials per cell (6 cells)")
    ap.add_argument("--no-sweep", action="store_true")
    ap.add_argument("--filter", default="invariant_ekf",
                    help="estimation.filter of parts 1 and 2 (invariant_ekf, the default; ekf)")
    args = ap.parse_args(argv)
    print(f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}")

    scs = {t: bench_ideal.bench_scenario(scenario, round(t / DT_S), filter_name=args.filter)
           for t in LENGTHS_S}
    runner.run(bench_ideal.bench_scenario(scenario, 200))  # warm imports
    rates: dict[float, list[float]] = {t: [] for t in LENGTHS_S}
    for r in range(args.rounds):
        for t in (LENGTHS_S if r % 2 == 0 else LENGTHS_S[::-1]):
            rates[t].append(steps_per_s(scs[t]))
    base = statistics.median(rates[LENGTHS_S[0]])
    print(f"1. control steps/s against run length (ideal world, filter {args.filter!r}; median of "
          f"{args.rounds} interleaved rounds):")
    for t in LENGTHS_S:
        med = statistics.median(rates[t])
        print(f"   {t:7.0f} s simulated ({round(t / DT_S):6d} steps): {med:9,.0f} steps/s "
              f"(range {min(rates[t]):,.0f}-{max(rates[t]):,.0f}); ratio to 10 s {med / base:.2f}")

    (p100, _), (p1000, t1000) = peak_bytes(scs[100.0]), peak_bytes(scs[1000.0])
    per_hour = (p1000 - p100) / 900.0 * 3600.0
    print("2. memory (tracemalloc peak during run):")
    n_cols = len(runner.run(scs[10.0]).table)
    print(f"   100 s: {p100 / 1e6:.1f} MB, 1000 s: {p1000 / 1e6:.1f} MB -> "
          f"{per_hour / 1e6:.0f} MB per simulated hour ({per_hour / 3600.0 / 50:,.0f} bytes a "
          f"control step); of it the result's table, {n_cols} columns x 8 bytes a step: "
          f"{t1000 * 3.6 / 1e6:.0f} MB per simulated hour")

    if args.no_sweep:
        return 0
    base_sc = scenario.load(bench_sweep.DEFAULT)
    campaign = sweep.Campaign(base=base_sc, axes=sweep.parse_vary(bench_sweep.VARY, base_sc),
                              trials=args.trials, backends=("ideal",))
    n = len(campaign.plan())
    root = Path(tempfile.mkdtemp(prefix="bench_scaling_"))
    walls: dict[int, list[float]] = {1: [], 2: []}
    for _ in range(args.rounds):
        for w in (1, 2):
            wall, *_ = bench_sweep.timed(campaign, root, f"w{w}", workers=w)
            walls[w].append(wall)
    one, two = statistics.median(walls[1]), statistics.median(walls[2])
    print(f"3. sweep, {n} trials ({' '.join('--vary ' + v for v in bench_sweep.VARY)}, "
          f"--trials {args.trials}), median of {args.rounds} interleaved rounds:")
    print(f"   1 worker : {n / one:6.2f} trials/s ({one:.2f} s)")
    print(f"   2 workers: {n / two:6.2f} trials/s ({two:.2f} s); ratio {one / two:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
