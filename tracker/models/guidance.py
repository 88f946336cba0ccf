"""Guidance: the linear navigation law and its relatives (seed ch. 6, after Belkhouche).

- ``linear``: theta_R(t) = N psi(t) + c, with psi unwrapped (so a non-integer N does
  not jump when psi crosses +/-pi). The robot tracks the commanded heading with a
  saturated turn rate: omega = clip(wrap(theta_cmd - theta) / dt, +/-max). With an
  unlimited turn rate (the seed) the heading is reached in one step.
- ``rate``: omega = N dpsi/dt, dpsi/dt from the relative velocity.
- ``pursuit``: theta_cmd = psi (N = 1, c = 0, whatever the config says).

The forward speed is the robot's constant ``speed_mps``, as in the seed.
"""

from __future__ import annotations

import math

from tracker.core.scenario import GuidanceConfig
from tracker.core.state import Twist2D, wrap_angle
from tracker.models.kinematics import los_rate


class Guidance:
    """Stateful only in the unwrapped line-of-sight angle."""

    def __init__(self, cfg: GuidanceConfig, *, speed_mps: float, max_turn_rate_radps: float,
                 control_dt_s: float):
        self._cfg = cfg
        self._v = speed_mps
        self._w_max = max_turn_rate_radps
        self._dt = control_dt_s
        self._psi_unwrapped: float | None = None
        self._psi_last = 0.0

    def unwrap(self, psi_rad: float) -> float:
        """Continuous line-of-sight angle: the first call sets the branch."""
        if self._psi_unwrapped is None:
            self._psi_unwrapped = psi_rad
        else:
            self._psi_unwrapped += wrap_angle(psi_rad - self._psi_last)
        self._psi_last = psi_rad
        return self._psi_unwrapped

    def heading_command(self, psi_rad: float) -> float:
        """theta_cmd for the linear and pursuit laws (rad, unwrapped)."""
        psi_u = self.unwrap(psi_rad)
        if self._cfg.law == "pursuit":
            return psi_u
        return self._cfg.N * psi_u + self._cfg.c_rad

    def command(self, *, robot_theta_rad: float, range_m: float, psi_rad: float,
                target_vel_mps: tuple[float, float]) -> Twist2D:
        """The twist to hold over the next control step.

        Args:
          robot_theta_rad: robot heading (true or estimated).
          range_m, psi_rad: range and world line-of-sight angle robot -> target.
          target_vel_mps: target world velocity (vx, vy), used by the rate law only.
        """
        v = self._v
        if self._cfg.law == "rate":
            self.unwrap(psi_rad)
            robot_vel = (v * math.cos(robot_theta_rad), v * math.sin(robot_theta_rad))
            omega = self._cfg.N * los_rate(range_m, psi_rad, robot_vel, target_vel_mps)
        else:
            error = wrap_angle(self.heading_command(psi_rad) - robot_theta_rad)
            omega = error / self._dt
        w_max = self._w_max
        if omega > w_max:
            omega = w_max
        elif omega < -w_max:
            omega = -w_max
        return Twist2D(v, omega)
