"""Paths around one obstacle for several deviation constants c, plain and avoiding.

The seed (ch. 6) says its formulation "allows an easy integration between the
navigation-tracking and obstacle avoidance modes ... by tuning the control variables of
the proportional navigation law", and never builds it. This study does, in the spirit of
its figs 9-10: the bundled ``navlaw_obstacle`` scenario (the seed's geometry and law
theta = N psi + c, a pillar in the way) is run for each c with the plain law and with
avoidance by the deviation constant (:mod:`tracker.models.guidance`), and the paths are
drawn side by side. ``tracker reproduce`` includes it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

C_VALUES_RAD = (-0.6, -0.3, 0.0, 0.3, 0.6)
SCENARIO = "navlaw_obstacle"


def c_study(c_values: tuple[float, ...] = C_VALUES_RAD) -> tuple[Any, dict[str, Any]]:
    """Run the bundled scenario for each c, plain and avoiding.

    Returns:
      (scenario, {"plain": {c: RunResult}, "avoiding": {c: RunResult}}).
    """
    from tracker import assets
    from tracker.core import runner, scenario

    base = scenario.load(assets.scenarios_dir() / f"{SCENARIO}.toml")
    runs: dict[str, Any] = {"plain": {}, "avoiding": {}}
    for mode, avoid in (("plain", False), ("avoiding", True)):
        for c in c_values:
            sc = scenario.with_overrides(base, {"guidance.c_rad": c,
                                                "guidance.avoid_obstacles": avoid},
                                         source=SCENARIO)
            runs[mode][c] = runner.run(sc, "ideal")
    return base, runs


def summary(runs: dict[str, Any]) -> dict[str, Any]:
    """Per mode and c: outcome, capture and collision times, closest approach, switches."""
    out: dict[str, Any] = {}
    for mode, by_c in runs.items():
        out[mode] = {}
        for c, res in by_c.items():
            m = res.metrics
            out[mode][f"{c:g}"] = {k: m[k] for k in (
                "outcome", "capture_time_s", "collision_time_s", "min_clearance_m",
                "guidance_mode_switches", "time_avoiding_s", "max_switch_jump_rad",
                "path_length_m")}
    return out


def _said(m: dict) -> str:
    if m["outcome"] == "captured":
        return f"caught at {m['capture_time_s']:.1f} s"
    if m["outcome"] == "collided":
        return f"hits the pillar at {m['collision_time_s']:.1f} s"
    return "not caught" if m["outcome"] == "timeout" else m["outcome"]


def plot(base, runs: dict[str, Any], path: Path) -> Path:
    """Two panels (plain law, avoiding), a path per c, collisions marked, the pillar drawn."""
    import matplotlib

    from tracker.sinks import obstacle_art, plotting

    fig, axes = plotting.subplots(1, 2, figsize=(12.5, 7.6), layout="constrained", sharey=True)
    cmap = matplotlib.colormaps["plasma"]
    cs = sorted(next(iter(runs.values())))
    ob = base.obstacles[0]
    for ax, (mode, by_c) in zip(axes, runs.items(), strict=True):
        # the whole chase, and a zoom on the pillar (inset, lower right: nothing runs there)
        ins = ax.inset_axes((0.5, 0.03, 0.47, 0.4))
        for a in (ax, ins):
            obstacle_art.draw_obstacles(a, base, label="pillar" if a is ax else None)
        for j, c in enumerate(cs):
            t, m = by_c[c].table, by_c[c].metrics
            colour = cmap(0.05 + 0.8 * j / max(len(cs) - 1, 1))
            avoiding = np.nan_to_num(t["guidance_mode"]) > 0.5
            for a in (ax, ins):
                a.plot(t["robot_x_m"], t["robot_y_m"], color=colour, lw=1.6,
                       label=f"c = {c:+.1f} rad: {_said(m)}" if a is ax else None)
                if avoiding.any():
                    a.plot(np.where(avoiding, t["robot_x_m"], np.nan),
                           np.where(avoiding, t["robot_y_m"], np.nan), color=colour, lw=4.5,
                           alpha=0.35, solid_capstyle="butt")
                if m["outcome"] == "collided":
                    a.plot(t["robot_x_m"][-1], t["robot_y_m"][-1], "X", ms=11,
                           color=obstacle_art.COLLISION_COLOUR, mec="#222222", zorder=8)
            if m["outcome"] == "captured":
                ax.plot(t["robot_x_m"][-1], t["robot_y_m"][-1], "*", ms=11, color="#f2b705",
                        mec="#333333", zorder=8)
        longest = max(by_c.values(), key=lambda r: r.table["t_s"].size).table
        ax.plot(longest["target_x_m"], longest["target_y_m"], color="#333333", lw=1.0, ls="--",
                label="goal (2 m/s north)")
        ax.plot(0, 0, "ko", mfc="white")
        half = 3.0 * ob.radius_m
        ins.set_xlim(ob.x_m - half, ob.x_m + half)
        ins.set_ylim(ob.y_m - half, ob.y_m + half)
        ins.set_aspect("equal")
        ins.tick_params(labelsize=7)
        ins.set_title("zoom on the pillar", fontsize=8)
        ins.grid(alpha=0.3)
        ax.indicate_inset_zoom(ins, edgecolor="#555555")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
        ax.set_xlabel("x (m)")
        title = ("the seed's law θ = 3ψ + c, plain" if mode == "plain" else
                 "avoiding: c retuned to the collision cone's edge (thick: avoiding)")
        ax.set_title(title, fontsize=10)
        ax.legend(fontsize=7.5, loc="upper left")
    axes[0].set_ylabel("y (m)")
    n_hit = sum(r.metrics["outcome"] == "collided" for r in runs["plain"].values())
    n_hit_avoid = sum(r.metrics["outcome"] == "collided" for r in runs["avoiding"].values())
    fig.suptitle(f"Seed ch. 6's obstacle claim, built: {len(cs)} values of c around a "
                 f"{base.obstacles[0].radius_m:g} m pillar — plain law {n_hit} collisions, "
                 f"avoiding {n_hit_avoid}", fontsize=11)
    return plotting.save_png(fig, path, dpi=110)

