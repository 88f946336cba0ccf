"""How the target moves: a body twist per control step. The robot is never told which.

- straight: constant speed and heading.
- circle: constant speed and turn rate (``target.turn_rate_radps``).
- weave: sinusoidal heading, theta(t) = theta0 + A sin(2 pi t / T), so the turn
  rate is A (2 pi / T) cos(2 pi t / T).
- random: the turn rate is an Ornstein-Uhlenbeck process with correlation time tau
  and stationary standard deviation ``turn_rate_radps``, sampled exactly at each
  step (smooth, seeded): w' = w e^{-dt/tau} + sigma sqrt(1 - e^{-2 dt/tau}) n.
"""

from __future__ import annotations

import math

import numpy as np

from tracker.core.scenario import TargetConfig
from tracker.core.state import Twist2D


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
