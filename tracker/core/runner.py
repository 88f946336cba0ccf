"""The one loop: guidance -> wheel command -> backend -> odometry -> sensing -> EKF.

The loop is written against :class:`tracker.worlds.backend.Backend` and never asks which
world it drives. Every step's numbers go into a column table (row 0 is the initial
state); sinks (report, video, rerun) read the finished :class:`RunResult` and
cannot change the run.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.stats import chi2

from tracker.core import slip
from tracker.core.scenario import Scenario
from tracker.core.state import BackendStep, Pose2D, WheelCommand, wrap_angle_array
from tracker.models import kinematics, odometry, se2
from tracker.models.guidance import Guidance
from tracker.models.maneuvers import Maneuver
from tracker.models.sensing import RangeBearingSensor
from tracker.models.wheel_control import twist_to_wheel_speeds
from tracker.worlds.backend import Backend, IdealBackend, SimulationError

BACKENDS = ("ideal", "physics")

#: trajectory.csv columns, in order (the contract's, then extensions).
COLUMNS = (
    "t_s", "robot_x_m", "robot_y_m", "robot_theta_rad",
    "target_x_m", "target_y_m", "target_theta_rad",
    "est_robot_x_m", "est_robot_y_m", "est_robot_theta_rad",
    "est_target_x_m", "est_target_y_m",
    "est_robot_cov_xx_m2", "est_robot_cov_xy_m2", "est_robot_cov_yy_m2",
    "odo_x_m", "odo_y_m", "odo_theta_rad",
    "range_m", "los_rad", "cmd_v_mps", "cmd_omega_radps",
    # extensions
    "est_target_vx_mps", "est_target_vy_mps",
    "est_target_cov_xx_m2", "est_target_cov_xy_m2", "est_target_cov_yy_m2",
    "est_robot_cov_thth_rad2",
    "odo_cov_xx_m2", "odo_cov_xy_m2", "odo_cov_yy_m2",
    "meas_range_m", "meas_bearing_rad", "gate_accepted",
    "nees_robot", "nees_target", "nis",
    "cmd_wheel_left_radps", "cmd_wheel_right_radps",
    "wheel_speed_left_radps", "wheel_speed_right_radps", "gyro_z_radps",
    "encoder_left_ticks", "encoder_right_ticks",
    "odo_k_scale",  # the wheel-noise multiplier the EKF used at this step (k_scale_fn)
    # the rest of the dead-reckoning covariance, in the coordinates odometry.uncertainty
    # names (Cartesian for chong_kleeman, body exponential coordinates for se2)
    "odo_cov_xt_mrad", "odo_cov_yt_mrad", "odo_cov_tt_rad2",
)
PHYSICS_COLUMNS = ("slip_left", "slip_right", "torque_left_Nm", "torque_right_Nm",
                   "skid_left_mps", "skid_right_mps", "sideslip_rad")


@dataclass
class RunResult:
    """Everything one run produced. ``table`` holds one array per column, rows = steps + 1."""

    scenario: Scenario
    backend: str
    table: dict[str, np.ndarray]
    metrics: dict
    failure: str | None = None
    qpos: np.ndarray | None = None
    extras: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.failure is None


def rng_streams(seed: int) -> dict[str, np.random.Generator]:
    """One generator per stream, derived from the scenario seed (bit-for-bit repeatable)."""
    names = ("maneuver", "sensor", "encoders", "estimator")
    children = np.random.SeedSequence(seed).spawn(len(names))
    return {n: np.random.default_rng(c) for n, c in zip(names, children, strict=True)}


def make_backend(scenario: Scenario, name: str, encoder_rng: np.random.Generator) -> Backend:
    if name == "ideal":
        return IdealBackend(scenario, encoder_rng)
    if name == "physics":
        from tracker.worlds.physics import MujocoBackend  # imports mujoco: only when asked for

        return MujocoBackend(scenario, encoder_rng)
    raise ValueError(f"backend must be one of {BACKENDS}, got {name!r}")


class _Table:
    """Preallocated columns; rows are written in place, trimmed at the end."""

    def __init__(self, columns: tuple[str, ...], n_rows: int):
        self.cols = {c: np.full(n_rows, np.nan) for c in columns}
        self.n = 0

    def trimmed(self) -> dict[str, np.ndarray]:
        return {c: v[: self.n].copy() for c, v in self.cols.items()}


def run(scenario: Scenario, backend: str | Backend = "ideal", *,
        k_scale_fn=None) -> RunResult:
    """Run one scenario in one world.

    Args:
      scenario: a validated scenario.
      backend: "ideal", "physics", or a backend object following the protocol.
      k_scale_fn: optional slip-aware odometry hook, called each step as
        ``k_scale_fn(step: BackendStep, odo_omega_radps) -> float`` to inflate the
        wheel-noise variance the filter assumes (1.0 = the nominal model).

    Returns:
      A RunResult; on a world that diverged, ``failure`` says why and the table
      holds every step up to it.
    """
    streams = rng_streams(scenario.seed)
    world = (make_backend(scenario, backend, streams["encoders"]) if isinstance(backend, str)
             else backend)
    physics = world.name != "ideal"
    columns = COLUMNS + (PHYSICS_COLUMNS if physics else ())
    n_steps = scenario.n_control_steps
    tab = _Table(columns, n_steps + 1)
    cols = tab.cols
    dt = scenario.sim.control_dt_s
    seed_order = scenario.sim.integrator == "seed"
    est_cfg = scenario.estimation
    r_w, base = world.wheel_radius_m, world.wheelbase_m
    ticks_per_rev = scenario.odometry.ticks_per_rev
    metres_per_tick = odometry.ticks_to_travel_m(1, wheel_radius_m=r_w,
                                                 ticks_per_rev=ticks_per_rev)
    k_left, k_right = scenario.odometry.k_left_m, scenario.odometry.k_right_m
    odo_se2 = scenario.odometry.uncertainty == "se2"
    odo_propagate = se2.propagate if odo_se2 else odometry.propagate

    maneuver = Maneuver(scenario.target, dt, streams["maneuver"])
    guidance = Guidance(scenario.guidance, speed_mps=scenario.robot.speed_mps,
                        max_turn_rate_radps=scenario.robot.max_turn_rate_radps,
                        control_dt_s=dt)
    sensor = RangeBearingSensor(scenario.sensor, scenario.sensor_every_n_steps,
                                streams["sensor"])
    landmarks = [(lm.x_m, lm.y_m) for lm in est_cfg.landmarks]
    if k_scale_fn is None and scenario.odometry.slip_aware:
        from tracker.estimation import slip_aware  # odometry.slip_aware = true: the built-in hook

        k_scale_fn = slip_aware.build(scenario, wheel_radius_m=r_w, wheelbase_m=base)
    nis_fn = getattr(k_scale_fn, "observe_nis", None)  # a hook may also watch target NIS

    t_wall0 = time.perf_counter()
    s0 = world.reset()
    estimator = None
    if est_cfg.enabled:
        from tracker.estimation.ekf import JointEstimator  # filterpy: only when filtering

        estimator = JointEstimator(scenario, s0.robot, s0.target, scenario.target.speed_mps,
                                   streams["estimator"])
    odo_pose = np.array([s0.robot.x_m, s0.robot.y_m, s0.robot.theta_rad])
    odo_cov = np.zeros((3, 3))
    if estimator is not None:
        odo_cov[:] = estimator.P[:3, :3]
        odo_pose = estimator.x[:3].copy()
        if odo_se2:
            odo_cov = se2.cartesian_to_body_cov(odo_pose, odo_cov)

    chi2_95 = float(chi2.ppf(0.95, 2))
    capture_radius = scenario.sim.capture_radius_m
    qpos_rows = [] if s0.qpos is not None else None
    n_physics = 0
    failure = None
    captured_at = None
    target_twist = maneuver.twist(0.0)
    step = s0
    last_ticks = (0, 0)

    # NEES is solved for all rows at once after the loop (a batched solve gives the
    # same bits as one solve per row, at a fraction of the per-call cost).
    if estimator is not None:
        err_rows = np.empty((n_steps + 1, estimator.dim_x))
        p_robot_rows = np.empty((n_steps + 1, 3, 3))
        p_target_rows = np.empty((n_steps + 1, estimator.dim_x - 3, estimator.dim_x - 3))

    def record(i: int, s: BackendStep, target_twist_now) -> None:
        c = cols
        r, g = s.robot, s.target
        c["t_s"][i] = i * dt
        c["robot_x_m"][i], c["robot_y_m"][i], c["robot_theta_rad"][i] = r.x_m, r.y_m, r.theta_rad
        c["target_x_m"][i], c["target_y_m"][i], c["target_theta_rad"][i] = (
            g.x_m, g.y_m, g.theta_rad)
        rng_m, psi = kinematics.line_of_sight(r, g)
        c["range_m"][i], c["los_rad"][i] = rng_m, psi
        # (element by element: unpacking a numpy array costs ten times as much)
        c["odo_x_m"][i], c["odo_y_m"][i], c["odo_theta_rad"][i] = (
            odo_pose[0], odo_pose[1], odo_pose[2])
        c["odo_cov_xx_m2"][i], c["odo_cov_xy_m2"][i], c["odo_cov_yy_m2"][i] = (
            odo_cov[0, 0], odo_cov[0, 1], odo_cov[1, 1])
        c["odo_cov_xt_mrad"][i], c["odo_cov_yt_mrad"][i], c["odo_cov_tt_rad2"][i] = (
            odo_cov[0, 2], odo_cov[1, 2], odo_cov[2, 2])
        c["wheel_speed_left_radps"][i] = s.wheel_speed_left_radps
        c["wheel_speed_right_radps"][i] = s.wheel_speed_right_radps
        c["gyro_z_radps"][i] = s.gyro_z_radps
        c["encoder_left_ticks"][i] = s.encoder_left_ticks
        c["encoder_right_ticks"][i] = s.encoder_right_ticks
        if physics:
            c["slip_left"][i], c["slip_right"][i] = s.slip_left, s.slip_right
            c["torque_left_Nm"][i], c["torque_right_Nm"][i] = s.torque_left_Nm, s.torque_right_Nm
            c["skid_left_mps"][i], c["skid_right_mps"][i] = s.skid_left_mps, s.skid_right_mps
            c["sideslip_rad"][i] = s.sideslip_rad
        if estimator is not None:
            x, p = estimator.x, estimator.P
            c["est_robot_x_m"][i], c["est_robot_y_m"][i], c["est_robot_theta_rad"][i] = (
                x[0], x[1], x[2])
            c["est_target_x_m"][i], c["est_target_y_m"][i] = x[3], x[4]
            vx, vy = estimator.target_velocity()
            c["est_target_vx_mps"][i], c["est_target_vy_mps"][i] = vx, vy
            c["est_robot_cov_xx_m2"][i], c["est_robot_cov_xy_m2"][i] = p[0, 0], p[0, 1]
            c["est_robot_cov_yy_m2"][i], c["est_robot_cov_thth_rad2"][i] = p[1, 1], p[2, 2]
            c["est_target_cov_xx_m2"][i], c["est_target_cov_xy_m2"][i] = p[3, 3], p[3, 4]
            c["est_target_cov_yy_m2"][i] = p[4, 4]
            truth = estimator.target_truth_vector(g, target_twist_now.v_mps,
                                                  target_twist_now.omega_radps)
            err_rows[i] = estimator.errors(r, truth)
            p_robot_rows[i] = p[:3, :3]
            p_target_rows[i] = p[3:, 3:]
        else:
            c["est_robot_x_m"][i], c["est_robot_y_m"][i], c["est_robot_theta_rad"][i] = odo_pose
            c["est_robot_cov_xx_m2"][i], c["est_robot_cov_xy_m2"][i] = odo_cov[0, 0], odo_cov[0, 1]
            c["est_robot_cov_yy_m2"][i] = odo_cov[1, 1]
            c["est_robot_cov_thth_rad2"][i] = odo_cov[2, 2]

    def observe(i: int, s: BackendStep) -> None:
        if not sensor.due(i):
            return
        obs = sensor.measure(s.robot, s.target.x_m, s.target.y_m)
        if obs is not None:
            cols["meas_range_m"][i], cols["meas_bearing_rad"][i] = obs.range_m, obs.bearing_rad
            if estimator is not None:
                ok, nis = estimator.update(obs)
                cols["nis"][i] = nis
                if nis_fn is not None:
                    nis_fn(nis)
                cols["gate_accepted"][i] = 1.0 if ok else 0.0
        for j, (lx, ly) in enumerate(landmarks):
            lobs = sensor.measure(s.robot, lx, ly, landmark=j)
            if lobs is not None and estimator is not None:
                estimator.update(lobs)

    observe(0, s0)
    record(0, s0, target_twist)
    tab.n = 1
    if qpos_rows is not None:
        qpos_rows.append(s0.qpos)

    for k in range(n_steps):
        t = k * dt
        # -- guidance on truth or on the estimate
        target_twist = maneuver.twist(t)
        if estimator is not None and est_cfg.guidance_uses_estimate:
            x = estimator.x
            g_robot = Pose2D(float(x[0]), float(x[1]), float(x[2]))
            g_target = Pose2D(float(x[3]), float(x[4]), 0.0)
            g_target_vel = estimator.target_velocity()
        else:
            g_robot, g_target = step.robot, step.target
            if seed_order:
                # The seed moves the goal first and aims at where it now is.
                g_target = kinematics.integrate_euler(g_target, target_twist, dt)
            th_t = g_target.theta_rad
            g_target_vel = (target_twist.v_mps * math.cos(th_t),
                            target_twist.v_mps * math.sin(th_t))
        if g_target is step.target:
            # Guidance on truth: row k already holds this line of sight.
            rng_m, psi = float(cols["range_m"][k]), float(cols["los_rad"][k])
        else:
            rng_m, psi = kinematics.line_of_sight(g_robot, g_target)
        twist = guidance.command(robot_theta_rad=g_robot.theta_rad, range_m=rng_m,
                                 psi_rad=psi, target_vel_mps=g_target_vel)
        wheels = twist_to_wheel_speeds(twist, wheel_radius_m=r_w, wheelbase_m=base,
                                       max_wheel_speed_radps=world.max_wheel_speed_radps)
        target_wheels = twist_to_wheel_speeds(
            target_twist, wheel_radius_m=r_w, wheelbase_m=base,
            max_wheel_speed_radps=world.max_wheel_speed_radps)
        i_prev = k
        cols["cmd_v_mps"][i_prev], cols["cmd_omega_radps"][i_prev] = twist.v_mps, twist.omega_radps
        cols["cmd_wheel_left_radps"][i_prev] = wheels.left_radps
        cols["cmd_wheel_right_radps"][i_prev] = wheels.right_radps

        # -- the world
        try:
            step = world.step(WheelCommand(robot=wheels, target=target_wheels))
        except SimulationError as exc:
            failure = f"t = {(k + 1) * dt:.3f} s: {exc}"
            break
        n_physics += step.n_physics_steps

        # -- odometry from the encoder counts alone
        d_left = (step.encoder_left_ticks - last_ticks[0]) * metres_per_tick
        d_right = (step.encoder_right_ticks - last_ticks[1]) * metres_per_tick
        last_ticks = (step.encoder_left_ticks, step.encoder_right_ticks)
        odo_pose, odo_cov = odo_propagate(odo_pose, odo_cov, d_left, d_right,
                                          wheelbase_m=base, k_left_m=k_left,
                                          k_right_m=k_right)
        i = k + 1
        if estimator is not None:
            scale = 1.0
            if k_scale_fn is not None:
                scale = k_scale_fn(step, (d_right - d_left) / base / dt)
            cols["odo_k_scale"][k + 1] = scale
            estimator.predict(d_left, d_right, scale)
            if not np.isfinite(estimator.P).all():
                failure = f"t = {i * dt:.3f} s: the filter's covariance is no longer finite"
        observe(i, step)
        record(i, step, target_twist)
        tab.n = i + 1
        if qpos_rows is not None:
            qpos_rows.append(step.qpos)
        if failure is not None:
            break
        if captured_at is None:
            frac = kinematics.capture_fraction(
                (cols["target_x_m"][k] - cols["robot_x_m"][k],
                 cols["target_y_m"][k] - cols["robot_y_m"][k]),
                (cols["target_x_m"][i] - cols["robot_x_m"][i],
                 cols["target_y_m"][i] - cols["robot_y_m"][i]),
                capture_radius)
            if frac is not None:
                captured_at = (k + frac) * dt
                if scenario.sim.stop_on_capture:
                    break

    if estimator is not None:
        n = tab.n
        cols["nees_robot"][:n] = _batched_nees(err_rows[:n, :3], p_robot_rows[:n])
        cols["nees_target"][:n] = _batched_nees(err_rows[:n, 3:], p_target_rows[:n])
    wall = time.perf_counter() - t_wall0
    table = tab.trimmed()
    extras = {}
    if estimator is not None:
        extras.update(n_target_accepted=estimator.n_accepted,
                      n_target_rejected=estimator.n_rejected,
                      n_target_reinitialised=estimator.n_reinitialised,
                      n_landmark_accepted=estimator.n_landmark_accepted,
                      n_landmark_rejected=estimator.n_landmark_rejected)
        if hasattr(k_scale_fn, "n_gyro_steps"):
            extras.update(slip_aware_gyro_steps=k_scale_fn.n_gyro_steps,
                          slip_aware_innovation_steps=k_scale_fn.n_innovation_steps)
    metrics = compute_metrics(scenario, table, captured_at=captured_at, wall_time_s=wall,
                              n_physics_steps=n_physics, chi2_95=chi2_95, extras=extras,
                              has_estimate=estimator is not None)
    metrics["backend"] = world.name
    metrics["failed"] = failure is not None
    metrics["failure"] = failure
    qpos = np.array(qpos_rows) if qpos_rows else None
    return RunResult(scenario=scenario, backend=world.name, table=table, metrics=metrics,
                     failure=failure, qpos=qpos, extras=extras)


def _batched_nees(errors: np.ndarray, covs: np.ndarray) -> np.ndarray:
    """e^T P^-1 e per row: errors (n, d), covs (n, d, d) -> (n,)."""
    sol = np.linalg.solve(covs, errors[:, :, None])
    return (errors[:, None, :] @ sol)[:, 0, 0]


def _min_range_between_steps(table: dict[str, np.ndarray]) -> float:
    """Closest approach, with the relative position moving linearly within each step
    (so a pass between two rows counts, as it does for capture)."""
    rx = table["target_x_m"] - table["robot_x_m"]
    ry = table["target_y_m"] - table["robot_y_m"]
    best = float(np.min(np.hypot(rx, ry)))
    if rx.size < 2:
        return best
    dx, dy = np.diff(rx), np.diff(ry)
    a = dx * dx + dy * dy
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.clip(-(rx[:-1] * dx + ry[:-1] * dy) / a, 0.0, 1.0)
    s = np.where(a > 0, s, 0.0)
    inner = np.hypot(rx[:-1] + s * dx, ry[:-1] + s * dy)
    return float(min(best, np.nanmin(inner)))


def _ellipse_coverage(table: dict[str, np.ndarray], who: str, ex: np.ndarray, ey: np.ndarray,
                      chi2_95: float) -> float | None:
    """Share of steps whose true position (error ex, ey) lies in the 95 % ellipse of
    ``est_{who}_cov_*``; None when no step has a positive-definite covariance."""
    sxx, sxy, syy = (table[f"est_{who}_cov_xx_m2"], table[f"est_{who}_cov_xy_m2"],
                     table[f"est_{who}_cov_yy_m2"])
    det = sxx * syy - sxy**2
    valid = det > 0
    if not np.any(valid):
        return None
    d2 = (syy * ex**2 - 2 * sxy * ex * ey + sxx * ey**2)[valid] / det[valid]
    return float(np.mean(d2 <= chi2_95))


def dead_reckoning_mahalanobis2(table: dict[str, np.ndarray], uncertainty: str) -> np.ndarray:
    """Per row, the true pose's squared Mahalanobis distance in the dead-reckoning model.

    chong_kleeman: e = truth - odo (heading wrapped), e^T P^-1 e; se2: xi =
    log(X_odo^-1 X_true), xi^T Sigma^-1 xi (tracker.models.se2). NaN where the
    covariance is not positive definite (e.g. row 0 without an estimator prior).
    """
    truth = np.stack([table["robot_x_m"], table["robot_y_m"], table["robot_theta_rad"]], 1)
    odo = np.stack([table["odo_x_m"], table["odo_y_m"], table["odo_theta_rad"]], 1)
    if uncertainty == "se2":
        err = se2.body_error(odo, truth)
    else:
        err = truth - odo
        err[:, 2] = wrap_angle_array(err[:, 2])
    xx, xy, xt = table["odo_cov_xx_m2"], table["odo_cov_xy_m2"], table["odo_cov_xt_mrad"]
    yy, yt, tt = table["odo_cov_yy_m2"], table["odo_cov_yt_mrad"], table["odo_cov_tt_rad2"]
    cov = np.stack([np.stack([xx, xy, xt], 1), np.stack([xy, yy, yt], 1),
                    np.stack([xt, yt, tt], 1)], 1)
    out = np.full(err.shape[0], np.nan)
    ok = np.all(np.isfinite(cov.reshape(-1, 9)), axis=1) & np.all(np.isfinite(err), axis=1)
    if np.any(ok):
        lam, vec = np.linalg.eigh(cov[ok])
        pd = lam[:, 0] > 1e-12 * np.maximum(lam[:, -1], 1e-300)
        proj = np.einsum("nij,ni->nj", vec, err[ok])  # error along the eigenvectors
        with np.errstate(divide="ignore", invalid="ignore"):
            d2 = np.sum(proj**2 / lam, axis=1)
        out[np.flatnonzero(ok)[pd]] = d2[pd]
    return out


def _nanmean_or_none(values: np.ndarray) -> float | None:
    finite = values[np.isfinite(values)]
    return float(finite.mean()) if finite.size else None


def compute_metrics(scenario: Scenario, table: dict[str, np.ndarray], *,
                    captured_at: float | None, wall_time_s: float, n_physics_steps: int,
                    chi2_95: float, extras: dict, has_estimate: bool) -> dict:
    """metrics.json: the contract's keys, then extensions."""
    n_rows = table["t_s"].size
    rx, ry = table["robot_x_m"], table["robot_y_m"]
    path = float(np.sum(np.hypot(np.diff(rx), np.diff(ry)))) if n_rows > 1 else 0.0
    sim_time = (n_rows - 1) * scenario.sim.control_dt_s
    odo_err = float(math.hypot(table["odo_x_m"][-1] - rx[-1], table["odo_y_m"][-1] - ry[-1]))
    m: dict = {
        "captured": captured_at is not None,
        "capture_time_s": captured_at,
        "min_range_m": _min_range_between_steps(table),
        "final_range_m": float(table["range_m"][-1]),
        "path_length_m": path,
        "robot_pos_rmse_m": None,
        "target_pos_rmse_m": None,
        "odometry_final_error_m": odo_err,
        "nees_robot_mean": None,
        "nis_mean": None,
        "ellipse95_coverage_robot": None,
        "n_control_steps": n_rows - 1,
        "n_physics_steps": int(n_physics_steps),
        "loop_wall_time_s": wall_time_s,
        "realtime_factor": sim_time / wall_time_s if wall_time_s > 0 else None,
        "sim_time_s": sim_time,
    }
    ex, ey = table["est_robot_x_m"] - rx, table["est_robot_y_m"] - ry
    m["robot_pos_rmse_m"] = float(np.sqrt(np.mean(ex**2 + ey**2)))
    m["robot_heading_rmse_rad"] = float(np.sqrt(np.mean(
        wrap_angle_array(table["est_robot_theta_rad"] - table["robot_theta_rad"]) ** 2)))
    odo_ex = table["odo_x_m"] - rx
    odo_ey = table["odo_y_m"] - ry
    m["odometry_pos_rmse_m"] = float(np.sqrt(np.mean(odo_ex**2 + odo_ey**2)))
    m["ellipse95_coverage_robot"] = _ellipse_coverage(table, "robot", ex, ey, chi2_95)
    d2_odo = dead_reckoning_mahalanobis2(table, scenario.odometry.uncertainty)
    valid = np.isfinite(d2_odo)
    m["dead_reckoning_coverage95"] = (float(np.mean(d2_odo[valid] <= chi2.ppf(0.95, 3)))
                                      if np.any(valid) else None)
    if has_estimate:
        tx = table["est_target_x_m"] - table["target_x_m"]
        ty = table["est_target_y_m"] - table["target_y_m"]
        m["target_pos_rmse_m"] = float(np.sqrt(np.mean(tx**2 + ty**2)))
        m["nees_robot_mean"] = _nanmean_or_none(table["nees_robot"])
        m["nees_target_mean"] = _nanmean_or_none(table["nees_target"])
        m["nis_mean"] = _nanmean_or_none(table["nis"])
        m["ellipse95_coverage_target"] = _ellipse_coverage(table, "target", tx, ty, chi2_95)
        m["n_observations"] = int(np.sum(np.isfinite(table["meas_range_m"])))
    m.update(slip.slip_metrics(table))  # physics only: {} without slip columns
    m.update(extras)
    return m
