"""Monte Carlo campaigns: a grid of scenario variants, many seeded trials each.

A campaign is a base scenario, axes (``--vary KEY=V1,V2`` or ``KEY=start:stop:count``,
any scalar scenario key; ``KEY1+KEY2=a+b,c+d`` moves two keys together as one axis), a
trial count and one or two backends. Every trial is a
cell of the grid (one value per axis), a backend and a trial index; its seed is

    SeedSequence([scenario seed, sha256(cell text), trial index]) -> 63-bit integer

where the cell text is the canonical ``key=value;...`` of the varied values (keys
sorted, values as validated, JSON-spelt). The seed does not depend on the backend,
so ideal and physics trials of one cell are paired (same target manoeuvre, same
sensor noise draws); nor on the order, the worker or the machine that runs it.

Files in the output directory:

- ``results.parquet``: one row per finished trial — ``trial_id``, ``cell``, the varied
  values (a column per key, named by the dotted key), ``backend``, ``trial``, ``seed``,
  every key of the run's metrics, and for the statistics ``nees_dt_s``,
  ``nees_robot_dof``, ``nees_target_dof`` and the NEES time series
  ``nees_robot_series``, ``nees_target_series`` (list<float32>). The series are the
  trajectory table's ``nees_robot``/``nees_target`` columns decimated (every
  ``stride``-th control step, not averaged) to a grid of ``NEES_GRID_DT_S`` so each
  stored value is still the NEES of one time step; element ``j`` is at
  ``t = j * nees_dt_s``. Rows are sorted by grid position, backend and trial.
- ``results.journal.jsonl``: every finished trial is appended there at once as a JSON
  line, so a crash or kill loses at most the trials in flight (Ctrl-C lets the
  running ones finish and keeps them);
  ``results.parquet`` is replaced atomically (temp file + rename) from memory every
  ten seconds or so and at the end, after which the journal is removed.
- ``sweep.json`` (the campaign), ``scenario.toml`` (the resolved base scenario),
  ``summary.json`` (:mod:`tracker.campaigns.stats`), ``report.html`` and ``plots/``
  (:mod:`tracker.campaigns.report`).

Running the same command again loads what is there and runs only what is missing;
growing the grid or the trial count works the same way. A different base scenario
in the same directory is refused.

Trials run in this process (``workers=1``), on a pool of local processes, or on a
Dask distributed cluster (``scheduler="tcp://host:port"``; ``distributed`` is
imported only then).
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import hashlib
import itertools
import json
import math
import multiprocessing
import os
import re
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from tracker.campaigns.plan import cell_text, grid  # noqa: F401  (sweep.grid, sweep.cell_text)
from tracker.core import scenario as scenario_mod
from tracker.core.scenario import Scenario, ScenarioError

BACKEND_CHOICES = ("ideal", "physics", "both")
#: Spacing of the stored NEES series (s); the control step if that is longer.
NEES_GRID_DT_S = 0.1
#: Columns that measure the machine, not the trial: excluded from equality checks.
WALL_CLOCK_COLUMNS = ("loop_wall_time_s", "realtime_factor")
SERIES_COLUMNS = ("nees_robot_series", "nees_target_series")
#: Identity columns of every row (the varied values come between cell and backend).
ID_COLUMNS = ("trial_id", "cell", "backend", "trial", "seed")
RESULTS_FILE = "results.parquet"
JOURNAL_FILE = "results.journal.jsonl"
CAMPAIGN_FILE = "sweep.json"
FLUSH_EVERY_S = 10.0
#: Trials per Dask task (at most).
DASK_CHUNK = 4
#: A campaign's budget: trials per cell, values a range may expand to, cells, trials in
#: all (a planned trial holds its scenario, ~2 kB, so 200,000 is ~0.4 GB; at the
#: measured 15-30 trials/s on two cores that is 2-4 hours), local worker processes.
MAX_TRIALS = 100_000
MAX_RANGE_COUNT = 10_000
MAX_CELLS = 10_000
MAX_PLANNED_TRIALS = 200_000
MAX_WORKERS = 256
INSTALL_CLUSTER = "pip install 'tracker[cluster]'  (or: pip install 'dask[distributed]')"


class SweepInputError(ValueError):
    """A sweep request the user must fix (bad --vary syntax, bad option, wrong directory)."""


# ---- axes -----------------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class Axis:
    """One varied scenario key and its values (validated, in the order given)."""

    key: str
    values: tuple


def parse_value(text: str) -> Any:
    """A command-line value as TOML would read it: bool, int, float, else string."""
    t = text.strip()
    if t in ("true", "false"):
        return t == "true"
    try:
        return int(t)
    except ValueError:
        pass
    try:
        return float(t)
    except ValueError:
        return t


def _parse_range(key: str, item: str) -> list:
    parts = item.split(":")
    try:
        start, stop = float(parts[0]), float(parts[1])
        count = int(parts[2])
    except ValueError:
        raise SweepInputError(f"--vary {key}: {item!r}: a range is start:stop:count "
                              "(two numbers and a whole count)") from None
    if not (math.isfinite(start) and math.isfinite(stop)):
        raise SweepInputError(f"--vary {key}: {item!r}: start and stop must be finite")
    if not 1 <= count <= MAX_RANGE_COUNT:
        raise SweepInputError(f"--vary {key}: {item!r}: count must be from 1 to "
                              f"{MAX_RANGE_COUNT}")
    values = np.linspace(start, stop, count) if count > 1 else np.array([start])
    ints = all(p.strip().lstrip("+-").isdigit() for p in parts[:2])
    if ints and np.all(values == np.round(values)):
        return [int(v) for v in np.round(values)]
    return [float(v) for v in values]


def get_key(scenario: Scenario, dotted: str) -> Any:
    """The value at a dotted key path (``guidance.N``, ``obstacles[0].enabled``); linked
    keys (``guidance.law+guidance.reference``) give their values joined by '+'."""
    if "+" in dotted:
        parts = [get_key(scenario, k) for k in dotted.split("+")]
        return "+".join(("true" if v else "false") if isinstance(v, bool) else str(v)
                        for v in parts)
    node: Any = scenario
    for part in dotted.split("."):
        name, bracket, index = part.partition("[")
        node = getattr(node, name)
        if bracket:  # an element of an array of tables: obstacles[0].radius_m
            node = node[int(index.rstrip("]"))]
    return node


def parse_vary(texts: Sequence[str], base: Scenario) -> tuple[Axis, ...]:
    """Axes from ``KEY=V1,V2,...`` texts; items may be ranges ``start:stop:count``.

    Each value is validated by applying it to ``base`` with
    :func:`tracker.core.scenario.with_overrides` and stored as the scenario holds it
    (``N=3`` becomes ``3.0``).

    Raises:
      SweepInputError: bad syntax, a key given twice, a repeated value, ``seed``.
      ScenarioError: an unknown key or a value the scenario does not allow (the
        message names the key).
    """
    axes: list[Axis] = []
    seen: set[str] = set()
    for text in texts:
        key, sep, rest = text.partition("=")
        key = key.strip()
        if not sep or not key or not rest.strip():
            raise SweepInputError(f"--vary {text!r}: expected KEY=V1,V2,... or KEY=start:stop:count")
        if key in seen:
            raise SweepInputError(f"--vary {key}: given twice; put all its values in one --vary")
        if key == "seed":
            raise SweepInputError("--vary seed: every trial gets its own seed; use --trials")
        seen.add(key)
        raw: list = []
        for item in rest.split(","):
            item = item.strip()
            if not item:
                raise SweepInputError(f"--vary {text!r}: empty value")
            raw.extend(_parse_range(key, item) if item.count(":") == 2 else [parse_value(item)])
            if len(raw) > MAX_RANGE_COUNT:
                raise SweepInputError(f"--vary {key}: more than {MAX_RANGE_COUNT} values")
        values = []
        for v in raw:
            sc = scenario_mod.with_overrides(base, {key: v}, source=f"--vary {key}")
            got = get_key(sc, key)
            if dataclasses.is_dataclass(got) or isinstance(got, tuple):
                raise SweepInputError(f"--vary {key}: a table, not a value")
            if got in values:
                raise SweepInputError(f"--vary {key}: value {got!r} given twice")
            values.append(got)
        axes.append(Axis(key=key, values=tuple(values)))
    return tuple(axes)


def trial_seed(base_seed: int, values: dict, trial: int) -> int:
    """The trial's scenario seed, from the base seed, the cell and the trial index."""
    digest = hashlib.sha256(cell_text(values).encode("utf-8")).digest()
    ss = np.random.SeedSequence([int(base_seed), int.from_bytes(digest[:16], "little"),
                                 int(trial)])
    return int(ss.generate_state(1, np.uint64)[0]) >> 1


def backends_of(choice: str) -> tuple[str, ...]:
    if choice not in BACKEND_CHOICES:
        raise SweepInputError(f"--backend {choice!r}: must be one of {', '.join(BACKEND_CHOICES)}")
    return ("ideal", "physics") if choice == "both" else (choice,)


# ---- plan -----------------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class Trial:
    """One run to do: picklable, self-contained (Dask and process pools send it as is)."""

    trial_id: str
    cell: str
    values: dict
    backend: str
    trial: int
    seed: int
    scenario: Scenario
    order: int  # position in the campaign (grid, backend, trial)


def trial_id(cell: str, backend: str, trial: int) -> str:
    return f"{cell}|{backend}|{trial}"


@dataclass(frozen=True, slots=True, kw_only=True)
class Campaign:
    base: Scenario
    axes: tuple[Axis, ...]
    trials: int
    backends: tuple[str, ...]

    def check_size(self) -> None:
        """Refuse a campaign beyond MAX_CELLS cells or MAX_PLANNED_TRIALS trials."""
        cells = math.prod(len(a.values) for a in self.axes)
        if cells > MAX_CELLS:
            raise SweepInputError(f"--vary: {cells} cells (" + " x ".join(
                f"{len(a.values)} {a.key}" for a in self.axes) + f") exceed {MAX_CELLS}")
        total = cells * len(self.backends) * self.trials
        if total > MAX_PLANNED_TRIALS:
            raise SweepInputError(
                f"--trials {self.trials}: {cells} cells x {len(self.backends)} backend(s) x "
                f"{self.trials} trials = {total} trials exceed the campaign budget of "
                f"{MAX_PLANNED_TRIALS}")

    def plan(self) -> list[Trial]:
        """Every trial of the campaign, validated (raises ScenarioError on a bad cell)."""
        self.check_size()
        out = []
        for values in grid(self.axes):
            cell = cell_text(values)
            try:
                sc_cell = scenario_mod.with_overrides(self.base, values, source="--vary")
            except ScenarioError as exc:
                raise ScenarioError(f"cell {cell}: {exc}") from None
            for backend in self.backends:
                for i in range(self.trials):
                    seed = trial_seed(self.base.seed, values, i)
                    out.append(Trial(trial_id=trial_id(cell, backend, i), cell=cell,
                                     values=values, backend=backend, trial=i, seed=seed,
                                     scenario=dataclasses.replace(sc_cell, seed=seed),
                                     order=len(out)))
        return out

    def to_json(self) -> dict:
        return {
            "scenario_name": self.base.name,
            "scenario_sha256": scenario_hash(self.base),
            "vary": {a.key: list(a.values) for a in self.axes},
            "trials": self.trials,
            "backends": list(self.backends),
            "n_trials_planned": len(grid(self.axes)) * len(self.backends) * self.trials,
            "seed_rule": "SeedSequence([scenario seed, sha256(cell text) low 128 bits, trial]) "
                         "-> uint64 >> 1; cell text = sorted key=json(value) joined by ';'",
        }


def scenario_hash(sc: Scenario) -> str:
    return hashlib.sha256(scenario_mod.dumps(sc).encode("utf-8")).hexdigest()


def code_hash() -> str:
    """A fingerprint of the tracker package's source (resuming with other code mixes rows)."""
    h = hashlib.sha256()
    pkg = Path(__file__).resolve().parent
    for p in sorted(pkg.glob("*.py")):
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return h.hexdigest()


# ---- one trial ------------------------------------------------------------------


def nees_stride(control_dt_s: float) -> int:
    return max(1, int(round(NEES_GRID_DT_S / control_dt_s)))


def run_trial(trial: Trial) -> dict:
    """Run one trial and return its results row (plain values and float32 arrays).

    An exception inside the run becomes a failed row (``failed`` true, ``failure``
    says what was raised) so one broken trial does not stop a campaign.
    """
    from tracker.core import runner  # the pool's workers import it once

    row: dict[str, Any] = {"trial_id": trial.trial_id, "cell": trial.cell, **trial.values,
                           "backend": trial.backend, "trial": trial.trial, "seed": trial.seed}
    sc = trial.scenario
    stride = nees_stride(sc.sim.control_dt_s)
    row_extra = {
        "nees_dt_s": stride * sc.sim.control_dt_s,
        "nees_robot_dof": sc.estimation.ROBOT_STATE_DIM,
        "nees_target_dof": sc.estimation.target_state_dim,
    }
    try:
        result = runner.run(sc, trial.backend)
    except Exception as exc:  # noqa: BLE001 - recorded, the campaign goes on
        row.update(failed=True, failure=f"{type(exc).__name__}: {exc}", **row_extra)
        row["nees_robot_series"] = np.zeros(0, np.float32)
        row["nees_target_series"] = np.zeros(0, np.float32)
        return row
    for k, v in result.metrics.items():
        if k not in row:
            row[k] = v.item() if isinstance(v, np.generic) else v
    row.update(row_extra)
    row["nees_robot_series"] = np.asarray(result.table["nees_robot"][::stride], np.float32)
    row["nees_target_series"] = np.asarray(result.table["nees_target"][::stride], np.float32)
    return row


# ---- storage --------------------------------------------------------------------


def rows_to_table(rows: Sequence[dict]):
    """A pyarrow table from rows (union of keys, first-seen order; missing = null)."""
    import pyarrow as pa

    names: list[str] = []
    seen: set[str] = set()
    for r in rows:
        for k in r:
            if k not in seen:
                seen.add(k)
                names.append(k)
    arrays = []
    for n in names:
        col = [r.get(n) for r in rows]
        if n in SERIES_COLUMNS:
            arrays.append(pa.array([None if v is None else np.asarray(v, np.float32) for v in col],
                                   type=pa.list_(pa.float32())))
        else:
            arrays.append(pa.array(col))
    return pa.table(arrays, names=names)


def table_to_rows(table) -> list[dict]:
    rows = table.to_pylist()
    for r in rows:
        for n in SERIES_COLUMNS:
            if r.get(n) is not None:
                r[n] = np.asarray(r[n], np.float32)
    return rows


def read_results(path: str | Path) -> list[dict]:
    """The rows of a results.parquet (series as float32 arrays)."""
    import pyarrow.parquet as pq

    return table_to_rows(pq.read_table(path))


def _write_parquet_atomic(table, path: Path) -> None:
    import pyarrow.parquet as pq

    from tracker.core import safe_io

    with safe_io.atomic_path(path) as tmp:
        pq.write_table(table, tmp)


class ResultStore:
    """Finished rows: in memory, journalled per trial, consolidated into results.parquet.

    The journal (``results.journal.jsonl``) gets one JSON line per finished trial,
    appended and flushed at once (a torn last line after a hard kill is skipped and
    that trial runs again). :meth:`flush` replaces results.parquet atomically with
    every row and then empties the journal; the rewrite is rate-limited so that it
    costs at most ~2 % of the run.
    """

    def __init__(self, out_dir: Path):
        self.out_dir = Path(out_dir)
        self.path = self.out_dir / RESULTS_FILE
        self.journal = self.out_dir / JOURNAL_FILE
        self.rows: dict[str, dict] = {}
        self._fh = None
        self._dirty = False
        self._last_flush = time.monotonic()
        self._flush_cost_s = 0.0

    def load(self, warn: Callable[[str], None] | None = None) -> int:
        """Read results.parquet and any journal left by an interrupted run; rows found.

        A results file that cannot be read, or journal lines that are not well-formed
        rows (a bad value, a type that does not match its column), are quarantined:
        the file is kept beside as ``NAME.damaged-TIME`` and ``warn`` says so; every
        readable row is recovered, and the trials lost run again.
        """
        warn = warn or (lambda text: None)
        if self.path.exists():
            try:
                rows = read_results(self.path)
                bad = sum(not _row_ok(r) for r in rows)
                if bad:
                    raise ValueError(f"{bad} malformed rows")
            except Exception as exc:  # noqa: BLE001 - pyarrow raises many kinds
                kept = _quarantine(self.path)
                warn(f"{self.path}: unreadable ({type(exc).__name__}: {str(exc)[:200]}); kept "
                     f"as {kept.name}; its trials will run again")
                rows = []
                self._dirty = True
            for r in rows:
                self.rows[r["trial_id"]] = r
        if self.journal.exists():
            lines = self.journal.read_bytes().decode("utf-8", "replace").splitlines()
            good, bad = [], 0
            for i, line in enumerate(lines):
                try:
                    r = _decode_row(line)
                    if not _row_ok(r):
                        raise ValueError("malformed row")
                    good.append(r)
                except ValueError:
                    if i < len(lines) - 1 or line.endswith("}"):  # not just a torn last line
                        bad += 1
            kinds = _column_kinds(list(self.rows.values()) + good)
            clean = [r for r in good if _kinds_match(r, kinds)]
            bad += len(good) - len(clean)
            if bad:
                kept = _quarantine(self.journal, copy=True)
                warn(f"{self.journal}: {bad} damaged row(s) skipped (kept as {kept.name}); "
                     f"{len(clean)} finished trials recovered from it")
            for r in clean:
                self.rows[r["trial_id"]] = r
                self._dirty = True
        return len(self.rows)

    def add(self, row: dict) -> None:
        if self._fh is None:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            # O_NOFOLLOW: a symlink planted under the journal's name is refused, not followed
            fd = os.open(self.journal, os.O_WRONLY | os.O_APPEND | os.O_CREAT
                         | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0), 0o666)
            self._fh = open(fd, "a", encoding="utf-8")  # noqa: SIM115 - kept open
        self._fh.write(_encode_row(row) + "\n")
        self._fh.flush()
        self.rows[row["trial_id"]] = row
        self._dirty = True

    def flush(self, order: dict[str, int], *, force: bool = False) -> None:
        """Rewrite results.parquet (sorted by ``order``, unknown ids last) if due."""
        now = time.monotonic()
        due = now - self._last_flush >= max(FLUSH_EVERY_S, 50.0 * self._flush_cost_s)
        if not self._dirty or not (force or due):
            return
        rows = sorted(self.rows.values(),
                      key=lambda r: (order.get(r["trial_id"], len(order)), r["trial_id"]))
        self.out_dir.mkdir(parents=True, exist_ok=True)
        _write_parquet_atomic(rows_to_table(rows), self.path)
        if self._fh is not None:
            self._fh.close()
            self._fh = None
        self.journal.unlink(missing_ok=True)
        self._dirty = False
        self._last_flush = time.monotonic()
        self._flush_cost_s = self._last_flush - now

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None


def _quarantine(path: Path, *, copy: bool = False) -> Path:
    """Keep a damaged file beside itself as ``NAME.damaged-YYYYmmddTHHMMSS[-n]``."""
    stamp = time.strftime("%Y%m%dT%H%M%S")
    for n in itertools.count():
        kept = path.with_name(f"{path.name}.damaged-{stamp}" + (f"-{n}" if n else ""))
        if not kept.exists():
            break
    if copy:
        import shutil

        shutil.copyfile(path, kept)
    else:
        os.rename(path, kept)
    return kept


def _kind(v: Any) -> str | None:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return None
    if isinstance(v, bool | np.bool_):
        return "bool"
    if isinstance(v, int | float | np.integer | np.floating):
        return "number"
    if isinstance(v, str):
        return "str"
    if isinstance(v, np.ndarray | list):
        return "array"
    return type(v).__name__


def _row_ok(r: Any) -> bool:
    """A row's identity is whole and consistent, and every value is a plain value."""
    if not isinstance(r, dict):
        return False
    tid, cell, backend, trial, seed = (r.get(k) for k in ID_COLUMNS)
    if not (isinstance(tid, str) and isinstance(cell, str) and backend in ("ideal", "physics")
            and isinstance(trial, int) and not isinstance(trial, bool) and trial >= 0
            and isinstance(seed, int) and not isinstance(seed, bool)):
        return False
    if tid != trial_id(cell, backend, trial):
        return False
    for n in SERIES_COLUMNS:
        v = r.get(n)
        if v is not None and not (isinstance(v, np.ndarray) and v.ndim == 1):
            return False
    return all(_kind(v) in (None, "bool", "number", "str", "array") for v in r.values())


def _column_kinds(rows: Sequence[dict]) -> dict[str, str]:
    """Each column's kind: the one most rows have (parquet rows agree by construction)."""
    from collections import Counter

    counts: dict[str, Counter] = {}
    for r in rows:
        for k, v in r.items():
            kind = _kind(v)
            if kind is not None:
                counts.setdefault(k, Counter())[kind] += 1
    return {k: c.most_common(1)[0][0] for k, c in counts.items()}


def _kinds_match(row: dict, kinds: dict[str, str]) -> bool:
    return all(_kind(v) in (None, kinds.get(k, _kind(v))) for k, v in row.items())


def _encode_row(row: dict) -> str:
    return json.dumps({k: (v.tolist() if isinstance(v, np.ndarray) else v)
                       for k, v in row.items()}, allow_nan=True)


def _decode_row(line: str) -> dict:
    r = json.loads(line)  # raises ValueError (JSONDecodeError) on a torn line
    if not isinstance(r, dict) or "trial_id" not in r:
        raise ValueError("not a row")
    for n in SERIES_COLUMNS:
        if r.get(n) is not None:
            r[n] = np.asarray(r[n], np.float32)
    return r


# ---- executing ------------------------------------------------------------------


def _worker_init() -> None:
    """Pool workers leave Ctrl-C to the parent, which stops the campaign cleanly, and
    (Linux) die with it if it is killed outright."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # not the parent's clean-stop handler
    if sys.platform == "linux":
        try:
            import ctypes

            ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass


def _raise_interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def _run_serial(todo: Sequence[Trial], on_row: Callable[[dict], None]) -> None:
    for t in todo:
        on_row(run_trial(t))


def _preload(todo: Sequence[Trial]) -> None:
    """Import what trials need before forking, so each worker does not import it again."""
    import tracker.core.runner  # noqa: F401
    import tracker.estimation.ekf  # noqa: F401  (filterpy)

    if any(t.backend == "physics" for t in todo):
        import tracker.worlds.physics  # noqa: F401  (mujoco)


def _run_pool(todo: Sequence[Trial], workers: int, on_row: Callable[[dict], None]) -> None:
    ctx = multiprocessing.get_context("fork" if sys.platform == "linux" else "spawn")
    _preload(todo)
    pending = iter(todo)
    in_flight: set[cf.Future] = set()
    pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_worker_init)
    killed = False
    try:
        for t in itertools.islice(pending, 2 * workers):
            in_flight.add(pool.submit(run_trial, t))
        while in_flight:
            done, in_flight = cf.wait(in_flight, return_when=cf.FIRST_COMPLETED)
            for f in done:
                on_row(f.result())
                nxt = next(pending, None)
                if nxt is not None:
                    in_flight.add(pool.submit(run_trial, nxt))
    except KeyboardInterrupt:
        for f in in_flight:
            f.cancel()
        try:
            cf.wait(in_flight)  # the trials already running finish: keep them
        except KeyboardInterrupt:  # a second Ctrl-C: stop them now, never wait
            killed = True
            _kill_workers(pool)
        else:
            for f in in_flight:
                if f.done() and not f.cancelled() and f.exception() is None:
                    on_row(f.result())
        raise
    finally:
        pool.shutdown(wait=not killed, cancel_futures=True)


def _kill_workers(pool: cf.ProcessPoolExecutor) -> None:
    """SIGKILL the pool's worker processes (their trials are lost and run again later)."""
    for proc in list((getattr(pool, "_processes", None) or {}).values()):
        try:
            proc.kill()
        except (OSError, AttributeError):
            pass


def check_scheduler(address: str) -> None:
    """Refuse a --scheduler that is not ``tcp://HOST:PORT`` (or tls://) before connecting."""
    m = re.fullmatch(r"(tcp|tls)://(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+):([0-9]{1,5})", address)
    if m is None or not 1 <= int(m.group(3)) <= 65535:
        raise SweepInputError(f"--scheduler {address!r}: expected tcp://HOST:PORT (or "
                              "tls://HOST:PORT), e.g. tcp://127.0.0.1:8786")


def connect(scheduler: str):
    """A Dask client for ``tcp://host:port`` (imports distributed only here)."""
    try:
        from distributed import Client
    except ImportError:
        raise SweepInputError(f"--scheduler needs dask.distributed: {INSTALL_CLUSTER}") from None
    try:
        return Client(scheduler, timeout="10s")
    except (OSError, TimeoutError) as exc:
        raise SweepInputError(f"--scheduler {scheduler}: cannot connect: {exc}") from None


def run_trials(trials: Sequence[Trial]) -> list[dict]:
    """Several trials in one task (fewer scheduler round trips on a cluster)."""
    return [run_trial(t) for t in trials]


def _run_dask(todo: Sequence[Trial], client, on_row: Callable[[dict], None]) -> None:
    """Keep the cluster busy (4 tasks a worker thread in flight, at least 32; workers may
    join during the run) and hand back rows as they finish. A task is a chunk of up to
    ``DASK_CHUNK`` trials, fewer when that is needed to give every thread work."""
    from distributed import as_completed

    def threads() -> int:
        info = client.scheduler_info().get("workers", {})
        return max(1, sum(int(w.get("nthreads", 1)) for w in info.values()))

    chunk = max(1, min(DASK_CHUNK, len(todo) // (4 * threads())))
    pending = iter(todo)
    ac = as_completed()

    def fill() -> None:
        while ac.count() < max(32, 4 * threads()):
            batch = list(itertools.islice(pending, chunk))
            if not batch:
                return
            ac.add(client.submit(run_trials, batch, pure=False))

    fill()
    try:
        for f in ac:
            for row in f.result():
                on_row(row)
            f.release()
            fill()
    except KeyboardInterrupt:
        client.cancel(list(ac.futures))
        raise


# ---- the campaign ---------------------------------------------------------------


@dataclass(slots=True, kw_only=True)
class SweepOutcome:
    out_dir: Path
    n_planned: int
    n_done_before: int
    n_run: int
    n_done: int
    n_failed: int
    interrupted: bool
    wall_time_s: float
    summary: dict | None = None

    @property
    def trials_per_s(self) -> float:
        return self.n_run / self.wall_time_s if self.wall_time_s > 0 else math.nan


def grid_difference(old: dict, new: dict) -> str:
    """Why campaign record ``new`` does not cover ``old`` (same keys, every old value,
    backend and trial), in words; "" when it does (its results then stay honest)."""
    old_vary, new_vary = old.get("vary") or {}, new.get("vary") or {}
    if not isinstance(old_vary, dict) or sorted(old_vary) != sorted(new_vary):
        return (f"it varies {', '.join(sorted(old_vary)) or 'nothing'}, this one "
                f"{', '.join(sorted(new_vary)) or 'nothing'}")
    for key in sorted(old_vary):
        def spelt(vs):
            return {json.dumps(v, sort_keys=True) for v in vs}

        missing = spelt(old_vary[key]) - spelt(new_vary[key])
        if missing:
            return (f"{key} there has {', '.join(sorted(missing))}, which this --vary {key} "
                    "leaves out")
    missing_b = set(old.get("backends") or ()) - set(new.get("backends") or ())
    if missing_b:
        return f"it ran backend {', '.join(sorted(missing_b))}, this one does not"
    if int(old.get("trials") or 0) > int(new.get("trials") or 0):
        return f"it has --trials {old.get('trials')}, this one {new.get('trials')}"
    return ""


def check_out_dir(out_dir: Path, campaign: Campaign) -> None:
    """Refuse a directory that holds a sweep of another base scenario (nothing written)."""
    if out_dir.exists() and not out_dir.is_dir():
        raise SweepInputError(f"--out {out_dir}: exists and is not a directory")
    record = out_dir / CAMPAIGN_FILE
    if record.exists():
        try:
            old = json.loads(record.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise SweepInputError(f"{record}: unreadable ({exc}); use another --out") from None
        if not isinstance(old, dict):
            raise SweepInputError(f"{record}: not a campaign record; use another --out")
        if old.get("scenario_sha256") != scenario_hash(campaign.base):
            raise SweepInputError(
                f"--out {out_dir}: holds a sweep of another scenario "
                f"({old.get('scenario_name')!r}, or the same name with other values); "
                "use another --out, or delete the directory")
        why = grid_difference(old, campaign.to_json())
        if why:
            raise SweepInputError(
                f"--out {out_dir}: holds another campaign ({why}); a campaign there may only "
                "grow (more values per key, more trials, both backends): use another --out")
    elif (out_dir / RESULTS_FILE).exists():
        raise SweepInputError(f"--out {out_dir}: has {RESULTS_FILE} but no {CAMPAIGN_FILE}; "
                              "use another --out")


LOCK_FILE = "sweep.lock"


def _take_lock(out_dir: Path):
    """An exclusive lock on ``out_dir/sweep.lock`` (held until the file is closed; the OS
    drops it if the process dies). Raises SweepInputError if another sweep holds it."""
    try:
        import fcntl
    except ImportError:  # not POSIX: no lock
        return None
    out_dir.mkdir(parents=True, exist_ok=True)
    fd = os.open(out_dir / LOCK_FILE, os.O_RDWR | os.O_CREAT | getattr(os, "O_NOFOLLOW", 0)
                 | getattr(os, "O_CLOEXEC", 0), 0o666)
    fh = os.fdopen(fd, "r+")
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        holder = fh.read().strip() or "unknown"
        fh.close()
        raise SweepInputError(f"--out {out_dir}: another sweep (pid {holder}) is running there; "
                              "wait for it to finish or use another --out") from None
    fh.seek(0)
    fh.truncate()
    fh.write(str(os.getpid()))
    fh.flush()
    return fh


def run_campaign(campaign: Campaign, out_dir: str | Path, *, workers: int | None = None,
                 scheduler: str | None = None, client=None, progress: bool = True,
                 report: bool = True, stream=None) -> SweepOutcome:
    """Run what is missing of a campaign into ``out_dir``; write summary and report.

    Args:
      campaign: base scenario, axes, trials per cell, backends.
      out_dir: results directory (created; resumed if it holds this campaign).
      workers: local processes; 1 runs in this process. Default: ``os.cpu_count()``.
      scheduler: ``tcp://host:port`` of a Dask scheduler (instead of local workers).
      client: an existing ``distributed.Client`` (instead of ``scheduler``).
      progress: show a tqdm bar with ETA on ``stream`` (stderr).
      report: write summary.json, plots/ and report.html at the end.

    Returns:
      What ran. On Ctrl-C the finished trials are kept, ``interrupted`` is true and
      the summary covers what is done.

    Raises:
      ScenarioError: a cell that is not a valid scenario (nothing written).
      SweepInputError: a directory holding another campaign, or one another sweep is
        running in (its lock, ``sweep.lock``, is held); nothing written.
    """
    out_dir = Path(out_dir)
    stream = stream if stream is not None else sys.stderr
    plan = campaign.plan()
    check_out_dir(out_dir, campaign)
    lock = _take_lock(out_dir)
    try:
        return _run_locked(campaign, plan, out_dir, workers=workers, scheduler=scheduler,
                           client=client, progress=progress, report=report, stream=stream)
    finally:
        if lock is not None:
            lock.close()


def _run_locked(campaign: Campaign, plan: list[Trial], out_dir: Path, *, workers, scheduler,
                client, progress, report, stream) -> SweepOutcome:
    order = {t.trial_id: t.order for t in plan}
    store = ResultStore(out_dir)
    n_before = store.load(warn=lambda text: print(f"warning: {text}", file=stream))
    todo = [t for t in plan if t.trial_id not in store.rows]
    n_done_before = len(plan) - len(todo)

    own_client = None
    if client is None and scheduler is not None:
        client = own_client = connect(scheduler)
    out_dir.mkdir(parents=True, exist_ok=True)
    from tracker.sinks import files as outputs

    record = out_dir / CAMPAIGN_FILE
    code = code_hash()
    if n_before and record.exists():
        old_code = json.loads(record.read_text(encoding="utf-8")).get("code_sha256")
        if old_code not in (None, code):
            print(f"warning: {out_dir} holds trials made by other tracker code; the new trials "
                  "use this code, so the campaign mixes both (use a new --out for a clean one)",
                  file=stream)
    outputs.write_json(record, {**campaign.to_json(), "code_sha256": code})
    scenario_mod.dump(campaign.base, out_dir / "scenario.toml")
    if n_before:
        store.flush(order, force=True)

    bar = None
    if progress and todo:
        from tqdm import tqdm

        bar = tqdm(total=len(plan), initial=n_done_before, unit="trial", file=stream,
                   desc=campaign.base.name, smoothing=0.1, dynamic_ncols=True, mininterval=0.5)
    n_failed_new = 0

    def on_row(row: dict) -> None:
        nonlocal n_failed_new
        store.add(row)
        n_failed_new += bool(row.get("failed"))
        if bar is not None:
            bar.update(1)
            if n_failed_new:
                bar.set_postfix(failed=n_failed_new, refresh=False)
        store.flush(order)

    workers = workers or os.cpu_count() or 1
    interrupted = False
    t0 = time.perf_counter()
    n_start = len(store.rows)
    old_term = None
    if threading.current_thread() is threading.main_thread():
        old_term = signal.signal(signal.SIGTERM, _raise_interrupt)  # kill: a clean stop too
    try:
        if client is not None:
            _run_dask(todo, client, on_row)
        elif workers == 1 or len(todo) <= 1:
            _run_serial(todo, on_row)
        else:
            _run_pool(todo, min(workers, len(todo)), on_row)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
        wall = time.perf_counter() - t0
        if bar is not None:
            bar.close()
        store.flush(order, force=True)
        store.close()
        if own_client is not None:
            own_client.close()

    done_ids = [t.trial_id for t in plan if t.trial_id in store.rows]
    rows = [store.rows[i] for i in done_ids]
    outcome = SweepOutcome(out_dir=out_dir, n_planned=len(plan), n_done_before=n_done_before,
                           n_run=len(store.rows) - n_start, n_done=len(rows),
                           n_failed=sum(bool(r.get("failed")) for r in rows),
                           interrupted=interrupted, wall_time_s=wall)
    if report and rows:
        from tracker.campaigns import report as sweep_report
        from tracker.campaigns import stats as sweep_stats

        summary = sweep_stats.summarize(rows, campaign, complete=len(rows) == len(plan))
        summary["run"] = {"wall_time_s": wall, "trials_run": outcome.n_run,
                          "trials_per_s": outcome.trials_per_s,
                          "executor": (f"dask {scheduler or 'client'}" if client is not None
                                       else f"{workers} local process(es)")}
        outputs.write_json(out_dir / "summary.json", summary)
        try:
            sweep_report.write_sweep_report(summary, out_dir)
        except KeyboardInterrupt:  # a second Ctrl-C: the results and summary are written
            outcome.interrupted = True
            return outcome
        outcome.summary = summary
    return outcome


def _nan_to_none(v: Any) -> Any:
    return None if isinstance(v, float) and math.isnan(v) else v


def comparable(rows: Iterable[dict]) -> list[dict]:
    """Rows without the wall-clock columns, NaN as None, series as lists: for ``==``."""
    out = []
    for r in rows:
        c = {k: _nan_to_none(v) for k, v in r.items() if k not in WALL_CLOCK_COLUMNS}
        for n in SERIES_COLUMNS:
            if isinstance(c.get(n), np.ndarray):
                c[n] = [_nan_to_none(float(x)) for x in c[n]]
        out.append(c)
    return out
