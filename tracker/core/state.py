"""Plain data types shared by every module: poses, twists, wheel commands, step records.

Frames follow ROS REP-103: world x east, y north, z up; body x forward, y left;
yaw counter-clockwise from world +x, wrapped to [-pi, pi) by :func:`wrap_angle`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

TWO_PI = 2.0 * math.pi


def wrap_angle(angle_rad: float) -> float:
    """Wrap an angle to [-pi, pi). The project's only angle-wrapping function for scalars."""
    return (angle_rad + math.pi) % TWO_PI - math.pi


def wrap_angle_array(angle_rad: np.ndarray) -> np.ndarray:
    """Vectorised :func:`wrap_angle`; returns a new array, never writes into the input."""
    return np.mod(np.asarray(angle_rad, dtype=float) + np.pi, TWO_PI) - np.pi


@dataclass(frozen=True, slots=True)
class Pose2D:
    """Planar pose: position in metres (world frame), yaw in radians CCW from +x."""

    x_m: float
    y_m: float
    theta_rad: float

    def as_array(self) -> np.ndarray:
        return np.array([self.x_m, self.y_m, self.theta_rad])


@dataclass(frozen=True, slots=True)
class Twist2D:
    """Body twist of a unicycle: forward speed (m/s) and yaw rate (rad/s)."""

    v_mps: float
    omega_radps: float


@dataclass(frozen=True, slots=True)
class WheelSpeeds:
    """Wheel angular speeds (rad/s), positive rolls the robot forward."""

    left_radps: float
    right_radps: float


@dataclass(frozen=True, slots=True)
class WheelCommand:
    """What the runner asks of a backend for one control step.

    Both backends take this same wheel-level command: the ideal backend rolls the
    wheels at exactly these speeds; the physics backend tracks them with a PI
    wheel-speed controller producing motor torques.
    """

    robot: WheelSpeeds
    target: WheelSpeeds


@dataclass(frozen=True, slots=True)
class BackendStep:
    """What a backend reports after one control step (or at reset).

    Attributes:
      robot: true robot chassis pose (world).
      target: true target chassis pose (world).
      encoder_left_ticks, encoder_right_ticks: cumulative, quantised encoder counts.
      gyro_z_radps: yaw rate the IMU reports (the ideal world reports the truth).
      slip_left, slip_right: slip ratio per wheel, 0 when rolling, 1 when spinning
        in place (physics only; 0 in the ideal world).
      torque_left_Nm, torque_right_Nm: applied motor torques (nan in the ideal world).
      wheel_speed_left_radps, wheel_speed_right_radps: measured wheel speeds.
      n_physics_steps: physics steps taken for this control step (0 at reset).
      qpos: the full MuJoCo generalised position, for rendering (None in the ideal world).
      lateral_velocity_mps: the robot chassis' sideways velocity (body y, m/s): 0 for a
        differential drive that rolls, non-zero when it skids in a turn (physics only).
      skid_left_mps, skid_right_mps: sideways (body y, + left) velocity of each wheel's
        contact point over the floor, m/s: 0 while the tyre grips, the lateral skid
        when it does not (physics only; 0 in the ideal world).
      sideslip_rad: chassis side-slip angle, the angle from the body's longitudinal
        axis to the velocity of the axle centre, atan2(v_lat, |v_long|) in
        [-pi/2, pi/2], + when sliding left (0 below 5 cm/s, and in the ideal world).
      collided, target_collided: the robot (target) touches an obstacle at the end of
        the step: its footprint overlaps one (ideal world) or MuJoCo has a contact
        between one of its geoms and an obstacle geom (physics).
    """

    robot: Pose2D
    target: Pose2D
    encoder_left_ticks: int
    encoder_right_ticks: int
    gyro_z_radps: float = 0.0
    slip_left: float = 0.0
    slip_right: float = 0.0
    torque_left_Nm: float = math.nan
    torque_right_Nm: float = math.nan
    wheel_speed_left_radps: float = 0.0
    wheel_speed_right_radps: float = 0.0
    n_physics_steps: int = 0
    qpos: np.ndarray | None = None
    lateral_velocity_mps: float = 0.0
    skid_left_mps: float = 0.0
    skid_right_mps: float = 0.0
    sideslip_rad: float = 0.0
    collided: bool = False
    target_collided: bool = False
