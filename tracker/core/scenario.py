"""Scenarios: TOML files into frozen, validated dataclasses, and back.

Every key of a scenario has a default, so the smallest scenario is an empty file.
Unknown keys are errors (with the closest valid name suggested); a bad value names
the file, the key path, the value and what is allowed. :func:`dump` writes a
resolved scenario (every default filled in) that loads back to an equal object.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import os
import re
import stat
import tomllib
import typing
import unicodedata
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

INF = math.inf
_INDEXED = re.compile(r"([a-z_]+)\[(\d+)\]")

#: The run's budget, checked by :func:`from_dict` (``tracker validate`` included):
#: the loop keeps about 1 kB a control step in memory (the trajectory table, the
#: filter's errors and covariances for NEES, MuJoCo's qpos), so 500,000 steps is
#: at most ~0.5 GB and 20 s to 2 min of loop on one core; MuJoCo steps at 1-1.5e5
#: a second, so 20 million physics steps is 2-4 min; a filter update costs tens of
#: microseconds, so 2 million updates (target and landmark observations) ~1 min.
MAX_CONTROL_STEPS = 500_000
MAX_PHYSICS_STEPS = 20_000_000
MAX_FILTER_UPDATES = 2_000_000
#: A scenario file is small text: bigger files, or other kinds of file, are refused.
MAX_SCENARIO_BYTES = 1 << 20

#: Bounds a numeric key gets when its field declares none (so that every number a
#: scenario can hold is finite and bounded; declare the physical range instead).
DEFAULT_MAGNITUDE = 1e6
DEFAULT_INT_MAX = 2**31 - 1
#: Items an array of tables may hold unless its field says otherwise.
DEFAULT_MAX_ITEMS = 1000
#: Characters a string key may hold unless its field says otherwise.
DEFAULT_MAX_LEN = 1000

#: Units read from a key's name suffix (DESIGN.md: names carry their units); a
#: field's ``unit=`` overrides it.
UNIT_SUFFIXES = (
    ("_radps2", "rad/s^2"), ("_mps2", "m/s^2"), ("_radps", "rad/s"), ("_mps", "m/s"),
    ("_rad", "rad"), ("_Nm", "N m"), ("_hz", "Hz"), ("_m", "m"), ("_s", "s"),
)


class ScenarioError(ValueError):
    """A scenario that cannot be used: the message says where and why."""


# ---- field helpers ---------------------------------------------------------------

#: Rules a field's metadata may hold (anything else is a typo, refused at import).
_RULES = frozenset({"gt", "ge", "lt", "le", "choices", "integer", "unit", "inf",
                    "max_items", "max_len", "single_line"})


def _f(default: Any, doc: str = "", **rules: Any) -> Any:
    """A dataclass field whose metadata holds its meaning and its validation rules.

    The metadata is the one source of validation (:func:`from_dict`), of the
    scenario reference (``tracker keys``, docs/scenarios.md) and of the fuzz test.

    Args:
      default: the value when the key is absent.
      doc: what the key means (one sentence; shown in the reference).
      **rules: ``gt``/``ge`` and ``lt``/``le`` (numeric bounds; a number without
        them gets +-DEFAULT_MAGNITUDE), ``choices`` (allowed strings), ``integer``,
        ``unit`` (overrides the one read from the name's suffix), ``inf`` (the
        meaning of +inf where infinity is allowed, e.g. "no limit"; other keys
        must be finite), ``max_items`` (arrays of tables), ``max_len`` and
        ``single_line`` (strings).

    Example::

        speed_mps: float = _f(1.0, "commanded forward speed", gt=0.0, le=100.0)
    """
    unknown = set(rules) - _RULES
    if unknown:
        raise TypeError(f"unknown field rule(s) {sorted(unknown)}; allowed: {sorted(_RULES)}")
    return field(default=default, metadata={"doc": doc, **rules})


#: Ranges shared by many keys.
WORLD_M = 1e4  # positions: within 10 km of the origin
ANGLE_RAD = 100.0  # headings and offsets (the linear law uses c unwrapped, the seed's c = -25)
SPEED_MPS = 100.0


def _pos(doc: str = "", default: float = 0.0) -> Any:
    return _f(default, doc, ge=-WORLD_M, le=WORLD_M)


def _angle(doc: str = "", default: float = 0.0) -> Any:
    return _f(default, doc, ge=-ANGLE_RAD, le=ANGLE_RAD)


@dataclass(frozen=True, slots=True, kw_only=True)
class SimConfig:
    """The loop: control step, capture, integration order."""

    control_dt_s: float = _f(0.02, "control step (guidance, odometry and filter run once a step)",
                             gt=0.0, le=10.0)
    capture_radius_m: float = _f(0.5, "range at which the target counts as caught",
                                 gt=0.0, le=1e3)
    stop_on_capture: bool = _f(True, "end the run at capture")
    stop_on_collision: bool = _f(True, "end the run when the robot touches an obstacle")
    integrator: str = _f(
        "exact",
        "'exact' integrates unicycles along the arc; 'seed' reproduces the seed's "
        "explicit Euler order (goal moves first, heading set instantly)",
        choices=("exact", "seed"),
    )


@dataclass(frozen=True, slots=True, kw_only=True)
class RobotConfig:
    """The pursuing robot: start pose, speed, turn-rate limit, wheel geometry."""

    x_m: float = _pos("start position, world x (east)")
    y_m: float = _pos("start position, world y (north)")
    theta_rad: float = _angle("start heading, counter-clockwise from +x")
    speed_mps: float = _f(1.0, "commanded forward speed", gt=0.0, le=SPEED_MPS)
    max_turn_rate_radps: float = _f(3.0, "turn-rate saturation", gt=0.0, le=1e3,
                                    inf="no saturation (the seed)")
    wheel_radius_m: float = _f(0.05, "wheel radius the odometry believes", ge=1e-3, le=10.0)
    wheelbase_m: float = _f(0.3, "distance between the wheel contact points", ge=1e-2, le=100.0)


@dataclass(frozen=True, slots=True, kw_only=True)
class TargetConfig:
    """The moving target: start pose, speed and manoeuvre."""

    x_m: float = _pos("start position, world x", 10.0)
    y_m: float = _pos("start position, world y", 10.0)
    theta_rad: float = _angle("start heading", math.pi / 2)
    speed_mps: float = _f(0.5, "speed along its heading", gt=0.0, le=SPEED_MPS)
    maneuver: str = _f("straight", "how the heading changes",
                       choices=("straight", "circle", "weave", "random"))
    turn_rate_radps: float = _f(
        0.2,
        "circle: constant turn rate; random: stationary std of the OU turn rate",
        ge=-1e3, le=1e3,
    )
    weave_amplitude_rad: float = _f(0.6, "weave: heading amplitude", ge=0.0, le=ANGLE_RAD)
    weave_period_s: float = _f(8.0, "weave: heading period", ge=1e-3, le=1e6)
    random_tau_s: float = _f(3.0, "random: OU turn-rate correlation time", ge=1e-3, le=1e6)
    placement: str = _f(
        "absolute",
        "'absolute': the target starts at (x_m, y_m); 'relative': at range_m and bearing_rad "
        "from the robot (bearing in the robot frame, CCW from its heading), which then set "
        "x_m and y_m", choices=("absolute", "relative"))
    range_m: float = _f(10.0, "relative placement: initial range", gt=0.0, le=WORLD_M)
    bearing_rad: float = _angle("relative placement: initial bearing in the robot frame")


@dataclass(frozen=True, slots=True, kw_only=True)
class GuidanceConfig:
    """The navigation law theta_R = N psi + c (or its rate form, or pure pursuit)."""

    law: str = _f("linear", "linear: theta = N psi + c; rate: omega = N psi_dot; pursuit",
                  choices=("linear", "rate", "pursuit"))
    N: float = _f(3.0, "navigation constant", gt=0.0, le=1e3)
    c_rad: float = _angle("heading offset of the linear law")
    reference: str = _f(
        "world",
        "linear law: 'world' is the seed's theta = N psi + c (absolute angles, so for N != 1 "
        "the run depends on the choice of world frame); 'initial' is theta = theta0 + "
        "N (psi - psi0) + c, measured from the initial geometry (frame-invariant)",
        choices=("world", "initial"))
    avoid_obstacles: bool = _f(
        False, "retune c so the heading passes the edge of an obstacle's collision cone "
        "while the course leads into it; back to tracking once clear")
    safety_margin_m: float = _f(
        0.3, "collision cones grow each obstacle by the footprint's bounding radius and this",
        ge=0.0, le=100.0)
    uncertainty_probability: float = _f(
        0.95, "steering on the estimate, cones also grow by the semi-major axis of the "
        "robot's position error ellipse of this probability (0: not at all)", ge=0.0, lt=1.0)


@dataclass(frozen=True, slots=True, kw_only=True)
class SensorConfig:
    """Range and bearing to the target (and to landmarks), with Gaussian noise."""

    enabled: bool = _f(True, "observe at all")
    rate_hz: float = _f(10.0, "observations a second (1/rate a whole number of control steps)",
                        gt=0.0, le=1e4)
    range_sigma_m: float = _f(0.5, "range noise std", ge=0.0, le=1e4)
    bearing_sigma_rad: float = _f(0.05, "bearing noise std", ge=0.0, le=10.0)
    bearing_frame: str = _f("robot", "bearing measured from the robot's heading, or from +x",
                            choices=("robot", "world"))
    max_range_m: float = _f(INF, "no observation beyond this range", gt=0.0, le=1e6,
                            inf="no limit")
    dropout_probability: float = _f(0.0, "chance that a due observation is lost",
                                    ge=0.0, lt=1.0)


@dataclass(frozen=True, slots=True, kw_only=True)
class OdometryConfig:
    """Wheel encoders and the Chong-Kleeman noise model (and slip-aware inflation)."""

    ticks_per_rev: int = _f(2048, "encoder resolution", ge=1, le=1 << 24, integer=True)
    k_left_m: float = _f(1e-5, "variance per metre of left-wheel travel", ge=0.0, le=1.0,
                         unit="m^2/m")
    k_right_m: float = _f(1e-5, "variance per metre of right-wheel travel", ge=0.0, le=1.0,
                          unit="m^2/m")
    uncertainty: str = _f(
        "chong_kleeman",
        "dead-reckoning pose uncertainty: 'chong_kleeman' (Cartesian, first order) or 'se2' "
        "(exponential coordinates of SE(2), second order: tracker.models.se2); names the "
        "coordinates of the odo_cov_* columns", choices=("chong_kleeman", "se2"))
    # Slip-aware odometry (tracker.estimation.slip_aware): inflate k for the steps where the
    # wheels slip. Off by default: the nominal Chong-Kleeman model.
    slip_aware: bool = _f(False, "inflate the EKF's wheel noise while encoders and gyro "
                          "disagree, or after a target innovation fails its test")
    slip_gyro_gate_probability: float = _f(
        0.999, "chi-square (1 dof) test of the encoder-vs-gyro yaw-rate discrepancy against "
        "the encoders' modelled noise", gt=0.0, lt=1.0)
    slip_gyro_window_s: float = _f(
        0.2, "the discrepancy is summed over this trailing window before the test (a "
        "persistent small bias shows in the sum)", gt=0.0, le=100.0)
    slip_gyro_sigma_radps: float = _f(0.005, "gyro yaw-rate noise assumed by that test",
                                      ge=0.0, le=100.0)
    slip_error_sigmas: float = _f(
        1.0, "the heading error accumulated in a slip episode is covered at this many sigmas",
        gt=0.0, le=100.0)
    slip_episode_end_s: float = _f(0.5, "a slip episode ends after this long without a "
                                   "disagreement", gt=0.0, le=1e4)
    slip_innovation_probability: float = _f(
        0.99, "a target observation whose NIS exceeds this chi-square (2 dof) quantile starts "
        "an inflation hold (straight-line wheelspin, which the gyro cannot see)",
        gt=0.0, lt=1.0)
    slip_innovation_k_scale: float = _f(25.0, "k multiplier during an innovation hold",
                                        ge=1.0, le=1e6)
    slip_innovation_hold_s: float = _f(1.0, "length of an innovation hold", ge=0.0, le=1e4)


@dataclass(frozen=True, slots=True, kw_only=True)
class LandmarkConfig:
    """A beacon at a known position that the robot ranges to."""

    x_m: float = _pos("world x")
    y_m: float = _pos("world y")


@dataclass(frozen=True, slots=True, kw_only=True)
class EstimationConfig:
    """The joint robot/target filter."""

    enabled: bool = _f(True, "run the filter (off: dead reckoning only)")
    guidance_uses_estimate: bool = _f(False, "steer on the filter's estimate instead of truth")
    target_model: str = _f("cv", "constant velocity or constant turn rate and velocity",
                           choices=("cv", "ctrv"))
    target_accel_sigma_mps2: float = _f(
        0.3, "target process noise: white acceleration, std of the velocity change over 1 s",
        ge=0.0, le=1e3)
    target_turn_accel_sigma_radps2: float = _f(
        0.1, "ctrv: white yaw acceleration, std of the turn-rate change over 1 s",
        ge=0.0, le=1e3)
    gate_probability: float = _f(0.999, "chi-square gate probability", gt=0.0, lt=1.0)
    reinit_after_rejections: int = _f(
        5, "restart the target track after this many gated-out observations in a row; 0 never",
        ge=0, le=1_000_000, integer=True)
    init_robot_pos_sigma_m: float = _f(0.02, "initial robot position std", gt=0.0, le=WORLD_M)
    init_robot_theta_sigma_rad: float = _f(0.01, "initial robot heading std", gt=0.0, le=10.0)
    init_target_pos_sigma_m: float = _f(1.0, "initial target position std", gt=0.0, le=WORLD_M)
    init_target_vel_sigma_mps: float = _f(0.2, "initial target velocity std", gt=0.0,
                                          le=SPEED_MPS)
    landmarks: tuple[LandmarkConfig, ...] = _f((), "known beacons the robot ranges to",
                                                max_items=100)
    filter: str = _f(
        "invariant_ekf",
        "'invariant_ekf': right-invariant EKF with second-order odometry propagation "
        "(consistent: tracker.estimation.invariant; with robot-frame bearings to a cv target "
        "and no landmarks its target errors are taken in the robot's axes: "
        "tracker.estimation.aligned); 'ekf': the plain joint EKF (the seed's kind, kept for "
        "side-by-side studies)", choices=("invariant_ekf", "ekf"))
    smoother: str = _f(
        "none",
        "'map': re-anchor the filter every smoother_period_s at the maximum a posteriori "
        "trajectory of the whole history (Gauss-Newton, tracker.estimation.smoother; cv "
        "target only); 'none': the filter alone", choices=("none", "map"))
    smoother_period_s: float = _f(2.0, "how often the smoother solves again", gt=0.0, le=1e6)
    smoother_min_range_m: float = _f(
        4.0, "target observations nearer than this are the filter's alone, and a period with "
        "one is not re-anchored (near the target the bearing's Gaussian linearisation fails)",
        ge=0.0, le=WORLD_M)

    #: State dimension of the robot block of the filter: x, y, theta.
    ROBOT_STATE_DIM = 3

    @property
    def target_state_dim(self) -> int:
        """Dimension of the filter's target block: 4 for cv (x, y, vx, vy), 5 for ctrv
        (x, y, theta, v, omega)."""
        return 5 if self.target_model == "ctrv" else 4


@dataclass(frozen=True, slots=True, kw_only=True)
class PatchConfig:
    """A rectangle of the floor with another friction (physics world)."""

    x_min_m: float = _pos("west edge", 0.0)
    x_max_m: float = _pos("east edge (> x_min_m)", 1.0)
    y_min_m: float = _pos("south edge", 0.0)
    y_max_m: float = _pos("north edge (> y_min_m)", 1.0)
    friction: float = _f(0.1, "sliding friction coefficient", gt=0.0, le=100.0)


@dataclass(frozen=True, slots=True, kw_only=True)
class PhysicsConfig:
    """The MuJoCo world: timestep, friction, motors, wheel controller, built-in errors."""

    timestep_s: float = _f(0.002, "MuJoCo timestep (divides sim.control_dt_s)",
                           ge=1e-5, le=0.1)
    floor_friction: float = _f(1.0, "floor sliding friction coefficient", gt=0.0, le=100.0)
    motor_torque_limit_Nm: float = _f(0.6, "wheel motor torque limit", gt=0.0, le=1e3)
    patches: tuple[PatchConfig, ...] = _f((), "floor areas of other friction", max_items=100)
    noslip_iterations: int = _f(0, "MuJoCo noslip solver passes (stops soft-contact creep)",
                                ge=0, le=1000, integer=True)
    wheel_pi_bandwidth_radps: float = _f(30.0, "wheel-speed PI closed-loop natural frequency",
                                         gt=0.0, le=1e5)
    wheel_pi_damping_ratio: float = _f(0.9, "wheel-speed PI closed-loop damping ratio",
                                       gt=0.0, le=100.0)
    left_wheel_radius_error: float = _f(
        0.0, "robot's true left wheel radius relative to robot.wheel_radius_m (0.01 = 1 % "
        "larger); odometry still believes the nominal radius", gt=-0.5, lt=0.5)
    right_wheel_radius_error: float = _f(
        0.0, "as left_wheel_radius_error, right wheel", gt=-0.5, lt=0.5)
    wheelbase_error: float = _f(
        0.0, "robot's true wheelbase relative to robot.wheelbase_m; odometry believes the "
        "nominal", gt=-0.5, lt=0.5)


@dataclass(frozen=True, slots=True, kw_only=True)
class ObstacleConfig:
    """A static obstacle (``[[obstacles]]``): a circular pillar or an oriented box."""

    enabled: bool = _f(True, "false leaves the obstacle out (for sweeps with and without it)")
    shape: str = _f("circle", "a circular pillar or an oriented box",
                    choices=("circle", "box"))
    x_m: float = _pos("centre", 5.0)
    y_m: float = _pos("centre")
    radius_m: float = _f(0.5, "circle: radius", gt=0.0, le=1e3)
    half_length_m: float = _f(0.5, "box: half-size along its own x axis", gt=0.0, le=1e3)
    half_width_m: float = _f(0.5, "box: half-size along its own y axis", gt=0.0, le=1e3)
    theta_rad: float = _angle("box: yaw of its x axis, CCW from world +x")


@dataclass(frozen=True, slots=True, kw_only=True)
class Scenario:
    """A whole scenario; every key has a default, so an empty file is a scenario."""

    name: str = _f("unnamed", "names the run (the default output folder is runs/NAME-...)",
                   max_len=100, single_line=True)
    description: str = _f("", "one line for `tracker list`, more for the report",
                          max_len=10_000)
    duration_s: float = _f(30.0, "simulated time (a whole number of control steps)",
                           gt=0.0, le=86_400.0)
    seed: int = _f(0, "seed of every random stream (same seed, same numbers)",
                   ge=0, le=2**63 - 1, integer=True)
    sim: SimConfig = field(default_factory=SimConfig)
    robot: RobotConfig = field(default_factory=RobotConfig)
    target: TargetConfig = field(default_factory=TargetConfig)
    guidance: GuidanceConfig = field(default_factory=GuidanceConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)
    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    estimation: EstimationConfig = field(default_factory=EstimationConfig)
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    obstacles: tuple[ObstacleConfig, ...] = _f(
        (), "static obstacles: in both worlds the robot and the target collide with them "
        "and they hide the target from the sensor")

    @property
    def n_control_steps(self) -> int:
        """Control steps in the run (the initial state is row 0, so rows = this + 1)."""
        return int(round(self.duration_s / self.sim.control_dt_s))

    @property
    def sensor_every_n_steps(self) -> int:
        """Control steps between two observations (checked to be an integer)."""
        return int(round(1.0 / (self.sensor.rate_hz * self.sim.control_dt_s)))

    @property
    def physics_steps_per_control(self) -> int:
        return int(round(self.sim.control_dt_s / self.physics.timestep_s))


# ---- the rules of a key, from its field ------------------------------------------


@dataclass(frozen=True, slots=True)
class KeySpec:
    """One scenario key as its field declares it (validation, reference, fuzzing).

    Attributes:
      path: dotted key path; items of an array of tables as ``table.array[].key``.
      kind: "float", "int", "bool", "str", "table" or "array" (of tables).
      default: the default value (arrays: ``()``).
      doc: the meaning.
      unit: SI unit ("" for none).
      lo, hi: numeric bounds (always finite for numbers); lo_open/hi_open: strict.
      inf: the meaning of +inf where infinity is allowed, else "".
      choices: allowed strings, or ().
      max_items, max_len: array and string limits (0 where not applicable).
      single_line: the string may not hold line breaks.
    """

    path: str
    kind: str
    default: Any
    doc: str
    unit: str = ""
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    inf: str = ""
    choices: tuple = ()
    max_items: int = 0
    max_len: int = 0
    single_line: bool = False

    def allowed(self) -> str:
        """What a value must be, in words (the end of every error message about it)."""
        if self.kind in ("float", "int"):
            unit = f" {self.unit}" if self.unit else ""
            what = "an integer" if self.kind == "int" else "a finite number"
            text = (f"{what} {'>' if self.lo_open else '>='} {_num(self.lo)} and "
                    f"{'<' if self.hi_open else '<='} {_num(self.hi)}{unit}")
            return text + (f", or inf: {self.inf}" if self.inf else "")
        if self.kind == "bool":
            return "true or false"
        if self.kind == "str":
            if self.choices:
                return "one of " + ", ".join(repr(c) for c in self.choices)
            return (f"a string of at most {self.max_len} characters"
                    + (" on one line" if self.single_line else ""))
        if self.kind == "array":
            return f"an array of at most {self.max_items} tables"
        return "a table"


def _num(v: float) -> str:
    if isinstance(v, int):
        return str(v)
    if v.is_integer() and abs(v) < 1e7:
        return str(int(v))
    return f"{v:g}"


def _unit(name: str, meta: dict) -> str:
    if "unit" in meta:
        return meta["unit"]
    for suffix, unit in UNIT_SUFFIXES:
        if name.endswith(suffix):
            return unit
    return ""


def spec_of(name: str, tp: Any, meta: dict, default: Any, path: str) -> KeySpec:
    """The :class:`KeySpec` of one dataclass field (its metadata and type)."""
    doc = meta.get("doc", "")
    if dataclasses.is_dataclass(tp):
        return KeySpec(path, "table", default, doc)
    if typing.get_origin(tp) is tuple:
        return KeySpec(path, "array", default, doc,
                       max_items=int(meta.get("max_items", DEFAULT_MAX_ITEMS)))
    if tp is bool:
        return KeySpec(path, "bool", default, doc)
    if tp is str:
        return KeySpec(path, "str", default, doc, choices=tuple(meta.get("choices", ())),
                       max_len=int(meta.get("max_len", DEFAULT_MAX_LEN)),
                       single_line=bool(meta.get("single_line", False)))
    is_int = tp is int
    big = DEFAULT_INT_MAX if is_int else DEFAULT_MAGNITUDE
    lo, lo_open = (meta["gt"], True) if "gt" in meta else (meta.get("ge", -big), False)
    hi, hi_open = (meta["lt"], True) if "lt" in meta else (meta.get("le", big), False)
    return KeySpec(path, "int" if is_int else "float", default, doc, unit=_unit(name, meta),
                   lo=lo, hi=hi, lo_open=lo_open, hi_open=hi_open, inf=meta.get("inf", ""))


def key_specs(cls: type = None, prefix: str = "") -> list[KeySpec]:
    """Every key of a config class (default: :class:`Scenario`), depth first.

    Tables come before their keys; an array of tables is followed by its items'
    keys as ``path[].key``.
    """
    cls = cls or Scenario
    hints = typing.get_type_hints(cls)
    out: list[KeySpec] = []
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        default = f.default if f.default is not dataclasses.MISSING else None
        spec = spec_of(f.name, tp, dict(f.metadata), default, prefix + f.name)
        if spec.kind == "table":
            out.append(dataclasses.replace(spec, doc=spec.doc or _first_line(tp.__doc__)))
            out.extend(key_specs(tp, f"{prefix}{f.name}."))
        elif spec.kind == "array":
            out.append(spec)
            (item_tp, _) = typing.get_args(tp)
            out.extend(key_specs(item_tp, f"{prefix}{f.name}[]."))
        else:
            out.append(spec)
    return out


def _first_line(text: str | None) -> str:
    return (text or "").strip().splitlines()[0] if text and text.strip() else ""


# ---- building from data ----------------------------------------------------------


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _fmt_path(path: tuple[str, ...]) -> str:
    return ".".join(path)


def _closest(word: str, options: list[str]) -> str:
    """'; did you mean X?' for the closest option (case-insensitive), or ''."""
    lowered = {o.lower(): o for o in options}
    close = difflib.get_close_matches(word.lower(), list(lowered), n=1, cutoff=0.5)
    return f"; did you mean {lowered[close[0]]!r}?" if close else ""


def _shown(value: Any) -> str:
    if isinstance(value, dict):
        return "a table"
    if isinstance(value, list):
        return f"an array of {len(value)}"
    text = repr(value)
    if len(text) <= 80:
        return text
    return text[:60] + f"... ({len(value) if isinstance(value, str) else len(text)} characters)"


def _fail(source: str, path: tuple[str, ...], value: Any, allowed: str) -> typing.NoReturn:
    raise ScenarioError(f"{source}: {_fmt_path(path)} = {_shown(value)}: {allowed}")


def _check_number(source: str, path: tuple[str, ...], value: float, spec: KeySpec) -> None:
    allowed = spec.allowed()
    if isinstance(value, int):
        pass
    elif math.isnan(value):
        _fail(source, path, value, f"must be a number, not nan (allowed: {allowed})")
    elif math.isinf(value):
        if value > 0 and spec.inf:
            return
        _fail(source, path, value, f"must be finite (allowed: {allowed})")
    for bad, words, bound in ((spec.lo_open and value <= spec.lo, ">", spec.lo),
                              (not spec.lo_open and value < spec.lo, ">=", spec.lo),
                              (spec.hi_open and value >= spec.hi, "<", spec.hi),
                              (not spec.hi_open and value > spec.hi, "<=", spec.hi)):
        if bad:
            _fail(source, path, value, f"must be {words} {_num(bound)} (allowed: {allowed})")


def _convert(source: str, path: tuple[str, ...], tp: Any, value: Any, meta: dict) -> Any:
    spec = spec_of(path[-1], tp, meta, None, _fmt_path(path))
    if spec.kind == "table":
        if not isinstance(value, dict):
            _fail(source, path, value, "must be a table")
        return _build(tp, value, source, path)
    if spec.kind == "array":
        (item_tp, _) = typing.get_args(tp)
        if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
            _fail(source, path, value, "must be an array of tables")
        if len(value) > spec.max_items:
            _fail(source, path, value, f"must have at most {spec.max_items} items")
        return tuple(
            _convert(source, (*path[:-1], f"{path[-1]}[{i}]"), item_tp, v, {})
            for i, v in enumerate(value)
        )
    if spec.kind == "bool":
        if not isinstance(value, bool):
            _fail(source, path, value, "must be true or false")
        return value
    if spec.kind == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            _fail(source, path, value, f"must be an integer (allowed: {spec.allowed()})")
        _check_number(source, path, value, spec)
        return value
    if spec.kind == "float":
        if isinstance(value, bool) or not isinstance(value, int | float):
            _fail(source, path, value, f"must be a number (allowed: {spec.allowed()})")
        try:
            value = float(value)
        except OverflowError:  # an integer beyond any float
            _fail(source, path, value, f"must be finite (allowed: {spec.allowed()})")
        _check_number(source, path, value, spec)
        return value
    if not isinstance(value, str):
        _fail(source, path, value, "must be a string")
    if spec.choices:
        if value not in spec.choices:
            _fail(source, path, value, "must be one of " + ", ".join(repr(c) for c in spec.choices)
                  + _closest(value, list(spec.choices)))
        return value
    if len(value) > spec.max_len:
        _fail(source, path, value, f"must be at most {spec.max_len} characters")
    allowed_controls = "" if spec.single_line else "\n\t"
    bad = next((c for c in value if (unicodedata.category(c) in ("Cc", "Cs")
                                      and c not in allowed_controls)), None)
    if bad is not None:
        _fail(source, path, value, f"must not hold control character {bad!r}"
              + (" (one line)" if spec.single_line else ""))
    return value


def _build(cls: type, data: dict, source: str, path: tuple[str, ...] = ()) -> Any:
    fields = {f.name: f for f in dataclasses.fields(cls)}
    hints = _hints(cls)
    kwargs = {}
    for key, value in data.items():
        if key not in fields:
            hint = _closest(key, list(fields))
            where = f"[{_fmt_path(path)}]" if path else "the top level"
            allowed = ", ".join(fields)
            raise ScenarioError(
                f"{source}: {_fmt_path((*path, _shown(key)[1:-1] if len(key) > 80 else key))}: "
                f"unknown key in {where}{hint} (allowed: {allowed})"
            )
        f = fields[key]
        kwargs[key] = _convert(source, (*path, key), hints[key], value, dict(f.metadata))
    return cls(**kwargs)


def _check_cross(s: Scenario, source: str) -> None:
    """Rules between keys, and the run's budget (MAX_CONTROL_STEPS and the others)."""
    dt = s.sim.control_dt_s
    ratio = dt / s.physics.timestep_s
    if abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio) or round(ratio) < 1:
        _fail(source, ("physics", "timestep_s"), s.physics.timestep_s,
              f"must divide sim.control_dt_s = {dt} a whole number of times")
    product = s.sensor.rate_hz * dt
    every = 1.0 / product if product > 0 else math.inf  # (tiny values underflow to 0)
    if not math.isfinite(every) or abs(every - round(every)) > 1e-6 or round(every) < 1:
        _fail(source, ("sensor", "rate_hz"), s.sensor.rate_hz,
              f"1/rate_hz must be a whole multiple of sim.control_dt_s = {dt}")
    steps = s.duration_s / dt
    if not steps <= MAX_CONTROL_STEPS + 0.5:  # also inf: a control step that underflows
        _fail(source, ("duration_s",), s.duration_s,
              f"{f'{steps:.0f}' if math.isfinite(steps) else 'unbounded'} control steps of "
              f"sim.control_dt_s = {dt} s exceed the budget of "
              f"{MAX_CONTROL_STEPS} (about 1 kB of memory a step): at most "
              f"{MAX_CONTROL_STEPS * dt:g} s at this control step")
    if abs(steps - round(steps)) > 1e-6:
        _fail(source, ("duration_s",), s.duration_s,
              f"must be a whole multiple of sim.control_dt_s = {dt}")
    n = s.n_control_steps
    if n > MAX_CONTROL_STEPS:
        _fail(source, ("duration_s",), s.duration_s,
              f"{n} control steps of sim.control_dt_s = {dt} s exceed the budget of "
              f"{MAX_CONTROL_STEPS} (about 1 kB of memory a step): at most "
              f"{MAX_CONTROL_STEPS * dt:g} s at this control step")
    n_phys = n * s.physics_steps_per_control
    if n_phys > MAX_PHYSICS_STEPS:
        _fail(source, ("physics", "timestep_s"), s.physics.timestep_s,
              f"{n} control steps of {s.physics_steps_per_control} physics steps are {n_phys}, "
              f"beyond the budget of {MAX_PHYSICS_STEPS} physics steps: raise timestep_s or "
              "shorten duration_s")
    if s.sensor.enabled:
        updates = (n // max(1, round(every)) + 1) * (1 + len(s.estimation.landmarks))
        if updates > MAX_FILTER_UPDATES:
            _fail(source, ("sensor", "rate_hz"), s.sensor.rate_hz,
                  f"{updates} observations (target and {len(s.estimation.landmarks)} "
                  f"landmarks) exceed the budget of {MAX_FILTER_UPDATES} filter updates: "
                  "lower rate_hz, shorten duration_s or use fewer landmarks")
    for i, p in enumerate(s.physics.patches):
        if not (p.x_max_m > p.x_min_m and p.y_max_m > p.y_min_m):
            _fail(source, ("physics", f"patches[{i}]"), (p.x_min_m, p.x_max_m, p.y_min_m,
                  p.y_max_m), "needs x_max_m > x_min_m and y_max_m > y_min_m")
    if s.sim.integrator == "seed" and s.estimation.enabled and s.estimation.guidance_uses_estimate:
        _fail(source, ("sim", "integrator"), "seed",
              "the seed's integrator steers on truth: set estimation.guidance_uses_estimate = false")
    if s.estimation.smoother != "none" and s.estimation.target_model != "cv":
        _fail(source, ("estimation", "smoother"), s.estimation.smoother,
              "needs estimation.target_model = 'cv' (the smoother has no ctrv model)")
    if s.estimation.guidance_uses_estimate and not s.estimation.enabled:
        _fail(source, ("estimation", "guidance_uses_estimate"), True,
              "needs estimation.enabled = true")
    if s.obstacles:
        _check_obstacles(s, source)


def _check_obstacles(s: Scenario, source: str) -> None:
    """Robot and target must start clear of every obstacle (their footprint, from the model)."""
    from tracker.models import obstacles as geometry  # pure; only when there are obstacles

    fp = geometry.footprint(s.robot.wheel_radius_m, s.robot.wheelbase_m)
    for i, ob in enumerate(s.obstacles):
        (shape,) = geometry.shapes_from_config([ob]) or (None,)
        if shape is None:
            continue
        for who, pose in (("robot", s.robot), ("target", s.target)):
            d = float(geometry.footprint_distance(fp, pose.x_m, pose.y_m, pose.theta_rad, shape))
            if d <= 0.0:
                _fail(source, (f"obstacles[{i}]",), (ob.x_m, ob.y_m),
                      f"overlaps the {who}'s footprint at its start ({pose.x_m}, {pose.y_m}); "
                      f"move it or the {who}")


def _resolve(s: Scenario) -> Scenario:
    """Fill in what one key derives from others: a target placed relative to the robot."""
    t = s.target
    if t.placement == "relative":
        heading = s.robot.theta_rad + t.bearing_rad
        x = s.robot.x_m + t.range_m * math.cos(heading)
        y = s.robot.y_m + t.range_m * math.sin(heading)
        if (x, y) != (t.x_m, t.y_m):
            s = dataclasses.replace(s, target=dataclasses.replace(t, x_m=x, y_m=y))
    return s


def from_dict(data: dict, source: str = "<scenario>") -> Scenario:
    """Build and validate a scenario from plain data (as TOML parses it).

    Raises:
      ScenarioError: unknown key, bad value, a rule between keys broken, or a run
        beyond the budget; the message names the source, key path, value and rule.
    """
    if not isinstance(data, dict):
        raise ScenarioError(f"{source}: a scenario is a table of keys, got {_shown(data)}")
    scenario = _resolve(_build(Scenario, data, source))
    _check_cross(scenario, source)
    return scenario


def read_text(path: str | Path, *, max_bytes: int = MAX_SCENARIO_BYTES,
              what: str = "scenario") -> str:
    """The text of a small regular UTF-8 file (a BOM is allowed).

    Special files (FIFOs, devices, directories) are refused without reading them: a
    FIFO is opened non-blocking, so a missing writer cannot hang the caller.

    Raises:
      ScenarioError: cannot open, not a regular file, bigger than ``max_bytes``, or
        not UTF-8 (the message gives the line and column of the first bad byte).
    """
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0)
                     | getattr(os, "O_CLOEXEC", 0))
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except ValueError as exc:  # a NUL in the path
        raise ScenarioError(f"{_shown(str(path))}: cannot read: {exc}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            kind = ("a directory" if stat.S_ISDIR(st.st_mode) else
                    "a FIFO" if stat.S_ISFIFO(st.st_mode) else
                    "a device" if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode) else
                    "a socket" if stat.S_ISSOCK(st.st_mode) else "not a regular file")
            raise ScenarioError(f"{path}: is {kind}; a {what} is a TOML text file")
        if st.st_size > max_bytes:
            raise ScenarioError(f"{path}: {st.st_size} bytes; a {what} file may have at most "
                                f"{max_bytes} bytes")
        chunks, size = [], 0
        while size <= max_bytes:
            try:
                chunk = os.read(fd, max_bytes + 1 - size)
            except OSError as exc:
                raise ScenarioError(f"{path}: cannot read: {exc.strerror or exc}") from None
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
        if size > max_bytes:
            raise ScenarioError(f"{path}: more than {max_bytes} bytes; a {what} file may have "
                                f"at most {max_bytes} bytes")
    finally:
        os.close(fd)
    raw = b"".join(chunks)
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = raw.count(b"\n", 0, exc.start) + 1
        col = exc.start - (raw.rfind(b"\n", 0, exc.start) + 1) + 1
        raise ScenarioError(f"{path}: not UTF-8 text: byte 0x{raw[exc.start]:02x} at line "
                            f"{line}, column {col}; save the file as UTF-8") from None


def loads(text: str, source: str = "<scenario>") -> Scenario:
    """Parse and validate scenario TOML text (``source`` names it in messages)."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{source}: not valid TOML: {exc}") from None
    except RecursionError:
        raise ScenarioError(f"{source}: not valid TOML for a scenario: arrays or tables "
                            "nested too deeply") from None
    return from_dict(data, source)


def load(path: str | Path) -> Scenario:
    """Read and validate a scenario file.

    Raises:
      ScenarioError: unreadable or special file, over MAX_SCENARIO_BYTES, not UTF-8,
        bad TOML, unknown key or bad value; the message names the file, the key
        path, the value and what is allowed.
    """
    return loads(read_text(path), str(path))


def to_dict(scenario: Any) -> dict:
    """Plain nested data (tables, arrays of tables) for a scenario or any config in it."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(scenario):
        value = getattr(scenario, f.name)
        if dataclasses.is_dataclass(value):
            out[f.name] = to_dict(value)
        elif isinstance(value, tuple):
            out[f.name] = [to_dict(v) for v in value]
        else:
            out[f.name] = value
    return out


def with_overrides(scenario: Scenario, overrides: dict[str, Any],
                   source: str = "--vary") -> Scenario:
    """A copy with dotted keys set (``{"guidance.N": 5}``), validated like a file.

    A key ``name[i].key`` sets an element of an array of tables (``obstacles[0].x_m``);
    linked keys ``a.b+c.d`` take values ``"x+y"`` and set both (one sweep axis).
    """
    data = to_dict(scenario)
    for dotted, value in _expand_linked(overrides, source).items():
        keys = dotted.split(".")
        node = data
        for depth, key in enumerate(keys[:-1]):
            indexed = _INDEXED.fullmatch(key)
            if indexed is not None:
                # An element of an array of tables: obstacles[0].radius_m
                name, index = indexed.group(1), int(indexed.group(2))
                items = node.get(name)
                if not isinstance(items, list) or not index < len(items):
                    n = len(items) if isinstance(items, list) else 0
                    raise ScenarioError(
                        f"{source}: {'.'.join(keys[:depth + 1])}: no such element "
                        f"({name} has {n})")
                node = items[index]
                continue
            if key not in node or not isinstance(node[key], dict):
                valid = [k for k, v in node.items() if isinstance(v, dict)]
                hint = _closest(key, valid)
                raise ScenarioError(
                    f"{source}: {'.'.join(keys[:depth + 1])}: no such table{hint} "
                    f"(tables: {', '.join(valid)})"
                )
            node = node[key]
        if keys[-1] not in node or isinstance(node[keys[-1]], dict | list):
            valid = [k for k, v in node.items() if not isinstance(v, dict | list)]
            hint = _closest(keys[-1], valid)
            raise ScenarioError(f"{source}: {dotted}: no such key{hint} "
                                f"(keys here: {', '.join(valid)})")
        node[keys[-1]] = value
    return from_dict(data, source)


def _plain_value(text: str) -> Any:
    """One part of a linked value, read as TOML would: bool, int, float, else string."""
    t = text.strip()
    if t in ("true", "false"):
        return t == "true"
    for kind in (int, float):
        try:
            return kind(t)
        except ValueError:
            pass
    return t


def _expand_linked(overrides: dict[str, Any], source: str) -> dict[str, Any]:
    """Linked keys set together: ``{"guidance.law+guidance.reference": "linear+world"}``
    is ``{"guidance.law": "linear", "guidance.reference": "world"}`` (one sweep axis that
    moves two keys at once)."""
    out: dict[str, Any] = {}
    for dotted, value in overrides.items():
        if "+" not in dotted:
            out[dotted] = value
            continue
        keys = dotted.split("+")
        parts = str(value).split("+")
        if len(parts) != len(keys):
            raise ScenarioError(f"{source}: {dotted} = {value!r}: a linked key takes one value "
                                f"per key, joined by '+' ({len(keys)} here)")
        out.update({k: _plain_value(v) for k, v in zip(keys, parts, strict=True)})
    return out


def key_paths(scenario: Scenario | None = None) -> list[str]:
    """Every scalar key of a scenario as a dotted path (for help texts and --vary);
    elements of top-level arrays of tables as ``name[i].key``."""
    data = to_dict(scenario or Scenario())
    out: list[str] = []

    def walk(node: dict, prefix: str) -> None:
        for k, v in node.items():
            if isinstance(v, dict):
                walk(v, f"{prefix}{k}.")
            elif isinstance(v, list):
                if not prefix:
                    for i, item in enumerate(v):
                        walk(item, f"{k}[{i}].")
            else:
                out.append(prefix + k)

    walk(data, "")
    return out


# ---- writing TOML ----------------------------------------------------------------


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        escaped = value.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n")
        return f'"{escaped}"'
    raise TypeError(f"cannot write {value!r} to TOML")


def dumps(scenario: Scenario) -> str:
    """The resolved scenario as TOML, every default written out; loads back equal."""
    data = to_dict(scenario)
    lines = ["# Resolved scenario: every key, defaults filled in. Re-run it with `tracker run`."]
    tables, top_arrays = [], []
    for key, value in data.items():
        if isinstance(value, dict):
            tables.append((key, value))
        elif isinstance(value, list):
            top_arrays.append((key, value))
        else:
            lines.append(f"{key} = {_toml_value(value)}")

    def write_table(name: str, table: dict) -> None:
        arrays = []
        lines.append("")
        lines.append(f"[{name}]")
        for k, v in table.items():
            if isinstance(v, list):
                arrays.append((k, v))
            else:
                lines.append(f"{k} = {_toml_value(v)}")
        for k, items in arrays:
            for item in items:
                lines.append("")
                lines.append(f"[[{name}.{k}]]")
                for ik, iv in item.items():
                    lines.append(f"{ik} = {_toml_value(iv)}")

    for name, table in tables:
        write_table(name, table)
    for name, items in top_arrays:
        for item in items:
            lines.append("")
            lines.append(f"[[{name}]]")
            for ik, iv in item.items():
                lines.append(f"{ik} = {_toml_value(iv)}")
    return "\n".join(lines) + "\n"


def dump(scenario: Scenario, path: str | Path) -> None:
    """Write the resolved scenario (every key) as TOML, atomically."""
    from tracker.core import safe_io

    safe_io.write_text(path, dumps(scenario))
