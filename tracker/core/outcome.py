"""How a run ended, and what its obstacles did: outcome, clearances, occlusion, avoidance.

Computed from the finished table (truth columns) with the same geometry both worlds
use (:mod:`tracker.models.obstacles`), so the figures of the two worlds compare.

- ``outcome``: ``"failed"`` (the world or the filter broke), else ``"collided"`` (the
  robot touched an obstacle before any capture), else ``"captured"``, else
  ``"timeout"``.
- ``collision_time_s``: the end of the first control step after which the robot
  touched an obstacle (the worlds report contacts per step), null if never.
- ``min_clearance_m``: the smallest signed distance of the robot's footprint to any
  obstacle over the run's rows (negative: overlapping that deep), null without
  obstacles; ``target_min_clearance_m`` likewise for the target.
- ``guidance_mode_switches``, ``time_avoiding_s``, ``max_switch_jump_rad``: the
  avoidance's switches, the time spent avoiding, and the largest step of the heading
  command across a switch.
- ``occluded_time_s``: time the target was hidden from the robot's centre;
  ``n_occluded_observations``: due target observations lost to it.
"""

from __future__ import annotations

import numpy as np

from tracker.core.scenario import Scenario
from tracker.models import obstacles as geometry

OUTCOMES = ("captured", "collided", "timeout", "failed")

#: Per-row columns (in :data:`tracker.core.run_data.COLUMNS`): the loop records the first
#: four, :func:`obstacle_columns` computes the rest after it.
COLUMNS = ("collided", "target_collided", "guidance_mode", "guidance_c_rad",
           "clearance_m", "target_clearance_m", "target_occluded")


def obstacle_columns(scenario: Scenario, table: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Clearance of robot and target and the occlusion flag per row, from the truth columns.

    Returns:
      ``clearance_m``, ``target_clearance_m`` (m, nan without obstacles) and
      ``target_occluded`` (1.0 hidden, 0.0 visible), each of the table's length.
    """
    shapes = geometry.shapes_from_config(scenario.obstacles)
    rx, ry, rth = table["robot_x_m"], table["robot_y_m"], table["robot_theta_rad"]
    tx, ty, tth = table["target_x_m"], table["target_y_m"], table["target_theta_rad"]
    n = rx.size
    if not shapes:
        nan = np.full(n, np.nan)
        return {"clearance_m": nan, "target_clearance_m": nan.copy(),
                "target_occluded": np.zeros(n)}
    fp = geometry.footprint(scenario.robot.wheel_radius_m, scenario.robot.wheelbase_m)
    return {
        "clearance_m": geometry.clearance(fp, rx, ry, rth, shapes),
        "target_clearance_m": geometry.clearance(fp, tx, ty, tth, shapes),
        "target_occluded": geometry.line_of_sight_blocked(shapes, rx, ry, tx, ty).astype(float),
    }


def outcome_of(*, captured_at: float | None, collision_at: float | None, failed: bool) -> str:
    """The run's outcome (see the module doc for the order of precedence)."""
    if failed:
        return "failed"
    if collision_at is not None and (captured_at is None or collision_at <= captured_at):
        return "collided"
    return "captured" if captured_at is not None else "timeout"


def _min_or_none(values: np.ndarray) -> float | None:
    finite = values[np.isfinite(values)]
    return float(finite.min()) if finite.size else None


def _first_time(flags: np.ndarray, t: np.ndarray) -> float | None:
    hits = np.flatnonzero(flags > 0.5)
    return float(t[hits[0]]) if hits.size else None


def outcome_metrics(scenario: Scenario, table: dict[str, np.ndarray], *,
                    captured_at: float | None, failed: bool, guidance=None) -> dict:
    """metrics.json's outcome and obstacle keys, from a table with :data:`COLUMNS`.

    Args:
      scenario: the run's scenario.
      table: the finished table, with the truth columns and ``COLUMNS``.
      captured_at: capture time (s) or None.
      failed: the run failed.
      guidance: the run's :class:`tracker.models.guidance.Guidance` (its switch counters),
        or None.
    """
    dt = scenario.sim.control_dt_s
    t = table["t_s"]
    collision_at = _first_time(table["collided"], t)
    mode = table["guidance_mode"]
    sensor_rows = np.isfinite(table["meas_range_m"])
    due = np.zeros(t.size, bool)
    if scenario.sensor.enabled:
        due[:: scenario.sensor_every_n_steps] = True
    hidden = table["target_occluded"] > 0.5
    target_hit = _first_time(table["target_collided"], t)
    return {
        "outcome": outcome_of(captured_at=captured_at, collision_at=collision_at, failed=failed),
        "collision_time_s": collision_at,
        "min_clearance_m": _min_or_none(table["clearance_m"]),
        "target_min_clearance_m": _min_or_none(table["target_clearance_m"]),
        "target_collision_time_s": target_hit,
        "guidance_mode_switches": None if guidance is None else int(guidance.n_switches),
        "time_avoiding_s": float(np.sum(mode[:-1] > 0.5) * dt) if mode.size > 1 else 0.0,
        "max_switch_jump_rad": None if guidance is None else float(guidance.max_switch_jump_rad),
        "occluded_time_s": float(np.sum(hidden[:-1]) * dt) if t.size > 1 else 0.0,
        "n_occluded_observations": int(np.sum(due & hidden & ~sensor_rows)),
    }
