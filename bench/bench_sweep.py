"""Campaign throughput: trials/s on 1 and 2 local workers and on a local Dask cluster.

One campaign (default: scenarios/sweep_pn_random_target.toml, guidance.N = 1, 3 ×
guidance.c_rad = -0.5, 0, 0.5, --trials per cell) is run end to end by
``tracker.campaigns.sweep.run_campaign`` (plan, trials, journal, results.parquet; no report)
into a fresh directory, by each executor in turn:

  1 worker   the trials in this process, one after another;
  2 workers  a pool of two forked processes;
  dask       a LocalCluster on 127.0.0.1 of two worker processes with one thread each
             (started once, after the local rounds; its start-up time is printed apart).

Rounds of the local executors are interleaved so that other load on the machine
hits them alike; then the Dask rounds run (no Dask client is alive during the local
rounds: its event-loop thread would slow the in-process baseline). The best round of
each is reported (the median too). Ratios are against 1 worker;
the issue's target is >= 1.8 on 2 workers. Parallel efficiency = ratio / workers.
Every executor's rows are checked equal to the first's (wall-clock columns aside).

Each local run also reports how many cores other jobs on the machine used meanwhile
(/proc/stat busy time minus this process's and its workers' CPU time, over the wall
time), and the ratios over the rounds where that was ~0 are printed apart.
Each round also measures the machine's own ceiling: a pure-Python busy loop run once
in one process, then twice at the same time in two processes; ``2 t1 / t2`` is the
most any 2-worker executor could gain at that moment (2.0 on two idle cores, less
when other jobs share them).

  /work/venv/bin/python bench/bench_sweep.py [--trials 8] [--rounds 3] [--no-dask]
"""

from __future__ import annotations

import argparse
import math
import os
import resource
import shutil
import statistics
import tempfile
import time
from pathlib import Path

from tracker.campaigns import sweep
from tracker.core import scenario as scenario_mod

DEFAULT = Path(__file__).resolve().parent.parent / "scenarios" / "sweep_pn_random_target.toml"
VARY = ["guidance.N=1,3", "guidance.c_rad=-0.5,0,0.5"]


def machine_busy_s() -> float:
    """CPU seconds all processes on the machine have used since boot (/proc/stat)."""
    try:
        with open("/proc/stat", encoding="ascii") as fh:
            f = [int(x) for x in fh.readline().split()[1:]]
    except OSError:
        return math.nan
    idle = f[3] + (f[4] if len(f) > 4 else 0)
    return (sum(f[:8]) - idle) / os.sysconf("SC_CLK_TCK")


def cpu_s() -> tuple[float, float]:
    """CPU seconds (user + system) of this process, and of its children: the reaped ones
    (pool workers) plus the live ones (a LocalCluster's scheduler-side workers, nannies)."""
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    live = 0.0
    try:
        import psutil  # a dependency of distributed

        for c in psutil.Process().children(recursive=True):
            try:
                t = c.cpu_times()
                live += t.user + t.system
            except psutil.Error:
                pass
    except ImportError:
        pass
    return me.ru_utime + me.ru_stime, kids.ru_utime + kids.ru_stime + live


def timed(campaign: sweep.Campaign, root: Path, name: str, **kw) -> tuple[float, float, float, list]:
    """Wall seconds, CPU seconds of this process and of the pool's workers, the rows."""
    out = root / name
    shutil.rmtree(out, ignore_errors=True)
    c0, b0 = cpu_s(), machine_busy_s()
    t0 = time.perf_counter()
    outcome = sweep.run_campaign(campaign, out, progress=False, report=False, **kw)
    wall = time.perf_counter() - t0
    c1, b1 = cpu_s(), machine_busy_s()
    assert outcome.n_run == outcome.n_planned and outcome.n_failed == 0, outcome
    rows = sweep.comparable(sweep.read_results(out / sweep.RESULTS_FILE))
    mine = (c1[0] - c0[0]) + (c1[1] - c0[1])
    others_cores = ((b1 - b0) - mine) / wall
    return wall, c1[0] - c0[0], c1[1] - c0[1], others_cores, rows


def _spin(n: int) -> int:
    x = 0
    for i in range(n):
        x = (x + i * i) % 1000003
    return x


def ceiling(pool, n: int = 3_000_000) -> float:
    """2 t(one loop) / t(two loops in two processes at once): the machine's 2-core gain."""
    t0 = time.perf_counter()
    pool.apply(_spin, (n,))
    t1 = time.perf_counter() - t0
    t0 = time.perf_counter()
    pool.map(_spin, [n, n], chunksize=1)
    t2 = time.perf_counter() - t0
    return 2.0 * t1 / t2


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", nargs="?", default=str(DEFAULT))
    ap.add_argument("--trials", type=int, default=8, help="trials per cell (6 cells)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--no-dask", action="store_true")
    args = ap.parse_args()

    base = scenario_mod.load(args.scenario)
    campaign = sweep.Campaign(base=base, axes=sweep.parse_vary(VARY, base), trials=args.trials,
                              backends=("ideal",))
    n = len(campaign.plan())
    print(f"campaign: {base.name}, {' '.join('--vary ' + v for v in VARY)}, --trials "
          f"{args.trials}: {n} trials; {os.cpu_count()} cores; load average before "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}")

    import multiprocessing

    spin_pool = multiprocessing.get_context("fork").Pool(2)
    names = ["1 worker", "2 workers"] + ([] if args.no_dask else ["dask 2 workers"])
    ceilings: list[float] = []
    walls: dict[str, list[float]] = {k: [] for k in names}
    cpus: dict[str, list[tuple[float, float]]] = {k: [] for k in names}
    other_load: dict[str, list[float]] = {k: [] for k in names}
    reference = None
    root = Path(tempfile.mkdtemp(prefix="bench_sweep_"))

    def rounds(executors: dict[str, dict], phase: str) -> None:
        nonlocal reference
        for r in range(args.rounds):
            for name, kw in executors.items():
                wall, cpu_main, cpu_workers, others, rows = timed(
                    campaign, root, name.replace(" ", "_"), **kw)
                walls[name].append(wall)
                cpus[name].append((cpu_main, cpu_workers))
                other_load[name].append(others)
                if reference is None:
                    reference = rows
                assert rows == reference, f"{name}: rows differ from the first executor's"
            line = ", ".join(
                f"{k} {walls[k][-1]:.2f} s"
                + ("" if k == "1 worker" else f" ({walls['1 worker'][r] / walls[k][-1]:.2f}x)")
                + ("" if math.isnan(other_load[k][-1]) else
                   f" [others {max(0.0, other_load[k][-1]):.1f} cores]") for k in executors)
            if phase == "local":
                ceilings.append(ceiling(spin_pool))
                line += f"; machine 2-process ceiling {ceilings[-1]:.2f}x"
            print(f"{phase} round {r + 1}: {line}")

    cluster = client = None
    try:
        # Local executors first, with no Dask client alive in this process (its event-loop
        # thread would slow the in-process 1-worker baseline by ~8 %).
        rounds({"1 worker": {"workers": 1}, "2 workers": {"workers": 2}}, "local")
        if not args.no_dask:
            from distributed import Client, LocalCluster

            t0 = time.perf_counter()
            cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                   host="127.0.0.1", dashboard_address=None)
            client = Client(cluster)
            client.run(sweep.run_trial, campaign.plan()[0])  # every worker imports, runs one
            print(f"dask LocalCluster (2 processes x 1 thread) up and warm in "
                  f"{time.perf_counter() - t0:.1f} s at {cluster.scheduler_address}; its ratios "
                  "are against the local round of the same number")
            rounds({"dask 2 workers": {"client": client}}, "dask")
    finally:
        spin_pool.close()
        shutil.rmtree(root, ignore_errors=True)
        if client is not None:
            client.close()
            cluster.close()

    best1 = min(walls["1 worker"])
    print(f"\n{'executor':<16}{'best s':>8}{'median s':>10}{'trials/s':>10}{'ratio':>8}"
          f"{'efficiency':>12}{'CPU ms/trial main+workers':>28}")
    for name, w in walls.items():
        workers = 1 if name == "1 worker" else 2
        ratio = best1 / min(w)
        i = w.index(min(w))
        cm, cw = cpus[name][i]
        cpu = f"{1e3 * cm / n:.0f} + {1e3 * cw / n:.0f}"
        print(f"{name:<16}{min(w):>8.2f}{statistics.median(w):>10.2f}{n / min(w):>10.2f}"
              f"{ratio:>8.2f}{ratio / workers:>12.0%}{cpu:>28}")
    print("rows identical across executors: yes (wall-clock columns aside)")
    print(f"machine 2-process ceiling (busy loop): best {max(ceilings):.2f}x, median "
          f"{statistics.median(ceilings):.2f}x")
    for name in names[1:]:
        calm = [r for r in range(args.rounds)
                if max(other_load["1 worker"][r], other_load[name][r]) < 0.1]
        if calm:
            ratios = [walls["1 worker"][r] / walls[name][r] for r in calm]
            print(f"{name}: rounds where other jobs used < 0.1 core in both runs ({len(calm)}): "
                  f"{statistics.median(ratios):.2f}x median, {max(ratios):.2f}x best, "
                  f"{min(ratios):.2f}x worst")
        else:
            print(f"{name}: no round without other jobs on the machine")
    quiet = [r for r, c in enumerate(ceilings) if c >= 1.8]
    if quiet:
        for name in names:
            if name != "1 worker":
                ratios = [walls["1 worker"][r] / walls[name][r] for r in quiet]
                print(f"rounds with the ceiling >= 1.8x ({len(quiet)}): {name} "
                      f"{statistics.median(ratios):.2f}x median, {max(ratios):.2f}x best")
    else:
        print("no round had the machine's 2-process ceiling >= 1.8x: other jobs share the cores, "
              "so the ratios above understate what two free cores give")
    print(f"target: 2 workers >= 1.8x 1 worker -> "
          f"{'met' if best1 / min(walls['2 workers']) >= 1.8 else 'NOT met'}; load average after "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
