"""The one loop: guidance -> wheel command -> backend -> odometry -> sensing -> filter.

The loop is written against :class:`tracker.worlds.backend.Backend` and never asks which
world it drives; a backend declares the extra columns it writes. Every step's numbers go
into a :class:`~tracker.core.recorder.Recorder` (row 0 is the initial state); sinks read
the finished :class:`~tracker.core.run_data.RunResult` from :mod:`tracker.core.run_data`
and cannot change the run.
"""

from __future__ import annotations

import math
import time

import numpy as np
from scipy.stats import chi2

from tracker.core import outcome
from tracker.core.recorder import Recorder
from tracker.core.run_data import BACKENDS, COLUMNS, PHYSICS_COLUMNS, RunResult, compute_metrics
from tracker.core.scenario import Scenario
from tracker.core.state import BackendStep, Pose2D, WheelCommand
from tracker.models import kinematics
from tracker.models import obstacles as geometry
from tracker.models.guidance import Guidance
from tracker.models.maneuvers import TARGET_MARGIN_M, Maneuver, steer_clear
from tracker.models.odometry import DeadReckoning, EncoderOdometry
from tracker.models.sensing import RangeBearingSensor
from tracker.models.wheel_control import twist_to_wheel_speeds
from tracker.worlds import make_backend
from tracker.worlds.backend import Backend, SimulationError, step_world

__all__ = ["BACKENDS", "COLUMNS", "PHYSICS_COLUMNS", "RunResult", "make_backend", "rng_streams",
           "run", "step_world"]


def rng_streams(seed: int) -> dict[str, np.random.Generator]:
    """One generator per stream, derived from the scenario seed (bit-for-bit repeatable)."""
    names = ("maneuver", "sensor", "encoders", "estimator")
    children = np.random.SeedSequence(seed).spawn(len(names))
    return {n: np.random.default_rng(c) for n, c in zip(names, children, strict=True)}


def run(scenario: Scenario, backend: str | Backend = "ideal", *, odometry_hook=None,
        stop=None) -> RunResult:
    """Run one scenario in one world.

    Args:
      scenario: a validated scenario.
      backend: "ideal", "physics", or a backend object following the protocol.
      odometry_hook: an :class:`~tracker.estimation.slip_aware.OdometryNoiseHook` that scales
        the wheel noise the filter assumes; by default the slip-aware one when
        ``odometry.slip_aware`` is on, else none.
      stop: a :class:`~tracker.core.interrupts.StopRequest` checked once a control step;
        when its ``reason`` is set the run ends there as a failed run (``failure`` says
        why) with every step so far in the table.

    Returns:
      A RunResult; on a world that diverged, ``failure`` says why and the table holds every
      step up to it.
    """
    streams = rng_streams(scenario.seed)
    world = (make_backend(scenario, backend, streams["encoders"]) if isinstance(backend, str)
             else backend)
    dt, n_steps = scenario.sim.control_dt_s, scenario.n_control_steps
    r_w, base = world.wheel_radius_m, world.wheelbase_m
    maneuver = Maneuver(scenario.target, dt, streams["maneuver"])
    shapes = geometry.shapes_from_config(scenario.obstacles)
    footprint = geometry.footprint(scenario.robot.wheel_radius_m, scenario.robot.wheelbase_m)
    target_grow_m = footprint.bounding_radius_m + TARGET_MARGIN_M
    guidance = Guidance(scenario.guidance, speed_mps=scenario.robot.speed_mps,
                        max_turn_rate_radps=scenario.robot.max_turn_rate_radps, control_dt_s=dt,
                        obstacles=shapes, footprint_radius_m=footprint.bounding_radius_m)
    sensor = RangeBearingSensor(scenario.sensor, scenario.sensor_every_n_steps, streams["sensor"],
                                shapes)
    encoders = EncoderOdometry(wheel_radius_m=r_w, ticks_per_rev=scenario.odometry.ticks_per_rev)
    hook = odometry_hook if odometry_hook is not None else _default_hook(scenario, r_w, base)

    t_wall0 = time.perf_counter()
    s0 = world.reset()
    estimator = _make_estimator(scenario, s0, streams["estimator"])
    odo = DeadReckoning(estimator.x[:3] if estimator else s0.robot.as_array(),
                        _cartesian_cov(estimator)[:3, :3] if estimator else np.zeros((3, 3)),
                        wheelbase_m=base,
                        k_left_m=scenario.odometry.k_left_m, k_right_m=scenario.odometry.k_right_m,
                        uncertainty=scenario.odometry.uncertainty)
    rec = Recorder(n_steps + 1, dt, world.extra_columns, estimator)
    landmarks = tuple((lm.x_m, lm.y_m) for lm in scenario.estimation.landmarks)
    qpos = [s0.qpos] if s0.qpos is not None else None
    n_physics, failure, captured_at = 0, None, None
    target_twist, step = maneuver.twist(0.0), s0
    if sensor.due(0):
        _observe(0, s0, sensor, landmarks, estimator, rec, hook)
    rec.state(0, s0, odo, target_twist)

    # The loop's constants, read once: a control step of the physics world has ~80 us of
    # MuJoCo, and each lookup through scenario, world or a frozen dataclass costs as much
    # as a line of the arithmetic (issue 12 wants the loop's Python within ~20 us).
    max_wheel = world.max_wheel_speed_radps
    how = (_ON_ESTIMATE if estimator is not None and scenario.estimation.guidance_uses_estimate
           else _SEED_GOAL if scenario.sim.integrator == "seed" else _ON_TRUTH)
    stop_on_collision, stop_on_capture = scenario.sim.stop_on_collision, scenario.sim.stop_on_capture
    capture_radius_m = scenario.sim.capture_radius_m
    # The target's wheel speeds are recomputed only when its twist's floats are other
    # objects than last step's (the same objects are the same bits: a straight or
    # circling target's maneuver hands the same two floats every step).
    target_v = target_omega = target_wheels = None

    for k in range(n_steps):
        if stop is not None and stop.reason is not None:
            failure = f"t = {k * dt:.3f} s: {stop.reason}"
            break
        target_twist = maneuver.twist(k * dt)
        if shapes:
            target_twist = steer_clear(step.target, target_twist, shapes, grow_m=target_grow_m,
                                       control_dt_s=dt)
        twist = _guide(how, guidance, estimator, step, target_twist, rec, k, dt)
        wheels = twist_to_wheel_speeds(twist, wheel_radius_m=r_w, wheelbase_m=base,
                                       max_wheel_speed_radps=max_wheel)
        if target_twist.v_mps is not target_v or target_twist.omega_radps is not target_omega:
            target_v, target_omega = target_twist.v_mps, target_twist.omega_radps
            target_wheels = twist_to_wheel_speeds(target_twist, wheel_radius_m=r_w,
                                                  wheelbase_m=base,
                                                  max_wheel_speed_radps=max_wheel)
        rec.decision(k, twist, wheels, guidance.mode, guidance.c_rad)
        before = step
        try:
            step, d_left, d_right = step_world(world, WheelCommand(wheels, target_wheels), encoders)
        except SimulationError as exc:
            failure = f"t = {(k + 1) * dt:.3f} s: {exc}"
            break
        n_physics += step.n_physics_steps
        odo.advance(d_left, d_right)
        i = k + 1
        if estimator is not None:
            scale = 1.0 if hook is None else hook.k_scale(step, (d_right - d_left) / base / dt)
            rec.k_scale(i, scale)
            estimator.predict(d_left, d_right, scale)
            if not estimator.covariance_finite():
                failure = f"t = {i * dt:.3f} s: the filter's covariance is no longer finite"
        if sensor.due(i):  # (checked here: 4 rows in 5 have no observation at 10 Hz)
            _observe(i, step, sensor, landmarks, estimator, rec, hook)
        rec.state(i, step, odo, target_twist)
        if qpos is not None:
            qpos.append(step.qpos)
        if failure is not None or (stop_on_collision and step.collided):
            break
        if captured_at is None:
            captured_at = _capture_time(before, step, k, capture_radius_m, dt)
            if captured_at is not None and stop_on_capture:
                break

    wall = time.perf_counter() - t_wall0
    table = rec.table()
    table.update(outcome.obstacle_columns(scenario, table))
    extras = _counters(estimator, hook)
    metrics = compute_metrics(scenario, table, captured_at=captured_at, wall_time_s=wall,
                              n_physics_steps=n_physics, chi2_95=float(chi2.ppf(0.95, 2)),
                              extras=extras, has_estimate=estimator is not None,
                              memory=_memory(estimator))
    metrics.update(outcome.outcome_metrics(scenario, table, captured_at=captured_at,
                                           failed=failure is not None, guidance=guidance))
    metrics.update(backend=world.name, failed=failure is not None, failure=failure)
    return RunResult(scenario=scenario, backend=world.name, table=table, metrics=metrics,
                     failure=failure, qpos=np.array(qpos) if qpos else None, extras=extras)


# ---- the loop's parts ------------------------------------------------------------------


def _default_hook(scenario: Scenario, wheel_radius_m: float, wheelbase_m: float):
    if not scenario.odometry.slip_aware:
        return None
    from tracker.estimation import slip_aware

    return slip_aware.build(scenario, wheel_radius_m=wheel_radius_m, wheelbase_m=wheelbase_m)


def _make_estimator(scenario: Scenario, s0: BackendStep, rng: np.random.Generator):
    if not scenario.estimation.enabled:
        return None
    # filterpy: only when filtering
    if scenario.estimation.filter == "ekf":
        from tracker.estimation.ekf import JointEstimator as estimator_class
    else:
        from tracker.estimation.aligned import make_estimator as estimator_class
    est = estimator_class(scenario, s0.robot, s0.target, scenario.target.speed_mps, rng)
    if scenario.estimation.smoother == "map":
        from tracker.estimation.smoother import SmoothingEstimator

        est = SmoothingEstimator(est, scenario)
    return est


def _cartesian_cov(estimator) -> np.ndarray:
    """The filter's covariance in Cartesian coordinates [x, y, theta, target...]: P itself
    for the plain EKF, the first-order map of its own error coordinates' for the
    invariant one."""
    to_cartesian = getattr(estimator, "cartesian_cov", None)
    return estimator.P if to_cartesian is None else to_cartesian()


# How :func:`_guide` steers: on the filter's estimate, on the truth after moving the
# goal first (the seed's order), or on the truth of row k.
_ON_ESTIMATE, _SEED_GOAL, _ON_TRUTH = 0, 1, 2


def _guide(how: int, guidance: Guidance, estimator, step: BackendStep, target_twist,
           rec: Recorder, k: int, dt: float):
    """The twist guidance commands at row k, on the estimate or on the truth."""
    if how == _ON_ESTIMATE:
        x = estimator.x
        robot = Pose2D(float(x[0]), float(x[1]), float(x[2]))
        rng_m, psi = kinematics.line_of_sight(robot, Pose2D(float(x[3]), float(x[4]), 0.0))
        target_vel = estimator.target_velocity()
        p = _cartesian_cov(estimator)
        pos_cov = (float(p[0, 0]), float(p[0, 1]), float(p[1, 1]))  # avoidance grows by it
    else:
        robot, target, pos_cov = step.robot, step.target, None
        if how == _SEED_GOAL:
            # The seed moves the goal first and aims at where it now is.
            target = kinematics.integrate_euler(target, target_twist, dt)
            rng_m, psi = kinematics.line_of_sight(robot, target)
        else:
            rng_m, psi = rec.line_of_sight(k)  # row k already holds the true line of sight
        th_t, v_t = target.theta_rad, target_twist.v_mps
        target_vel = (v_t * math.cos(th_t), v_t * math.sin(th_t))
    return guidance.command(robot_theta_rad=robot.theta_rad, range_m=rng_m, psi_rad=psi,
                            target_vel_mps=target_vel, robot_x_m=robot.x_m,
                            robot_y_m=robot.y_m, robot_pos_cov_m2=pos_cov)


def _observe(i: int, s: BackendStep, sensor: RangeBearingSensor, landmarks, estimator,
             rec: Recorder, hook) -> None:
    """The sensor's observations at row i (target, then landmarks), into the filter; the
    caller has checked that the sensor is due.

    Landmarks are measured with or without a filter, so the sensor's random stream is the
    same either way."""
    obs = sensor.measure(s.robot, s.target.x_m, s.target.y_m)
    if obs is not None:
        if estimator is None:
            rec.observation(i, obs)
        else:
            ok, nis = estimator.update(obs)
            rec.observation(i, obs, nis, ok)
            if hook is not None:
                hook.observe_nis(nis)
    for j, (lx, ly) in enumerate(landmarks):
        lobs = sensor.measure(s.robot, lx, ly, landmark=j)
        if lobs is not None and estimator is not None:
            estimator.update(lobs)


def _capture_time(before: BackendStep, after: BackendStep, k: int, capture_radius_m: float,
                  dt: float) -> float | None:
    """When, within the step from row k (``before``) to k + 1 (``after``), the range first
    fell to the capture radius (the rows' own poses, the same floats the table holds)."""
    r0, g0, r1, g1 = before.robot, before.target, after.robot, after.target
    frac = kinematics.capture_fraction((g0.x_m - r0.x_m, g0.y_m - r0.y_m),
                                       (g1.x_m - r1.x_m, g1.y_m - r1.y_m), capture_radius_m)
    return None if frac is None else (k + frac) * dt


def _memory(estimator) -> dict | None:
    """The filter's model of its errors' memory, per block (tracker.estimation.memory), as
    callables of a window's first row: the verdicts form it only for a mean below the
    dimension."""
    mem = getattr(estimator, "memory", None)
    if mem is None:
        return None
    n = estimator.dim_x
    return {"robot": lambda first_row=0: mem.autocorrelation_times(slice(0, 3), first_row),
            "target": lambda first_row=0: mem.autocorrelation_times(slice(3, n), first_row)}


def _counters(estimator, hook) -> dict:
    """The run's counts for metrics.json: the filter's gate and the hook's triggers."""
    if estimator is None:
        return {}
    out = dict(n_target_accepted=estimator.n_accepted, n_target_rejected=estimator.n_rejected,
               n_target_reinitialised=estimator.n_reinitialised,
               n_landmark_accepted=estimator.n_landmark_accepted,
               n_landmark_rejected=estimator.n_landmark_rejected)
    if getattr(estimator, "n_smoother_solves", None) is not None:
        out.update(n_smoother_solves=estimator.n_smoother_solves,
                   n_smoother_kept=estimator.n_smoother_kept)
    if hook is not None:
        out.update(hook.counters())
    return out
