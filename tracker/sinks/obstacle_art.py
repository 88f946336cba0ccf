"""Obstacles, collisions, occluded and avoiding spans on matplotlib axes (report, compare,
reproduce, sweep). Read-only: it draws what a finished run recorded."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from matplotlib.patches import Circle, Polygon

from tracker.models import obstacles as geometry

OBSTACLE_FACE = "#8c857a"
OBSTACLE_EDGE = "#4a4640"
COLLISION_COLOUR = "#d62728"
OCCLUDED_COLOUR = "#7f7f7f"
AVOIDING_COLOUR = "#9467bd"


def draw_obstacles(ax, scenario, *, label: str | None = "obstacle", zorder: float = 2.5) -> None:
    """Every enabled obstacle of ``scenario`` as a filled shape (world frame, metres)."""
    for j, shape in enumerate(geometry.shapes_from_config(scenario.obstacles)):
        kw = dict(facecolor=OBSTACLE_FACE, edgecolor=OBSTACLE_EDGE, lw=1.0, alpha=0.85,
                  zorder=zorder, label=label if j == 0 else None)
        if isinstance(shape, geometry.Disc):
            ax.add_patch(Circle((shape.x_m, shape.y_m), shape.radius_m, **kw))
        else:
            ax.add_patch(Polygon(shape.corners(), closed=True, **kw))


def _first(flags: np.ndarray | None) -> int | None:
    if flags is None:
        return None
    hits = np.flatnonzero(np.nan_to_num(flags) > 0.5)
    return int(hits[0]) if hits.size else None


def mark_collision(ax, table: Mapping[str, np.ndarray], *, label_prefix: str = "") -> None:
    """A red burst where the robot first touched an obstacle (and the target, if it did)."""
    for who, col, mark in (("robot", "collided", "X"), ("target", "target_collided", "P")):
        i = _first(table.get(col))
        if i is None:
            continue
        ax.plot(table[f"{who}_x_m"][i], table[f"{who}_y_m"][i], marker=mark, ms=13,
                color=COLLISION_COLOUR, mec="#222222", mew=0.8, ls="none", zorder=8,
                label=f"{label_prefix}{who} collision at {table['t_s'][i]:.2f} s")


def spans(flags: np.ndarray | None, t: np.ndarray) -> list[tuple[float, float]]:
    """Contiguous (t_start, t_end) spans where ``flags`` > 0.5; a flag holds for its row's step."""
    if flags is None or t.size == 0:
        return []
    on = np.nan_to_num(np.asarray(flags, float)) > 0.5
    dt = float(t[1] - t[0]) if t.size > 1 else 0.0
    out, start = [], None
    for i, f in enumerate(on):
        if f and start is None:
            start = i
        elif not f and start is not None:
            out.append((float(t[start]), float(t[i])))
            start = None
    if start is not None:
        out.append((float(t[start]), float(t[-1]) + dt))
    return out


def shade_spans(ax, table: Mapping[str, np.ndarray], *, label_prefix: str = "") -> None:
    """Shade the time axis where the target was hidden and where the guidance avoided."""
    t = table["t_s"]
    for col, colour, what in (("target_occluded", OCCLUDED_COLOUR, "target hidden"),
                              ("guidance_mode", AVOIDING_COLOUR, "avoiding")):
        for j, (a, b) in enumerate(spans(table.get(col), t)):
            ax.axvspan(a, b, color=colour, alpha=0.18, lw=0, zorder=0,
                       label=f"{label_prefix}{what}" if j == 0 else None)


def hidden_track(ax, table: Mapping[str, np.ndarray], *, label_prefix: str = "") -> None:
    """Over the target's true track, the stretches where the robot could not see it."""
    flags = table.get("target_occluded")
    if flags is None or not np.any(np.nan_to_num(flags) > 0.5):
        return
    hidden = np.nan_to_num(flags) > 0.5
    x = np.where(hidden, table["target_x_m"], np.nan)
    y = np.where(hidden, table["target_y_m"], np.nan)
    ax.plot(x, y, color="#111111", lw=1.0, ls=(0, (2, 2)), zorder=3.4,
            label=f"{label_prefix}target hidden (occluded)")


def obstacle_extent(scenario) -> tuple[float, float, float, float] | None:
    """(x_min, x_max, y_min, y_max) of every enabled obstacle, None without any."""
    shapes = geometry.shapes_from_config(scenario.obstacles)
    if not shapes:
        return None
    xs, ys = [], []
    for s in shapes:
        r = geometry.bounding_radius(s)
        xs += [s.x_m - r, s.x_m + r]
        ys += [s.y_m - r, s.y_m + r]
    return min(xs), max(xs), min(ys), max(ys)

