"""Unicycle kinematics and line-of-sight geometry (plain functions, no state).

Unicycle: x' = v cos(theta), y' = v sin(theta), theta' = omega.
"""

from __future__ import annotations

import math

import numpy as np

from tracker.core.state import Pose2D, Twist2D, wrap_angle

_SMALL_TURN_RAD = 1e-9


def integrate_unicycle(pose_world: Pose2D, twist_body: Twist2D, duration_s: float) -> Pose2D:
    """Advance a pose under a constant body twist, exactly (along the arc).

    Args:
      pose_world: x, y in metres (world, REP-103), yaw in radians CCW from +x.
      twist_body: forward speed (m/s) and yaw rate (rad/s).
      duration_s: step length, > 0.

    Raises:
      ValueError: if duration_s <= 0.
    """
    if duration_s <= 0.0:
        raise ValueError(f"duration_s must be > 0, got {duration_s}")
    v, w = twist_body.v_mps, twist_body.omega_radps
    th = pose_world.theta_rad
    dth = w * duration_s
    if abs(dth) < _SMALL_TURN_RAD:
        # Straight line; the chord formula below is 0/0 here.
        ds = v * duration_s
        thm = th + 0.5 * dth
        return Pose2D(pose_world.x_m + ds * math.cos(thm), pose_world.y_m + ds * math.sin(thm),
                      wrap_angle(th + dth))
    # Chord of the arc: length 2 (v/w) sin(dth/2) along the mid heading. (The same
    # as the difference-of-sines form, without its cancellation at small turns.)
    chord = 2.0 * (v / w) * math.sin(0.5 * dth)
    thm = th + 0.5 * dth
    return Pose2D(pose_world.x_m + chord * math.cos(thm), pose_world.y_m + chord * math.sin(thm),
                  wrap_angle(th + dth))


def integrate_seed(pose_world: Pose2D, twist_body: Twist2D, duration_s: float) -> Pose2D:
    """The seed thesis's update: turn first, then move v*h along the new heading.

    With omega = (theta_cmd - theta)/h this sets the heading instantly to theta_cmd
    and moves the robot v*h along it, as the seed's MATLAB loop does.
    """
    return Pose2D(*_seed_move(pose_world.x_m, pose_world.y_m, pose_world.theta_rad,
                              twist_body.v_mps * duration_s, twist_body.omega_radps * duration_s))


def _seed_move(x: float, y: float, theta: float, ds: float, dth: float
               ) -> tuple[float, float, float]:
    th = theta + dth
    return x + ds * math.cos(th), y + ds * math.sin(th), wrap_angle(th)


def seed_step(pose: np.ndarray, u: np.ndarray) -> np.ndarray:
    """:func:`integrate_seed` by increments: turn by ``u[1]`` (rad), then move ``u[0]`` (m).

    Args:
      pose: (3,) [x_m, y_m, theta_rad]. Not modified.
      u: (2,) [distance_m, turn_rad].

    Returns:
      A new (3,) pose.
    """
    return np.array(_seed_move(pose[0], pose[1], pose[2], u[0], u[1]))


def seed_step_jacobians(pose: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """d seed_step / d pose (3x3) and d seed_step / d u (3x2)."""
    th = pose[2] + u[1]
    c, s = math.cos(th), math.sin(th)
    fx = np.array([[1.0, 0.0, -u[0] * s], [0.0, 1.0, u[0] * c], [0.0, 0.0, 1.0]])
    fu = np.array([[c, -u[0] * s], [s, u[0] * c], [0.0, 1.0]])
    return fx, fu


def integrate_euler(pose_world: Pose2D, twist_body: Twist2D, duration_s: float) -> Pose2D:
    """Explicit Euler: move along the old heading, then turn (the seed's goal update)."""
    th = pose_world.theta_rad
    ds = twist_body.v_mps * duration_s
    return Pose2D(pose_world.x_m + ds * math.cos(th), pose_world.y_m + ds * math.sin(th),
                  wrap_angle(th + twist_body.omega_radps * duration_s))


def line_of_sight(robot: Pose2D, target: Pose2D) -> tuple[float, float]:
    """Range (m) and world-frame line-of-sight angle psi (rad) from robot to target."""
    dx = target.x_m - robot.x_m
    dy = target.y_m - robot.y_m
    return math.hypot(dx, dy), math.atan2(dy, dx)


def los_rate(range_m: float, psi_rad: float, robot_vel: tuple[float, float],
             target_vel: tuple[float, float]) -> float:
    """d(psi)/dt (rad/s) from the relative velocity (world-frame velocity vectors, m/s).

    r psi' = (vT - vR) . (-sin psi, cos psi).
    """
    if range_m <= 0.0:
        return 0.0
    rvx = target_vel[0] - robot_vel[0]
    rvy = target_vel[1] - robot_vel[1]
    return (-rvx * math.sin(psi_rad) + rvy * math.cos(psi_rad)) / range_m


def capture_fraction(rel0: tuple[float, float], rel1: tuple[float, float],
                     radius_m: float) -> float | None:
    """First fraction s in (0, 1] of a step at which the range reaches ``radius_m``.

    The relative position target - robot is taken to move on a straight line from
    ``rel0`` to ``rel1`` over the step, so a robot that passes through the capture
    circle between two control steps is still caught (and the capture time is not
    rounded up to the step). None if the range stays above the radius.
    """
    x0, y0 = rel0
    dx, dy = rel1[0] - x0, rel1[1] - y0
    c = x0 * x0 + y0 * y0 - radius_m * radius_m
    if c <= 0.0:
        return 0.0
    a = dx * dx + dy * dy
    if a == 0.0:
        return None
    b = 2.0 * (x0 * dx + y0 * dy)
    disc = b * b - 4.0 * a * c
    if disc < 0.0:
        return None
    s = (-b - math.sqrt(disc)) / (2.0 * a)
    return s if 0.0 < s <= 1.0 else None
