"""Range and bearing sensing (seed ch. 6): r~ = r + v2, psi~ = psi + v1, Gaussian.

The bearing is measured in the robot frame (beta = psi - theta_R, a real sensor) or,
as in the seed, in the world frame (psi itself). Observations come at ``rate_hz``,
only within ``max_range_m``, and each due one is lost with ``dropout_probability``.
The same sensor ranges to known landmarks (beacons) when the scenario has them.
Obstacles block the line of sight (:func:`tracker.models.obstacles.segment_hits`, the
one test both worlds use): a point hidden behind one yields no observation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tracker.core.scenario import SensorConfig
from tracker.core.state import Pose2D, wrap_angle
from tracker.models import obstacles as geometry


@dataclass(frozen=True, slots=True)
class Observation:
    """One range/bearing measurement. ``landmark`` is None for the target."""

    range_m: float
    bearing_rad: float
    landmark: int | None = None


class RangeBearingSensor:
    """Range and bearing from the robot's centre to a point, every ``every_n_steps`` steps.

    Args:
      cfg: the sensor's configuration.
      every_n_steps: control steps between two observations.
      rng: the sensor's random stream.
      obstacles: world shapes that block the line of sight.
    """

    def __init__(self, cfg: SensorConfig, every_n_steps: int, rng: np.random.Generator,
                 obstacles: tuple[geometry.Shape, ...] = ()):
        self._cfg = cfg
        self._every = every_n_steps
        self._rng = rng
        self._obstacles = tuple(obstacles)

    def due(self, step_index: int) -> bool:
        return self._cfg.enabled and step_index % self._every == 0

    def measure(self, robot: Pose2D, x_m: float, y_m: float,
                landmark: int | None = None) -> Observation | None:
        """Measure a point from the true robot pose; None if out of range, hidden or dropped."""
        cfg = self._cfg
        dx = x_m - robot.x_m
        dy = y_m - robot.y_m
        r = math.hypot(dx, dy)
        # Draw every number whether or not it is used, so one dropout does not shift
        # the noise of all later observations.
        n_r, n_b, u = self._rng.standard_normal(), self._rng.standard_normal(), self._rng.random()
        if r > cfg.max_range_m or u < cfg.dropout_probability:
            return None
        if self._obstacles and any(geometry.segment_hits(s, robot.x_m, robot.y_m, x_m, y_m)
                                   for s in self._obstacles):
            return None
        psi = math.atan2(dy, dx)
        bearing = psi - robot.theta_rad if cfg.bearing_frame == "robot" else psi
        return Observation(
            range_m=r + cfg.range_sigma_m * float(n_r),
            bearing_rad=wrap_angle(bearing + cfg.bearing_sigma_rad * float(n_b)),
            landmark=landmark,
        )
