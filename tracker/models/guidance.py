"""Guidance: the linear navigation law and its relatives (seed ch. 6, after Belkhouche),
and obstacle avoidance by the deviation constant (Belkhouche & Belkhouche).

- ``linear``: theta_R(t) = N psi(t) + c (``reference = "world"``, the seed's law), or
  theta_R(t) = theta_R(0) + N (psi(t) - psi(0)) + c (``reference = "initial"``), with
  psi unwrapped (so a non-integer N does not jump when psi crosses +/-pi). The world
  form uses absolute angles, so for N != 1 its run depends on the choice of world
  frame; the initial form measures both angles from the initial geometry, so rotating
  a whole scenario rotates its run. The robot tracks the commanded heading with a
  saturated turn rate: omega = clip(wrap(theta_cmd - theta) / dt, +/-max). With an
  unlimited turn rate (the seed) the heading is reached in one step.
- ``rate``: omega = N dpsi/dt, dpsi/dt from the relative velocity (frame-invariant).
- ``pursuit``: theta_cmd = psi (N = 1, c = 0, whatever the config says).

**Avoidance** (``avoid_obstacles``): each obstacle nearer than the target, grown by the
footprint's bounding radius and ``safety_margin_m`` (and, steering on the estimate, by
the semi-major axis of the robot's position error ellipse at ``uncertainty_probability``:
the obstacles are known, where the robot is is not), has a collision cone
(:func:`tracker.models.obstacles.collision_cone`). While the course the law asks for
(its heading command; for the rate law the heading it would reach in one step) lies
in a cone (overlapping cones merged), the guidance *avoids*: it retunes the deviation
constant, c_avoid = edge - (theta_cmd - c), so the commanded heading is the cone's edge
on the side chosen when the episode began (the edge nearer the course). Once the law's
own course comes out through that edge it *tracks* again with the scenario's c (a
course that swings out through the far edge keeps the robot on its side until it can
leave through the chosen one). Each switch happens where the course crosses the
followed edge, so the heading command is continuous there (up to one step's motion of
course and edge); :attr:`Guidance.max_switch_jump_rad` measures it. The command does
jump when an obstacle stops counting (the target is now nearer than it).

The forward speed is the robot's constant ``speed_mps``, as in the seed.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from tracker.core.scenario import GuidanceConfig
from tracker.core.state import Twist2D, wrap_angle
from tracker.models import obstacles as geometry
from tracker.models.kinematics import los_rate

TRACKING, AVOIDING = 0, 1
#: While avoiding, the followed cone is found this far inside the last edge (rad): more
#: than an edge moves in one control step.
_PROBE_RAD = 0.02


class Guidance:
    """Stateful in the unwrapped line-of-sight angle, the initial geometry and the mode.

    Attributes:
      mode: TRACKING (0) or AVOIDING (1) after the last :meth:`command`.
      c_rad: the deviation constant used in the last command (rad): the scenario's c
        while tracking, the retuned one while avoiding (linear and pursuit laws).
      heading_cmd_rad: the last commanded heading (rad, unwrapped; for the rate law the
        heading it asks for one step ahead).
      n_switches: mode switches so far (into and out of avoidance).
      max_switch_jump_rad: the largest change of the commanded heading across a step
        with a switch (the continuity of the switching, measured).
      grow_m: how far the cones grow the obstacles at the last command (m): footprint
        bounding radius + safety margin (+ the position-uncertainty term on the estimate).
    """

    def __init__(self, cfg: GuidanceConfig, *, speed_mps: float, max_turn_rate_radps: float,
                 control_dt_s: float, obstacles: Sequence[geometry.Shape] = (),
                 footprint_radius_m: float = 0.0):
        self._cfg = cfg
        self._v = speed_mps
        self._w_max = max_turn_rate_radps
        self._dt = control_dt_s
        self._psi_unwrapped: float | None = None
        self._psi_last = 0.0
        self._initial: tuple[float, float] | None = None  # (theta0, psi0), reference "initial"
        self._obstacles = tuple(obstacles) if cfg.avoid_obstacles else ()
        self._grow_m = footprint_radius_m + cfg.safety_margin_m
        p = cfg.uncertainty_probability
        self._ellipse_k = math.sqrt(-2.0 * math.log(1.0 - p)) if p > 0 else 0.0
        self.grow_m = self._grow_m
        self._side = 0
        self.mode = TRACKING
        self.c_rad = cfg.c_rad if cfg.law != "pursuit" else 0.0
        self.heading_cmd_rad = math.nan
        self.n_switches = 0
        self.max_switch_jump_rad = 0.0

    def unwrap(self, psi_rad: float) -> float:
        """Continuous line-of-sight angle: the first call sets the branch."""
        if self._psi_unwrapped is None:
            self._psi_unwrapped = psi_rad
        else:
            self._psi_unwrapped += wrap_angle(psi_rad - self._psi_last)
        self._psi_last = psi_rad
        return self._psi_unwrapped

    def heading_command(self, psi_rad: float, robot_theta_rad: float = 0.0) -> float:
        """theta_cmd for the linear and pursuit laws with the scenario's c (rad, unwrapped).

        Args:
          psi_rad: world line-of-sight angle robot -> target.
          robot_theta_rad: robot heading; only the first call's is used, and only by
            ``reference = "initial"`` (it is theta_R(0)).
        """
        psi_u = self.unwrap(psi_rad)
        cfg = self._cfg
        if cfg.law == "pursuit":
            return psi_u
        if cfg.reference == "initial":
            if self._initial is None:
                self._initial = (robot_theta_rad, psi_u)
            theta0, psi0 = self._initial
            return theta0 + cfg.N * (psi_u - psi0) + cfg.c_rad
        return cfg.N * psi_u + cfg.c_rad

    def command(self, *, robot_theta_rad: float, range_m: float, psi_rad: float,
                target_vel_mps: tuple[float, float], robot_x_m: float = 0.0,
                robot_y_m: float = 0.0,
                robot_pos_cov_m2: tuple[float, float, float] | None = None) -> Twist2D:
        """The twist to hold over the next control step.

        Args:
          robot_theta_rad: robot heading (true or estimated).
          range_m, psi_rad: range and world line-of-sight angle robot -> target.
          target_vel_mps: target world velocity (vx, vy), used by the rate law only.
          robot_x_m, robot_y_m: robot position (true or estimated), used by avoidance.
          robot_pos_cov_m2: (xx, xy, yy) covariance of an estimated robot position (m^2),
            None on truth; avoidance grows the cones by its error ellipse's semi-major
            axis at ``uncertainty_probability``, k sqrt(lambda_max), k = sqrt(-2 ln(1 - p)).
        """
        if robot_pos_cov_m2 is not None and self._obstacles:
            xx, xy, yy = robot_pos_cov_m2
            lam = 0.5 * (xx + yy) + math.sqrt(0.25 * (xx - yy) ** 2 + xy * xy)
            self.grow_m = self._grow_m + self._ellipse_k * math.sqrt(max(lam, 0.0))
        v, dt, w_max, cfg = self._v, self._dt, self._w_max, self._cfg
        law = cfg.law
        c_track = 0.0 if law == "pursuit" else cfg.c_rad
        if law == "rate":
            self.unwrap(psi_rad)
            robot_vel = (v * math.cos(robot_theta_rad), v * math.sin(robot_theta_rad))
            omega = cfg.N * los_rate(range_m, psi_rad, robot_vel, target_vel_mps)
            omega = min(w_max, max(-w_max, omega))
            course = robot_theta_rad + omega * dt
        else:
            course = self.heading_command(psi_rad, robot_theta_rad)
            omega = None
        heading, c_used = course, c_track
        mode = TRACKING
        if self._obstacles:
            edge = self._avoid(course, robot_x_m, robot_y_m, range_m)
            if edge is not None:
                mode, heading = AVOIDING, edge
                c_used = edge - (course - c_track)
        if mode != self.mode:
            self.n_switches += 1
            if not math.isnan(self.heading_cmd_rad):
                jump = abs(wrap_angle(heading - self.heading_cmd_rad))
                self.max_switch_jump_rad = max(self.max_switch_jump_rad, jump)
        self.mode, self.c_rad, self.heading_cmd_rad = mode, c_used, heading
        if omega is None or mode == AVOIDING:
            omega = wrap_angle(heading - robot_theta_rad) / dt
        if omega > w_max:
            omega = w_max
        elif omega < -w_max:
            omega = -w_max
        return Twist2D(v, omega)

    def _avoid(self, course: float, x: float, y: float, range_m: float) -> float | None:
        """The cone edge to steer along, or None when the course is clear.

        While avoiding on side s, the episode lasts until the law's course comes out of
        the followed cone through the chosen edge (s * wrap(course - edge) >= 0): a course
        that swings out through the far edge (the target crossing behind the obstacle)
        keeps the robot on its side until the geometry lets the course out on it, so the
        command never jumps across the cone.
        """
        cones = []
        for shape in self._obstacles:
            cone = geometry.collision_cone(shape, self.grow_m, x, y)
            # An obstacle beyond the target is not in the way of the chase.
            if cone.distance_m < range_m:
                cones.append(cone)
        side = self._side
        if side != 0:
            probe = self.heading_cmd_rad - side * _PROBE_RAD  # just inside the followed cone
            interval = geometry.blocked_interval(probe, cones)
            if interval is not None:
                edge = probe + (interval[1] if side > 0 else interval[0])
                if side * wrap_angle(course - edge) < 0.0:
                    return edge
        interval = geometry.blocked_interval(course, cones)
        if interval is None:
            self._side = 0
            return None
        lo, hi = interval
        if self._side == 0:
            self._side = 1 if hi <= -lo else -1
        return course + (hi if self._side > 0 else lo)
