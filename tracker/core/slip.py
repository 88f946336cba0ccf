"""Slip and skid figures of a run's table: how much the wheels slipped, and how.

Two kinds of losing grip, from the physics world's columns
(:class:`tracker.worlds.physics.MujocoBackend` defines them):

- longitudinal slip, ``slip_left``/``slip_right``: (rim speed - hub speed) over the
  larger of the two, along the wheel; 0 rolling, 1 spinning in place, -1 locked;
- side slip, ``sideslip_rad``: the angle from the chassis' longitudinal axis to its
  velocity, and ``skid_left_mps``/``skid_right_mps``, each contact point's sideways
  speed over the floor: 0 for a differential drive that rolls, large when a turn
  outruns the tyres' grip (on ice).

The ideal world has none of these columns; :func:`slip_metrics` then returns {}.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

#: |slip ratio| above which a wheel counts as slipping along its axis.
SLIP_THRESHOLD = 0.1
#: |side-slip angle| above which the chassis counts as skidding (rad; ~2.9 deg). On the
#: grippy floor (mu 1) the hardest turns of the bundled scenarios reach 0.03 rad: soft
#: contacts creep sideways a little, as a tyre runs at a small slip angle.
SIDESLIP_THRESHOLD_RAD = 0.05

#: metrics.json keys :func:`slip_metrics` writes (physics runs only).
SLIP_METRIC_KEYS = (
    "slip_peak", "slip_mean", "slip_time_share",
    "sideslip_peak_rad", "sideslip_mean_rad", "sideslip_time_share",
    "skid_peak_mps", "slipping_time_share",
)


def _finite(values: np.ndarray) -> np.ndarray:
    return values[np.isfinite(values)]


def wheel_slip(table: Mapping[str, np.ndarray]) -> np.ndarray:
    """Per row, the larger |longitudinal slip| of the two wheels; shape (n_rows,)."""
    return np.maximum(np.abs(table["slip_left"]), np.abs(table["slip_right"]))


def wheel_skid(table: Mapping[str, np.ndarray]) -> np.ndarray:
    """Per row, the larger |sideways contact speed| of the two wheels, m/s; shape (n_rows,)."""
    return np.maximum(np.abs(table["skid_left_mps"]), np.abs(table["skid_right_mps"]))


def slipping_rows(table: Mapping[str, np.ndarray]) -> np.ndarray:
    """Boolean per row: a wheel slips along its axis or the chassis skids sideways."""
    return (wheel_slip(table) > SLIP_THRESHOLD) | (np.abs(table["sideslip_rad"])
                                                   > SIDESLIP_THRESHOLD_RAD)


def slip_metrics(table: Mapping[str, np.ndarray]) -> dict[str, float | None]:
    """Peak, mean and time share of longitudinal slip and of side slip.

    Args:
      table: a run's columns (one array per column, n_rows long).

    Returns:
      The keys of :data:`SLIP_METRIC_KEYS`: ``slip_peak``/``slip_mean`` (the larger
      wheel's |slip ratio|, over rows), ``slip_time_share`` (rows above
      :data:`SLIP_THRESHOLD`), ``sideslip_peak_rad``/``sideslip_mean_rad`` (|side-slip
      angle|), ``sideslip_time_share`` (rows above :data:`SIDESLIP_THRESHOLD_RAD`),
      ``skid_peak_mps`` (the larger wheel's sideways contact speed) and
      ``slipping_time_share`` (rows with either kind). {} when the table has no slip
      columns (the ideal world); a key is None when its column has no finite value.
    """
    if "sideslip_rad" not in table or "slip_left" not in table:
        return {}
    slip, skid = _finite(wheel_slip(table)), _finite(wheel_skid(table))
    beta = _finite(np.abs(table["sideslip_rad"]))

    def stat(values: np.ndarray, fn) -> float | None:
        return float(fn(values)) if values.size else None

    return {
        "slip_peak": stat(slip, np.max),
        "slip_mean": stat(slip, np.mean),
        "slip_time_share": stat(slip, lambda v: np.mean(v > SLIP_THRESHOLD)),
        "sideslip_peak_rad": stat(beta, np.max),
        "sideslip_mean_rad": stat(beta, np.mean),
        "sideslip_time_share": stat(beta, lambda v: np.mean(v > SIDESLIP_THRESHOLD_RAD)),
        "skid_peak_mps": stat(skid, np.max),
        "slipping_time_share": float(np.mean(slipping_rows(table))) if table["t_s"].size
        else None,
    }
