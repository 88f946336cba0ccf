"""How the target moves: a body twist per control step. The robot is never told which.

- straight: constant speed and heading.
- circle: constant speed and turn rate (``target.turn_rate_radps``).
- weave: sinusoidal heading, theta(t) = theta0 + A sin(2 pi t / T), so the turn
  rate is A (2 pi / T) cos(2 pi t / T).
- random: the turn rate is an Ornstein-Uhlenbeck process with correlation time tau
  and stationary standard deviation ``turn_rate_radps``, sampled exactly at each
  step (smooth, seeded): w' = w e^{-dt/tau} + sigma sqrt(1 - e^{-2 dt/tau}) n.

Obstacles (:func:`steer_clear`, a deliberately simple rule): while the target's heading
points into the collision cone of an obstacle less than ``TARGET_LOOKAHEAD_M`` away
(obstacle grown by the footprint's bounding radius and ``TARGET_MARGIN_M``), the target
ignores its maneuver and turns towards the nearer edge of the cone at up to
``TARGET_AVOID_TURN_RATE_RADPS``; once its heading is clear the maneuver resumes (its
turn rate, not its old heading: a straight-line target goes on along the new line).
"""

from __future__ import annotations

import math

import numpy as np

from tracker.core.scenario import TargetConfig
from tracker.core.state import Pose2D, Twist2D
from tracker.models import obstacles as geometry

#: The target looks this far ahead for obstacles (m, to the grown obstacle's boundary).
TARGET_LOOKAHEAD_M = 2.0
#: Safety margin the target keeps, beyond its footprint's bounding radius (m).
TARGET_MARGIN_M = 0.15
#: The fastest the target turns to avoid an obstacle (rad/s).
TARGET_AVOID_TURN_RATE_RADPS = 1.5


class Maneuver:
    """A target maneuver, stepped once per control step."""

    def __init__(self, cfg: TargetConfig, control_dt_s: float, rng: np.random.Generator):
        self._cfg = cfg
        self._dt = control_dt_s
        self._rng = rng
        self._omega = 0.0
        self._decay = math.exp(-control_dt_s / cfg.random_tau_s)
        self._kick = abs(cfg.turn_rate_radps) * math.sqrt(1.0 - self._decay**2)
        if cfg.maneuver == "random":
            # Start from the stationary distribution so the process has no transient.
            self._omega = abs(cfg.turn_rate_radps) * float(rng.standard_normal())

    def twist(self, t_s: float) -> Twist2D:
        """The twist held over [t_s, t_s + dt)."""
        cfg = self._cfg
        kind = cfg.maneuver
        if kind == "straight":
            return Twist2D(cfg.speed_mps, 0.0)
        if kind == "circle":
            return Twist2D(cfg.speed_mps, cfg.turn_rate_radps)
        if kind == "weave":
            # Exact average rate over the step, so the heading follows the sine exactly.
            k = 2.0 * math.pi / cfg.weave_period_s
            a = cfg.weave_amplitude_rad
            dtheta = a * (math.sin(k * (t_s + self._dt)) - math.sin(k * t_s))
            return Twist2D(cfg.speed_mps, dtheta / self._dt)
        # random
        omega = self._omega
        self._omega = omega * self._decay + self._kick * float(self._rng.standard_normal())
        return Twist2D(cfg.speed_mps, omega)


def steer_clear(pose: Pose2D, twist: Twist2D, obstacles: tuple[geometry.Shape, ...], *,
                grow_m: float, control_dt_s: float) -> Twist2D:
    """The target's twist for one step with its obstacle rule applied (see the module doc).

    Args:
      pose: the target's true pose.
      twist: what its maneuver asks for.
      obstacles: world shapes.
      grow_m: the target's footprint bounding radius plus ``TARGET_MARGIN_M`` (m).
      control_dt_s: the control step (s).

    Returns:
      ``twist`` itself when the heading is clear, else the same speed with the turn rate
      towards the nearer cone edge, saturated at ``TARGET_AVOID_TURN_RATE_RADPS``.
    """
    if not obstacles:
        return twist
    cones = [c for c in (geometry.collision_cone(s, grow_m, pose.x_m, pose.y_m)
                         for s in obstacles) if c.distance_m < TARGET_LOOKAHEAD_M]
    interval = geometry.blocked_interval(pose.theta_rad, cones)
    if interval is None:
        return twist
    lo, hi = interval
    turn = hi if hi <= -lo else lo
    w_max = TARGET_AVOID_TURN_RATE_RADPS
    return Twist2D(twist.v_mps, min(w_max, max(-w_max, turn / control_dt_s)))
