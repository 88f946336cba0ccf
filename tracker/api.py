"""The Python API for notebooks and scripts: load, run, compare, sweep, reproduce.

Everything here is exported from :mod:`tracker` itself::

    import tracker
    sc = tracker.load("pn_straight_target", {"guidance.N": 4.0})
    res = tracker.run(sc, backend="ideal")
    res.metrics["capture_time_s"], res.table["range_m"]

Heavy parts (filterpy, mujoco, matplotlib, dask) are imported only when a function needs
them, so ``import tracker`` stays light. Units are SI and named in every key
(``_m``, ``_s``, ``_rad``...); arrays of a run's table have shape ``(n_rows,)``, one row
per control step, the initial state first.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from tracker import assets
from tracker.core import scenario as scenario_mod
from tracker.core.run_data import RunResult
from tracker.core.scenario import Scenario, ScenarioError

__all__ = ["RunResult", "Scenario", "ScenarioError", "bundled_scenarios", "compare", "load",
           "reproduce", "run", "sweep"]

ScenarioLike = str | os.PathLike | Scenario


def bundled_scenarios() -> dict[str, Path]:
    """The bundled scenarios by name (what ``tracker list`` shows) -> their files."""
    return {p.stem: p for p in assets.bundled_scenario_files()}


def load(scenario: ScenarioLike, overrides: Mapping[str, Any] | None = None) -> Scenario:
    """A validated scenario from a bundled name, a TOML path or a Scenario, with overrides.

    Args:
      scenario: a bundled scenario's name (``"pn_straight_target"``), a path to a TOML
        file, or a :class:`~tracker.core.scenario.Scenario`.
      overrides: dotted keys to change, e.g. ``{"guidance.N": 4.0, "duration_s": 20.0}``;
        validated like the file (every key and value is checked).

    Raises:
      ScenarioError: no such scenario, an invalid file, or an override that is not
        allowed (the message names the file, key, value and what is allowed).
    """
    if isinstance(scenario, Scenario):
        sc, source = scenario, scenario.name
    else:
        path = Path(scenario)
        if not path.is_file():
            bundled = assets.bundled_scenario(str(scenario))
            if bundled is None:
                names = ", ".join(sorted(bundled_scenarios()))
                raise ScenarioError(f"{scenario}: no such file, nor a bundled scenario "
                                    f"(bundled: {names})")
            path = bundled
        sc, source = scenario_mod.load(path), str(path)
    if overrides:
        sc = scenario_mod.with_overrides(sc, dict(overrides), source=f"{source} (overrides)")
    return sc


def run(scenario: ScenarioLike, backend: str = "ideal", *,
        overrides: Mapping[str, Any] | None = None, out: str | os.PathLike | None = None,
        report: bool = True) -> RunResult:
    """Run one scenario in one world.

    Args:
      scenario: as :func:`load`.
      backend: "ideal" (kinematic unicycles) or "physics" (MuJoCo).
      overrides: as :func:`load`.
      out: if given, the run's files go there as ``tracker run`` writes them
        (``trajectory.csv``, ``metrics.json``, ``scenario.toml``, ``report.html``, ``plots/``).
      report: with ``out``, also the HTML report and plots.

    Returns:
      The :class:`~tracker.core.run_data.RunResult`: ``table`` (column -> array of shape
      ``(n_rows,)``), ``metrics`` (the ``metrics.json`` dict), ``failure`` (None, or why
      the world or filter broke), ``files`` (name -> path of what was written);
      ``frame()`` gives the table as a pandas DataFrame.
    """
    from tracker.core import runner

    sc = load(scenario, overrides)
    result = runner.run(sc, backend)
    if out is not None:
        from tracker.sinks import files

        out = Path(out)
        files.write_run(result, out, report=report)
        result.files.update({p.name: p for p in sorted(out.iterdir()) if p.is_file()})
    return result


def compare(scenario: ScenarioLike, *, overrides: Mapping[str, Any] | None = None,
            out: str | os.PathLike | None = None):
    """Ideal and physics worlds with one seed, the variants, and the error attribution.

    Args:
      scenario, overrides: as :func:`load`.
      out: if given, ``ideal/``, ``physics/``, ``variants/``, ``comparison.json`` and
        ``report.html`` go there as ``tracker compare`` writes them.

    Returns:
      A :class:`tracker.studies.compare.Comparison`: ``runs`` (name -> RunResult: "ideal",
      "physics" and the variants), ``data`` (what ``comparison.json`` holds).
    """
    from tracker.studies import compare as compare_mod

    comp = compare_mod.compare(load(scenario, overrides))
    if out is not None:
        compare_mod.write_comparison(comp, Path(out), quiet=True)
    return comp


def sweep(scenario: ScenarioLike, vary: Mapping[str, Sequence[Any]] | Sequence[str], *,
          out: str | os.PathLike, trials: int = 10, backend: str = "ideal",
          workers: int | None = 1, scheduler: str | None = None, progress: bool = False,
          report: bool = True):
    """A Monte Carlo campaign over a grid of scenario keys, resumable in ``out``.

    Args:
      scenario: the base scenario, as :func:`load`.
      vary: ``{"guidance.N": [1, 3], "guidance.c_rad": [-0.5, 0.5]}``, or the CLI's texts
        (``["guidance.N=1,3", "guidance.c_rad=-0.5:0.5:3"]``).
      out: results directory: ``results.parquet`` (a row per trial), ``summary.json``,
        ``report.html``, ``plots/``; a directory holding this campaign is resumed.
      trials: seeded trials per cell.
      backend: "ideal", "physics" or "both" (paired trials).
      workers: local processes (1: in this process); ignored with ``scheduler``.
      scheduler: ``tcp://host:port`` of a Dask scheduler you run.
      progress: a progress bar on stderr.
      report: write summary, plots and report at the end.

    Returns:
      A :class:`tracker.campaigns.sweep.SweepOutcome` (counts, ``summary`` dict); its rows
      are in ``out/results.parquet`` (``tracker.campaigns.sweep.read_results``).

    Raises:
      ScenarioError: a key or value the scenario does not allow.
      tracker.campaigns.sweep.SweepInputError: bad grid syntax, too large a campaign, or an
        ``out`` that holds another campaign.
    """
    from tracker.campaigns import sweep as sweep_mod

    base = load(scenario)
    texts = list(vary) if not isinstance(vary, Mapping) else [
        f"{k}=" + ",".join(_vary_item(v) for v in values) for k, values in vary.items()]
    campaign = sweep_mod.Campaign(base=base, axes=sweep_mod.parse_vary(texts, base),
                                  trials=trials, backends=sweep_mod.backends_of(backend))
    return sweep_mod.run_campaign(campaign, Path(out), workers=workers, scheduler=scheduler,
                                  progress=progress, report=report)


def _vary_item(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)


def reproduce(out: str | os.PathLike, *, progress: bool = False) -> dict:
    """The seed thesis's figures 6-14, regenerated into ``out`` (``report.html`` there).

    Returns:
      What ``reproduce.json`` holds: per figure, the numbers and the verdict on the seed's code.
    """
    from tracker.studies import reproduce as reproduce_mod

    return reproduce_mod.reproduce(Path(out), progress=progress)
