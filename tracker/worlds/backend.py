"""The backend interface the runner is written against, and the ideal (kinematic) world.

A backend takes one wheel-level command per control step (:class:`WheelCommand`)
for robot and target, advances its world by one control step, and reports truth
and sensors as a :class:`BackendStep`. The runner never asks which backend it has.
The physics world (``tracker.worlds.physics.MujocoBackend``) implements the same protocol.
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np

from tracker.core.scenario import Scenario
from tracker.core.state import BackendStep, Pose2D, WheelCommand, WheelSpeeds
from tracker.models import kinematics
from tracker.models import obstacles as geometry
from tracker.models.odometry import EncoderOdometry
from tracker.models.wheel_control import wheel_speeds_to_twist

#: Obstacles are prisms of this height standing on the floor (the physics world's geoms,
#: the video and the recording draw them so).
OBSTACLE_HEIGHT_M = 0.4


class Backend(Protocol):
    """What the runner needs of a world."""

    name: str
    wheel_radius_m: float
    wheelbase_m: float
    max_wheel_speed_radps: float
    #: The trajectory columns this world adds, each the name of a BackendStep field
    #: (the ideal world: none; the physics world: slip and torques).
    extra_columns: tuple[str, ...]

    def reset(self) -> BackendStep:
        """Put the world at the scenario's initial state and report it."""

    def step(self, command: WheelCommand) -> BackendStep:
        """Advance one control step under ``command``.

        Raises:
          tracker.worlds.backend.SimulationError: the world diverged; the run stops there.
        """


class SimulationError(RuntimeError):
    """The simulated world broke (NaN state, solver warnings): the run cannot go on."""


class EncoderModel:
    """Wheel encoders that see true wheel travel plus Chong-Kleeman noise, in ticks.

    Each step the reported travel of a wheel is its true travel ds plus zero-mean
    Gaussian noise of variance k*|ds| (k in m^2/m), accumulated and quantised to
    ``ticks_per_rev`` counts per revolution. The odometry model assumes exactly this,
    so the ideal world's filter is honest by construction.
    """

    def __init__(self, *, wheel_radius_m: float, ticks_per_rev: int, k_left_m: float,
                 k_right_m: float, rng: np.random.Generator):
        self._metres_per_tick = 2.0 * math.pi * wheel_radius_m / ticks_per_rev
        self._k = (k_left_m, k_right_m)
        self._rng = rng
        self._travel_m = [0.0, 0.0]

    def reset(self) -> None:
        self._travel_m = [0.0, 0.0]

    def advance(self, true_left_m: float, true_right_m: float) -> tuple[int, int]:
        """Add one step's true wheel travel; return cumulative (left, right) ticks."""
        n_left, n_right = self._rng.standard_normal(2).tolist()
        travel, (k_left, k_right) = self._travel_m, self._k
        travel[0] += true_left_m + n_left * math.sqrt(k_left * abs(true_left_m))
        travel[1] += true_right_m + n_right * math.sqrt(k_right * abs(true_right_m))
        per_tick = self._metres_per_tick  # :meth:`ticks`, written out (once a control step)
        return round(travel[0] / per_tick), round(travel[1] / per_tick)

    def ticks(self) -> tuple[int, int]:
        return (round(self._travel_m[0] / self._metres_per_tick),
                round(self._travel_m[1] / self._metres_per_tick))


class IdealBackend:
    """Robot and target as kinematic unicycles whose wheels roll without slip.

    The wheels turn at exactly the commanded speeds (no motor limits, no lag); the
    pose is integrated along the arc (``sim.integrator = "exact"``) or by the seed's
    turn-then-move Euler step (``"seed"``). Obstacles do not stop anything here: a
    footprint (the physics world's, :func:`tracker.models.obstacles.footprint`) that
    overlaps one is reported as a collision, and the runner ends the run.
    """

    name = "ideal"
    extra_columns: tuple[str, ...] = ()

    def __init__(self, scenario: Scenario, encoder_rng: np.random.Generator):
        self._scenario = scenario
        self.wheel_radius_m = scenario.robot.wheel_radius_m
        self.wheelbase_m = scenario.robot.wheelbase_m
        self.max_wheel_speed_radps = math.inf
        self._dt = scenario.sim.control_dt_s
        self._seed_order = scenario.sim.integrator == "seed"
        self._robot_step = (kinematics.integrate_seed if self._seed_order
                            else kinematics.integrate_unicycle)
        self._target_step = (kinematics.integrate_euler if self._seed_order
                             else kinematics.integrate_unicycle)
        self._encoders = EncoderModel(
            wheel_radius_m=self.wheel_radius_m, ticks_per_rev=scenario.odometry.ticks_per_rev,
            k_left_m=scenario.odometry.k_left_m, k_right_m=scenario.odometry.k_right_m,
            rng=encoder_rng)
        self._robot = self._target = None
        self._obstacles = geometry.shapes_from_config(scenario.obstacles)
        self._footprint = geometry.footprint(self.wheel_radius_m, self.wheelbase_m)

    def _touches(self, pose: Pose2D) -> bool:
        fp, shapes = self._footprint, self._obstacles
        if not geometry.may_touch(fp, pose.x_m, pose.y_m, shapes):
            return False
        return bool(geometry.clearance(fp, pose.x_m, pose.y_m, pose.theta_rad, shapes) <= 0.0)

    def reset(self) -> BackendStep:
        r, t = self._scenario.robot, self._scenario.target
        self._robot = Pose2D(r.x_m, r.y_m, r.theta_rad)
        self._target = Pose2D(t.x_m, t.y_m, t.theta_rad)
        self._encoders.reset()
        return BackendStep(robot=self._robot, target=self._target, encoder_left_ticks=0,
                           encoder_right_ticks=0)

    def step(self, command: WheelCommand) -> BackendStep:
        r, b = self.wheel_radius_m, self.wheelbase_m
        twist = wheel_speeds_to_twist(command.robot, wheel_radius_m=r, wheelbase_m=b)
        self._target = self._target_step(
            self._target, wheel_speeds_to_twist(command.target, wheel_radius_m=r, wheelbase_m=b),
            self._dt)
        self._robot = self._robot_step(self._robot, twist, self._dt)
        w: WheelSpeeds = command.robot
        travel = self.wheel_radius_m * self._dt
        left, right = self._encoders.advance(w.left_radps * travel, w.right_radps * travel)
        collided = target_collided = False
        if self._obstacles:
            collided, target_collided = self._touches(self._robot), self._touches(self._target)
        return BackendStep(
            robot=self._robot, target=self._target, encoder_left_ticks=left,
            encoder_right_ticks=right, gyro_z_radps=twist.omega_radps,
            wheel_speed_left_radps=w.left_radps, wheel_speed_right_radps=w.right_radps,
            collided=collided, target_collided=target_collided)


def step_world(world: Backend, command: WheelCommand, encoders: EncoderOdometry
               ) -> tuple[BackendStep, float, float]:
    """One control step of a world and what its encoders say: (report, d_left_m, d_right_m).

    The step every driver of a world shares (the runner's loop and UMBmark's square driver).
    Raises :class:`~tracker.worlds.backend.SimulationError` when the world diverges.
    """
    step = world.step(command)
    d_left, d_right = encoders.travel(step.encoder_left_ticks, step.encoder_right_ticks)
    return step, d_left, d_right
