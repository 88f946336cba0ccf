"""Polar capture-region maps of a campaign over the initial geometry.

When a campaign varies ``target.bearing_rad`` (the target's initial bearing in the robot
frame, with ``target.placement = "relative"``), each map is a polar chart seen from the
robot, which starts at the centre heading right (east, the 0 of the bearing): a wedge per
bearing, and, when ``target.theta_rad`` varies too, a ring per target heading (inner to
outer in the order given; the ring's label and the small arrows say which way the target
starts). Colour is the capture probability (or the mean capture time). One map per
backend and per combination of the other varied keys (the law, the obstacle switch ...).
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.cm import ScalarMappable
from matplotlib.colors import Normalize
from matplotlib.figure import Figure

from tracker.sinks import html, plotting

BEARING_KEY = "target.bearing_rad"
HEADING_KEY = "target.theta_rad"
MAX_PANELS = 16


_fmt = html.fmt_key_value  # a key's value as on --vary: 0.5, 3, true


def _label(key: str, value) -> str:
    """A panel's line for one varied key: short where the key is one of the study's."""
    if key == "guidance.law+guidance.reference":
        law, ref = str(value).split("+")
        return {"linear": f"linear law, reference {ref}", "rate": "rate PN",
                "pursuit": "pure pursuit"}.get(law, str(value))
    if key.startswith("obstacles[") and key.endswith("].enabled"):
        return f"{key[:-len('.enabled')]} {'on' if value else 'off'}"
    return f"{key} = {_fmt(value)}"


def _wedge(values: list[float]) -> float:
    """Angular width of one bearing's wedge: the smallest spacing on the circle."""
    if len(values) < 2:
        return 2.0 * math.pi
    a = np.sort(np.mod(values, 2.0 * math.pi))
    gaps = np.diff(np.concatenate([a, [a[0] + 2.0 * math.pi]]))
    return float(gaps[gaps > 1e-9].min())


def plot_polar_maps(summary: dict, plots: Path) -> list[Path]:
    """Capture probability and mean capture time as polar maps; [] without a bearing axis."""
    axes = summary["axes"]
    keys = [a["key"] for a in axes]
    if BEARING_KEY not in keys or len(axes[keys.index(BEARING_KEY)]["values"]) < 2:
        return []
    ib = keys.index(BEARING_KEY)
    ir = keys.index(HEADING_KEY) if HEADING_KEY in keys else None
    bearings = list(axes[ib]["values"])
    rings = list(axes[ir]["values"]) if ir is not None else [None]
    others = [i for i in range(len(axes)) if i not in (ib, ir)]
    index = {(tuple(c["values"].get(k) for k in keys), c["backend"]): c for c in summary["cells"]}
    backends = list(dict.fromkeys(c["backend"] for c in summary["cells"]))
    facets = [(b, combo) for b in backends
              for combo in itertools.product(*(axes[i]["values"] for i in others))][:MAX_PANELS]
    width = _wedge(bearings)
    out = []
    for what, fname in (("capture probability", "capture_region_probability.png"),
                        ("mean capture time (s)", "capture_region_time.png")):
        n = len(facets)
        cols = min(n, 4)
        nrows = math.ceil(n / cols)
        fig = Figure(figsize=(3.9 * cols + 0.8, 4.4 * nrows))
        values = []
        cells = {}
        for f, (backend, combo) in enumerate(facets):
            for ring, vr in enumerate(rings):
                for vb in bearings:
                    key = [None] * len(keys)
                    key[ib] = vb
                    if ir is not None:
                        key[ir] = vr
                    for i, v in zip(others, combo, strict=True):
                        key[i] = v
                    cell = index.get((tuple(key), backend))
                    if cell is None:
                        continue
                    if what.startswith("capture probability"):
                        z = cell["capture"]["probability"]
                    else:
                        d = cell.get("capture_time_s")
                        z = d["mean"] if d else None
                    z = math.nan if z is None else float(z)
                    cells[(f, ring, vb)] = z
                    values.append(z)
        finite = [v for v in values if math.isfinite(v)]
        if what.startswith("capture probability"):
            norm, cmap = Normalize(0.0, 1.0), matplotlib.colormaps["viridis"]
        else:
            lo, hi = (min(finite), max(finite)) if finite else (0.0, 1.0)
            norm, cmap = Normalize(lo, hi if hi > lo else lo + 1.0), matplotlib.colormaps["magma_r"]
        for f, (backend, combo) in enumerate(facets):
            ax = fig.add_subplot(nrows, cols, f + 1, projection="polar")
            for ring, vr in enumerate(rings):
                for vb in bearings:
                    z = cells.get((f, ring, vb))
                    if z is None:
                        continue
                    colour = "#dddddd" if not math.isfinite(z) else cmap(norm(z))
                    ax.bar(vb, 1.0, width=width, bottom=ring + 0.5, color=colour,
                           edgecolor="white", linewidth=0.6)
                if vr is not None:
                    # an arrow on the ring, pointing the way the target starts
                    r0 = ring + 1.0
                    ax.annotate("", xy=(vr, r0 + 0.35), xytext=(vr, r0 - 0.35),
                                arrowprops=dict(arrowstyle="-|>", color="#222222", lw=0.8))
            ax.set_ylim(0, len(rings) + 0.5)
            ax.set_yticks([ring + 1.0 for ring in range(len(rings))],
                          [f"heading {math.degrees(v):.0f}°" if v is not None else ""
                           for v in rings], fontsize=6.5, color="#222222",
                          bbox=dict(boxstyle="round,pad=0.1", fc="white", ec="none", alpha=0.7))
            ax.set_rlabel_position(112)
            ax.set_xticks(np.radians(np.arange(0, 360, 45)),
                          [f"{d}°" for d in range(0, 360, 45)], fontsize=7)
            ax.plot([0, 0], [0, 0.45], color="#1f3a93", lw=2.5)  # the robot, heading east
            ax.grid(alpha=0.3)
            extra = "\n".join(_label(keys[i], v) for i, v in zip(others, combo, strict=True))
            ax.set_title(f"[{backend}]\n{extra}", fontsize=8.5, pad=14)
        fig.subplots_adjust(left=0.03, right=0.86, wspace=0.5, hspace=0.55, top=0.8)
        sm = ScalarMappable(norm=norm, cmap=cmap)
        fig.colorbar(sm, cax=fig.add_axes((0.9, 0.15, 0.015, 0.6)), label=what)
        rings_said = (f"rings: target heading ({HEADING_KEY}, inner to outer; arrows point it)"
                      if ir is not None else "")
        fig.suptitle(f"{what} over the initial bearing of the target ({BEARING_KEY}, robot "
                     f"at the centre heading 0°); {rings_said}; grey: no capture", fontsize=9.5)
        out.append(plotting.save_png(fig, plots / fname))
    return out
