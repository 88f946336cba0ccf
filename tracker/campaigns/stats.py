"""Statistics of a campaign (``summary.json``): capture, miss distance, filter honesty.

Per cell (one value per varied key) and backend, over the trials that did not fail:

- capture probability ``k/n`` with its Wilson score interval (95 %);
- capture time (captured trials) and miss distance (``min_range_m``, every trial):
  mean, standard deviation and quantiles 5/25/50/75/95 %;
- Bar-Shalom's averaged-NEES test, per time step ``t_j``: with ``N_j`` trials still
  running at ``t_j`` and state dimension ``n`` (robot 3; target 4 for ``cv``, 5 for
  ``ctrv``), ``N_j * mean_j(NEES)`` is χ²(``N_j n``) for an honest filter, so the
  two-sided 95 % band is ``[χ²⁻¹(0.025, N_j n), χ²⁻¹(0.975, N_j n)] / N_j``. The
  summary gives the band, the averaged NEES, and the share of time steps inside,
  above (covariance too small: optimistic) and below (too large: pessimistic). The
  series are those of results.parquet (every ``nees_dt_s``, see :mod:`tracker.campaigns.sweep`);
  trials stop at capture, so late steps average fewer trials and the band widens.
- 95 % error-ellipse coverage of the true robot and target positions (share of
  steps inside), averaged over trials; 0.95 for an honest filter;
- outcome counts (captured, collided, timeout, failed; every trial) and the closest
  approach to an obstacle (``min_clearance_m``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy.stats import norm

from tracker.estimation.consistency import ASSUMPTION, VERDICTS, nees_bounds

QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)
OUTCOMES = ("captured", "collided", "timeout", "failed")
#: Share of time steps inside the band at or above which the filter is called honest.
HONEST_SHARE = 0.85


def wilson_interval(k: int, n: int, probability: float = 0.95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion ``k/n``.

    ``(p + z²/2n ± z √(p(1-p)/n + z²/4n²)) / (1 + z²/n)`` with ``z`` the two-sided
    normal quantile. ``n = 0`` gives ``(0, 1)``. Always ``0 <= lo <= k/n <= hi <= 1``.
    """
    if n <= 0:
        return (0.0, 1.0)
    if not 0 <= k <= n:
        raise ValueError(f"need 0 <= k <= n, got k={k}, n={n}")
    z = float(norm.ppf(0.5 + probability / 2.0))
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    # The closed form is exact at the edges (k = 0 gives lo = 0, k = n gives hi = 1) but
    # rounding can put hi at 0.9999999999999999 < p = 1; clamp into [0, 1] and around p.
    lo = 0.0 if k == 0 else min(max(0.0, centre - half), p)
    hi = 1.0 if k == n else max(min(1.0, centre + half), p)
    return (lo, hi)


def distribution(values: Sequence[float]) -> dict | None:
    """n, mean, std, min, max and the QUANTILES of the finite values; None if none."""
    v = np.asarray([x for x in values if x is not None], dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return None
    out = {"n": int(v.size), "mean": float(v.mean()),
           "std": float(v.std(ddof=1)) if v.size > 1 else 0.0,
           "min": float(v.min()), "max": float(v.max())}
    for q, x in zip(QUANTILES, np.quantile(v, QUANTILES), strict=True):
        out[f"q{int(round(q * 100)):02d}"] = float(x)
    return out


def _round(a: np.ndarray, digits: int = 5) -> list:
    return [float(f"{x:.{digits}g}") if math.isfinite(x) else None for x in np.asarray(a, float)]


def averaged_nees(series: Sequence[np.ndarray], dof: int, dt_s: float,
                  probability: float = 0.95) -> dict | None:
    """Bar-Shalom's test over trials: averaged NEES per time step against its χ² band.

    Args:
      series: one NEES series per trial, element j at ``t = j * dt_s`` (any lengths;
        NaN where there is no estimate).
      dof: state dimension.

    Returns:
      ``t_s, n, mean, lower, upper`` (lists, steps with at least one trial), the
      shares of those steps inside/above/below the band, ``time_mean`` (every sample
      pooled; ``dof`` when honest) and a ``verdict``; None without any samples.
    """
    series = [np.asarray(s, float) for s in series if s is not None and len(s)]
    if not series:
        return None
    length = max(s.size for s in series)
    m = np.full((len(series), length), np.nan)
    for i, s in enumerate(series):
        m[i, : s.size] = s
    finite = np.isfinite(m)
    n = finite.sum(axis=0)
    keep = n > 0
    if not np.any(keep):
        return None
    total = np.where(finite, m, 0.0).sum(axis=0)
    mean = total[keep] / n[keep]
    lo, hi = nees_bounds(dof, n[keep], probability)
    inside = (mean >= lo) & (mean <= hi)
    above, below = mean > hi, mean < lo
    share_inside = float(inside.mean())
    share_above, share_below = float(above.mean()), float(below.mean())
    if share_inside >= HONEST_SHARE:
        verdict = "honest"
    elif share_above >= share_below:
        verdict = "optimistic"
    else:
        verdict = "pessimistic"
    return {
        "dof": int(dof), "probability": probability, "dt_s": dt_s,
        "n_trials": len(series), "n_steps": int(keep.sum()),
        "share_inside": share_inside, "share_above": share_above, "share_below": share_below,
        "time_mean": float(m[finite].mean()), "verdict": verdict,
        "t_s": _round(np.flatnonzero(keep) * dt_s, 6), "n": [int(x) for x in n[keep]],
        "mean": _round(mean), "lower": _round(lo), "upper": _round(hi),
    }


def _mean(rows: Sequence[dict], key: str) -> float | None:
    v = [r.get(key) for r in rows]
    v = [x for x in v if x is not None and math.isfinite(x)]
    return float(np.mean(v)) if v else None


def _legacy_outcome(row: dict) -> str:
    """The outcome of a row journalled before runs reported one."""
    if row.get("failed"):
        return "failed"
    return "captured" if row.get("captured") else "timeout"


def cell_summary(rows: Sequence[dict], values: dict, backend: str) -> dict:
    """The statistics of one cell and backend (rows of that cell only)."""
    ok = [r for r in rows if not r.get("failed")]
    n = len(ok)
    k = sum(bool(r.get("captured")) for r in ok)
    lo, hi = wilson_interval(k, n)
    out: dict = {
        "cell": rows[0]["cell"] if rows else "",
        "values": values, "backend": backend,
        "n_trials": len(rows), "n_failed": len(rows) - n,
        "failures": sorted({str(r.get("failure")) for r in rows if r.get("failed")})[:5],
        "capture": {"n": n, "n_captured": k, "probability": k / n if n else None,
                    "wilson95": [lo, hi]},
        "capture_time_s": distribution([r.get("capture_time_s") for r in ok if r.get("captured")]),
        "min_range_m": distribution([r.get("min_range_m") for r in ok]),
        "final_range_m": distribution([r.get("final_range_m") for r in ok]),
        # every trial's outcome (failed ones included): captured, collided, timeout, failed
        "outcomes": {o: sum(r.get("outcome", _legacy_outcome(r)) == o for r in rows)
                     for o in OUTCOMES},
        "min_clearance_m": distribution([r.get("min_clearance_m") for r in ok]),
    }
    for key in ("ellipse95_coverage_robot", "ellipse95_coverage_target", "robot_pos_rmse_m",
                "target_pos_rmse_m", "odometry_final_error_m", "nees_robot_mean",
                "nees_target_mean", "nis_mean", "path_length_m", "time_avoiding_s",
                "occluded_time_s"):
        out[f"mean_{key}"] = _mean(ok, key)
    nees = {}
    if ok:
        dt = float(ok[0]["nees_dt_s"])
        for who in ("robot", "target"):
            dof = int(ok[0][f"nees_{who}_dof"])
            nees[who] = averaged_nees([r.get(f"nees_{who}_series") for r in ok], dof, dt)
    out["nees"] = nees
    out["verdicts"] = verdict_shares(ok)
    return out


def verdict_shares(rows: Sequence[dict]) -> dict:
    """Per filter block, how the trials' single-run verdicts fell.

    ``consistency_robot``, ``consistency_target`` and ``consistency_nis`` of each trial
    (tracker.estimation.consistency.mean_test): {"robot": {"n", "honest", "optimistic",
    "pessimistic"} (shares of the n trials with a verdict), ...}; a block without any
    verdict is left out. Over honest trials about 0.95 are called honest.
    """
    out = {}
    for who in ("robot", "target", "nis"):
        calls = [r.get(f"consistency_{who}") for r in rows]
        calls = [c for c in calls if c in VERDICTS]
        if calls:
            out[who] = {"n": len(calls), **{v: calls.count(v) / len(calls) for v in VERDICTS}}
    return out


def summarize(rows: Sequence[dict], campaign, *, complete: bool) -> dict:
    """summary.json: the campaign, then one entry per cell and backend (grid order)."""
    from tracker.campaigns.plan import cell_text, grid

    by_cell: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        by_cell.setdefault((r["cell"], r["backend"]), []).append(r)
    cells = []
    for values in grid(campaign.axes):
        for backend in campaign.backends:
            got = by_cell.get((cell_text(values), backend), [])
            if got:
                cells.append(cell_summary(got, values, backend))
    return {
        "campaign": campaign.to_json(),
        "complete": complete,
        "n_trials_done": len(rows),
        "n_failed": sum(bool(r.get("failed")) for r in rows),
        "axes": [{"key": a.key, "values": list(a.values)} for a in campaign.axes],
        "definitions": {
            "capture.wilson95": "Wilson score interval, 95 %, over trials that did not fail",
            "capture_time_s": "captured trials only",
            "min_range_m": "miss distance: smallest true range of each trial",
            "outcomes": "trials per outcome: captured; collided (touched an obstacle before any "
                        "capture); timeout; failed",
            "min_clearance_m": "closest approach of the robot's footprint to any obstacle, "
                               "per trial (negative: overlapping)",
            "verdicts": "share of trials whose single-run verdict was honest, optimistic or "
                        "pessimistic (robot NEES, target NEES, NIS). " + ASSUMPTION,
            "nees": "Bar-Shalom averaged NEES per time step over the trials running then; "
                    "band = chi2.ppf([0.025, 0.975], N*dof)/N, which assumes independent "
                    "trials with Gaussian errors (NEES chi-square); verdict 'honest' when at least "
                    f"{HONEST_SHARE:.0%} of steps are inside, else optimistic (mostly above: "
                    "covariance too small) or pessimistic (mostly below)",
            "mean_ellipse95_coverage_*": "share of steps whose true position is inside the 95 % "
                                         "error ellipse, averaged over trials (0.95 when honest)",
        },
        "cells": cells,
    }
