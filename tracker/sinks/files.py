"""Files a run leaves behind: trajectory.csv, metrics.json, scenario.toml (the resolved,
re-runnable scenario), and through :mod:`tracker.sinks.report` the plots and report.html.

A run folder is written whole (:class:`OutputFolder`): every file goes into a hidden
sibling folder, the folder's marker file (``metrics.json`` for a run) is written last
with ``"complete": true``, and only then is the folder swapped into place, replacing
an earlier run there in one step. A folder whose marker is missing or lacks that flag
is not a result: :func:`read_run` refuses it (:func:`is_complete` says which).
"""

from __future__ import annotations

import ctypes
import json
import math
import os
import secrets
import shutil
import tempfile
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


#: The key a folder's marker file gets when everything else in the folder is written.
COMPLETE_KEY = "complete"
#: Marker files: a folder holding one of them is this package's output, which a
#: re-run may replace whole (any other non-empty folder is refused as a target).
MARKERS = ("metrics.json", "comparison.json", "umbmark.json", "reproduce.json")
_OUTPUT_FILES = (*MARKERS, "trajectory.csv")


class IncompleteRunError(ValueError):
    """A folder without its completeness mark: interrupted while written, or not a run."""


class NotAnOutputFolder(ValueError):
    """A target folder that holds other files than this package's (never replaced)."""


def check_replaceable(path: Path) -> None:
    """Raise NotAnOutputFolder unless ``path`` is absent, empty, or this package's output."""
    path = Path(path)
    if not path.is_dir():
        return
    names = sorted(p.name for p in path.iterdir())
    if names and not any(n in names for n in _OUTPUT_FILES):
        shown = ", ".join(names[:5]) + (", ..." if len(names) > 5 else "")
        raise NotAnOutputFolder(
            f"{path}: holds other files ({shown}) and no tracker output; a run replaces its "
            "folder whole, so give a new or empty folder")


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths in one step (Linux renameat2 RENAME_EXCHANGE); False if unsupported."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    rc = fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange)
    return rc == 0


def _swap_into_place(new: Path, final: Path) -> None:
    """Put folder ``new`` at ``final``; an old folder there is replaced, then removed."""
    if not final.exists() and not final.is_symlink():
        os.rename(new, final)
        return
    if _exchange(new, final):
        shutil.rmtree(new)  # now the old folder
        return
    old = final.with_name(f".{final.name}.{secrets.token_hex(6)}.old")
    os.rename(final, old)
    os.rename(new, final)
    shutil.rmtree(old, ignore_errors=True)


class OutputFolder:
    """A folder written whole or not at all (a context manager).

    Files go into ``path``, a hidden sibling of ``final`` created exclusively
    (``.NAME.XXXXXXXX.partial``). :meth:`commit` writes the marker file last, with
    ``"complete": true``, and swaps the folder into place; leaving the block without
    committing (an exception, Ctrl-C) removes it, so ``final`` is never half written
    and never a mix of two runs.

    Args:
      final: the folder to make (or replace: see :func:`check_replaceable`).
      marker: the marker file's name (``metrics.json`` for a run).
    """

    def __init__(self, final: str | os.PathLike, marker: str = "metrics.json"):
        self.final = Path(os.path.realpath(final))
        self.marker = marker
        self.path: Path | None = None
        self.committed = False

    def __enter__(self) -> OutputFolder:
        check_replaceable(self.final)
        self.final.parent.mkdir(parents=True, exist_ok=True)
        self.path = Path(tempfile.mkdtemp(prefix=f".{self.final.name[:100]}.",
                                          suffix=".partial", dir=self.final.parent))
        os.chmod(self.path, safe_io.DIR_MODE)
        return self

    def commit(self, data: dict | None = None) -> Path:
        """Write the marker (``data``, or the marker already written) with the complete
        flag, then put the folder in place; returns ``final``."""
        if data is None:
            data = json.loads((self.path / self.marker).read_text(encoding="utf-8"))
        write_json(self.path / self.marker, {**data, COMPLETE_KEY: True})
        _swap_into_place(self.path, self.final)
        self.committed = True
        return self.final

    def __exit__(self, *exc) -> None:
        if not self.committed and self.path is not None:
            shutil.rmtree(self.path, ignore_errors=True)


def is_complete(folder: str | os.PathLike, marker: str = "metrics.json") -> bool:
    """True if ``folder``'s marker file exists, parses and says ``"complete": true``."""
    try:
        data = json.loads((Path(folder) / marker).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(data, dict) and data.get(COMPLETE_KEY) is True


def read_run(folder: str | os.PathLike) -> tuple[dict[str, np.ndarray], dict]:
    """A run folder's table (trajectory.csv) and metrics (metrics.json).

    Raises:
      IncompleteRunError: the folder has no completeness mark (interrupted while it
        was written, or not a run folder): its files are not a result.
    """
    folder = Path(folder)
    if not is_complete(folder):
        raise IncompleteRunError(f"{folder}: not a complete run (metrics.json missing or "
                                 f"without \"{COMPLETE_KEY}\": true); its files are not a result")
    metrics = json.loads((folder / "metrics.json").read_text(encoding="utf-8"))
    return read_csv(folder / "trajectory.csv"), metrics


def write_run_files(result: RunResult, out_dir: Path, *, report: bool = True) -> None:
    """A run's files except its marker (metrics.json): trajectory, scenario, report."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    write_csv(out_dir / "trajectory.csv", result.table)
    scenario_mod.dump(result.scenario, out_dir / "scenario.toml")
    if report:
        from tracker.sinks import report as report_mod

        report_mod.write_run_report(result, out_dir)


def write_run(result: RunResult, out_dir: Path, *, report: bool = True) -> Path:
    """Write a run's folder whole (:class:`OutputFolder`): trajectory.csv, scenario.toml,
    plots and report.html, then metrics.json with ``"complete": true``; a run there
    before is replaced in one step. Returns the folder."""
    with OutputFolder(out_dir) as folder:
        write_run_files(result, folder.path, report=report)
        return folder.commit(result.metrics)
