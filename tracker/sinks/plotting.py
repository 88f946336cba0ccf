"""The plotting toolkit every report uses: figures, axes style, world geometry, PNG files.

Figures are :class:`matplotlib.figure.Figure` objects made here and saved here; nothing
touches pyplot's global state (no backend switch, no current figure), so importing a
report never changes how a notebook or another library plots.

World geometry is drawn as the video draws it: friction patches as the floor they are
(ice light blue, carpet brown: ``models/scene.xml``'s ``ice_sheet`` and ``carpet_pile``
materials), labelled with their friction. Patches exist only in the physics world;
a plot of the ideal world alone leaves them out, a plot that shows a physics run draws
them. :func:`draw_world` takes a second drawer for obstacles (``[[obstacles]]``), so
every trajectory plot shows both kinds of geometry through one call.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle
from matplotlib.ticker import FuncFormatter, LogLocator, NullLocator

DPI = 100
TEXT = "#333333"
GRID = dict(color="#dddddd", linewidth=0.6)
#: Patch colours, as models/scene.xml renders them in the video.
ICE_COLOR = "#8cccff"
ICE_EDGE = "#3d8fd1"
CARPET_COLOR = "#8c4d33"
CARPET_EDGE = "#5c2f1d"
#: Track columns whose extent bounds a plot of a run (truth, estimate, dead reckoning).
TRACK_COLUMNS = (("robot_x_m", "robot_y_m"), ("target_x_m", "target_y_m"),
                 ("est_robot_x_m", "est_robot_y_m"), ("est_target_x_m", "est_target_y_m"),
                 ("odo_x_m", "odo_y_m"))


def new_figure(width_in: float, height_in: float, nrows: int = 1, *, top_in: float = 0.45,
               gap_in: float = 0.25, left_in: float = 0.8, bottom_in: float = 0.55,
               sharex: bool = True) -> tuple[Figure, list]:
    """A Figure with ``nrows`` stacked axes at fixed margins, in inches.

    Fixed margins instead of constrained layout: the layout engine would cost more than
    drawing the data. Returns (figure, list of ``nrows`` axes).
    """
    fig = Figure(figsize=(width_in, height_in))
    panel = (height_in - top_in - bottom_in - gap_in * (nrows - 1)) / nrows
    axes = fig.subplots(nrows, 1, sharex=sharex, squeeze=False, gridspec_kw=dict(
        left=left_in / width_in, right=1 - 0.2 / width_in, bottom=bottom_in / height_in,
        top=1 - top_in / height_in, hspace=gap_in / panel))[:, 0]
    return fig, list(axes)


def grid_figure(width_in: float, height_in: float, nrows: int, ncols: int,
                **gridspec) -> tuple[Figure, np.ndarray]:
    """A Figure with an ``nrows`` x ``ncols`` grid of axes (array of that shape)."""
    fig = Figure(figsize=(width_in, height_in))
    axes = fig.subplots(nrows, ncols, squeeze=False, gridspec_kw=gridspec or None)
    return fig, axes


def save_png(fig: Figure, path: str | Path, *, dpi: int = DPI) -> Path:
    """Write ``fig`` as a PNG on a white background, atomically; returns the path."""
    from tracker.core import safe_io

    path = Path(path)
    with safe_io.atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi, facecolor="white")
    return path


def style_axes(ax) -> None:
    """The project's axes look: light grid below the data, no top/right spines."""
    ax.grid(True, **GRID)
    ax.set_axisbelow(True)
    for side in ("top", "right"):
        ax.spines[side].set_visible(False)
    ax.tick_params(labelsize=8.5, colors=TEXT)
    ax.xaxis.label.set_size(9.5)
    ax.yaxis.label.set_size(9.5)


def log_y(ax) -> None:
    """Log y axis with plain decade labels (0.1, 1, 10): no mathtext, no minor ticks (fast)."""
    ax.set_yscale("log")
    ax.yaxis.set_major_locator(LogLocator(base=10.0, numticks=12))
    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _pos: f"{v:g}"))
    ax.yaxis.set_minor_locator(NullLocator())


def empty_note(ax, text: str) -> None:
    """A grey italic note in the middle of an axes that has nothing to show."""
    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center", va="center",
            color="#888888", fontsize=9, style="italic")


# ---- world geometry ------------------------------------------------------------------


def track_bounds(*tables: Mapping[str, np.ndarray]) -> tuple[float, float, float, float]:
    """(x_min, x_max, y_min, y_max) of every track in the tables, m ((0, 1, 0, 1) if none)."""
    xs, ys = [], []
    for t in tables:
        for cx, cy in TRACK_COLUMNS:
            if cx in t:
                xs.append(np.asarray(t[cx], float))
                ys.append(np.asarray(t[cy], float))
    x = np.concatenate(xs) if xs else np.empty(0)
    y = np.concatenate(ys) if ys else np.empty(0)
    x, y = x[np.isfinite(x)], y[np.isfinite(y)]
    if not x.size or not y.size:
        return 0.0, 1.0, 0.0, 1.0
    return float(x.min()), float(x.max()), float(y.min()), float(y.max())


def clip_box(box: Sequence[float], limits: Sequence[float]) -> tuple[float, float, float, float]:
    """(x0, x1, y0, y1) of ``box`` inside ``limits`` (same order); x0 > x1 when disjoint."""
    return (max(box[0], limits[0]), min(box[1], limits[1]),
            max(box[2], limits[2]), min(box[3], limits[3]))


def patches_in(scenario, backend: str) -> tuple:
    """The friction patches of the world ``backend`` runs (none in the ideal world)."""
    return tuple(scenario.physics.patches) if backend != "ideal" else ()


def patch_style(friction: float, floor_friction: float) -> tuple[str, str, str]:
    """(face colour, edge colour, word) of a patch: ice below the floor's friction, else carpet."""
    if friction < floor_friction:
        return ICE_COLOR, ICE_EDGE, "ice"
    return CARPET_COLOR, CARPET_EDGE, "carpet"


def draw_patches(ax, patches: Sequence, floor_friction: float,
                 bounds: tuple[float, float, float, float], *, zorder: float = 1.0) -> None:
    """Friction patches as the floor they are, labelled with their friction.

    They never set the view: drawn with ``add_artist`` (no autoscaling), since a patch
    may reach far beyond the tracks. Args: ``patches`` with ``x_min_m, x_max_m, y_min_m,
    y_max_m, friction``; ``bounds`` (x0, x1, y0, y1) is the region the label goes in.
    """
    seen: set[str] = set()
    for pt in patches:
        face, edge, word = patch_style(pt.friction, floor_friction)
        label = None if word in seen else f"{word} (μ = {pt.friction:g})"
        seen.add(word)
        ax.add_artist(Rectangle((pt.x_min_m, pt.y_min_m), pt.x_max_m - pt.x_min_m,
                                pt.y_max_m - pt.y_min_m, facecolor=face, alpha=0.45,
                                edgecolor=edge, lw=0.9, zorder=zorder, label=label))
        lx0, lx1, ly0, ly1 = clip_box((pt.x_min_m, pt.x_max_m, pt.y_min_m, pt.y_max_m), bounds)
        if lx0 <= lx1 and ly0 <= ly1:
            ax.text(0.5 * (lx0 + lx1), ly1, f"{word}, μ = {pt.friction:g}", ha="center",
                    va="top", fontsize=8.5, color=edge, zorder=zorder + 0.5, clip_on=True,
                    bbox=dict(boxstyle="round,pad=0.15", fc="white", ec="none", alpha=0.75))


def draw_world(ax, scenario, backend: str, bounds: tuple[float, float, float, float], *,
               obstacles: Callable[[object], None] | None = None) -> None:
    """Everything of the world a run drove in, under its tracks: patches, then obstacles.

    Args:
      ax: the axes of a trajectory plot.
      scenario: the run's scenario (its ``physics.patches`` and floor friction).
      backend: "ideal" draws no patches (the ideal world has none); any other does.
      bounds: (x0, x1, y0, y1) of the tracks, m: where labels go.
      obstacles: called with ``ax`` to draw the scenario's obstacles, if it has any.
    """
    draw_patches(ax, patches_in(scenario, backend), scenario.physics.floor_friction, bounds)
    if obstacles is not None:
        obstacles(ax)


def subplots(nrows: int = 1, ncols: int = 1, *, figsize: tuple[float, float],
             layout: str | None = None, **kwargs) -> tuple[Figure, object]:
    """pyplot.subplots' signature on a bare Figure: (figure, axes or array of axes).

    ``kwargs`` go to :meth:`matplotlib.figure.Figure.subplots` (``gridspec_kw``,
    ``sharex``, ``squeeze`` ...); nothing is registered with pyplot.
    """
    fig = Figure(figsize=figsize, layout=layout)
    return fig, fig.subplots(nrows, ncols, **kwargs)
