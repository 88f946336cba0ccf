"""Plots and a self-contained HTML report for one run, and the pieces other reports reuse.

``write_run_report(result, out_dir)`` writes ``out_dir/plots/*.png`` and
``out_dir/report.html`` (every image embedded as base64, no external reference):

  trajectory.png   truth, estimate and dead reckoning of robot and target, 95 % error
                   ellipses every few steps, landmarks, friction patches, capture point
  range.png        true and measured range, capture radius
  errors.png       estimate - truth of robot x, y, heading and target x, y with +-2 sigma
  consistency.png  NEES (robot 3 dof, target 4 or 5) and NIS (2 dof) with chi-square bounds
  drift.png        dead-reckoning error against its own predicted +-2 sigma
  wheels.png       physics runs only: slip, torque, commanded and measured wheel speed

Building blocks for the comparison report (``tracker compare``): the axes-level
``plot_*`` functions draw one run onto a given matplotlib ``Axes`` (with a label
prefix and a palette, so two runs can share one set of axes); chi-square bounds and the
single-run verdict come from :mod:`tracker.estimation.consistency`; ``html_page``, ``embed_png``,
``figure_html``, ``metrics_table`` and ``scenario_html`` build the page.

Figures are built with :class:`matplotlib.figure.Figure` directly (no pyplot, no
global state), so this module can be used from threads and never opens a window.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Ellipse, Patch

from tracker.core import safe_io
from tracker.core import scenario as scenario_mod
from tracker.core.run_data import PHYSICS_COLUMNS, RunResult
from tracker.core.state import wrap_angle_array
from tracker.estimation import consistency
from tracker.estimation.consistency import chi2_interval, nees_bounds  # noqa: F401  (re-exported)
from tracker.estimation.ekf import error_ellipse
from tracker.sinks import html, obstacle_art, overlay, plotting

#: Probability of every bound, band and ellipse in the report.
PROBABILITY = 0.95
#: About this many error ellipses per track on the trajectory plot.
N_ELLIPSES = 18
#: About this many dead-reckoning regions on the trajectory plot.
N_REGIONS = 6
#: The robot zoom inset is drawn only if it magnifies at least this much.
MIN_ZOOM = 2.0
#: Velocity arrows of the capture-geometry figure show this many seconds of travel.
ARROW_S = 2.0
#: Length of the moving window of the NEES/NIS averages, seconds.
WINDOW_S = 2.0
DPI = plotting.DPI

ROBOT_DOF = 3
NIS_DOF = 2


# ---- chi-square bounds and the single-run verdict: tracker.estimation.consistency ----


def moving_mean(t: np.ndarray, values: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    """Trailing mean over the last ``window`` finite samples (NaN rows skipped).

    Returns (t_end, mean), one entry per complete window, t_end the time of its last sample.
    """
    ok = np.isfinite(values)
    tv, v = np.asarray(t)[ok], np.asarray(values)[ok]
    if window < 1 or v.size < window:
        return np.empty(0), np.empty(0)
    c = np.concatenate(([0.0], np.cumsum(v)))
    return tv[window - 1:], (c[window:] - c[:-window]) / window


def target_dof(scenario) -> int:
    """Dimension of the filter's target block: 4 (cv) or 5 (ctrv)."""
    return scenario.estimation.target_state_dim


@dataclass(frozen=True, slots=True)
class Check:
    """What a metric should be: the single-run verdict of its series, or an expected value.

    ``verdict`` is one of consistency.VERDICTS (None: no test), with its p-value and
    effective sample size; ``lo``, ``hi`` the interval of the mean the test accepts.
    """

    lo: float | None = None
    hi: float | None = None
    expected: float | None = None
    note: str = ""
    verdict: str | None = None
    p_value: float | None = None

    def passes(self, value) -> bool | None:
        if self.verdict is None:
            return None
        return self.verdict == "honest"


def windows(result: RunResult) -> tuple[int, int]:
    """(NEES window in control steps, NIS window in observations) for WINDOW_S."""
    sc = result.scenario
    return (max(5, round(WINDOW_S / sc.sim.control_dt_s)),
            max(5, round(WINDOW_S * sc.sensor.rate_hz)))


#: metric key -> (series column, the verdict's key in metrics.json)
VERDICT_OF = {"nees_robot_mean": ("nees_robot", "consistency_robot"),
              "nees_target_mean": ("nees_target", "consistency_target"),
              "nis_mean": ("nis", "consistency_nis")}


def consistency_checks(result: RunResult, probability: float = PROBABILITY) -> dict[str, Check]:
    """The single-run verdict of the run's mean NEES and NIS, and the coverage targets.

    Reads ``consistency_robot``, ``consistency_target``, ``consistency_nis`` and their
    ``_p``, ``_n_eff`` from the metrics (computed by
    :func:`tracker.estimation.consistency.run_consistency`, which accounts for the
    autocorrelation of the series; see ``consistency.ASSUMPTION``).
    """
    m = result.metrics
    out: dict[str, Check] = {}
    dofs = {"nees_robot_mean": ROBOT_DOF, "nees_target_mean": target_dof(result.scenario),
            "nis_mean": NIS_DOF}
    for key, (_col_name, vkey) in VERDICT_OF.items():
        verdict = m.get(vkey)
        if verdict is None:
            continue
        p, n_eff = m.get(f"{vkey}_p"), m.get(f"{vkey}_n_eff")
        where = consistency.deciding_window(verdict, m.get(f"{vkey}_window"))
        out[key] = Check(expected=float(dofs[key]), verdict=verdict, p_value=p,
                         note=f"{dofs[key]} dof; p = {p:.2g}, {n_eff:.1f} effective samples"
                              + (f"; decided on the {where} of the run" if where else ""))
    pct = f"{100 * probability:.0f} %"
    for key in ("ellipse95_coverage_robot", "ellipse95_coverage_target",
                "ellipse95_coverage_relative", "ellipse95_coverage_relative_body"):
        out[key] = Check(expected=probability, note=f"expected about {pct}")
    return out


# ---- palettes and small helpers ---------------------------------------------------


@dataclass(frozen=True, slots=True)
class Palette:
    """Colours of one run's lines; a comparison gives each run its own palette."""

    robot: str = "#1f6fb4"
    target: str = "#d0342c"
    odometry: str = "#7a7a7a"
    measured: str = "#e08a00"
    relative: str = "#7b3294"


DEFAULT_PALETTE = Palette()
#: A second palette for overlaying another run (e.g. physics over ideal).
ALT_PALETTE = Palette(robot="#2a9d5c", target="#8e44ad", odometry="#b08d57", measured="#c2185b",
                      relative="#b8860b")

_style_axes = plotting.style_axes
_log_y = plotting.log_y


def _col(table: Mapping[str, np.ndarray], name: str) -> np.ndarray | None:
    v = table.get(name)
    if v is None or not np.any(np.isfinite(v)):
        return None
    return v


def _has_estimate(result: RunResult) -> bool:
    return result.scenario.estimation.enabled and _col(result.table, "est_target_x_m") is not None


def has_physics_columns(result: RunResult) -> bool:
    return all(c in result.table for c in PHYSICS_COLUMNS)


def capture_index(result: RunResult) -> int | None:
    """Row of the capture, or None if the target was not caught."""
    ct = result.metrics.get("capture_time_s")
    if not result.metrics.get("captured") or ct is None:
        return None
    t = result.table["t_s"]
    return int(np.argmin(np.abs(t - ct)))


_empty_note = plotting.empty_note


def _status_text(result: RunResult) -> str:
    m = result.metrics
    if result.failure:
        return "FAILED"
    if m.get("outcome") == "collided":
        return f"collided with an obstacle at {m['collision_time_s']:.2f} s"
    if m.get("captured"):
        return f"captured at {m['capture_time_s']:.2f} s"
    return "not captured"


# ---- axes-level plots (reusable) ----------------------------------------------------


def ellipse_rows(n_rows: int, n_ellipses: int = N_ELLIPSES) -> np.ndarray:
    """Rows at which to draw ellipses: evenly spaced, first and last included."""
    if n_rows <= 0:
        return np.empty(0, dtype=int)
    every = max(1, math.ceil((n_rows - 1) / max(1, n_ellipses - 1)))
    rows = list(range(0, n_rows, every))
    if rows[-1] != n_rows - 1:
        rows.append(n_rows - 1)
    return np.array(rows, dtype=int)


def add_error_ellipses(ax, x: np.ndarray, y: np.ndarray, cxx: np.ndarray, cxy: np.ndarray,
                       cyy: np.ndarray, rows: Sequence[int], *, color: str,
                       probability: float = PROBABILITY, label: str | None = None) -> list[Ellipse]:
    """Add the ``probability`` error ellipse of each row as an Ellipse patch.

    Args:
      x, y: ellipse centres (m), (n,).
      cxx, cxy, cyy: position covariance entries (m^2), (n,).
      rows: which rows to draw; rows with a non-finite or non-PSD covariance are skipped.

    Returns:
      The patches added (the first carries ``label``).
    """
    patches = []
    for i in rows:
        c = np.array([[cxx[i], cxy[i]], [cxy[i], cyy[i]]])
        if not (np.all(np.isfinite(c)) and np.isfinite(x[i]) and np.isfinite(y[i])):
            continue
        try:
            a, b, ang = error_ellipse(c, probability)
        except ValueError:
            continue
        e = Ellipse((x[i], y[i]), 2 * a, 2 * b, angle=math.degrees(ang), facecolor=color,
                    alpha=0.9, edgecolor=color, linewidth=0.9, fill=False,
                    label=label if not patches else None, zorder=4)
        ax.add_patch(e)
        patches.append(e)
    return patches


def plot_trajectories(ax, result: RunResult, *, label_prefix: str = "",
                      palette: Palette = DEFAULT_PALETTE, n_ellipses: int = N_ELLIPSES,
                      probability: float = PROBABILITY, decorations: bool = True,
                      n_regions: int = N_REGIONS) -> None:
    """Truth, estimate, dead reckoning and error ellipses of one run on ``ax``.

    Besides the robot and target ellipses: the relative robot-target ellipse
    (covariance of p_T - p_R from the joint covariance, drawn about the true robot plus
    the estimated relative vector, so it holds the true target when the relative
    estimate is honest) and dead reckoning's 3-dof region (its shadow on the plane: an
    ellipse for ``chong_kleeman``, the curved outline of the exponential map for
    ``se2``).

    Args:
      ax: a matplotlib Axes (its aspect is set equal).
      label_prefix: prepended to every legend label (e.g. "physics: ").
      palette: line colours.
      n_ellipses: about this many ellipses per track (robot and target).
      probability: of the ellipses.
      decorations: draw landmarks, friction patches and start markers (set False for
        the second run on shared axes).
      n_regions: about this many dead-reckoning regions (0: none).
    """
    t = result.table
    p, pre = palette, label_prefix
    pct = f"{100 * probability:.0f} %"
    sc = result.scenario
    if decorations:
        _draw_patches(ax, result, _track_bounds(t))
        for j, lm in enumerate(sc.estimation.landmarks):
            ax.plot(lm.x_m, lm.y_m, marker="^", ms=9, color="#222222", ls="none", zorder=6,
                    label="landmark" if j == 0 else None)
    # the robot often runs down the target's track: draw it thinner, on top
    ax.plot(t["robot_x_m"], t["robot_y_m"], color=p.robot, lw=1.6, label=f"{pre}robot truth",
            zorder=3.2)
    ax.plot(t["odo_x_m"], t["odo_y_m"], color=p.odometry, lw=1.2, ls=(0, (1, 1.5)),
            label=f"{pre}robot dead reckoning", zorder=3)
    estimate = _has_estimate(result)
    if estimate:
        ax.plot(t["est_robot_x_m"], t["est_robot_y_m"], color=p.robot, lw=1.1, ls="--",
                alpha=0.85, label=f"{pre}robot estimate", zorder=3)
    ax.plot(t["target_x_m"], t["target_y_m"], color=p.target, lw=2.8, alpha=0.9,
            label=f"{pre}target truth", zorder=3)
    if estimate:
        ax.plot(t["est_target_x_m"], t["est_target_y_m"], color=p.target, lw=1.1, ls="--",
                alpha=0.85, label=f"{pre}target estimate", zorder=3)
    rows = ellipse_rows(t["t_s"].size, n_ellipses)
    add_error_ellipses(ax, t["est_robot_x_m"], t["est_robot_y_m"], t["est_robot_cov_xx_m2"],
                       t["est_robot_cov_xy_m2"], t["est_robot_cov_yy_m2"], rows, color=p.robot,
                       probability=probability, label=f"{pre}robot {pct} ellipse")
    if estimate:
        add_error_ellipses(ax, t["est_target_x_m"], t["est_target_y_m"],
                           t["est_target_cov_xx_m2"], t["est_target_cov_xy_m2"],
                           t["est_target_cov_yy_m2"], rows, color=p.target,
                           probability=probability, label=f"{pre}target {pct} ellipse")
        if "est_rel_cov_xx_m2" in t:
            rx, ry = overlay.relative_centre(t)
            for e in add_error_ellipses(ax, rx, ry, t["est_rel_cov_xx_m2"],
                                        t["est_rel_cov_xy_m2"], t["est_rel_cov_yy_m2"], rows,
                                        color=p.relative, probability=probability,
                                        label=f"{pre}relative {pct} ellipse (true robot + "
                                              "estimated offset)"):
                e.set_linestyle((0, (4, 1.5, 1, 1.5)))
    plot_dead_reckoning_regions(ax, result, n_regions, color=p.odometry, label_prefix=pre,
                                probability=probability)
    if decorations:
        ax.plot(t["robot_x_m"][0], t["robot_y_m"][0], "o", color=p.robot, ms=7, mfc="white",
                mew=1.8, zorder=6, label="start")
        ax.plot(t["target_x_m"][0], t["target_y_m"][0], "o", color=p.target, ms=7, mfc="white",
                mew=1.8, zorder=6)
    obstacle_art.hidden_track(ax, t, label_prefix=pre)
    obstacle_art.mark_collision(ax, t, label_prefix=pre)
    _draw_end(ax, result, palette, pre)
    ax.set_xlabel("x (m, east)")
    ax.set_ylabel("y (m, north)")
    ax.set_aspect("equal", adjustable="datalim")
    _style_axes(ax)


def plot_dead_reckoning_regions(ax, result: RunResult, n_regions: int = N_REGIONS, *,
                                color: str = "#7a7a7a", label_prefix: str = "",
                                probability: float = PROBABILITY) -> list:
    """Dead reckoning's 3-dof ``probability`` region at ``n_regions`` rows, as outlines.

    The region of the model ``odometry.uncertainty`` names, seen from above: for
    ``chong_kleeman`` the ellipse of its Cartesian x, y covariance scaled to the 3-dof
    probability, for ``se2`` the outline of {X_hat exp(xi) : xi^T Sigma^-1 xi <=
    chi2_3(p)} (:func:`tracker.sinks.overlay.dead_reckoning_outline`): the curved band.

    Returns:
      The Line2D objects drawn.
    """
    t = result.table
    kind = result.scenario.odometry.uncertainty
    if n_regions <= 0 or "odo_cov_xx_m2" not in t:
        return []
    name = "curved, exp. coordinates" if kind == "se2" else "Chong–Kleeman"
    label = f"{label_prefix}dead-reckoning {100 * probability:.0f} % region ({name})"
    drawn = []
    for i in ellipse_rows(t["t_s"].size, n_regions)[1:]:
        for line in overlay.dead_reckoning_outline(t, int(i), kind, probability):
            drawn += ax.plot(line[:, 0], line[:, 1], color=color, lw=0.9, ls="-", alpha=0.9,
                             zorder=3.5, label=label if not drawn else None)
    return drawn


def _track_bounds(t: Mapping[str, np.ndarray]) -> tuple[float, float, float, float]:
    """(x_min, x_max, y_min, y_max) of every track in the table (truth, estimate, odometry)."""
    return plotting.track_bounds(t)


def _draw_patches(ax, result: RunResult, bounds: tuple[float, float, float, float]) -> None:
    """The run's world under its tracks (friction patches of the physics world, obstacles)."""
    plotting.draw_world(ax, result.scenario, result.backend, bounds,
                        obstacles=lambda a: obstacle_art.draw_obstacles(a, result.scenario))


def _draw_end(ax, result: RunResult, palette: Palette, pre: str) -> None:
    """Capture point (star and capture circle), or the closest approach, or the failure point."""
    t = result.table
    i = capture_index(result)
    if i is not None:
        ax.plot(t["robot_x_m"][i], t["robot_y_m"][i], marker="*", ms=15, color="#f2b705",
                mec="#333333", mew=0.8, ls="none", zorder=7, label=f"{pre}capture")
        ax.add_patch(Circle((t["target_x_m"][i], t["target_y_m"][i]),
                            result.scenario.sim.capture_radius_m, fill=False, ls=":",
                            edgecolor="#333333", lw=1.0, zorder=5))
        return
    if np.any(np.isfinite(t["range_m"])):
        j = int(np.nanargmin(t["range_m"]))
        ax.plot([t["robot_x_m"][j], t["target_x_m"][j]], [t["robot_y_m"][j], t["target_y_m"][j]],
                color="#333333", lw=1.0, ls="-", marker="x", ms=7, zorder=7,
                label=f"{pre}closest approach ({t['range_m'][j]:.2f} m)")
    if result.failure:
        ax.plot(t["robot_x_m"][-1], t["robot_y_m"][-1], marker="X", ms=12, color="#b00020",
                ls="none", zorder=8, label=f"{pre}run failed here")


def plot_range(ax, result: RunResult, *, label_prefix: str = "",
               palette: Palette = DEFAULT_PALETTE, decorations: bool = True) -> None:
    """True range (line) and measured range (dots) over time; capture radius and time."""
    t = result.table
    pre = label_prefix
    ax.plot(t["t_s"], t["range_m"], color=palette.robot, lw=1.6, label=f"{pre}true range")
    meas = _col(t, "meas_range_m")
    if meas is not None:
        ok = np.isfinite(meas)
        ax.plot(t["t_s"][ok], meas[ok], ".", ms=3, color=palette.measured, alpha=0.7,
                label=f"{pre}measured range")
    if decorations:
        ax.axhline(result.scenario.sim.capture_radius_m, color="#333333", lw=0.9, ls="--",
                   label=f"capture radius ({result.scenario.sim.capture_radius_m:g} m)")
        max_r = result.scenario.sensor.max_range_m
        if math.isfinite(max_r) and max_r < 2 * np.nanmax(t["range_m"]):
            ax.axhline(max_r, color="#888888", lw=0.9, ls="-.", label=f"sensor max range ({max_r:g} m)")
    i = capture_index(result)
    if i is not None:
        ax.axvline(t["t_s"][i], color="#f2b705", lw=1.2,
                   label=f"{pre}capture at {t['t_s'][i]:.2f} s")
    obstacle_art.shade_spans(ax, t, label_prefix=pre)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("range (m)")
    ax.set_ylim(bottom=0)
    _style_axes(ax)


def _band(ax, t, err, sigma, color, label_err, probability_k=2.0):
    inside = None
    if sigma is not None:
        ax.fill_between(t, -probability_k * sigma, probability_k * sigma, color=color, alpha=0.15,
                        lw=0, label="±2σ (filter)")
        ok = np.isfinite(err) & np.isfinite(sigma)
        if np.any(ok):
            inside = float(np.mean(np.abs(err[ok]) <= probability_k * sigma[ok]))
    ax.plot(t, err, color=color, lw=1.1, label=label_err)
    ax.axhline(0.0, color="#555555", lw=0.6)
    return inside


def plot_error_panels(axes: Sequence, result: RunResult, *, palette: Palette = DEFAULT_PALETTE
                      ) -> None:
    """Five panels: robot x, y, heading and target x, y error (estimate - truth), +-2 sigma."""
    t = result.table
    ts = t["t_s"]
    est = _has_estimate(result)
    specs = [
        ("robot x error (m)", t["est_robot_x_m"] - t["robot_x_m"], t["est_robot_cov_xx_m2"],
         palette.robot, 1.0),
        ("robot y error (m)", t["est_robot_y_m"] - t["robot_y_m"], t["est_robot_cov_yy_m2"],
         palette.robot, 1.0),
        ("robot heading error (°)",
         wrap_angle_array(t["est_robot_theta_rad"] - t["robot_theta_rad"]),
         t["est_robot_cov_thth_rad2"], palette.robot, 180.0 / math.pi),
        ("target x error (m)", t["est_target_x_m"] - t["target_x_m"] if est else None,
         t["est_target_cov_xx_m2"], palette.target, 1.0),
        ("target y error (m)", t["est_target_y_m"] - t["target_y_m"] if est else None,
         t["est_target_cov_yy_m2"], palette.target, 1.0),
    ]
    for ax, (label, err, var, color, scale) in zip(axes, specs, strict=True):
        _style_axes(ax)
        ax.set_ylabel(label, fontsize=8.5)
        if err is None or not np.any(np.isfinite(err)):
            _empty_note(ax, "no estimate in this run")
            continue
        sigma = np.sqrt(np.clip(var, 0, None)) * scale if var is not None and np.any(
            np.isfinite(var)) else None
        inside = _band(ax, ts, err * scale, sigma, color, "estimate − truth")
        if inside is not None:
            ok = inside >= 0.9
            ax.text(0.995, 0.96, f"inside ±2σ: {100 * inside:.1f} % (expect ≈ 95 %)",
                    transform=ax.transAxes, ha="right", va="top", fontsize=8,
                    color="#1b7a3a" if ok else "#b00020",
                    bbox=dict(boxstyle="round,pad=0.2", fc="white", ec="none", alpha=0.8))
        lim = _robust_limit(err * scale, sigma)
        if lim:
            ax.set_ylim(-lim, lim)
    axes[-1].set_xlabel("t (s)")


def _robust_limit(err: np.ndarray, sigma: np.ndarray | None) -> float | None:
    """A symmetric y-limit that shows the error and its band without the first-step spike."""
    vals = [np.abs(err[np.isfinite(err)])]
    if sigma is not None:
        vals.append(2.0 * sigma[np.isfinite(sigma)])
    v = np.concatenate(vals)
    if not v.size:
        return None
    top = float(np.max(v))
    p99 = float(np.percentile(v, 99))
    lim = top if top <= 3 * p99 else 1.5 * p99
    return 1.08 * lim if lim > 0 else None


def plot_consistency(ax, t: np.ndarray, values: np.ndarray, dof: int, *, window: int,
                     title: str, probability: float = PROBABILITY, color: str = "#1f6fb4",
                     accepted: np.ndarray | None = None, label_prefix: str = "",
                     window_label: str | None = None,
                     verdict: tuple[str, float, float] | None = None) -> dict | None:
    """One NEES or NIS series on a log axis with its chi-square bounds and the verdict.

    Draws the per-sample values, the single-value ``probability`` bounds of
    chi-square(dof) (a reference: an honest filter with Gaussian errors keeps about that
    share inside), the trailing mean over ``window`` samples, and the expected value
    ``dof``. The right-hand title gives the run's mean and the single-run verdict
    (:func:`tracker.estimation.consistency.mean_test`), which accounts for the
    autocorrelation of the series, with the window that decided a verdict other than
    honest.

    Args:
      t, values: times (s) and NEES/NIS values (NaN where there is none), (n,).
      accepted: optional, 1/0 per sample (NIS: gate accepted/rejected); rejected
        samples are drawn as red crosses.
      window_label: how the window is named in the legend (default "N samples").
      verdict: (verdict, p-value, n_eff) from the run's metrics, optionally with the
        deciding window's share as a fourth item; None: computed here from the series
        alone.

    Returns:
      {"mean", "n", "inside_share", "bounds", "verdict", "p_value"} or None if no samples.
    """
    _style_axes(ax)
    ax.set_title(title, fontsize=10, loc="left", color=plotting.TEXT)
    ok = np.isfinite(values)
    if not np.any(ok):
        _empty_note(ax, "no values in this run")
        return None
    tv, v = t[ok], values[ok]
    lo, hi = nees_bounds(dof, 1, probability)
    pct = f"{100 * probability:.0f} %"
    ax.axhspan(lo, hi, color="#2a9d5c", alpha=0.07, lw=0)
    ax.axhline(lo, color="#2a9d5c", lw=0.9, ls="--")
    ax.axhline(hi, color="#2a9d5c", lw=0.9, ls="--", label=f"{pct} bounds of one value")
    ax.axhline(dof, color="#555555", lw=0.7, ls="-", label="expected value (= dof)")
    floor = 1e-3
    if accepted is not None:
        acc = accepted[ok]
        good = acc > 0.5
        ax.plot(tv[good], np.maximum(v[good], floor), ".", ms=3.5, color=color, alpha=0.55,
                label=f"{label_prefix}value (gate accepted)")
        if np.any(~good):
            ax.plot(tv[~good], np.maximum(v[~good], floor), "x", ms=5, color="#b00020",
                    label=f"{label_prefix}rejected by gate")
    else:
        ax.plot(tv, np.maximum(v, floor), color=color, lw=0.7, alpha=0.45,
                label=f"{label_prefix}value")
    tw, mw = moving_mean(t, values, window)
    if mw.size:
        ax.plot(tw, mw, color="#222222", lw=1.6,
                label=f"{label_prefix}moving mean ({window_label or f'{window} samples'})")
    _log_y(ax)
    top = max(hi * 3, float(np.nanmax(v)) * 1.5)
    bottom = max(floor, min(lo / 3, float(np.nanpercentile(v, 2)) / 1.5))
    ax.set_ylim(bottom, top)
    inside = float(np.mean((v >= lo) & (v <= hi)))
    mean = float(np.mean(v))
    if verdict is None:
        res = consistency.mean_test(values, dof, probability=probability)
        verdict = (res.verdict, res.p_value, res.n_eff, res.window) if res else None
    if verdict is not None:
        word, p, n_eff = verdict[:3]
        where = consistency.deciding_window(word, verdict[3] if len(verdict) > 3 else None)
        head = (f"mean {mean:.2f}: {word}" + (f" on the {where}" if where else "")
                + f" (p = {p:.2g}, n_eff {n_eff:.3g})")
    else:
        word, p, head = None, None, f"mean {mean:.2f}: too few values to test"
    ax.set_title(f"{head} · {100 * inside:.1f} % in one-value bounds",
                 loc="right", fontsize=8.5,
                 color={"honest": "#1b7a3a", None: plotting.TEXT}.get(word, "#b00020"))
    return {"mean": mean, "n": int(v.size), "inside_share": inside, "bounds": (lo, hi),
            "verdict": word, "p_value": p}


def plot_drift_panels(axes: Sequence, result: RunResult, *, palette: Palette = DEFAULT_PALETTE
                      ) -> None:
    """Dead reckoning minus truth in x and y with the predicted +-2 sigma, and |error|."""
    t = result.table
    ts = t["t_s"]
    ex, ey = t["odo_x_m"] - t["robot_x_m"], t["odo_y_m"] - t["robot_y_m"]
    var_x, var_y = t["odo_cov_xx_m2"], t["odo_cov_yy_m2"]
    if result.scenario.odometry.uncertainty == "se2":
        # Body exponential coordinates: the world x, y variances of the tangent ellipse.
        th = t["odo_theta_rad"]
        c, s = np.cos(th), np.sin(th)
        sxx, sxy, syy = t["odo_cov_xx_m2"], t["odo_cov_xy_m2"], t["odo_cov_yy_m2"]
        var_x = c * c * sxx - 2 * c * s * sxy + s * s * syy
        var_y = s * s * sxx + 2 * c * s * sxy + c * c * syy
    for ax, err, var, name in ((axes[0], ex, var_x, "x"), (axes[1], ey, var_y, "y")):
        _style_axes(ax)
        sigma = np.sqrt(np.clip(var, 0, None))
        inside = _band(ax, ts, err, sigma, palette.odometry, "dead reckoning − truth")
        ax.set_ylabel(f"{name} drift (m)", fontsize=8.5)
        if inside is not None:
            ax.text(0.995, 0.96, f"inside ±2σ: {100 * inside:.1f} % (expect ≈ 95 %)",
                    transform=ax.transAxes, ha="right", va="top", fontsize=8,
                    color="#1b7a3a" if inside >= 0.9 else "#b00020",
                    bbox=dict(boxstyle="round,pad=0.2", fc="white", ec="none", alpha=0.8))
        lim = _robust_limit(err, sigma)
        if lim:
            ax.set_ylim(-lim, lim)
    ax = axes[2]
    _style_axes(ax)
    ax.plot(ts, np.hypot(ex, ey), color=palette.odometry, lw=1.4, label="dead reckoning")
    if _has_estimate(result):
        ax.plot(ts, np.hypot(t["est_robot_x_m"] - t["robot_x_m"],
                             t["est_robot_y_m"] - t["robot_y_m"]),
                color=palette.robot, lw=1.2, ls="--", label="EKF estimate")
    ax.set_ylabel("|position error| (m)", fontsize=8.5)
    ax.set_xlabel("t (s)")
    ax.set_ylim(bottom=0)
    ax.legend(fontsize=8, loc="upper left", frameon=False)


def wheel_panel_names(result: RunResult) -> list[str]:
    """The panels :func:`plot_wheel_panels` draws for this run, top to bottom."""
    names = ["slip"]
    if "sideslip_rad" in result.table:
        names.append("sideslip")
    names += ["torque", "speed"]
    if _k_scale_varies(result):
        names.append("k_scale")
    return names


def plot_wheel_panels(axes: Sequence, result: RunResult) -> None:
    """Physics runs, one panel an axes (see :func:`wheel_panel_names`): slip ratio along
    the wheels; the chassis side slip and the wheels' sideways skid; motor torque (with
    its limit); wheel speeds; the wheel-noise scale of the slip-aware odometry."""
    t = result.table
    ts = t["t_s"]
    left, right = "#1f6fb4", "#e08a00"
    for ax, name in zip(axes, wheel_panel_names(result), strict=False):
        _style_axes(ax)
        if name == "slip":
            ax.plot(ts, t["slip_left"], color=left, lw=1.0, label="left")
            ax.plot(ts, t["slip_right"], color=right, lw=1.0, label="right")
            ax.set_ylabel("slip ratio", fontsize=8.5)
            ax.legend(fontsize=8, loc="upper right", frameon=False, ncol=2)
        elif name == "sideslip":
            ax.plot(ts, np.degrees(t["sideslip_rad"]), color="#b00020", lw=1.1,
                    label="chassis side slip (°)")
            ax.plot(ts, t["skid_left_mps"] * 100.0, color=left, lw=0.8, alpha=0.8,
                    label="left contact, sideways (cm/s)")
            ax.plot(ts, t["skid_right_mps"] * 100.0, color=right, lw=0.8, alpha=0.8, ls="--",
                    label="right contact, sideways (cm/s)")
            ax.axhline(0.0, color="#555555", lw=0.6)
            ax.set_ylabel("side slip (°)\nskid (cm/s)", fontsize=8.5)
            ax.legend(fontsize=8, loc="upper right", frameon=False, ncol=3)
        elif name == "torque":
            ax.plot(ts, t["torque_left_Nm"], color=left, lw=1.0, label="left")
            ax.plot(ts, t["torque_right_Nm"], color=right, lw=1.0, label="right")
            lim = result.scenario.physics.motor_torque_limit_Nm
            ax.axhline(lim, color="#b00020", lw=0.9, ls="--", label=f"limit ±{lim:g} N·m")
            ax.axhline(-lim, color="#b00020", lw=0.9, ls="--")
            ax.set_ylabel("torque (N·m)", fontsize=8.5)
            ax.legend(fontsize=8, loc="upper right", frameon=False, ncol=3)
        elif name == "speed":
            for side, color in (("left", left), ("right", right)):
                ax.plot(ts, t[f"cmd_wheel_{side}_radps"], color=color, lw=0.9, ls="--",
                        label=f"{side} commanded")
                ax.plot(ts, t[f"wheel_speed_{side}_radps"], color=color, lw=1.1,
                        label=f"{side} measured")
            ax.set_ylabel("wheel speed (rad/s)", fontsize=8.5)
            ax.legend(fontsize=8, loc="upper right", frameon=False, ncol=4)
        elif name == "k_scale":
            ax.plot(ts, t["odo_k_scale"], color="#8e44ad", lw=1.2, drawstyle="steps-post")
            ax.axhline(1.0, color="#555555", lw=0.7)
            ax.set_ylabel("EKF wheel-noise\nscale (slip-aware)", fontsize=8.5)
            if np.nanmax(t["odo_k_scale"]) > 10 * max(np.nanmin(t["odo_k_scale"]), 1e-12):
                _log_y(ax)
    axes[-1].set_xlabel("t (s)")


def _k_scale_varies(result: RunResult) -> bool:
    """True if the slip-aware odometry hook changed the EKF's wheel noise at some step."""
    k = _col(result.table, "odo_k_scale")
    return k is not None and bool(np.any(np.abs(k[np.isfinite(k)] - 1.0) > 1e-12))


# ---- figures ----------------------------------------------------------------------


def _title(result: RunResult) -> str:
    return f"{result.scenario.name} [{result.backend}] — {_status_text(result)}"


new_figure = plotting.new_figure


def _fit_equal_limits(ax, bounds: tuple[float, float, float, float], pad: float = 0.04) -> None:
    """Set limits around ``bounds`` with equal scales for the axes box as laid out."""
    x0, x1, y0, y1 = bounds
    pos = ax.get_position()
    fw, fh = ax.figure.get_size_inches()
    ratio = (pos.height * fh) / (pos.width * fw)
    w, h = max(x1 - x0, 1e-6) * (1 + 2 * pad), max(y1 - y0, 1e-6) * (1 + 2 * pad)
    if h / w < ratio:
        h = w * ratio
    else:
        w = h / ratio
    cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    ax.set_xlim(cx - w / 2, cx + w / 2)
    ax.set_ylim(cy - h / 2, cy + h / 2)
    ax.set_aspect("equal", adjustable="box")


#: Corner boxes of an axes (x, y, width, height in axes fractions), for the legend or an inset.
_CORNERS = {"upper left": (0.0, 0.58, 0.44, 0.42), "upper right": (0.56, 0.58, 0.44, 0.42),
            "lower left": (0.0, 0.0, 0.44, 0.42), "lower right": (0.56, 0.0, 0.44, 0.42)}
#: Where the zoom inset goes in each corner (x, y, width, height), room left for its labels.
_INSETS = {"upper left": (0.07, 0.6, 0.32, 0.32), "upper right": (0.67, 0.6, 0.32, 0.32),
           "lower left": (0.07, 0.07, 0.32, 0.32), "lower right": (0.67, 0.07, 0.32, 0.32)}


def _corner_order(ax, t: Mapping[str, np.ndarray], landmarks=()) -> list[str]:
    """Corners of the axes, emptiest first (counting track points in each corner box; a
    landmark counts as a hundred)."""
    (xa, xb), (ya, yb) = ax.get_xlim(), ax.get_ylim()
    pts = [np.repeat([[(lm.x_m - xa) / (xb - xa), (lm.y_m - ya) / (yb - ya)]], 100, axis=0)
           for lm in landmarks]
    for cx, cy in (("robot_x_m", "robot_y_m"), ("target_x_m", "target_y_m"),
                   ("est_target_x_m", "est_target_y_m"), ("odo_x_m", "odo_y_m")):
        pts.append(np.column_stack([(t[cx] - xa) / (xb - xa), (t[cy] - ya) / (yb - ya)]))
    p = np.concatenate(pts)
    p = p[np.all(np.isfinite(p), axis=1)]
    counts = {name: int(np.sum((p[:, 0] >= fx) & (p[:, 0] <= fx + w) & (p[:, 1] >= fy)
                               & (p[:, 1] <= fy + h)))
              for name, (fx, fy, w, h) in _CORNERS.items()}
    return sorted(counts, key=lambda k: counts[k])


def _view_bounds(ax, t: Mapping[str, np.ndarray], landmarks=(), obstacles=None
                 ) -> tuple[float, float, float, float]:
    """Track bounds widened to the ellipses and the obstacles' extent (x0, x1, y0, y1),
    by at most a quarter of the tracks' span, and to every landmark."""
    x0, x1, y0, y1 = _track_bounds(t)
    span = max(x1 - x0, y1 - y0, 1e-3)
    ex0, ex1, ey0, ey1 = x0, x1, y0, y1
    for e in ax.patches:
        if type(e) is Ellipse:
            (cx, cy), r = e.center, 0.5 * max(e.width, e.height)
            ex0, ex1 = min(ex0, cx - r), max(ex1, cx + r)
            ey0, ey1 = min(ey0, cy - r), max(ey1, cy + r)
    m = 0.25 * span
    b = [max(ex0, x0 - m), min(ex1, x1 + m), max(ey0, y0 - m), min(ey1, y1 + m)]
    for lm in landmarks:
        b = [min(b[0], lm.x_m), max(b[1], lm.x_m), min(b[2], lm.y_m), max(b[3], lm.y_m)]
    if obstacles is not None:  # widened to the obstacles, by at most the same margin
        ox0, ox1, oy0, oy1 = obstacles
        b = [max(min(b[0], ox0), x0 - m), min(max(b[1], ox1), x1 + m),
             max(min(b[2], oy0), y0 - m), min(max(b[3], oy1), y1 + m)]
    return tuple(b)


def add_robot_zoom(ax, result: RunResult, loc: str, *, probability: float = PROBABILITY,
                   palette: Palette = DEFAULT_PALETTE):
    """An inset that magnifies the robot's estimate and error ellipse mid-run.

    Drawn when the robot's ellipses are too small to see at the scale of the whole
    run. Returns the inset axes, or None when no zoom is needed.
    """
    t = result.table
    rows = ellipse_rows(t["t_s"].size)
    sizes = []
    for i in rows:
        c = np.array([[t["est_robot_cov_xx_m2"][i], t["est_robot_cov_xy_m2"][i]],
                      [t["est_robot_cov_xy_m2"][i], t["est_robot_cov_yy_m2"][i]]])
        try:
            sizes.append((error_ellipse(c, probability)[0], i))
        except ValueError:
            continue
    view = ax.get_xlim()[1] - ax.get_xlim()[0]
    if not sizes or np.median([a for a, _ in sizes]) > 0.012 * view or t["t_s"].size < 3:
        return None
    a, i = sizes[len(sizes) // 2]
    tx, ty = t["robot_x_m"][i], t["robot_y_m"][i]
    ex, ey = t["est_robot_x_m"][i], t["est_robot_y_m"][i]
    half = max(1.25 * a, 1.25 * math.hypot(tx - ex, ty - ey), 1e-3)
    cx, cy = 0.5 * (tx + ex), 0.5 * (ty + ey)
    box = _INSETS[loc]
    # the inset's real magnification: inches per metre inside it over the main axes'; an
    # equal-aspect inset is as wide as the shorter side of its box
    pos = ax.get_position()
    fw, fh = ax.figure.get_size_inches()
    ax_w, ax_h = pos.width * fw, pos.height * fh
    side_in = min(box[2] * ax_w, box[3] * ax_h)
    magnification = (side_in / (2 * half)) / (ax_w / view)
    if magnification < MIN_ZOOM:
        return None
    ins = ax.inset_axes(list(box))
    ins.plot(t["robot_x_m"], t["robot_y_m"], color=palette.robot, lw=1.6)
    ins.plot(t["est_robot_x_m"], t["est_robot_y_m"], color=palette.robot, lw=1.1, ls="--")
    ins.plot(t["odo_x_m"], t["odo_y_m"], color=palette.odometry, lw=1.2, ls=(0, (1, 1.5)))
    add_error_ellipses(ins, t["est_robot_x_m"], t["est_robot_y_m"], t["est_robot_cov_xx_m2"],
                       t["est_robot_cov_xy_m2"], t["est_robot_cov_yy_m2"], [i],
                       color=palette.robot, probability=probability)
    ins.plot([tx], [ty], "o", color=palette.robot, ms=5)
    ins.plot([ex], [ey], "+", color=palette.robot, ms=9, mew=1.5)
    ins.set_xlim(cx - half, cx + half)
    ins.set_ylim(cy - half, cy + half)
    ins.set_aspect("equal", adjustable="box")
    ins.tick_params(labelsize=7)
    ins.locator_params(nbins=4)
    ins.set_title(f"robot at t = {t['t_s'][i]:.1f} s, zoom ×{magnification:.0f}", fontsize=7.5)
    ins.set_facecolor("#fbfbfb")
    ax.indicate_inset_zoom(ins, edgecolor="#555555", alpha=0.6)
    return ins


def figure_trajectory(result: RunResult) -> Figure:
    """The trajectory figure: every track, ellipses, a zoom on the robot if its ellipses
    are too small to see, the legend in the emptiest corner."""
    fig, (ax,) = new_figure(9.5, 7.2, top_in=0.35)
    plot_trajectories(ax, result)
    ax.set_title(_title(result), fontsize=11, loc="left")
    _fit_equal_limits(ax, _view_bounds(ax, result.table, result.scenario.estimation.landmarks,
                                       obstacle_art.obstacle_extent(result.scenario)))
    corners = _corner_order(ax, result.table, result.scenario.estimation.landmarks)
    handles, labels = ax.get_legend_handles_labels()
    ax.legend(handles, labels, fontsize=8, loc=corners[0], framealpha=0.9, ncol=2)
    add_robot_zoom(ax, result, corners[1])
    return fig


def initial_heading_command(result: RunResult) -> float | None:
    """The heading the guidance law asks for at t = 0 (rad), or None (rate law, no rows).

    Linear law θ = Nψ + c and pursuit θ = ψ, with ψ the true line of sight of row 0
    (where the estimate starts, too).
    """
    t, g = result.table, result.scenario.guidance
    if g.law == "rate" or not t["t_s"].size or not np.isfinite(t["los_rad"][0]):
        return None
    psi = float(t["los_rad"][0])
    return psi if g.law == "pursuit" else g.N * psi + g.c_rad


def figure_capture_geometry(result: RunResult, *, title: str | None = None) -> Figure:
    """The start of the chase: poses, velocity vectors, line of sight, the first command.

    Robot and target at t = 0 with their velocity vectors (drawn as the distance each
    covers in ``ARROW_S`` seconds), the line of sight and its angle ψ, the heading the
    guidance law commands at once, the capture circle, and the world's patches and
    obstacles.
    """
    t, sc = result.table, result.scenario
    rx, ry, rth = (float(t[c][0]) for c in ("robot_x_m", "robot_y_m", "robot_theta_rad"))
    tx, ty, tth = (float(t[c][0]) for c in ("target_x_m", "target_y_m", "target_theta_rad"))
    vr, vt = sc.robot.speed_mps, sc.target.speed_mps
    r0 = math.hypot(tx - rx, ty - ry)
    arrow_s = ARROW_S
    # view: both bodies, their arrows and the capture circle, with a margin
    xs = [rx, tx, rx + vr * arrow_s * math.cos(rth), tx + vt * arrow_s * math.cos(tth)]
    ys = [ry, ty, ry + vr * arrow_s * math.sin(rth), ty + vt * arrow_s * math.sin(tth)]
    pad = max(0.15 * max(max(xs) - min(xs), max(ys) - min(ys)), 2 * sc.sim.capture_radius_m, 0.5)
    bounds = (min(xs) - pad, max(xs) + pad, min(ys) - pad, max(ys) + pad)
    # axes 5.4 in wide, as tall as the scene's aspect asks (within 2.4-6 in); legend right
    width_in, axes_w = 9.5, 5.4
    axes_h = min(max(axes_w * (bounds[3] - bounds[2]) / (bounds[1] - bounds[0]), 2.4), 6.0)
    fig = Figure(figsize=(width_in, axes_h + 0.9))
    ax = fig.add_axes([0.7 / width_in, 0.5 / (axes_h + 0.9), axes_w / width_in,
                       axes_h / (axes_h + 0.9)])
    plotting.draw_world(ax, sc, result.backend, bounds,
                        obstacles=lambda a: obstacle_art.draw_obstacles(a, sc))
    ax.plot([rx, tx], [ry, ty], color="#1b7a3a", lw=1.2, ls="--",
            label=f"line of sight, r₀ = {r0:.2f} m, ψ₀ = {math.degrees(math.atan2(ty - ry, tx - rx)):.1f}°")
    for (x, y, th, v, color, who) in ((rx, ry, rth, vr, DEFAULT_PALETTE.robot, "robot"),
                                      (tx, ty, tth, vt, DEFAULT_PALETTE.target, "target")):
        ax.plot([x], [y], "o", color=color, ms=9, mfc="white", mew=2, zorder=6)
        if v > 0:
            ax.annotate("", xy=(x + v * arrow_s * math.cos(th), y + v * arrow_s * math.sin(th)),
                        xytext=(x, y), zorder=5,
                        arrowprops=dict(arrowstyle="-|>", color=color, lw=2.0, mutation_scale=16))
        ax.plot([], [], color=color, lw=2.0,
                label=f"{who}: {v:g} m/s at {math.degrees(th):.0f}° "
                      f"(arrow: {arrow_s:g} s of travel)")
    cmd = initial_heading_command(result)
    if cmd is not None:
        length = 0.6 * max(vr * arrow_s, 0.25 * r0)
        ax.annotate("", xy=(rx + length * math.cos(cmd), ry + length * math.sin(cmd)),
                    xytext=(rx, ry), zorder=5,
                    arrowprops=dict(arrowstyle="-|>", color="#e08a00", lw=1.6, ls="--",
                                    mutation_scale=14))
        g = sc.guidance
        law = "θ = ψ" if g.law == "pursuit" else f"θ = {g.N:g}ψ + {g.c_rad:g}"
        deg = math.degrees(math.atan2(math.sin(cmd), math.cos(cmd)))
        ax.plot([], [], color="#e08a00", lw=1.6, ls="--",
                label=f"commanded heading at t = 0: {deg:.0f}° ({law})")
    elif t["t_s"].size and np.isfinite(t["cmd_omega_radps"][0]):
        ax.plot([], [], ls="none", label=f"rate law: first turn rate {t['cmd_omega_radps'][0]:+.2f} rad/s")
    ax.add_patch(Circle((tx, ty), sc.sim.capture_radius_m, fill=False, ls=":", edgecolor="#333333",
                        lw=1.0, zorder=5, label=f"capture radius {sc.sim.capture_radius_m:g} m"))
    ax.set_xlabel("x (m, east)")
    ax.set_ylabel("y (m, north)")
    style_title = title or f"{sc.name}: the start of the chase"
    ax.set_title(style_title, fontsize=11, loc="left")
    _style_axes(ax)
    _fit_equal_limits(ax, bounds, pad=0.0)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0), frameon=False)
    return fig


def figure_range(result: RunResult) -> Figure:
    fig, (ax,) = new_figure(9.5, 3.6, top_in=0.35)
    plot_range(ax, result)
    ax.set_title("Range to the target", fontsize=10, loc="left")
    ax.legend(fontsize=8, loc="upper right", framealpha=0.9)
    return fig


def figure_errors(result: RunResult) -> Figure:
    fig, axes = new_figure(9.5, 9.0, 5, top_in=0.45, gap_in=0.12)
    plot_error_panels(axes, result)
    fig.suptitle("Estimation error (estimate − truth) and the filter's ±2σ", fontsize=11,
                 x=0.01, ha="left")
    handles = [Line2D([], [], color="#555555", lw=1.1, label="estimate − truth"),
               Patch(color="#555555", alpha=0.2, label="±2σ from the filter's covariance")]
    axes[0].legend(handles=handles, fontsize=8, loc="upper left", frameon=False, ncol=2)
    return fig


def figure_consistency(result: RunResult) -> Figure:
    t = result.table
    fig, axes = new_figure(9.5, 9.2, 3, top_in=0.75, gap_in=0.45)
    w_nees, w_nis = windows(result)
    tdof = target_dof(result.scenario)
    m = result.metrics

    def verdict(key):
        v = m.get(key)
        return None if v is None else (v, m[f"{key}_p"], m[f"{key}_n_eff"],
                                       m.get(f"{key}_window"))

    plot_consistency(axes[0], t["t_s"], t["nees_robot"], ROBOT_DOF, window=w_nees,
                     title=f"Robot NEES ({ROBOT_DOF} dof: x, y, heading)",
                     color=DEFAULT_PALETTE.robot, window_label=f"{w_nees} steps",
                     verdict=verdict("consistency_robot"))
    plot_consistency(axes[1], t["t_s"], t["nees_target"], tdof, window=w_nees,
                     title=f"Target NEES ({tdof} dof, {result.scenario.estimation.target_model} model)",
                     color=DEFAULT_PALETTE.target, window_label=f"{w_nees} steps",
                     verdict=verdict("consistency_target"))
    plot_consistency(axes[2], t["t_s"], t["nis"], NIS_DOF, window=w_nis,
                     title=f"Target NIS ({NIS_DOF} dof: range, bearing)",
                     color=DEFAULT_PALETTE.measured, accepted=t.get("gate_accepted"),
                     window_label=f"{w_nis} observations", verdict=verdict("consistency_nis"))
    for ax in axes:
        ax.set_ylabel("value (log scale)", fontsize=8.5)
    axes[-1].set_xlabel("t (s)")
    pct = f"{100 * PROBABILITY:.0f} %"
    handles = [
        Line2D([], [], color="#2a9d5c", lw=0.9, ls="--", label=f"{pct} bounds of one value"),
        Line2D([], [], color="#555555", lw=0.7, label="expected value (= dof)"),
        Line2D([], [], color="#222222", lw=1.6, label=f"moving mean ({WINDOW_S:g} s)"),
        Line2D([], [], color="#b00020", marker="x", ls="none", label="rejected by the gate"),
    ]
    fig.legend(handles=handles, loc="upper center", ncol=4, fontsize=8, frameon=False,
               bbox_to_anchor=(0.5, 1 - 0.08 / 9.2))
    return fig


#: Window of the moving ellipse coverage on the relative-ellipse plot, seconds.
COVERAGE_WINDOW_S = 4.0


def figure_relative(result: RunResult) -> Figure:
    """Moving 95 % ellipse coverage of the robot, the target and the relative vector.

    The absolute ellipses can drift (the robot's pose is unobservable from measurements
    relative to a moving target, and a plain EKF grows overconfident about it) while the
    relative one, from the joint covariance with its cross terms, stays honest: that is
    what interception depends on.
    """
    t = result.table
    fig, (ax,) = new_figure(9.5, 3.8, top_in=0.35)
    _style_axes(ax)
    w = max(5, round(COVERAGE_WINDOW_S / result.scenario.sim.control_dt_s))
    q = consistency.chi2_quantile(PROBABILITY, 2)
    rel = consistency.relative_d2(t)
    series = [
        ("robot", consistency.mahalanobis2_2d(t["robot_x_m"] - t["est_robot_x_m"],
                                              t["robot_y_m"] - t["est_robot_y_m"],
                                              t["est_robot_cov_xx_m2"], t["est_robot_cov_xy_m2"],
                                              t["est_robot_cov_yy_m2"]), DEFAULT_PALETTE.robot),
        ("target", consistency.mahalanobis2_2d(t["target_x_m"] - t["est_target_x_m"],
                                               t["target_y_m"] - t["est_target_y_m"],
                                               t["est_target_cov_xx_m2"],
                                               t["est_target_cov_xy_m2"],
                                               t["est_target_cov_yy_m2"]), DEFAULT_PALETTE.target),
    ]
    if rel is not None:
        series.append(("relative p_T − p_R", rel, DEFAULT_PALETTE.relative))
    drawn = False
    for name, d2, color in series:
        inside = np.where(np.isfinite(d2), (d2 <= q).astype(float), np.nan)
        tw, share = moving_mean(t["t_s"], inside, w)
        total = consistency.coverage(d2, 2)
        if share.size and total is not None:
            ax.plot(tw, share, color=color, lw=1.6 if name.startswith("relative") else 1.1,
                    label=f"{name}: {100 * total:.1f} % of the run")
            drawn = True
    if not drawn:
        _empty_note(ax, "no estimate in this run")
        return fig
    ax.axhline(PROBABILITY, color="#555555", lw=0.8, ls="--", label="95 % (honest)")
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("t (s)")
    ax.set_ylabel(f"inside the 95 % ellipse\n(moving share, {COVERAGE_WINDOW_S:g} s)",
                  fontsize=8.5)
    ax.set_title("Absolute and relative 95 % ellipses: how often they hold the truth",
                 fontsize=10, loc="left")
    ax.legend(fontsize=8, loc="lower left", framealpha=0.9)
    return fig


def figure_drift(result: RunResult) -> Figure:
    fig, axes = new_figure(9.5, 6.6, 3, top_in=0.45, gap_in=0.12)
    plot_drift_panels(axes, result)
    fig.suptitle("Dead reckoning (odometry alone) against truth, with its predicted ±2σ",
                 fontsize=11, x=0.01, ha="left")
    return fig


def figure_wheels(result: RunResult) -> Figure:
    n = len(wheel_panel_names(result))
    fig, axes = new_figure(9.5, 0.6 + 1.9 * n, n, top_in=0.45, gap_in=0.12)
    plot_wheel_panels(axes, result)
    fig.suptitle("Wheels: slip, side slip, motor torque, speed", fontsize=11, x=0.01, ha="left")
    return fig


@dataclass(frozen=True, slots=True)
class PlotSpec:
    name: str
    title: str
    caption: str
    build: object  # (RunResult) -> Figure


PLOTS = (
    PlotSpec("capture_geometry", "Capture geometry",
             "The chase at t = 0: robot (blue) and target (red) with their velocity vectors, "
             "the line of sight, the heading the guidance law commands at once (orange, "
             "dashed), the capture circle around the target, the obstacles, and the floor's "
             "friction patches in the physics world.", figure_capture_geometry),
    PlotSpec("trajectory", "Trajectories",
             "Solid: truth. Dashed: the EKF's estimate. Dotted grey: dead reckoning from the wheel "
             "encoders alone. Ellipses: 95 % error ellipses of the estimate, every few steps "
             "(robot blue, target red); the robot's are small when odometry and the sensor keep "
             "it well localised. Star: the robot at capture, inside the dotted capture circle "
             "around the target; without a capture, a line joins robot and target at the "
             "closest approach.",
             figure_trajectory),
    PlotSpec("range", "Range",
             "True range (line) and the sensor's noisy range (dots), with the capture radius.",
             figure_range),
    PlotSpec("errors", "Estimation errors",
             "Estimate minus truth, against ±2 standard deviations from the filter's own "
             "covariance. An honest filter keeps about 95 % of the error inside the band; "
             "much less means it is overconfident, much more that it is too cautious.",
             figure_errors),
    PlotSpec("consistency", "Consistency (NEES, NIS)",
             "Normalised estimation error squared (NEES, needs the truth) and normalised "
             "innovation squared (NIS, from the measurements alone), log scale, with a 2 s "
             "moving mean in black. Green dashed: the 95 % chi-square bounds of a single value "
             "(a reference for Gaussian errors). Right-hand title: the run's mean and its "
             "single-run verdict. " + consistency.ASSUMPTION,
             figure_consistency),
    PlotSpec("relative", "Relative robot–target ellipse",
             "Share of the last 4 s in which the true position lies inside its 95 % ellipse: "
             "the robot's, the target's, and the relative vector p_T − p_R's, whose "
             "covariance P_TT + P_RR − P_TR − P_RT keeps the joint covariance's cross terms "
             "(seed ch. 8, two-point ellipses). With measurements relative to a moving "
             "target the absolute ellipses can drift while the relative one stays near "
             "95 %: interception needs only the relative one.", figure_relative),
    PlotSpec("drift", "Dead-reckoning drift",
             "What odometry alone would believe: its error against truth and the ±2σ its "
             "Chong–Kleeman covariance predicts. Bottom: the position error of dead reckoning "
             "and of the EKF.", figure_drift),
    PlotSpec("wheels", "Wheels (physics)",
             "Slip ratio along each wheel (0 rolling, 1 spinning in place); the chassis side "
             "slip (the angle between heading and velocity, negative sliding right) with each "
             "contact point's sideways speed over the floor; motor torque against its limit; "
             "commanded against measured wheel speed; with slip-aware odometry, the factor by "
             "which the EKF inflated its wheel noise.", figure_wheels),
)


def plots_for(result: RunResult) -> list[PlotSpec]:
    """The plots that apply to this run (the wheel plot only for physics runs, the
    relative-ellipse plot only with a filter)."""
    return [p for p in PLOTS if (p.name != "wheels" or has_physics_columns(result))
            and (p.name != "relative" or _has_estimate(result))]


def write_plots(result: RunResult, out_dir: Path) -> dict[str, Path]:
    """Write ``out_dir/plots/NAME.png`` for every plot that applies; returns name -> path.

    A plot that cannot be drawn does not stop the others: its error is returned as a
    string in place of the path, and the report shows it.
    """
    plots = Path(out_dir) / "plots"
    plots.mkdir(parents=True, exist_ok=True)
    out: dict[str, Path] = {}
    for spec in plots_for(result):
        path = plots / f"{spec.name}.png"
        try:
            fig = spec.build(result)
            with safe_io.atomic_path(path) as tmp:
                fig.savefig(tmp, format="png", dpi=DPI, facecolor="white")
        except OSError:  # a full disk or a lost folder fails the writing, not one plot
            raise
        except Exception as exc:  # a report of a broken run must still be written
            out[spec.name] = f"{type(exc).__name__}: {exc}"
            continue
        out[spec.name] = path
    return out


# ---- HTML ---------------------------------------------------------------------------


PAGE_CSS = html.STYLESHEET
esc = html.esc
_anchor = html.anchor
embed_png = html.embed_png
figure_html = html.figure_html
html_page = html.page


def status_banner(result: RunResult) -> str:
    """Green (captured), amber (not captured) or red (failed, with the message; collided)."""
    m = result.metrics
    if result.failure:
        return ('<div class="banner bad">The run failed. Its files hold every step up to the '
                f"failure.<pre>{esc(result.failure)}</pre></div>")
    if m.get("outcome") == "collided":
        return (f'<div class="banner bad">Collided with an obstacle at t = '
                f'{m["collision_time_s"]:.2f} s (closest approach to the target '
                f'{m.get("min_range_m", float("nan")):.2f} m).</div>')
    if m.get("captured"):
        return (f'<div class="banner ok">Captured at t = {m["capture_time_s"]:.2f} s '
                f"(range ≤ {result.scenario.sim.capture_radius_m:g} m).</div>")
    return (f'<div class="banner warn">Not captured in {m.get("sim_time_s", float("nan")):.1f} s; '
            f'closest approach {m.get("min_range_m", float("nan")):.2f} m.</div>')


@dataclass(frozen=True, slots=True)
class MetricInfo:
    """How one metrics.json key is shown: group, label, unit, one-line meaning."""

    key: str
    group: str
    label: str
    unit: str
    explain: str
    kind: str = "float"  # float | bool | int | share | rad | factor | text


GROUPS = ("Outcome", "Obstacles", "Estimation quality", "Consistency", "Gate counts",
          "Slip and skid", "Slip-aware odometry", "Performance", "Other")

METRICS = (
    MetricInfo("captured", "Outcome", "Captured", "", "the robot came within the capture radius",
               "bool"),
    MetricInfo("capture_time_s", "Outcome", "Capture time", "s",
               "first time the true range was within the capture radius"),
    MetricInfo("min_range_m", "Outcome", "Closest approach", "m", "smallest true range"),
    MetricInfo("final_range_m", "Outcome", "Final range", "m", "true range at the last step"),
    MetricInfo("path_length_m", "Outcome", "Robot path length", "m", "distance the robot drove (truth)"),
    MetricInfo("sim_time_s", "Outcome", "Simulated time", "s", "length of the run"),
    MetricInfo("backend", "Outcome", "World", "", "ideal kinematics or MuJoCo physics", "text"),
    MetricInfo("failed", "Outcome", "Failed", "", "the world or the filter broke", "bool"),
    MetricInfo("failure", "Outcome", "Failure", "", "why the run stopped early", "text"),
    MetricInfo("outcome", "Outcome", "Outcome", "",
               "captured, collided (touched an obstacle first), timeout or failed", "text"),
    MetricInfo("collision_time_s", "Obstacles", "Collision time", "s",
               "end of the first step after which the robot touched an obstacle"),
    MetricInfo("min_clearance_m", "Obstacles", "Closest approach to an obstacle", "m",
               "smallest signed distance of the robot's footprint to any obstacle (< 0: overlap)"),
    MetricInfo("target_min_clearance_m", "Obstacles", "Target's closest approach to an obstacle",
               "m", "the same for the target's footprint"),
    MetricInfo("target_collision_time_s", "Obstacles", "Target collision time", "s",
               "when the target first touched an obstacle"),
    MetricInfo("guidance_mode_switches", "Obstacles", "Guidance mode switches", "",
               "tracking to avoiding and back", "int"),
    MetricInfo("time_avoiding_s", "Obstacles", "Time avoiding", "s",
               "time the guidance steered along a collision cone's edge"),
    MetricInfo("max_switch_jump_rad", "Obstacles", "Largest heading step at a switch", "rad",
               "change of the commanded heading across a mode switch (continuity)", "rad"),
    MetricInfo("occluded_time_s", "Obstacles", "Target hidden", "s",
               "time an obstacle blocked the line of sight"),
    MetricInfo("n_occluded_observations", "Obstacles", "Observations lost to occlusion", "",
               "due target observations the sensor could not make", "int"),
    MetricInfo("robot_pos_rmse_m", "Estimation quality", "Robot position RMSE", "m",
               "root mean square of |estimated − true robot position| over all steps"),
    MetricInfo("robot_heading_rmse_rad", "Estimation quality", "Robot heading RMSE", "rad",
               "root mean square heading error (wrapped)", "rad"),
    MetricInfo("target_pos_rmse_m", "Estimation quality", "Target position RMSE", "m",
               "root mean square of |estimated − true target position|"),
    MetricInfo("odometry_pos_rmse_m", "Estimation quality", "Dead-reckoning position RMSE", "m",
               "the same for odometry alone (what the filter improves on)"),
    MetricInfo("odometry_final_error_m", "Estimation quality", "Dead-reckoning final error", "m",
               "distance between dead reckoning and truth at the end"),
    MetricInfo("n_observations", "Estimation quality", "Target observations", "",
               "range/bearing measurements of the target received", "int"),
    MetricInfo("nees_robot_mean", "Consistency", "Robot NEES, mean", "",
               "mean of eᵀP⁻¹e over the robot pose; an honest filter averages 3"),
    MetricInfo("nees_target_mean", "Consistency", "Target NEES, mean", "",
               "the same over the target state; averages its dimension (4 cv, 5 ctrv)"),
    MetricInfo("nis_mean", "Consistency", "NIS, mean", "",
               "mean of yᵀS⁻¹y of the target innovations; averages 2"),
    MetricInfo("consistency_robot", "Consistency", "Robot verdict", "",
               "single-run test of the robot NEES mean (honest, optimistic: covariance too "
               "small, pessimistic: too large)", "text"),
    MetricInfo("consistency_robot_p", "Consistency", "Robot verdict, p-value", "",
               "below 0.05: not honest"),
    MetricInfo("consistency_robot_n_eff", "Consistency", "Robot NEES, effective samples", "",
               "n / autocorrelation time: how many independent values the run is worth"),
    MetricInfo("consistency_robot_window", "Consistency", "Robot verdict, deciding window", "",
               "the share of the run, at its end, whose test gave the smallest p (1: the "
               "whole run; the test also tries the last half, quarter and eighth)"),
    MetricInfo("consistency_target", "Consistency", "Target verdict", "",
               "the same test of the target NEES mean", "text"),
    MetricInfo("consistency_target_p", "Consistency", "Target verdict, p-value", "", ""),
    MetricInfo("consistency_target_n_eff", "Consistency", "Target NEES, effective samples", "",
               ""),
    MetricInfo("consistency_target_window", "Consistency", "Target verdict, deciding window",
               "", ""),
    MetricInfo("consistency_nis", "Consistency", "NIS verdict", "",
               "the same test of the NIS mean (needs no truth)", "text"),
    MetricInfo("consistency_nis_p", "Consistency", "NIS verdict, p-value", "", ""),
    MetricInfo("consistency_nis_n_eff", "Consistency", "NIS, effective samples", "", ""),
    MetricInfo("consistency_nis_window", "Consistency", "NIS verdict, deciding window", "", ""),
    MetricInfo("nees_robot_position_mean", "Consistency", "Robot NEES, position", "",
               "eᵀP⁻¹e over the position block alone, in the filter's own error coordinates "
               "(those of the total); averages 2"),
    MetricInfo("nees_robot_heading_mean", "Consistency", "Robot NEES, heading", "",
               "e_θ²/P_θθ; averages 1"),
    MetricInfo("nees_target_position_mean", "Consistency", "Target NEES, position", "",
               "over the target's x, y alone; averages 2"),
    MetricInfo("nees_relative_mean", "Consistency", "Relative NEES", "",
               "over p_T − p_R with the joint covariance's cross terms; averages 2"),
    MetricInfo("ellipse95_coverage_robot", "Consistency", "Robot inside its 95 % ellipse", "",
               "share of steps whose true robot position lies inside the 95 % ellipse", "share"),
    MetricInfo("ellipse95_coverage_target", "Consistency", "Target inside its 95 % ellipse", "",
               "the same for the target", "share"),
    MetricInfo("ellipse95_coverage_relative", "Consistency",
               "Relative position inside its 95 % ellipse", "",
               "share of steps whose true p_T − p_R lies in the ellipse of Σ_rel = P_TT + P_RR "
               "− P_TR − P_RT (what interception depends on)", "share"),
    MetricInfo("ellipse95_coverage_relative_body", "Consistency",
               "Relative position in the robot's axes inside its 95 % ellipse", "",
               "the same for q = R(θ)ᵀ(p_T − p_R), the offset as the robot sees it (what "
               "robot-frame bearings observe; free of the heading's drift)", "share"),
    MetricInfo("nees_relative_body_mean", "Consistency", "Relative NEES, robot's axes", "",
               "over q = R(θ)ᵀ(p_T − p_R); averages 2"),
    MetricInfo("n_target_accepted", "Gate counts", "Target observations accepted", "",
               "inside the χ² gate, used to update", "int"),
    MetricInfo("n_target_rejected", "Gate counts", "Target observations rejected", "",
               "outside the χ² gate, ignored", "int"),
    MetricInfo("n_landmark_accepted", "Gate counts", "Landmark observations accepted", "",
               "ranges/bearings to known beacons used to update", "int"),
    MetricInfo("n_landmark_rejected", "Gate counts", "Landmark observations rejected", "",
               "outside the χ² gate, ignored", "int"),
    MetricInfo("n_smoother_solves", "Gate counts", "Smoother solves", "",
               "estimation.smoother = \"map\": whole-history solutions computed", "int"),
    MetricInfo("n_smoother_kept", "Gate counts", "Smoother solutions kept", "",
               "those the filter was re-anchored at (the rest failed the line search or put "
               "the filter's estimate outside its own 99.99 % region)", "int"),
    MetricInfo("slip_peak", "Slip and skid", "Peak slip ratio", "",
               "largest |rim − hub speed| / max of the two, along a wheel (1 = spinning in place)"),
    MetricInfo("slip_mean", "Slip and skid", "Mean slip ratio", "",
               "mean over steps of the larger wheel's |slip ratio|"),
    MetricInfo("slip_time_share", "Slip and skid", "Time slipping along the wheels", "",
               "share of steps with a wheel's |slip ratio| above 0.1", "share"),
    MetricInfo("sideslip_peak_rad", "Slip and skid", "Peak side slip", "rad",
               "largest angle between the chassis' heading and its velocity", "rad"),
    MetricInfo("sideslip_mean_rad", "Slip and skid", "Mean side slip", "rad",
               "mean over steps of |side-slip angle|", "rad"),
    MetricInfo("sideslip_time_share", "Slip and skid", "Time skidding sideways", "",
               "share of steps with |side slip| above 0.05 rad (2.9°)", "share"),
    MetricInfo("skid_peak_mps", "Slip and skid", "Peak sideways skid", "m/s",
               "largest sideways speed of a wheel's contact point over the floor"),
    MetricInfo("slipping_time_share", "Slip and skid", "Time slipping (either kind)", "",
               "share of steps slipping along a wheel or skidding sideways", "share"),
    MetricInfo("slip_aware_gyro_steps", "Slip-aware odometry", "Steps inflated by the gyro", "",
               "steps whose wheel noise was widened because encoders and gyro disagreed", "int"),
    MetricInfo("slip_aware_innovation_steps", "Slip-aware odometry",
               "Steps inflated by innovations", "",
               "steps whose wheel noise was widened after a target NIS beyond its quantile", "int"),
    MetricInfo("n_control_steps", "Performance", "Control steps", "", "steps of the loop run", "int"),
    MetricInfo("n_physics_steps", "Performance", "Physics steps", "",
               "MuJoCo steps (0 in the ideal world)", "int"),
    MetricInfo("loop_wall_time_s", "Performance", "Loop wall time", "s",
               "time the loop took (without writing files)"),
    MetricInfo("realtime_factor", "Performance", "Real-time factor", "×",
               "simulated seconds per wall-clock second", "factor"),
)
METRIC_INFO = {m.key: m for m in METRICS}


def format_value(value, info: MetricInfo | None) -> str:
    """A metric value as text with its unit ("—" for none)."""
    kind = info.kind if info else "float"
    unit = f" {info.unit}" if info and info.unit and info.unit != "×" else ""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "—"
    if isinstance(value, bool) or kind == "bool":
        return "yes" if value else "no"
    if kind == "text" or isinstance(value, str):
        return str(value)
    if kind == "int":
        return f"{int(value):,}"
    if kind == "share":
        return f"{100 * value:.1f} %"
    if kind == "factor":
        return f"{value:,.0f}×" if value >= 10 else f"{value:.2f}×"
    if kind == "rad":
        return f"{value:.4g} rad ({math.degrees(value):.2f}°)"
    if isinstance(value, int):
        return f"{value:,}{unit}"
    return f"{value:.4g}{unit}"


def _cell(value, info: MetricInfo | None, check: Check | None) -> str:
    text = esc(format_value(value, info))
    if check is None:
        return text
    if check.verdict is not None:
        cls = "ok" if check.verdict == "honest" else "bad"
        text += f'<span class="badge {cls}">{esc(check.verdict)}</span>'
    if check.lo is not None:
        text += f'<span class="bound">95 % bounds [{check.lo:.3g}, {check.hi:.3g}] ({esc(check.note)})</span>'
    elif check.note:
        text += f'<span class="bound">{esc(check.note)}</span>'
    return text


def metrics_table(columns: Mapping[str, Mapping], *,
                  checks: Mapping[str, Mapping[str, Check]] | None = None,
                  hide: Sequence[str] = ()) -> str:
    """The metrics of one or more runs as one grouped HTML table.

    Args:
      columns: column heading -> metrics dict (one column per run, e.g.
        {"ideal": m1, "physics": m2}). Keys that METRIC_INFO does not know go under
        "Other", so new metrics show up without an edit here.
      checks: column heading -> metric key -> Check (from ``consistency_checks``); a
        value outside its chi-square interval gets a red badge.
      hide: keys not to show.

    Returns:
      A <table class="metrics"> element.
    """
    checks = checks or {}
    names = list(columns)
    keys: list[str] = []
    for m in columns.values():
        keys.extend(k for k in m if k not in keys and k not in hide)
    by_group: dict[str, list[str]] = {g: [] for g in GROUPS}
    for k in [m.key for m in METRICS if m.key in keys] + [k for k in keys if k not in METRIC_INFO]:
        by_group[METRIC_INFO[k].group if k in METRIC_INFO else "Other"].append(k)
    # Beyond two runs the meaning goes under the label, so the table fits 1280 px.
    inline_meaning = len(names) > 2
    head = "".join(f"<th>{esc(n)}</th>" for n in names)
    rows = [f"<tr><th>Metric</th>{head}" + ("" if inline_meaning else "<th>Meaning</th>")
            + "</tr>"]
    span = len(names) + (1 if inline_meaning else 2)
    for group, group_keys in by_group.items():
        if not group_keys:
            continue
        rows.append(f'<tr class="group"><td colspan="{span}">{esc(group)}</td></tr>')
        for k in group_keys:
            info = METRIC_INFO.get(k)
            label = info.label if info else k.replace("_", " ")
            cells = "".join(
                f'<td class="val">{_cell(columns[n].get(k), info, checks.get(n, {}).get(k))}</td>'
                for n in names)
            explain = esc(info.explain if info else "")
            if inline_meaning:
                rows.append(f"<tr><td>{esc(label)} <code>{esc(k)}</code>"
                            f'<span class="exp">{explain}</span></td>{cells}</tr>')
            else:
                rows.append(f"<tr><td>{esc(label)} <code>{esc(k)}</code></td>{cells}"
                            f'<td class="exp">{explain}</td></tr>')
    cls = "metrics wide" if inline_meaning else "metrics"
    return f'<table class="{cls}">' + "".join(rows) + "</table>"


def summary_cards(result: RunResult, checks: Mapping[str, Check]) -> str:
    """A row of headline numbers."""
    m = result.metrics

    def card(label, value, cls=""):
        return (f'<div class="card {cls}"><div class="v">{esc(value)}</div>'
                f'<div class="k">{esc(label)}</div></div>')

    out = [card("outcome", _status_text(result), "bad" if result.failure else
                ("ok" if m.get("captured") else ""))]
    out.append(card("closest approach", format_value(m.get("min_range_m"), METRIC_INFO["min_range_m"])))
    out.append(card("robot position RMSE", format_value(m.get("robot_pos_rmse_m"),
                                                        METRIC_INFO["robot_pos_rmse_m"])))
    out.append(card("target position RMSE", format_value(m.get("target_pos_rmse_m"),
                                                         METRIC_INFO["target_pos_rmse_m"])))
    for key, label in (("nees_robot_mean", "robot NEES mean (expect 3)"),
                       ("nees_target_mean",
                        f"target NEES mean (expect {target_dof(result.scenario)})"),
                       ("nis_mean", "NIS mean (expect 2)")):
        v = m.get(key)
        c = checks.get(key)
        verdict = c.passes(v) if c else None
        if c is not None and c.verdict is not None:
            label = f"{label}: {c.verdict} (p = {c.p_value:.2g})"
        out.append(card(label, format_value(v, METRIC_INFO[key]),
                        {True: "ok", False: "bad"}.get(verdict, "")))
    out.append(card("real-time factor", format_value(m.get("realtime_factor"),
                                                     METRIC_INFO["realtime_factor"])))
    return '<div class="cards">' + "".join(out) + "</div>"


def scenario_html(scenario, *, open_: bool = False, command: str = "tracker run",
                  file_name: str = "scenario.toml") -> str:
    """The resolved scenario (TOML, every default filled in) in a collapsible block.

    ``command`` is what re-runs it (``tracker compare``, ``tracker umbmark``, ...), on
    ``file_name``, the copy written beside the report.
    """
    text = scenario_mod.dumps(scenario)
    return (f"<details{' open' if open_ else ''}><summary>show the TOML "
            f"({len(text.splitlines())} lines; re-run it with <code>{esc(command)} "
            f"{esc(file_name)}</code>)</summary><pre>{esc(text)}</pre></details>")


def scenario_summary(scenario) -> str:
    """One paragraph on what was run: robot, target, guidance, sensor, filter."""
    sc = scenario
    r, g, gd, se, es = sc.robot, sc.target, sc.guidance, sc.sensor, sc.estimation
    law = {"linear": f"linear law θ = Nψ + c, N = {gd.N:g}, c = {gd.c_rad:g} rad",
           "rate": f"rate law ω = N dψ/dt, N = {gd.N:g}",
           "pursuit": "pure pursuit"}.get(gd.law, gd.law)
    feed = "the estimate" if es.enabled and es.guidance_uses_estimate else "truth"
    sensor = (f"range/bearing at {se.rate_hz:g} Hz (σr = {se.range_sigma_m:g} m, "
              f"σβ = {se.bearing_sigma_rad:g} rad, {se.bearing_frame} frame)"
              if se.enabled else "no sensor")
    filt = (f"joint EKF, target model {es.target_model}, gate p = {es.gate_probability:g}"
            + (f", {len(es.landmarks)} landmarks" if es.landmarks else "")
            if es.enabled else "no filter (dead reckoning only)")
    parts = [f"Robot from ({r.x_m:g}, {r.y_m:g}) m at {r.speed_mps:g} m/s",
             f"target from ({g.x_m:g}, {g.y_m:g}) m at {g.speed_mps:g} m/s, {g.maneuver}",
             f"guidance: {law}, on {feed}", f"sensor: {sensor}", f"estimation: {filt}",
             f"control step {sc.sim.control_dt_s:g} s, seed {sc.seed}"]
    return f'<p class="sub">{esc("; ".join(parts))}.</p>'


def run_report_html(result: RunResult, plots: Mapping[str, Path | str], *,
                    media: str = "") -> str:
    """The report page of one run, given its written plots (name -> path or error).

    ``media``: HTML of the video and recording beside the report
    (:func:`tracker.sinks.html.media_section`), shown after the summary.
    """
    sc = result.scenario
    checks = consistency_checks(result)
    specs = {p.name: p for p in PLOTS}
    summary = summary_cards(result, checks) + scenario_summary(sc)
    if "capture_geometry" in plots:
        spec = specs["capture_geometry"]
        summary += figure_html(plots["capture_geometry"], spec.caption, spec.title)
    sections = [("Summary", summary)]
    if media:
        sections.append(("Video and recording", media))
    figs = "".join(f"<h3>{esc(specs[name].title)}</h3>"
                   + figure_html(path, specs[name].caption, specs[name].title)
                   for name, path in plots.items() if name != "capture_geometry")
    sections.append(("Plots", figs))
    hide = () if result.failure else ("failure",)
    sections.append((
        "Metrics",
        metrics_table({f"{result.backend} run": result.metrics},
                      checks={f"{result.backend} run": checks}, hide=hide)
        + f"<p class='sub'>Observations are gated at χ²(2) p = {sc.estimation.gate_probability:g}. "
        + esc(consistency.ASSUMPTION) + "</p>"))
    sections.append(("Resolved scenario", scenario_html(sc)))
    return html_page(f"{sc.name} — {result.backend} world", sections,
                     subtitle=sc.description or "", banner=status_banner(result))


def write_run_report(result: RunResult, out_dir: Path, *, reuse_plots: bool = False) -> Path:
    """Write ``out_dir/plots/*.png`` and ``out_dir/report.html``; returns the report's path.

    The page embeds ``video.mp4`` and links ``run.rrd`` when they are in ``out_dir``;
    after writing them, call again with ``reuse_plots=True`` to rewrite the page alone
    (the PNGs already in ``out_dir/plots`` are embedded, none is drawn again).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if reuse_plots:
        plots = {spec.name: out_dir / "plots" / f"{spec.name}.png" for spec in plots_for(result)}
        plots = {k: v if v.is_file() else "not found in plots/" for k, v in plots.items()}
    else:
        plots = write_plots(result, out_dir)
    path = out_dir / "report.html"
    safe_io.write_text(path, run_report_html(result, plots, media=html.media_section(out_dir)))
    return path
