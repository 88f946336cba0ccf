"""Files a run leaves behind: trajectory.csv, metrics.json, scenario.toml (the resolved,
re-runnable scenario), and through :mod:`tracker.sinks.report` the plots and report.html."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from tracker.core import safe_io
from tracker.core import scenario as scenario_mod
from tracker.core.run_data import RunResult


def _json_safe(value):
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write_json(path: Path, data: dict) -> None:
    """JSON with non-finite numbers as null, written atomically (tracker.core.safe_io)."""
    safe_io.write_text(path, json.dumps(_json_safe(data), indent=2) + "\n")


def write_csv(path: Path, table: dict[str, np.ndarray]) -> None:
    """One row per control step, header first; empty cells for NaN."""
    names = list(table)
    data = np.column_stack([table[n] for n in names])
    with safe_io.atomic_open(path, "w") as fh:
        fh.write(",".join(names) + "\n")
        for row in data:
            fh.write(",".join("" if not math.isfinite(v) else f"{v:.12g}" for v in row))
            fh.write("\n")


def read_csv(path: Path) -> dict[str, np.ndarray]:
    """Read a trajectory.csv back into columns (empty cells become NaN)."""
    with open(path, encoding="utf-8") as fh:
        names = fh.readline().strip().split(",")
        rows = [[float(v) if v else math.nan for v in line.rstrip("\n").split(",")]
                for line in fh if line.strip()]
    data = np.array(rows, dtype=float).reshape(-1, len(names))
    return {n: data[:, i] for i, n in enumerate(names)}


def write_run(result: RunResult, out_dir: Path, *, report: bool = True) -> None:
    """Write a run's files into ``out_dir`` (created if needed)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    write_csv(out_dir / "trajectory.csv", result.table)
    write_json(out_dir / "metrics.json", result.metrics)
    scenario_mod.dump(result.scenario, out_dir / "scenario.toml")
    if report:
        from tracker.sinks import report as report_mod

        report_mod.write_run_report(result, out_dir)
