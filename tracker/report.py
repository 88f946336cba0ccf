"""Plots and a self-contained HTML report for one run."""

from __future__ import annotations

import base64
import html
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from tracker import scenario as scenario_mod  # noqa: E402
from tracker.runner import RunResult  # noqa: E402


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_trajectory(result: RunResult, path: Path) -> Path:
    t = result.table
    fig, ax = plt.subplots(figsize=(7, 6))
    ax.plot(t["robot_x_m"], t["robot_y_m"], color="tab:blue", label="robot (truth)")
    ax.plot(t["est_robot_x_m"], t["est_robot_y_m"], "--", color="tab:blue", lw=1,
            label="robot (estimate)")
    ax.plot(t["odo_x_m"], t["odo_y_m"], ":", color="tab:gray", label="dead reckoning")
    ax.plot(t["target_x_m"], t["target_y_m"], color="tab:red", label="target (truth)")
    ax.plot(t["est_target_x_m"], t["est_target_y_m"], "--", color="tab:red", lw=1,
            label="target (estimate)")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=8)
    ax.set_title(f"{result.scenario.name} [{result.backend}]")
    return _save(fig, path)


def plot_range(result: RunResult, path: Path) -> Path:
    t = result.table
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.plot(t["t_s"], t["range_m"], label="true range")
    ax.plot(t["t_s"], t["meas_range_m"], ".", ms=2, label="measured")
    ax.axhline(result.scenario.sim.capture_radius_m, color="k", lw=0.8, ls="--",
               label="capture radius")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("range (m)")
    ax.legend(fontsize=8)
    return _save(fig, path)


def write_plots(result: RunResult, out_dir: Path) -> list[Path]:
    plots = Path(out_dir) / "plots"
    plots.mkdir(parents=True, exist_ok=True)
    return [plot_trajectory(result, plots / "trajectory.png"),
            plot_range(result, plots / "range.png")]


def embed_png(path: Path) -> str:
    data = base64.b64encode(Path(path).read_bytes()).decode("ascii")
    return f'<img src="data:image/png;base64,{data}" style="max-width:100%">'


def metrics_table(metrics: dict) -> str:
    rows = []
    for k, v in metrics.items():
        shown = f"{v:.4g}" if isinstance(v, float) else str(v)
        rows.append(f"<tr><td>{html.escape(k)}</td><td>{html.escape(shown)}</td></tr>")
    return "<table>" + "".join(rows) + "</table>"


PAGE_CSS = ("body{font-family:sans-serif;max-width:1000px;margin:2em auto;}"
            "table{border-collapse:collapse}td{border:1px solid #ccc;padding:2px 8px}"
            "pre{background:#f6f6f6;padding:1em;overflow:auto}")


def write_run_report(result: RunResult, out_dir: Path) -> Path:
    out_dir = Path(out_dir)
    pngs = write_plots(result, out_dir)
    failure = (f"<p style='color:#b00'><b>Run failed:</b> {html.escape(result.failure)}</p>"
               if result.failure else "")
    body = "".join(f"<p>{embed_png(p)}</p>" for p in pngs)
    doc = (f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(result.scenario.name)}"
           f"</title><style>{PAGE_CSS}</style></head><body>"
           f"<h1>{html.escape(result.scenario.name)} — {result.backend} world</h1>{failure}"
           f"<p>{html.escape(result.scenario.description)}</p>{body}"
           f"<h2>Metrics</h2>{metrics_table(result.metrics)}"
           f"<h2>Resolved scenario</h2><pre>{html.escape(scenario_mod.dumps(result.scenario))}</pre>"
           "</body></html>")
    path = out_dir / "report.html"
    path.write_text(doc, encoding="utf-8")
    return path
