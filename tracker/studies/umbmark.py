"""UMBmark (Borenstein & Feng 1996): calibrate the systematic odometry errors of a
differential drive from a square driven both ways.

The robot drives an ``L`` x ``L`` square (4 m in the paper) clockwise and
counter-clockwise, several times each, steering on its own odometry, so that it
*believes* it ends where it started. The true end point, expressed in the start
frame, is the return error ``eps = p_true - p_odo``. Two systematic errors dominate:

- type A, a wrong wheelbase: every 90 deg turn is off by ``alpha`` (under-turned for
  ``alpha > 0``, when the true wheelbase is larger than the one odometry believes);
- type B, unequal wheel diameters ``Ed = D_R / D_L``: every straight leg is in truth
  an arc, the heading turning by ``beta`` (counter-clockwise for ``beta > 0``, the right
  wheel larger).

Linearising the four legs in this project's frame (REP-103: start at the origin
heading +x, counter-clockwise positive, the CCW square turning left) gives the
centroids of the return errors

  CCW: x = 2L(beta - alpha),   y = -2L(beta - alpha)
  CW:  x = -2L(alpha + beta),  y = -2L(alpha + beta)

so that, as in the paper (whose frame and start agree with this one),

  alpha = (x_cw + x_ccw) / (-4L) = (y_cw - y_ccw) / (-4L),
  beta  = (x_cw - x_ccw) / (-4L) = (y_cw + y_ccw) / (-4L);

both forms are averaged. Then ``R = (L/2) / sin(beta/2)`` is the radius of the
curved legs, ``Ed = (R + b/2) / (R - b/2)`` and ``Eb = (pi/2) / (pi/2 - alpha)`` (the
true wheelbase over the believed one). The correction scales the encoder travel
of the left wheel by ``c_L = 2 / (Ed + 1)`` and of the right by ``c_R = 2 / (1/Ed + 1)``
(their mean stays 1: UMBmark cannot see a common scale error) and replaces the
wheelbase by ``Eb b``.

The driver talks to the world only through the :class:`tracker.worlds.backend.Backend`
protocol (``reset``, ``step(WheelCommand)``); the robot's geometry errors come from
``physics.left_wheel_radius_error``, ``right_wheel_radius_error`` and
``wheelbase_error``. In the physics world they are built into the MuJoCo model; for
the ideal world :class:`KinematicErrorBackend` rolls wheels of the true sizes while
the encoders and odometry believe the nominal ones.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tracker.core import safe_io
from tracker.core.scenario import Scenario
from tracker.core.state import BackendStep, Pose2D, Twist2D, WheelCommand, WheelSpeeds, wrap_angle
from tracker.models import kinematics, odometry
from tracker.models.odometry import EncoderOdometry
from tracker.models.wheel_control import twist_to_wheel_speeds
from tracker.worlds import backend as worlds
from tracker.worlds import make_backend as make_world
from tracker.worlds.backend import IdealBackend

DIRECTIONS = ("cw", "ccw")
#: Control-law constants of the square driver (dimensionless or per second).
HEADING_GAIN_PER_S = 3.0     # turn-rate command per rad of heading error
LOOKAHEAD_M = 0.3            # cross-track correction: aim this far down the leg
DECEL_MPS2 = 0.4             # leg speed profile: v = sqrt(2 a s) near the vertex
MIN_SPEED_MPS = 0.02
MIN_TURN_RATE_RADPS = 0.05
TURN_DONE_RAD = 2e-4         # a turn ends inside this heading error (odometry),
                             # or within one encoder tick's worth of heading
SETTLE_S = 0.3               # wait, wheels commanded still, after each leg and turn
MAX_TIME_FACTOR = 3.0        # a square taking longer than this times its plan fails


# ---- the ideal world with systematic errors --------------------------------------


class KinematicErrorBackend(IdealBackend):
    """The ideal (kinematic) world, but the robot's wheels are not what odometry believes.

    The wheels turn at exactly the commanded speeds; the chassis moves as wheels of
    the true radii ``r (1 + physics.left/right_wheel_radius_error)`` on the true
    wheelbase ``b (1 + physics.wheelbase_error)`` would move it (exactly, along the
    arc); the encoders count wheel rotation, reported as travel of the nominal
    radius (with the scenario's Chong-Kleeman noise). The target stands still.
    Set-up and reset are :class:`tracker.worlds.backend.IdealBackend`'s.
    """

    def __init__(self, scenario: Scenario, encoder_rng: np.random.Generator):
        super().__init__(scenario, encoder_rng)
        r, b, phys = self.wheel_radius_m, self.wheelbase_m, scenario.physics
        self.true_wheel_radii_m = (r * (1.0 + phys.left_wheel_radius_error),
                                   r * (1.0 + phys.right_wheel_radius_error))
        self.true_wheelbase_m = b * (1.0 + phys.wheelbase_error)

    def step(self, command: WheelCommand):
        w = command.robot
        rl, rr = self.true_wheel_radii_m
        twist = Twist2D(0.5 * (rr * w.right_radps + rl * w.left_radps),
                        (rr * w.right_radps - rl * w.left_radps) / self.true_wheelbase_m)
        self._robot = kinematics.integrate_unicycle(self._robot, twist, self._dt)
        nominal = self.wheel_radius_m * self._dt
        left, right = self._encoders.advance(w.left_radps * nominal, w.right_radps * nominal)
        return BackendStep(robot=self._robot, target=self._target, encoder_left_ticks=left,
                           encoder_right_ticks=right, gyro_z_radps=twist.omega_radps,
                           wheel_speed_left_radps=w.left_radps,
                           wheel_speed_right_radps=w.right_radps)


def make_backend(scenario: Scenario, world: str, encoder_rng: np.random.Generator):
    """The UMBmark world: "physics" (MuJoCo, errors in the model) or "ideal"."""
    if world == "physics":
        return make_world(scenario, "physics", encoder_rng)
    if world == "ideal":
        return KinematicErrorBackend(scenario, encoder_rng)
    raise ValueError(f"world must be 'ideal' or 'physics', got {world!r}")


# ---- odometry with calibration ------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class OdometryCalibration:
    """What odometry applies to the encoder travel: per-wheel scale and a wheelbase."""

    left_scale: float = 1.0
    right_scale: float = 1.0
    wheelbase_m: float

    def as_dict(self) -> dict:
        return {"left_scale": self.left_scale, "right_scale": self.right_scale,
                "wheelbase_m": self.wheelbase_m}


# ---- the driver -------------------------------------------------------------------------


def square_waypoints(side_m: float, direction: str) -> list[tuple[float, float]]:
    """Vertices in the start frame (origin, heading +x), in driving order, ending at the start."""
    s = side_m if direction == "ccw" else -side_m
    return [(side_m, 0.0), (side_m, s), (0.0, s), (0.0, 0.0)]


@dataclass
class SquareRun:
    """One square: where odometry and truth ended, in the start frame, and the paths."""

    direction: str
    seed: int
    odo_end: np.ndarray             # (3,) x, y, theta in the start frame
    true_end: np.ndarray            # (3,)
    true_path: np.ndarray = field(repr=False)   # (n, 2) start frame
    odo_path: np.ndarray = field(repr=False)    # (n, 2)
    duration_s: float = 0.0
    n_control_steps: int = 0
    failure: str | None = None

    @property
    def return_error(self) -> np.ndarray:
        """(2,) true minus believed end position in the start frame (m)."""
        return self.true_end[:2] - self.odo_end[:2]


def _to_start_frame(pose: Pose2D, start: Pose2D) -> np.ndarray:
    c, s = math.cos(start.theta_rad), math.sin(start.theta_rad)
    dx, dy = pose.x_m - start.x_m, pose.y_m - start.y_m
    return np.array([c * dx + s * dy, -s * dx + c * dy,
                     wrap_angle(pose.theta_rad - start.theta_rad)])


def square_max_steps(scenario: Scenario, side_m: float) -> int:
    """Control steps after which :func:`drive_square` gives a square up (its budget).

    The plan is four legs at ``robot.speed_mps``, four quarter turns at
    ``min(robot.max_turn_rate_radps, 1)`` and eight settling pauses;
    ``MAX_TIME_FACTOR`` times that, plus 200 steps.
    """
    v_max = scenario.robot.speed_mps
    w_max = min(scenario.robot.max_turn_rate_radps, 1.0)
    plan_s = 4 * side_m / v_max + 4 * (math.pi / 2) / w_max + 8 * SETTLE_S
    return int(MAX_TIME_FACTOR * plan_s / scenario.sim.control_dt_s) + 200


def drive_square(backend, scenario: Scenario, direction: str, calib: OdometryCalibration, *,
                 side_m: float, seed: int = 0) -> SquareRun:
    """Drive one square on odometry through the Backend protocol.

    Legs follow the line between vertices (heading control towards a point
    ``LOOKAHEAD_M`` down the line) at ``robot.speed_mps``, slowing as ``sqrt(2 a s)``
    into the vertex; turns are in place at up to ``min(robot.max_turn_rate_radps, 1)``;
    the wheels are commanded still for ``SETTLE_S`` after each leg and turn.
    Odometry (the only thing the driver sees) is the midpoint model on the encoder
    travel scaled by ``calib``.
    """
    from tracker.worlds.backend import SimulationError

    dt = scenario.sim.control_dt_s
    v_max = scenario.robot.speed_mps
    w_max = min(scenario.robot.max_turn_rate_radps, 1.0)
    r_belief, b_belief = backend.wheel_radius_m, backend.wheelbase_m
    encoders = EncoderOdometry(wheel_radius_m=r_belief, ticks_per_rev=scenario.odometry.ticks_per_rev,
                               left_scale=calib.left_scale, right_scale=calib.right_scale)
    m_per_tick = encoders.metres_per_tick
    # Odometry resolves heading only to about one tick of one wheel (both wheels can
    # tick together, a jump of two): a turn ends within a little more than one tick.
    turn_done_rad = max(TURN_DONE_RAD, 1.05 * m_per_tick / calib.wheelbase_m)
    turn_max_steps = int(round((math.pi / w_max + 2.0) / dt))
    s0 = backend.reset()
    start = s0.robot
    pose = np.zeros(3)  # odometry, start frame
    encoders.reset(s0.encoder_left_ticks, s0.encoder_right_ticks)
    still = WheelCommand(robot=WheelSpeeds(0.0, 0.0), target=WheelSpeeds(0.0, 0.0))
    true_path, odo_path = [_to_start_frame(start, start)[:2]], [pose[:2].copy()]
    n = 0
    max_steps = square_max_steps(scenario, side_m)
    step = s0
    failure = None

    def advance(cmd: WheelCommand):
        nonlocal pose, n, step
        step, d_left, d_right = worlds.step_world(backend, cmd, encoders)
        pose = odometry.step_pose(pose, d_left, d_right, calib.wheelbase_m)
        n += 1
        true_path.append(_to_start_frame(step.robot, start)[:2])
        odo_path.append(pose[:2].copy())
        if n > max_steps:
            raise SimulationError(f"the {direction} square did not finish in "
                                  f"{max_steps * dt:.0f} s")

    def command(v: float, w: float) -> WheelCommand:
        wheels = twist_to_wheel_speeds(Twist2D(v, w), wheel_radius_m=r_belief,
                                       wheelbase_m=b_belief,
                                       max_wheel_speed_radps=backend.max_wheel_speed_radps)
        return WheelCommand(robot=wheels, target=WheelSpeeds(0.0, 0.0))

    def settle():
        for _ in range(int(round(SETTLE_S / dt))):
            advance(still)

    verts = square_waypoints(side_m, direction)
    prev = (0.0, 0.0)
    try:
        for i, vert in enumerate(verts):
            ux, uy = vert[0] - prev[0], vert[1] - prev[1]
            length = math.hypot(ux, uy)
            ux, uy = ux / length, uy / length
            leg_heading = math.atan2(uy, ux)
            if i > 0:  # turn in place onto the leg
                for _ in range(turn_max_steps):
                    err = wrap_angle(leg_heading - pose[2])
                    if abs(err) < turn_done_rad:
                        break
                    w = max(MIN_TURN_RATE_RADPS, min(w_max, HEADING_GAIN_PER_S * abs(err)))
                    w = math.copysign(min(w, abs(err) / dt), err)
                    advance(command(0.0, w))
                settle()
            while True:
                px, py = pose[0] - prev[0], pose[1] - prev[1]
                along = px * ux + py * uy
                cross = -px * uy + py * ux  # left of the line positive
                remaining = length - along
                v = min(v_max, max(MIN_SPEED_MPS, math.sqrt(2.0 * DECEL_MPS2 * max(remaining, 0))))
                if remaining <= 0.5 * v * dt:
                    break
                v = min(v, remaining / dt)
                want = leg_heading + math.atan2(-cross, LOOKAHEAD_M)
                w = max(-w_max, min(w_max, HEADING_GAIN_PER_S * wrap_angle(want - pose[2])))
                advance(command(v, w))
            settle()
            prev = vert
    except SimulationError as exc:
        failure = str(exc)
    return SquareRun(direction=direction, seed=seed, odo_end=pose.copy(),
                     true_end=_to_start_frame(step.robot, start),
                     true_path=np.array(true_path), odo_path=np.array(odo_path),
                     duration_s=n * dt, n_control_steps=n, failure=failure)


# ---- the estimator -------------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class UmbmarkEstimate:
    """Borenstein & Feng's figures from the CW and CCW centroids (start frame)."""

    centroid_cw_m: tuple[float, float]
    centroid_ccw_m: tuple[float, float]
    alpha_rad: float
    beta_rad: float
    alpha_from_x_rad: float
    alpha_from_y_rad: float
    beta_from_x_rad: float
    beta_from_y_rad: float
    curve_radius_m: float
    Ed: float
    Eb: float

    def as_dict(self) -> dict:
        return {f: getattr(self, f) for f in self.__slots__}


def estimate(errors_cw: np.ndarray, errors_ccw: np.ndarray, *, side_m: float,
             wheelbase_m: float) -> UmbmarkEstimate:
    """Ed and Eb from return errors (true - odometry, start frame).

    Args:
      errors_cw, errors_ccw: (n, 2) return errors of the CW and CCW runs (m).
      side_m: the square's side L.
      wheelbase_m: the wheelbase odometry used (b in R +- b/2).
    """
    cw = np.asarray(errors_cw, dtype=float).reshape(-1, 2).mean(axis=0)
    ccw = np.asarray(errors_ccw, dtype=float).reshape(-1, 2).mean(axis=0)
    k = -4.0 * side_m
    a_x, a_y = (cw[0] + ccw[0]) / k, (cw[1] - ccw[1]) / k
    b_x, b_y = (cw[0] - ccw[0]) / k, (cw[1] + ccw[1]) / k
    alpha, beta = 0.5 * (a_x + a_y), 0.5 * (b_x + b_y)
    half_b = 0.5 * wheelbase_m
    if abs(beta) < 1e-12:
        radius, ed = math.inf, 1.0
    else:
        radius = (0.5 * side_m) / math.sin(0.5 * beta)
        ed = (radius + half_b) / (radius - half_b)
    eb = (0.5 * math.pi) / (0.5 * math.pi - alpha)
    return UmbmarkEstimate(centroid_cw_m=(float(cw[0]), float(cw[1])),
                           centroid_ccw_m=(float(ccw[0]), float(ccw[1])),
                           alpha_rad=float(alpha), beta_rad=float(beta),
                           alpha_from_x_rad=float(a_x), alpha_from_y_rad=float(a_y),
                           beta_from_x_rad=float(b_x), beta_from_y_rad=float(b_y),
                           curve_radius_m=float(radius), Ed=float(ed), Eb=float(eb))


def corrected(calib: OdometryCalibration, est: UmbmarkEstimate) -> OdometryCalibration:
    """The calibration after applying an estimate on top of ``calib``."""
    return OdometryCalibration(left_scale=calib.left_scale * 2.0 / (est.Ed + 1.0),
                               right_scale=calib.right_scale * 2.0 / (1.0 / est.Ed + 1.0),
                               wheelbase_m=calib.wheelbase_m * est.Eb)


def e_max_syst(errors_cw: np.ndarray, errors_ccw: np.ndarray) -> float:
    """Borenstein's measure of systematic odometry error: the larger centroid distance (m)."""
    return float(max(np.hypot(*np.mean(np.reshape(e, (-1, 2)), axis=0))
                     for e in (errors_cw, errors_ccw)))


# ---- the whole benchmark ----------------------------------------------------------------


@dataclass
class UmbmarkResult:
    scenario: Scenario
    world: str
    side_m: float
    runs_per_direction: int
    nominal: OdometryCalibration
    before: list[SquareRun]
    estimate: UmbmarkEstimate | None
    calibration: OdometryCalibration | None
    after: list[SquareRun]
    injected: dict
    wall_time_s: float = 0.0

    @property
    def failures(self) -> list[str]:
        return [f"{r.direction} run seed {r.seed}: {r.failure}"
                for r in self.before + self.after if r.failure]


def _errors(runs: list[SquareRun], direction: str) -> np.ndarray:
    return np.array([r.return_error for r in runs if r.direction == direction]).reshape(-1, 2)


def _phase_summary(runs: list[SquareRun]) -> dict:
    cw, ccw = _errors(runs, "cw"), _errors(runs, "ccw")
    out = {"runs": [{"direction": r.direction, "seed": r.seed,
                     "return_error_m": r.return_error.tolist(),
                     "return_error_norm_m": float(np.hypot(*r.return_error)),
                     "odo_end": r.odo_end.tolist(), "true_end": r.true_end.tolist(),
                     "duration_s": r.duration_s, "failure": r.failure} for r in runs]}
    if cw.size and ccw.size:
        out["centroid_cw_m"] = cw.mean(axis=0).tolist()
        out["centroid_ccw_m"] = ccw.mean(axis=0).tolist()
        out["e_max_syst_m"] = e_max_syst(cw, ccw)
        out["mean_return_error_m"] = float(np.mean(np.hypot(*np.vstack([cw, ccw]).T)))
    return out


def injected_errors(scenario: Scenario) -> dict:
    """The geometry errors the scenario builds into the robot, as Ed and Eb."""
    p = scenario.physics
    return {"left_wheel_radius_error": p.left_wheel_radius_error,
            "right_wheel_radius_error": p.right_wheel_radius_error,
            "wheelbase_error": p.wheelbase_error,
            "Ed": (1.0 + p.right_wheel_radius_error) / (1.0 + p.left_wheel_radius_error),
            "Eb": 1.0 + p.wheelbase_error}


def run_umbmark(scenario: Scenario, *, world: str = "physics", runs_per_direction: int = 5,
                side_m: float = 4.0, progress=None) -> UmbmarkResult:
    """UMBmark before calibration, the estimate, and UMBmark again after it.

    Run i of a direction uses encoder seed ``scenario.seed + i`` (the same seeds before
    and after, so the comparison is paired).
    """
    import time

    t0 = time.perf_counter()
    nominal = OdometryCalibration(wheelbase_m=scenario.robot.wheelbase_m)

    def phase(calib: OdometryCalibration, label: str) -> list[SquareRun]:
        out = []
        for direction in DIRECTIONS:
            for i in range(runs_per_direction):
                if progress is not None:
                    progress(f"{label}: {direction} square {i + 1}/{runs_per_direction}")
                seed = scenario.seed + i
                rng = np.random.default_rng(np.random.SeedSequence([seed, 7]))
                backend = make_backend(scenario, world, rng)
                out.append(drive_square(backend, scenario, direction, calib, side_m=side_m,
                                        seed=seed))
        return out

    before = phase(nominal, "before")
    est = calib = None
    after: list[SquareRun] = []
    if not any(r.failure for r in before):
        est = estimate(_errors(before, "cw"), _errors(before, "ccw"), side_m=side_m,
                       wheelbase_m=nominal.wheelbase_m)
        calib = corrected(nominal, est)
        after = phase(calib, "after")
    return UmbmarkResult(scenario=scenario, world=world, side_m=side_m,
                         runs_per_direction=runs_per_direction, nominal=nominal, before=before,
                         estimate=est, calibration=calib, after=after,
                         injected=injected_errors(scenario),
                         wall_time_s=time.perf_counter() - t0)


def result_data(res: UmbmarkResult) -> dict:
    """umbmark.json."""
    b, a = _phase_summary(res.before), _phase_summary(res.after) if res.after else None
    data = {
        "scenario": res.scenario.name, "world": res.world, "side_m": res.side_m,
        "runs_per_direction": res.runs_per_direction,
        "injected": res.injected,
        "nominal_odometry": res.nominal.as_dict(),
        "before": b,
        "estimate": res.estimate.as_dict() if res.estimate else None,
        "corrected_odometry": res.calibration.as_dict() if res.calibration else None,
        "after": a,
        "failures": res.failures,
        "wall_time_s": res.wall_time_s,
    }
    if a and "e_max_syst_m" in a and "e_max_syst_m" in b and a["e_max_syst_m"] > 0:
        data["improvement_factor_e_max_syst"] = b["e_max_syst_m"] / a["e_max_syst_m"]
    return data


# ---- report -------------------------------------------------------------------------------


def figure_returns(res: UmbmarkResult):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(11.0, 5.2))
    ax0, ax1 = fig.subplots(1, 2, gridspec_kw=dict(left=0.07, right=0.98, bottom=0.11,
                                                   top=0.9, wspace=0.25))
    colors = {"cw": "#1f6fb4", "ccw": "#d0342c"}
    for phase, runs, marker, fill in (("before", res.before, "o", True),
                                      ("after", res.after, "s", False)):
        for d in DIRECTIONS:
            e = _errors(runs, d)
            if not e.size:
                continue
            ax0.scatter(e[:, 0] * 100, e[:, 1] * 100, marker=marker, s=36,
                        facecolors=colors[d] if fill else "none", edgecolors=colors[d],
                        label=f"{d.upper()} {phase}")
            c = e.mean(axis=0) * 100
            ax0.plot(c[0], c[1], marker="+", ms=16, mew=2, color=colors[d])
    ax0.axhline(0, color="#999999", lw=0.6)
    ax0.axvline(0, color="#999999", lw=0.6)
    ax0.set_aspect("equal", adjustable="datalim")
    ax0.set_xlabel("return error x (cm, start frame)")
    ax0.set_ylabel("return error y (cm, start frame)")
    ax0.set_title("Return errors (true − odometry end point); + centroids", fontsize=10,
                  loc="left")
    ax0.legend(fontsize=8, frameon=False)
    for runs, ls, phase in ((res.before, "-", "before"), (res.after, "--", "after")):
        for d in DIRECTIONS:
            r = next((x for x in runs if x.direction == d), None)
            if r is None:
                continue
            ax1.plot(r.true_path[:, 0], r.true_path[:, 1], ls=ls, color=colors[d], lw=1.2,
                     label=f"{d.upper()} {phase}: true path")
    for d in DIRECTIONS:
        v = np.array([(0.0, 0.0)] + square_waypoints(res.side_m, d))
        ax1.plot(v[:, 0], v[:, 1], color="#bbbbbb", lw=3, zorder=0)
    ax1.set_aspect("equal", adjustable="datalim")
    ax1.set_xlabel("x (m, start frame)")
    ax1.set_ylabel("y (m)")
    ax1.set_title("True paths, first run each way (grey: the square on odometry)",
                  fontsize=10, loc="left")
    ax1.legend(fontsize=8, frameon=False, loc="center right")
    return fig


def report_html(res: UmbmarkResult, data: dict, plot: Path | str) -> str:
    from tracker.sinks import report

    esc = report.esc
    inj, est = data["injected"], data["estimate"]
    b, a = data["before"], data["after"]

    def row(label, *vals):
        return ("<tr><td>" + esc(label) + "</td>"
                + "".join(f"<td class='val'>{esc(v)}</td>" for v in vals) + "</tr>")

    def f(v, digits=5):
        return "—" if v is None else f"{v:.{digits}g}"

    summary = []
    if est is not None:
        summary.append(
            f"<p>{res.runs_per_direction} runs each way of a {res.side_m:g} m square in the "
            f"{esc(res.world)} world. Borenstein's measure of systematic error, the larger "
            f"distance of the CW and CCW centroids from the origin, was "
            f"<b>{100 * b['e_max_syst_m']:.2f} cm</b> before calibration and "
            f"<b>{100 * a['e_max_syst_m']:.2f} cm</b> after "
            f"(×{data.get('improvement_factor_e_max_syst', float('nan')):.1f} better); the mean "
            f"return error went from {100 * b['mean_return_error_m']:.2f} cm to "
            f"{100 * a['mean_return_error_m']:.2f} cm.</p>")
    table = ["<table class='metrics'><tr><th></th><th>built into the robot</th>"
             "<th>UMBmark estimate</th></tr>",
             row("Ed = D_R / D_L", f(inj["Ed"], 6), f(est["Ed"] if est else None, 6)),
             row("Eb = b_true / b_nominal", f(inj["Eb"], 6), f(est["Eb"] if est else None, 6))]
    if est:
        table += [row("α (turn error per 90°, rad)", "", f(est["alpha_rad"])),
                  row("   from x / from y", "", f"{est['alpha_from_x_rad']:.5g} / "
                      f"{est['alpha_from_y_rad']:.5g}"),
                  row("β (heading change per leg, rad)", "", f(est["beta_rad"])),
                  row("   from x / from y", "", f"{est['beta_from_x_rad']:.5g} / "
                      f"{est['beta_from_y_rad']:.5g}"),
                  row("R (radius of a curved leg, m)", "", f(est["curve_radius_m"]))]
    table.append("</table>")
    if res.world == "physics":
        table.append("<p class='sub'>In the physics world the effective values differ from the "
                     "built-in ones: the tyre's rolling radius under load is a little smaller "
                     "than its geometric radius (about 0.2 %), so the robot turns a little "
                     "less than its encoders say, which UMBmark sees as a wheelbase error "
                     "(Eb = 1.0015 on an error-free robot). The estimate calibrates what the "
                     "robot really does.</p>")
    cal = data["corrected_odometry"]
    calib = ""
    if cal:
        calib = ("<table class='metrics'><tr><th></th><th>nominal</th><th>corrected</th></tr>"
                 + row("left-wheel travel scale", "1", f(cal["left_scale"], 7))
                 + row("right-wheel travel scale", "1", f(cal["right_scale"], 7))
                 + row("wheelbase (m)", f(data["nominal_odometry"]["wheelbase_m"], 6),
                       f(cal["wheelbase_m"], 6)) + "</table>")
    runs_rows = ["<table class='metrics'><tr><th>phase</th><th>direction</th><th>seed</th>"
                 "<th>return error x, y (cm)</th><th>|error| (cm)</th><th>time (s)</th></tr>"]
    for phase, p in (("before", b), ("after", a)):
        for r in (p or {}).get("runs", []):
            ex, ey = r["return_error_m"]
            runs_rows.append(f"<tr><td>{phase}</td><td>{r['direction'].upper()}</td>"
                             f"<td>{r['seed']}</td><td class='val'>{100 * ex:+.2f}, "
                             f"{100 * ey:+.2f}</td><td class='val'>"
                             f"{100 * r['return_error_norm_m']:.2f}</td>"
                             f"<td class='val'>{r['duration_s']:.1f}</td></tr>")
    runs_rows.append("</table>")
    method = (
        "<p>The robot drives the square on its own odometry (turns in place, legs along the "
        "line between vertices), so it believes it ends where it started; the return error "
        "is its true end point minus that belief, in the start frame. With L the side and "
        "centroids (x, y) of each direction's errors: α = (x_cw + x_ccw)/(−4L) = "
        "(y_cw − y_ccw)/(−4L), β = (x_cw − x_ccw)/(−4L) = (y_cw + y_ccw)/(−4L) (averaged), "
        "R = (L/2)/sin(β/2), Ed = (R + b/2)/(R − b/2), Eb = (π/2)/(π/2 − α). The signs follow "
        "from linearising the four legs in this project's REP-103 frame (CCW positive, start "
        "heading +x), and agree with the paper's. Correction: left travel × 2/(Ed + 1), right "
        "travel × 2/(1/Ed + 1), wheelbase × Eb.</p>")
    sections = [("Result", "".join(summary) + "".join(table)),
                ("Return errors", report.figure_html(
                    plot, "Left: each run's return error, filled before and hollow after the "
                    "correction, with the CW/CCW centroids (+). Right: true paths.",
                    "UMBmark return errors")),
                ("Correction applied to odometry", calib),
                ("Every run", "".join(runs_rows)),
                ("Method", method),
                ("Resolved scenario", report.scenario_html(
                    res.scenario, command=f"tracker umbmark --world {res.world} "
                    f"--runs {res.runs_per_direction} --side {res.side_m:g}"))]
    if res.failures:
        sections.insert(0, ("Failures", "<div class='banner bad'>" + "<br>".join(
            esc(x) for x in res.failures) + "</div>"))
    return report.html_page(f"UMBmark — {res.scenario.name} ({res.world} world)", sections,
                            subtitle="Borenstein & Feng (1996): systematic odometry errors "
                            "from a square driven both ways")


def write_result(res: UmbmarkResult, out_dir: Path) -> dict:
    """DIR/umbmark.json, DIR/plots/umbmark.png, DIR/report.html, DIR/scenario.toml."""
    from tracker.core import scenario as scenario_mod
    from tracker.sinks import files as outputs
    from tracker.sinks import report

    out_dir = Path(out_dir)
    (out_dir / "plots").mkdir(parents=True, exist_ok=True)
    data = result_data(res)
    outputs.write_json(out_dir / "umbmark.json", data)
    scenario_mod.dump(res.scenario, out_dir / "scenario.toml")
    path: Path | str = out_dir / "plots" / "umbmark.png"
    try:
        with safe_io.atomic_path(path) as tmp:
            figure_returns(res).savefig(tmp, format="png", dpi=report.DPI, facecolor="white")
    except OSError:  # a full disk fails the writing, not one plot
        raise
    except Exception as exc:  # noqa: BLE001 - the report says the plot is missing
        path = f"{type(exc).__name__}: {exc}"
    html_path = out_dir / "report.html"
    safe_io.write_text(html_path, report_html(res, data, path))
    return data
