"""Plots and the self-contained report.html of a campaign, from its summary.json.

Polar capture-region maps when the campaign varies the target's initial bearing
(:mod:`tracker.campaigns.polar`); maps (heatmaps) of capture probability and mean
capture time over the first two varied keys that have more than one value — one map per backend and per
combination of any further keys — or curves with Wilson error bars when only one
key varies; capture-time box plots; Bar-Shalom NEES band plots for robot and target.
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter
from scipy.stats import t as student_t

from tracker.campaigns.polar import plot_polar_maps
from tracker.core import safe_io
from tracker.estimation.consistency import ASSUMPTION
from tracker.sinks import html, plotting

MAX_FACETS = 8
MAX_NEES_PANELS = 12
embed_png = html.embed_png
_fmt = html.fmt_key_value  # a key's value as on --vary: 0.5, 3, true


def _cell_label(values: dict) -> str:
    return ", ".join(f"{k}={_fmt(v)}" for k, v in values.items()) or "base scenario"


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    return plotting.save_png(fig, path)


def mean_interval(d: dict | None, probability: float = 0.95) -> tuple[float, float] | None:
    """Student-t interval of the mean of a ``distribution`` (n, mean, std); None if n < 2."""
    if not d or d.get("n", 0) < 2:
        return None
    half = float(student_t.ppf(0.5 + 0.5 * probability, d["n"] - 1)) * d["std"] / math.sqrt(d["n"])
    return d["mean"] - half, d["mean"] + half


def _index(summary: dict) -> dict:
    return {(tuple(c["values"].get(a["key"]) for a in summary["axes"]), c["backend"]): c
            for c in summary["cells"]}


def _mean_capture_time(c: dict) -> float:
    d = c.get("capture_time_s")
    return d["mean"] if d else math.nan


def plot_maps(summary: dict, plots: Path) -> list[Path]:
    """Capture probability and mean capture time over the two main varied keys."""
    axes = summary["axes"]
    multi = [i for i, a in enumerate(axes) if len(a["values"]) > 1]
    if len(multi) < 2:
        return plot_curves(summary, plots, multi[0] if multi else None)
    iy, ix = multi[0], multi[1]
    ay, ax_ = axes[iy], axes[ix]
    others = [i for i in range(len(axes)) if i not in (iy, ix)]
    index = _index(summary)
    backends = list(dict.fromkeys(c["backend"] for c in summary["cells"]))
    facets = [(b, combo) for b in backends
              for combo in itertools.product(*(axes[i]["values"] for i in others))][:MAX_FACETS]
    out = []
    for what, fname in (("capture probability", "capture_probability_map.png"),
                        ("mean capture time (s)", "capture_time_map.png")):
        n = len(facets)
        cols = min(n, 2)
        rows = math.ceil(n / cols)
        fig, grid = plotting.grid_figure(6.2 * cols, 4.6 * rows, rows, cols)
        for f, (backend, combo) in enumerate(facets):
            ax = grid[f // cols][f % cols]
            z = np.full((len(ay["values"]), len(ax_["values"])), np.nan)
            text = [["" for _ in ax_["values"]] for _ in ay["values"]]
            for r, vy in enumerate(ay["values"]):
                for c, vx in enumerate(ax_["values"]):
                    key = [None] * len(axes)
                    key[iy], key[ix] = vy, vx
                    for i, v in zip(others, combo, strict=True):
                        key[i] = v
                    cell = index.get((tuple(key), backend))
                    if cell is None:
                        continue
                    cap = cell["capture"]
                    if what.startswith("capture probability"):
                        if cap["probability"] is not None:
                            z[r, c] = cap["probability"]
                            lo, hi = cap["wilson95"]
                            text[r][c] = f"{z[r, c]:.2f}\n[{lo:.2f}, {hi:.2f}]\nn={cap['n']}"
                    else:
                        z[r, c] = _mean_capture_time(cell)
                        d = cell.get("capture_time_s")
                        ci = mean_interval(d)
                        text[r][c] = ("no capture" if not d else
                                      f"{z[r, c]:.1f}" + (f" ± {0.5 * (ci[1] - ci[0]):.1f}"
                                                          if ci else "")
                                      + f"\nIQR {d['q25']:.1f}–{d['q75']:.1f}")
            if what.startswith("capture probability"):
                im = ax.imshow(z, origin="lower", cmap="viridis", vmin=0.0, vmax=1.0,
                               aspect="auto")
            else:
                cmap = matplotlib.colormaps["magma_r"].with_extremes(bad="#dddddd")
                im = ax.imshow(np.ma.masked_invalid(z), origin="lower", cmap=cmap, aspect="auto")
            finite = z[np.isfinite(z)]
            if finite.size:  # no colour scale for a map with nothing on it
                fig.colorbar(im, ax=ax, label=what)
            lo, hi = im.get_clim()
            for r in range(z.shape[0]):
                for c in range(z.shape[1]):
                    # white on the dark half of the colour map (viridis low, magma_r high)
                    rel = (z[r, c] - lo) / (hi - lo) if hi > lo else 0.0
                    light = np.isfinite(z[r, c]) and (rel < 0.5 if what.startswith("capture p")
                                                      else rel > 0.5)
                    ax.text(c, r, text[r][c], ha="center", va="center", fontsize=8,
                            color="white" if light else "black")
            ax.set_xticks(range(len(ax_["values"])), [_fmt(v) for v in ax_["values"]])
            ax.set_yticks(range(len(ay["values"])), [_fmt(v) for v in ay["values"]])
            ax.set_xlabel(ax_["key"])
            ax.set_ylabel(ay["key"])
            extra = ", ".join(f"{axes[i]['key']}={_fmt(v)}" for i, v in zip(others, combo,
                                                                             strict=True))
            ax.set_title(f"{what} [{backend}]" + (f"\n{extra}" if extra else ""), fontsize=10)
        for f in range(n, rows * cols):
            grid[f // cols][f % cols].axis("off")
        out.append(_save(fig, plots / fname))
    return out


def plot_curves(summary: dict, plots: Path, i_axis: int | None) -> list[Path]:
    """One varied key (or none): capture probability and time against it, every point
    with its interval.

    Capture probability with its Wilson 95 % interval; capture time as the mean with
    its Student-t 95 % interval (thin bar) over the interquartile range of the trials
    (thick bar), on an axis from 0 that holds every cell's 5-95 % range: a difference
    between means inside the spread of the trials does not read as a slope.
    """
    cells = summary["cells"]
    backends = list(dict.fromkeys(c["backend"] for c in cells))
    fig, grid = plotting.grid_figure(11, 4, 1, 2)
    a1, a2 = grid[0]
    top = 0.0
    offsets = np.linspace(-0.12, 0.12, len(backends)) if len(backends) > 1 else [0.0]
    for b, dx in zip(backends, offsets, strict=True):
        cs = [c for c in cells if c["backend"] == b]
        if i_axis is None:
            labels = [b]
        else:
            key = summary["axes"][i_axis]["key"]
            labels = [_fmt(c["values"][key]) for c in cs]
        x = np.arange(len(cs))
        p = np.array([c["capture"]["probability"] if c["capture"]["probability"] is not None
                      else np.nan for c in cs])
        lo = np.array([c["capture"]["wilson95"][0] for c in cs])
        hi = np.array([c["capture"]["wilson95"][1] for c in cs])
        # Error bars as distances, never negative (an empty cell has p = nan: no bar).
        yerr = np.clip(np.vstack([p - lo, hi - p]), 0.0, None)
        line = a1.errorbar(x + dx, p, yerr=yerr, marker="o", capsize=4, label=b)
        color = line[0].get_color()
        dists = [c.get("capture_time_s") for c in cs]
        t = np.array([_mean_capture_time(c) for c in cs])
        cis = [mean_interval(d) for d in dists]
        t_err = np.array([[m - ci[0], ci[1] - m] if ci else [np.nan, np.nan]
                          for m, ci in zip(t, cis, strict=True)]).T.reshape(2, -1)
        q25 = np.array([d["q25"] if d else np.nan for d in dists])
        q75 = np.array([d["q75"] if d else np.nan for d in dists])
        a2.vlines(x + dx, q25, q75, color=color, lw=7, alpha=0.3,
                  label=f"{b}: interquartile range of the trials")
        a2.errorbar(x + dx, t, yerr=t_err, marker="o", capsize=4, color=color, ls="-",
                    label=f"{b}: mean, 95 % interval of the mean")
        top = max([top] + [d["q95"] for d in dists if d])
        a1.set_xticks(x, labels)
        a2.set_xticks(x, labels)
    xlabel = summary["axes"][i_axis]["key"] if i_axis is not None else ""
    a1.set(ylim=(-0.02, 1.02), ylabel="capture probability (Wilson 95 %)", xlabel=xlabel)
    a2.set(ylim=(0.0, 1.08 * top if top > 0 else 1.0), ylabel="capture time (s)",
           xlabel=xlabel)
    for ax in (a1, a2):
        plotting.style_axes(ax)
    a1.legend(fontsize=8)
    a2.legend(fontsize=7, loc="lower right")
    return [_save(fig, plots / "capture_probability.png")]


def plot_capture_times(summary: dict, plots: Path) -> Path | None:
    cells = [c for c in summary["cells"] if c.get("capture_time_s")]
    if not cells:
        return None
    fig, grid = plotting.grid_figure(min(max(6.0, 0.9 * len(cells) + 2), 12.5), 4, 1, 1)
    ax = grid[0, 0]
    stats = [{"med": c["capture_time_s"]["q50"], "q1": c["capture_time_s"]["q25"],
              "q3": c["capture_time_s"]["q75"], "whislo": c["capture_time_s"]["q05"],
              "whishi": c["capture_time_s"]["q95"], "mean": c["capture_time_s"]["mean"],
              "label": _cell_label(c["values"]).replace(", ", "\n")
              + f"\n[{c['backend']}] n = {c['capture_time_s']['n']}"}
             for c in cells]
    ax.bxp(stats, showfliers=False, showmeans=True)
    ax.set_ylabel("capture time (s): 5-25-50-75-95 %, mean ▲")
    ax.set_ylim(bottom=0.0)  # from 0: a shift inside the spread does not read as a trend
    ax.tick_params(axis="x", labelsize=7)
    return _save(fig, plots / "capture_time.png")


def plot_nees(summary: dict, plots: Path, who: str) -> Path | None:
    cells = [c for c in summary["cells"] if c["nees"].get(who)][:MAX_NEES_PANELS]
    if not cells:
        return None
    cols = min(3, len(cells))
    rows = math.ceil(len(cells) / cols)
    fig, grid = plotting.grid_figure(4.2 * cols, 3.2 * rows, rows, cols)
    for f, c in enumerate(cells):
        ax = grid[f // cols][f % cols]
        d = c["nees"][who]
        t = np.array(d["t_s"])
        mean = np.array([np.nan if v is None else v for v in d["mean"]])
        lo = np.array([np.nan if v is None else v for v in d["lower"]])
        hi = np.array([np.nan if v is None else v for v in d["upper"]])
        ax.fill_between(t, lo, hi, color="tab:green", alpha=0.25, step="mid",
                        label=f"95 % band (N={d['n_trials']})")
        ax.plot(t, mean, color="tab:blue", lw=1, label="averaged NEES")
        ax.axhline(d["dof"], color="k", lw=0.7, ls="--", label=f"dof = {d['dof']}")
        ax.set_yscale("log")
        finite = mean[np.isfinite(mean) & (mean > 0)]
        span = (max(finite.max(), np.nanmax(hi)) / min(finite.min(), np.nanmin(lo))
                if finite.size else 10.0)
        ax.yaxis.set_major_locator(LogLocator(base=10, subs=(1.0,) if span > 100 else
                                              (1.0, 2.0, 5.0)))
        ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        ax.yaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel("t (s)")
        ax.set_title(f"{_cell_label(c['values'])} [{c['backend']}]\n{d['verdict']}: "
                     f"{d['share_inside']:.0%} of steps inside", fontsize=8)
        if f == 0:
            ax.legend(fontsize=7)
    for f in range(len(cells), rows * cols):
        grid[f // cols][f % cols].axis("off")
    fig.suptitle(f"{who} NEES averaged over trials (Bar-Shalom)", fontsize=11)
    return _save(fig, plots / f"nees_{who}.png")


def _ci(c: dict) -> str:
    cap = c["capture"]
    if cap["probability"] is None:
        return "—"
    lo, hi = cap["wilson95"]
    return f"{cap['probability']:.2f} [{lo:.2f}, {hi:.2f}]"


def _dist(d: dict | None, unit: str = "") -> str:
    if not d:
        return "—"
    return f"{d['q50']:.2f}{unit} [{d['q25']:.2f}–{d['q75']:.2f}]"


def _nees_cell(d: dict | None) -> str:
    if not d:
        return "—"
    colour = {"honest": "#070", "optimistic": "#b00", "pessimistic": "#a60"}[d["verdict"]]
    return (f"<span style='color:{colour}'>{d['verdict']}</span> {d['share_inside']:.0%} in; "
            f"mean {d['time_mean']:.2f}/{d['dof']}")


def _verdict_cell(d: dict | None) -> str:
    if not d:
        return "—"
    return (f"{d['honest']:.0%} / {d['optimistic']:.0%} / {d['pessimistic']:.0%} "
            f"of {d['n']}")


def _num(v, fmt=".3f") -> str:
    return "—" if v is None else format(v, fmt)


def answers(summary: dict) -> list[str]:
    """Plain sentences: where the robot catches the target, how fast, is the filter honest."""
    out = []
    for b in dict.fromkeys(c["backend"] for c in summary["cells"]):
        cs = [c for c in summary["cells"] if c["backend"] == b]
        likely = [c for c in cs if (c["capture"]["probability"] or 0) >= 0.9]
        sure = [c for c in likely if c["capture"]["wilson95"][0] >= 0.9]
        never = [c for c in cs if c["capture"]["n"] and c["capture"]["wilson95"][1] <= 0.1]
        best = sorted((c for c in cs if c.get("capture_time_s")),
                      key=lambda c: (-(c["capture"]["probability"] or 0), c["capture_time_s"]["q50"]))
        line = [f"<b>{html.esc(b)} world.</b>"]
        names = "; ".join(html.esc(_cell_label(c["values"])) for c in likely)
        where = f"all {len(cs)} cells" if len(likely) == len(cs) else f"{len(likely)} of {len(cs)} cells"
        line.append(f"Capture probability ≥ 0.9 in {where}"
                    + (f" ({names})" if likely and len(likely) <= 8 and len(likely) < len(cs) else "")
                    + f", {len(sure)} of them with the Wilson 95 % lower bound ≥ 0.9 too.")
        if never:
            line.append("Practically never (upper bound ≤ 0.1): "
                        + "; ".join(html.esc(_cell_label(c["values"])) for c in never) + ".")
        if best:
            c = best[0]
            line.append(f"Best: {html.esc(_cell_label(c['values']))}, P = {_ci(c)}, median "
                        f"capture {c['capture_time_s']['q50']:.2f} s.")
            fast = min(best, key=lambda c: c["capture_time_s"]["q50"])
            if fast is not c:
                line.append(f"Fastest median capture: {html.esc(_cell_label(fast['values']))} "
                            f"({fast['capture_time_s']['q50']:.2f} s, P = {_ci(fast)}).")
        for who in ("robot", "target"):
            ds = [c["nees"].get(who) for c in cs if c["nees"].get(who)]
            if ds:
                verdicts = {v: sum(d["verdict"] == v for d in ds)
                            for v in ("honest", "optimistic", "pessimistic")}
                said = ", ".join(f"{n} {v}" for v, n in verdicts.items() if n)
                honest = [html.esc(_cell_label(c["values"])) for c in cs
                          if c["nees"].get(who) and c["nees"][who]["verdict"] == "honest"]
                line.append(f"{who.capitalize()} filter (averaged NEES vs χ² band): {said} "
                            f"of {len(ds)} cells"
                            + (f" (honest: {'; '.join(honest)})" if 0 < len(honest) <= 8
                               and len(honest) < len(ds) else "")
                            + f"; median share of steps inside "
                            f"{np.median([d['share_inside'] for d in ds]):.0%}.")
        shares = [c["verdicts"]["robot"] for c in cs if c.get("verdicts", {}).get("robot")]
        if shares:
            n = sum(d["n"] for d in shares)
            honest = sum(d["honest"] * d["n"] for d in shares) / n
            opt = sum(d["optimistic"] * d["n"] for d in shares) / n
            line.append(f"Single-run verdicts of the robot filter: {honest:.0%} of {n} trials "
                        f"honest, {opt:.0%} optimistic (about 95 % honest when the filter is).")
        cov = [c["mean_ellipse95_coverage_robot"] for c in cs
               if c.get("mean_ellipse95_coverage_robot") is not None]
        if cov:
            line.append(f"Robot 95 % ellipse coverage {min(cov):.2f}–{max(cov):.2f} across cells "
                        "(0.95 when honest).")
        out.append(" ".join(line))
    return out


def _outcomes(c: dict) -> str:
    """'12 captured, 3 collided, 1 timeout' (outcomes that occurred)."""
    counts = c.get("outcomes") or {}
    return ", ".join(f"{n} {o}" for o, n in counts.items() if n) or "—"


def outcome_totals(summary: dict) -> str:
    """Outcome counts per backend over the whole campaign, as one sentence each."""
    lines = []
    for b in dict.fromkeys(c["backend"] for c in summary["cells"]):
        tot: dict[str, int] = {}
        for c in summary["cells"]:
            if c["backend"] == b:
                for o, n in (c.get("outcomes") or {}).items():
                    tot[o] = tot.get(o, 0) + n
        if tot.get("collided"):
            said = ", ".join(f"{n} {o}" for o, n in tot.items() if n)
            lines.append(f"<b>{html.esc(b)} world</b>, outcomes of all trials: {said}.")
    return "".join(f"<p>{line}</p>" for line in lines)


def cells_table(summary: dict) -> str:
    keys = [a["key"] for a in summary["axes"]]
    head = "".join(f"<th>{html.esc(k)}</th>" for k in keys) + (
        "<th>backend</th><th>n</th><th>failed</th><th>outcomes</th>"
        "<th>P(capture) [Wilson 95 %]</th>"
        "<th>capture time s, median [IQR]</th><th>miss distance m, median [IQR]</th>"
        "<th>robot NEES</th><th>target NEES</th>"
        "<th>single-run verdicts, robot (honest / optimistic / pessimistic)</th>"
        "<th>ellipse95 robot</th>"
        "<th>ellipse95 target</th><th>robot RMSE m</th><th>target RMSE m</th>")
    body = []
    for c in summary["cells"]:
        tds = [_fmt(c["values"][k]) for k in keys] + [
            c["backend"], str(c["n_trials"]), str(c["n_failed"]), _outcomes(c), _ci(c),
            _dist(c.get("capture_time_s")), _dist(c.get("min_range_m"))]
        cells = "".join(f"<td class='num'>{html.esc(t)}</td>" for t in tds)
        cells += f"<td>{_nees_cell(c['nees'].get('robot'))}</td>"
        cells += f"<td>{_nees_cell(c['nees'].get('target'))}</td>"
        cells += f"<td>{_verdict_cell(c.get('verdicts', {}).get('robot'))}</td>"
        cells += "".join(f"<td>{_num(c.get(k))}</td>" for k in (
            "mean_ellipse95_coverage_robot", "mean_ellipse95_coverage_target",
            "mean_robot_pos_rmse_m", "mean_target_pos_rmse_m"))
        body.append(f"<tr>{cells}</tr>")
    return f"<table class='wide'><tr>{head}</tr>{''.join(body)}</table>"


def write_sweep_report(summary: dict, out_dir: str | Path) -> Path:
    """Write plots/ and report.html (images embedded) into ``out_dir``."""
    out_dir = Path(out_dir)
    plots = out_dir / "plots"
    plots.mkdir(parents=True, exist_ok=True)
    maps = plot_polar_maps(summary, plots) + plot_maps(summary, plots)
    times = plot_capture_times(summary, plots)
    nees = [p for p in (plot_nees(summary, plots, "robot"), plot_nees(summary, plots, "target"))
            if p is not None]
    camp = summary["campaign"]
    run = summary.get("run", {})
    status = ("complete" if summary["complete"] else
              "<b style='color:#b00'>incomplete</b> (run the same command again to resume)")
    vary = "; ".join(f"{html.esc(k)} = {', '.join(_fmt(v) for v in vs)}"
                     for k, vs in camp["vary"].items()) or "nothing (the base scenario only)"
    speed = (f" Last run: {run['trials_run']} trials in {run['wall_time_s']:.1f} s "
             f"({run['trials_per_s']:.2f} trials/s, {html.esc(str(run['executor']))})."
             if run.get("trials_run") else "")
    img = "".join
    intro = (f"<p>Varied: {vary}. {camp['trials']} trials per cell, backends "
             f"{', '.join(camp['backends'])}. {summary['n_trials_done']} of "
             f"{camp['n_trials_planned']} trials done, {summary['n_failed']} failed; "
             f"{status}.{speed}</p>")
    sections = [
        ("Answers", "".join(f"<p>{a}</p>" for a in answers(summary)) + outcome_totals(summary)),
        ("Capture", img(f"<figure>{embed_png(p)}</figure>" for p in maps)
         + "<p class='sub'>Capture probability with its Wilson 95 % interval; capture time as "
         "the mean with the Student-t 95 % interval of the mean, over the interquartile "
         "range of the trials.</p>"),
    ]
    if times:
        sections.append(("Capture time", f"<figure>{embed_png(times)}</figure>"))
    sections += [
        ("Cells", cells_table(summary)),
        ("Filter consistency",
         "<p>Bar-Shalom's averaged NEES, over the trials still running at each step, against "
         "the two-sided 95 % χ² band for that many trials. Above the band: the filter claims "
         "more certainty than it has (optimistic); below: pessimistic. The band assumes "
         "independent trials with Gaussian errors (each NEES χ²-distributed); where errors are "
         "skewed (dead reckoning with no absolute reference) it is too narrow.</p>"
         "<p>The cells table also gives, per cell, how the trials' single-run verdicts fell "
         "(the test the run report and <code>compare</code> print). "
         f"{html.esc(ASSUMPTION)}</p>"
         + img(f"<figure>{embed_png(p)}</figure>" for p in nees)),
        ("Definitions", "<table>" + "".join(
            f"<tr><td>{html.esc(k)}</td><td>{html.esc(v)}</td></tr>"
            for k, v in summary["definitions"].items())
         + f"<tr><td>seed rule</td><td>{html.esc(camp['seed_rule'])}</td></tr></table>"
         "<p>Numbers: <code>summary.json</code>; one row per trial: "
         "<code>results.parquet</code>; base scenario: <code>scenario.toml</code>.</p>"),
    ]
    doc = html.page(f"Sweep of {camp['scenario_name']}", sections, intro=intro)
    path = out_dir / "report.html"
    safe_io.write_text(path, doc)
    return path
