"""How well the physics robot's tyres roll: encoder-predicted against true motion.

  /work/venv/bin/python bench/tyre_contact.py

Encoder noise off throughout (ticks still quantised), the robot alone on the floor.

1. Hard turning, scenario level: physics_ice_patch with its ice band removed, first
   2 s (the linear law swings the robot round ~120 deg), floor mu 1, 2, 5: dead
   reckoning's heading minus the true heading, and its position error after 4 s.
2. Hard turning, wheel level: 1 m/s straight, then wheel speeds 10 / 30 rad/s for
   2 s: yaw the encoders predict ((dR - dL) / b) against the chassis' true yaw.
3. Turn in place at -6 / +6 rad/s for 4 s: true yaw / encoder-predicted yaw
   (1 = no scrub; below 1 the chassis yaws less than the encoders say).
4. Straight 5 m at 20 rad/s: dead-reckoned / true distance, on mu 1 (0.3 N m), on
   mu 5 (0.6 N m).
5. A 1 s launch at 20 rad/s on ice (mu 0.1, 0.05): mean slip ratio and
   dead-reckoned / true distance.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from tracker.core import runner, scenario
from tracker.core.state import WheelCommand, WheelSpeeds, wrap_angle
from tracker.models.odometry import EncoderOdometry
from tracker.worlds.physics import MujocoBackend

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"
STILL = WheelSpeeds(0.0, 0.0)
NO_NOISE = {"k_left_m": 0.0, "k_right_m": 0.0}
TICKS_PER_REV = scenario.Scenario().odometry.ticks_per_rev  # the scenarios' default


def scenario_turn(mu: float) -> tuple[float, float]:
    sc = scenario.load(SCENARIOS / "physics_ice_patch.toml")
    sc = scenario.with_overrides(sc, {"physics.floor_friction": mu, "odometry.k_left_m": 0.0,
                                      "odometry.k_right_m": 0.0, "duration_s": 4.0},
                                 source="bench")
    sc = dataclasses.replace(sc, physics=dataclasses.replace(sc.physics, patches=()))
    t = runner.run(sc, backend="physics").table
    i2 = int(np.searchsorted(t["t_s"], 2.0))
    head = math.degrees(wrap_angle(t["odo_theta_rad"][i2] - t["robot_theta_rad"][i2]))
    pos = math.hypot(t["odo_x_m"][-1] - t["robot_x_m"][-1], t["odo_y_m"][-1] - t["robot_y_m"][-1])
    return head, pos


def _backend(physics: dict) -> MujocoBackend:
    return MujocoBackend(scenario.from_dict({"physics": physics, "odometry": NO_NOISE}),
                         np.random.default_rng(0))


class _Odo:
    """Encoder-predicted yaw and distance from the cumulative tick counts."""

    def __init__(self, b: MujocoBackend, ticks_per_rev: int):
        self.encoders = EncoderOdometry(wheel_radius_m=b.wheel_radius_m,
                                        ticks_per_rev=ticks_per_rev)
        self.base = b.wheelbase_m
        self.yaw = self.dist = 0.0

    def add(self, step) -> None:
        dl, dr = self.encoders.travel(step.encoder_left_ticks, step.encoder_right_ticks)
        self.yaw += (dr - dl) / self.base
        self.dist += 0.5 * (dl + dr)


def _run(b: MujocoBackend, wheels: WheelSpeeds, n: int, odo: _Odo | None = None):
    steps = []
    for _ in range(n):
        s = b.step(WheelCommand(robot=wheels, target=STILL))
        steps.append(s)
        if odo is not None:
            odo.add(s)
    return steps


def wheel_turn(mu: float) -> tuple[float, float]:
    b = _backend({"floor_friction": mu})
    b.reset()
    steps = _run(b, WheelSpeeds(20.0, 20.0), 50)
    odo = _Odo(b, TICKS_PER_REV)
    odo.add(steps[-1])
    odo.yaw = odo.dist = 0.0
    true, prev = 0.0, steps[-1].robot.theta_rad
    for s in _run(b, WheelSpeeds(10.0, 30.0), 100):
        odo.add(s)
        true += wrap_angle(s.robot.theta_rad - prev)
        prev = s.robot.theta_rad
    return math.degrees(odo.yaw), math.degrees(true)


def spin(mu: float) -> float:
    b = _backend({"floor_friction": mu})
    prev = b.reset().robot.theta_rad
    odo, true = _Odo(b, TICKS_PER_REV), 0.0
    for s in _run(b, WheelSpeeds(-6.0, 6.0), 200):
        odo.add(s)
        true += wrap_angle(s.robot.theta_rad - prev)
        prev = s.robot.theta_rad
    return true / odo.yaw


def straight(mu: float, torque: float) -> float:
    b = _backend({"floor_friction": mu, "motor_torque_limit_Nm": torque})
    s0 = b.reset()
    odo, s = _Odo(b, TICKS_PER_REV), s0
    while math.hypot(s.robot.x_m - s0.robot.x_m, s.robot.y_m - s0.robot.y_m) < 5.0:
        s = _run(b, WheelSpeeds(20.0, 20.0), 1, odo)[0]
    return odo.dist / math.hypot(s.robot.x_m - s0.robot.x_m, s.robot.y_m - s0.robot.y_m)


def ice(mu: float) -> tuple[float, float]:
    b = _backend({"floor_friction": mu})
    s0 = b.reset()
    odo = _Odo(b, TICKS_PER_REV)
    steps = _run(b, WheelSpeeds(20.0, 20.0), 50, odo)
    slip = float(np.mean([0.5 * (s.slip_left + s.slip_right) for s in steps]))
    return slip, odo.dist / (steps[-1].robot.x_m - s0.robot.x_m)


def main() -> None:
    print("1. physics_ice_patch without its ice band, encoder noise off")
    for mu in (1.0, 2.0, 5.0):
        head, pos = scenario_turn(mu)
        print(f"   mu {mu:g}: odometry heading - true at 2 s {head:+7.2f} deg, "
              f"position error at 4 s {pos:.3f} m")
    print("2. 2 s at wheel speeds 10 / 30 rad/s after a 1 m/s launch")
    for mu in (1.0, 2.0, 5.0):
        enc, true = wheel_turn(mu)
        print(f"   mu {mu:g}: encoder yaw {enc:7.2f} deg, true yaw {true:7.2f} deg, "
              f"error {true - enc:+6.2f} deg")
    print("3. turn in place, -6 / +6 rad/s for 4 s: true yaw / encoder yaw")
    for mu in (1.0, 2.0, 5.0):
        print(f"   mu {mu:g}: {spin(mu):.4f}")
    print("4. straight 5 m at 20 rad/s: dead-reckoned / true distance")
    for mu, torque in ((1.0, 0.3), (1.0, 0.6), (5.0, 0.6)):
        print(f"   mu {mu:g}, {torque:g} N m: {straight(mu, torque):.4f}")
    print("5. 1 s launch at 20 rad/s on ice")
    for mu in (0.1, 0.05):
        slip, ratio = ice(mu)
        print(f"   mu {mu:g}: mean slip {slip:.3f}, dead-reckoned / true distance {ratio:.2f}")


if __name__ == "__main__":
    main()
