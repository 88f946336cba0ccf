"""What the sinks draw, as plain arrays: error-ellipse outlines, measured points, path stops.

Shared by :mod:`tracker.sinks.render` (video) and :mod:`tracker.sinks.rerun_sink` (recordings), so
both show the same ellipses and the same measurements. Everything here reads a
finished run's table (one row per control step) and returns new arrays; nothing
imports mujoco or rerun.
"""

from __future__ import annotations

import math

import numpy as np

from tracker.estimation.ekf import error_ellipse

#: Probability of the drawn error ellipses.
ELLIPSE_PROBABILITY = 0.95

#: (estimate x, estimate y, cov xx, cov xy, cov yy) column names per estimated body.
ESTIMATE_COLUMNS = {
    "robot": ("est_robot_x_m", "est_robot_y_m",
              "est_robot_cov_xx_m2", "est_robot_cov_xy_m2", "est_robot_cov_yy_m2"),
    "target": ("est_target_x_m", "est_target_y_m",
               "est_target_cov_xx_m2", "est_target_cov_xy_m2", "est_target_cov_yy_m2"),
}


def ellipse_axes(table: dict[str, np.ndarray], body: str,
                 probability: float = ELLIPSE_PROBABILITY) -> np.ndarray:
    """Semi-axes and orientation of one estimate's error ellipse at every row.

    Args:
      table: a run's column table.
      body: "robot" or "target" (keys of :data:`ESTIMATE_COLUMNS`).
      probability: in (0, 1).

    Returns:
      (n_rows, 5) array of centre x, centre y (m), semi-major, semi-minor (m) and
      angle (rad, from +x); rows whose covariance is missing or not PSD are NaN.
    """
    cx, cy, sxx, sxy, syy = (np.asarray(table[c], dtype=float) for c in ESTIMATE_COLUMNS[body])
    out = np.full((cx.size, 5), np.nan)
    for i in range(cx.size):
        c = np.array([[sxx[i], sxy[i]], [sxy[i], syy[i]]])
        if not (np.all(np.isfinite(c)) and math.isfinite(cx[i]) and math.isfinite(cy[i])):
            continue
        try:
            a, b, ang = error_ellipse(c, probability)
        except ValueError:
            continue
        out[i] = cx[i], cy[i], a, b, ang
    return out


def ellipse_outlines(axes: np.ndarray, n_points: int = 48) -> np.ndarray:
    """Closed outlines of ellipses given as :func:`ellipse_axes` rows.

    Args:
      axes: (n, 5) centre x, centre y, semi-major, semi-minor, angle.
      n_points: points per outline; the last repeats the first.

    Returns:
      (n, n_points, 2) world x, y in metres (NaN rows stay NaN).
    """
    s = np.linspace(0.0, 2.0 * math.pi, n_points)
    cx, cy, a, b, ang = (axes[:, k, None] for k in range(5))
    ex, ey = a * np.cos(s), b * np.sin(s)
    ca, sa = np.cos(ang), np.sin(ang)
    return np.stack([cx + ca * ex - sa * ey, cy + sa * ex + ca * ey], axis=-1)


def measured_points(table: dict[str, np.ndarray], bearing_frame: str) -> np.ndarray:
    """Where each range/bearing measurement puts the target, seen from the true robot pose.

    Args:
      table: a run's column table (``meas_range_m``, ``meas_bearing_rad``, robot truth).
      bearing_frame: the scenario's ``sensor.bearing_frame`` ("robot" or "world").

    Returns:
      (n_rows, 2) world x, y in metres; NaN on rows without a measurement.
    """
    r, beta = table["meas_range_m"], table["meas_bearing_rad"]
    psi = beta + table["robot_theta_rad"] if bearing_frame == "robot" else beta
    return np.stack([table["robot_x_m"] + r * np.cos(psi),
                     table["robot_y_m"] + r * np.sin(psi)], axis=-1)


def path_stops(n_rows: int, max_stops: int) -> np.ndarray:
    """Rows at which a growing path is re-drawn: at most ``max_stops``, always the last row.

    Returns:
      (k,) increasing int row indices, k <= max_stops, ending at n_rows - 1.
    """
    if n_rows <= 0:
        return np.zeros(0, dtype=int)
    k = min(n_rows, max(1, max_stops))
    return np.unique(np.linspace(0, n_rows - 1, k).round().astype(int))


def decimate(n_rows: int, max_points: int) -> np.ndarray:
    """At most ``max_points`` row indices spread over ``range(n_rows)``, first and last kept."""
    if n_rows <= max_points:
        return np.arange(n_rows)
    return np.unique(np.linspace(0, n_rows - 1, max_points).round().astype(int))


def simplify(points_xy: np.ndarray, tolerance_m: float) -> np.ndarray:
    """Indices of a Douglas-Peucker simplification of a polyline, first and last kept.

    Every dropped point lies within ``tolerance_m`` of the simplified line, so a
    path drawn from the kept points differs from the full one by less than that.

    Args:
      points_xy: (n, 2) finite points in metres.
      tolerance_m: >= 0.

    Returns:
      (k,) increasing int indices into points_xy, k >= min(n, 2).
    """
    p = np.asarray(points_xy, dtype=float)
    n = len(p)
    if n <= 2:
        return np.arange(n)
    keep = np.zeros(n, dtype=bool)
    keep[0] = keep[-1] = True
    stack = [(0, n - 1)]
    while stack:
        a, b = stack.pop()
        if b - a < 2:
            continue
        seg = p[b] - p[a]
        rel = p[a + 1:b] - p[a]
        length = math.hypot(seg[0], seg[1])
        if length > 0.0:
            dist = np.abs(seg[0] * rel[:, 1] - seg[1] * rel[:, 0]) / length
        else:
            dist = np.hypot(rel[:, 0], rel[:, 1])
        j = int(np.argmax(dist))
        if dist[j] > tolerance_m:
            m = a + 1 + j
            keep[m] = True
            stack.extend(((a, m), (m, b)))
    return np.flatnonzero(keep)
