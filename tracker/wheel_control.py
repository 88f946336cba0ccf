"""From a body twist to wheel-speed targets (and, in the physics world, to torques).

Differential drive with wheel radius r and wheelbase b:
  omega_R = (v + omega b/2) / r,  omega_L = (v - omega b/2) / r,
  v = r (omega_R + omega_L) / 2,  omega = r (omega_R - omega_L) / b.
"""

from __future__ import annotations

import math

from tracker.state import Twist2D, WheelSpeeds


def twist_to_wheel_speeds(twist: Twist2D, *, wheel_radius_m: float, wheelbase_m: float,
                          max_wheel_speed_radps: float = math.inf) -> WheelSpeeds:
    """Wheel speeds (rad/s) that realise a body twist, saturated to +/- max.

    When a wheel would exceed the limit, both are scaled down together so the turn
    radius is kept and only the speed along the path is lost.
    """
    half = 0.5 * twist.omega_radps * wheelbase_m
    right = (twist.v_mps + half) / wheel_radius_m
    left = (twist.v_mps - half) / wheel_radius_m
    peak = max(abs(left), abs(right))
    if peak > max_wheel_speed_radps:
        scale = max_wheel_speed_radps / peak
        left *= scale
        right *= scale
    return WheelSpeeds(left, right)


def wheel_speeds_to_twist(wheels: WheelSpeeds, *, wheel_radius_m: float,
                          wheelbase_m: float) -> Twist2D:
    """Body twist of a differential drive rolling without slip at these wheel speeds."""
    return Twist2D(
        0.5 * wheel_radius_m * (wheels.right_radps + wheels.left_radps),
        wheel_radius_m * (wheels.right_radps - wheels.left_radps) / wheelbase_m,
    )
