"""What the sinks draw, as plain arrays: error-ellipse outlines, measured points, path stops,
the relative robot-target ellipse and the dead-reckoning region (an ellipse, or with
``odometry.uncertainty = "se2"`` the curved outline of the exponential map).

Shared by :mod:`tracker.sinks.render` (video) and :mod:`tracker.sinks.rerun_sink` (recordings), so
both show the same ellipses and the same measurements. Everything here reads a
finished run's table (one row per control step) and returns new arrays; nothing
imports mujoco or rerun.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.stats import chi2

from tracker.estimation.ekf import error_ellipse
from tracker.models import se2

#: Probability of the drawn error ellipses.
ELLIPSE_PROBABILITY = 0.95

#: (estimate x, estimate y, cov xx, cov xy, cov yy) column names per estimated body.
ESTIMATE_COLUMNS = {
    "robot": ("est_robot_x_m", "est_robot_y_m",
              "est_robot_cov_xx_m2", "est_robot_cov_xy_m2", "est_robot_cov_yy_m2"),
    "target": ("est_target_x_m", "est_target_y_m",
               "est_target_cov_xx_m2", "est_target_cov_xy_m2", "est_target_cov_yy_m2"),
}


#: The bodies :func:`ellipse_axes` draws: the estimates, the relative vector, dead reckoning.
ELLIPSE_BODIES = ("robot", "target", "relative", "odometry")


def relative_centre(table: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Where the relative ellipse is drawn: the true robot plus the estimated p_T - p_R.

    Seen from where the robot really is, the estimated relative vector puts the target
    here; the relative 95 % ellipse about it holds the true target when the relative
    estimate is honest, however far the absolute estimates have drifted together.
    """
    return (table["robot_x_m"] + (table["est_target_x_m"] - table["est_robot_x_m"]),
            table["robot_y_m"] + (table["est_target_y_m"] - table["est_robot_y_m"]))


def dead_reckoning_probability(probability: float = ELLIPSE_PROBABILITY) -> float:
    """2-D ellipse probability whose scale is that of the 3-dof ``probability`` region.

    The dead-reckoning region is 3-dof (x, y, heading: ``dead_reckoning_coverage95``);
    its shadow on the plane is the ellipse of the x, y covariance scaled by
    sqrt(chi2_3(p)), i.e. :func:`error_ellipse` at 1 - exp(-chi2_3(p) / 2)
    (0.980 for p = 0.95).
    """
    return 1.0 - math.exp(-0.5 * float(chi2.ppf(probability, 3)))


def ellipse_axes(table: dict[str, np.ndarray], body: str,
                 probability: float = ELLIPSE_PROBABILITY) -> np.ndarray:
    """Semi-axes and orientation of one error ellipse at every row.

    Args:
      table: a run's column table.
      body: "robot" or "target" (the estimates, :data:`ESTIMATE_COLUMNS`), "relative"
        (covariance ``est_rel_cov_*`` of p_T - p_R, centred at :func:`relative_centre`)
        or "odometry" (the shadow of dead reckoning's 3-dof region when its covariance is
        Cartesian; see :func:`dead_reckoning_outline` for ``se2``).
      probability: in (0, 1).

    Returns:
      (n_rows, 5) array of centre x, centre y (m), semi-major, semi-minor (m) and
      angle (rad, from +x); rows whose covariance is missing or not PSD are NaN.
    """
    if body == "relative":
        if "est_rel_cov_xx_m2" not in table:
            return np.full((table["t_s"].size, 5), np.nan)
        cx, cy = relative_centre(table)
        sxx, sxy, syy = (np.asarray(table[f"est_rel_cov_{c}_m2"], float) for c in ("xx", "xy", "yy"))
    elif body == "odometry":
        cx, cy = np.asarray(table["odo_x_m"], float), np.asarray(table["odo_y_m"], float)
        sxx, sxy, syy = (np.asarray(table[f"odo_cov_{c}_m2"], float) for c in ("xx", "xy", "yy"))
        probability = dead_reckoning_probability(probability)
    else:
        cx, cy, sxx, sxy, syy = (np.asarray(table[c], dtype=float)
                                 for c in ESTIMATE_COLUMNS[body])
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


# ---- the dead-reckoning region of odometry.uncertainty = "se2" ----------------------


def _silhouette_field(xi: np.ndarray, sigma_inv: np.ndarray) -> np.ndarray:
    """g = n . k on the ellipsoid's surface points xi (..., 3): zero on the fold curve.

    n = Sigma^-1 xi is the surface normal; k the direction in xi along which the plane
    position of X_hat exp(xi) does not move (to first order): the cross product of the
    gradients of x and y. Where k is tangent to the surface the surface folds over in
    the plane's projection, and the image of those points is the region's outline.
    """
    rx, ry, th = xi[..., 0], xi[..., 1], xi[..., 2]
    a, b = se2._v_coeffs(th)
    small = np.abs(th) < 1e-4
    safe = np.where(small, 1.0, th)
    da = np.where(small, -th / 3.0, (safe * np.cos(safe) - np.sin(safe)) / safe**2)
    db = np.where(small, 0.5 - th * th / 8.0,
                  (safe * np.sin(safe) - (1.0 - np.cos(safe))) / safe**2)
    gx = np.stack([a, -b, da * rx - db * ry], axis=-1)  # d(body x)/d xi (rotation dropped)
    gy = np.stack([b, a, db * rx + da * ry], axis=-1)
    k = np.cross(gx, gy)
    return np.einsum("...i,ij,...j->...", xi, sigma_inv, k)


def se2_region_outline(pose, cov, probability: float = ELLIPSE_PROBABILITY, *,
                       n_lat: int = 48, n_lon: int = 96) -> list[np.ndarray]:
    """The outline in the plane of a pose's exponential-coordinate region.

    The region {X_hat exp(xi) : xi^T Sigma^-1 xi <= chi2_3(p)} (3 dof; that of
    :func:`tracker.models.se2.region_points`) is a solid that curls along an arc. Its
    shadow on the (x, y) plane is bounded by the image of its fold curve: the points of
    the ellipsoid's surface where the direction that leaves (x, y) unchanged is tangent
    (:func:`_silhouette_field` = 0). The curve is found as a zero contour on a
    latitude-longitude grid of the unit sphere and mapped through exp. For a small
    heading spread it is the ellipse of the Cartesian covariance; for a large one, the
    curved band.

    Args:
      pose: (3,) mean pose [x_m, y_m, theta_rad].
      cov: (3, 3) covariance of xi = log(X_hat^-1 X).
      probability: in (0, 1).
      n_lat, n_lon: grid on the sphere.

    Returns:
      Polylines (m, 2) in world metres (usually one closed loop); [] for a covariance
      that is not finite.
    """
    import contourpy

    c = np.asarray(cov, dtype=float)
    if c.shape != (3, 3) or not np.all(np.isfinite(c)):
        return []
    w, vecs = np.linalg.eigh(0.5 * (c + c.T))
    top = float(np.max(w))
    if not top > 0:
        return []
    w = np.clip(w, 1e-12 * top, None)
    root = vecs * np.sqrt(w)
    sigma_inv = (vecs / w) @ vecs.T
    r = math.sqrt(float(chi2.ppf(probability, 3)))
    lat = np.linspace(-0.5 * math.pi, 0.5 * math.pi, n_lat)
    lon = np.linspace(-math.pi, math.pi, n_lon)
    la, lo = np.meshgrid(lat, lon, indexing="ij")
    unit = np.stack([np.cos(la) * np.cos(lo), np.cos(la) * np.sin(lo), np.sin(la)], axis=-1)
    xi = r * unit @ root.T
    g = _silhouette_field(xi, sigma_inv)
    lines = contourpy.contour_generator(lon, lat, g).lines(0.0)
    out = []
    pose = np.asarray(pose, dtype=float)
    for ln in lines:
        if len(ln) < 2:
            continue
        la_, lo_ = ln[:, 1], ln[:, 0]
        u = np.stack([np.cos(la_) * np.cos(lo_), np.cos(la_) * np.sin(lo_), np.sin(la_)], axis=-1)
        out.append(se2.compose(pose, se2.exp(r * u @ root.T))[:, :2])
    return _join(out)


def _join(pieces: list[np.ndarray], tol_m: float | None = None) -> list[np.ndarray]:
    """Join polylines whose ends meet (the sphere grid's seam cuts a loop in two)."""
    pieces = [p for p in pieces if len(p)]
    if not pieces:
        return []
    scale = max(float(np.ptp(np.concatenate(pieces), axis=0).max()), 1e-9)
    tol = tol_m if tol_m is not None else 1e-6 * scale
    out: list[np.ndarray] = []
    while pieces:
        cur = pieces.pop(0)
        grown = True
        while grown:
            grown = False
            for j, p in enumerate(pieces):
                for a, b in ((cur, p), (cur, p[::-1]), (p, cur), (p[::-1], cur)):
                    if np.hypot(*(a[-1] - b[0])) <= tol:
                        cur = np.concatenate([a, b[1:]])
                        pieces.pop(j)
                        grown = True
                        break
                if grown:
                    break
        out.append(cur)
    return out


def dead_reckoning_outline(table: dict[str, np.ndarray], row: int, uncertainty: str,
                           probability: float = ELLIPSE_PROBABILITY,
                           n_points: int = 96) -> list[np.ndarray]:
    """The plane outline of dead reckoning's 3-dof ``probability`` region at one row.

    ``chong_kleeman``: the shadow ellipse of the Cartesian covariance (one closed
    polyline of ``n_points``). ``se2``: :func:`se2_region_outline` of the
    exponential-coordinate covariance held by the ``odo_cov_*`` columns.

    Returns:
      Polylines (m, 2) in world metres; [] where the covariance is missing or zero.
    """
    t = table
    if uncertainty != "se2":
        axes = ellipse_axes({k: t[k][row:row + 1] for k in ("odo_x_m", "odo_y_m", "odo_cov_xx_m2",
                                                            "odo_cov_xy_m2", "odo_cov_yy_m2")},
                            "odometry", probability)
        if not np.isfinite(axes[0, 0]) or not axes[0, 2] > 0:
            return []
        return [ellipse_outlines(axes, n_points)[0]]
    pose = np.array([t["odo_x_m"][row], t["odo_y_m"][row], t["odo_theta_rad"][row]])
    xx, xy, xt = t["odo_cov_xx_m2"][row], t["odo_cov_xy_m2"][row], t["odo_cov_xt_mrad"][row]
    yy, yt, tt = t["odo_cov_yy_m2"][row], t["odo_cov_yt_mrad"][row], t["odo_cov_tt_rad2"][row]
    cov = np.array([[xx, xy, xt], [xy, yy, yt], [xt, yt, tt]])
    if not np.all(np.isfinite(pose)):
        return []
    return se2_region_outline(pose, cov, probability)


#: How often the video and the recording redraw the dead-reckoning region, seconds.
REGION_EVERY_S = 0.25


def region_rows(table: dict[str, np.ndarray], every_s: float = REGION_EVERY_S) -> np.ndarray:
    """Rows at which the dead-reckoning region is computed (every ``every_s``, last kept);
    a frame between two shows the earlier one."""
    t = table["t_s"]
    n = t.size
    if n == 0:
        return np.zeros(0, dtype=int)
    dt = float(t[1] - t[0]) if n > 1 else 1.0
    step = max(1, round(every_s / dt))
    rows = np.arange(0, n, step)
    return rows if rows[-1] == n - 1 else np.append(rows, n - 1)


def dead_reckoning_outlines(table: dict[str, np.ndarray], uncertainty: str,
                            rows: np.ndarray, probability: float = ELLIPSE_PROBABILITY
                            ) -> dict[int, np.ndarray]:
    """The longest outline polyline of dead reckoning's region at each of ``rows``.

    Returns:
      row -> (m, 2) world metres, for the rows where there is a region.
    """
    out = {}
    for i in rows:
        lines = dead_reckoning_outline(table, int(i), uncertainty, probability)
        if lines:
            out[int(i)] = max(lines, key=len)
    return out


def polygon_area_m2(points: np.ndarray) -> float:
    """Area enclosed by a closed polyline (shoelace formula), m^2."""
    x, y = points[:, 0], points[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))
