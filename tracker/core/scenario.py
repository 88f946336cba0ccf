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
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

INF = math.inf


class ScenarioError(ValueError):
    """A scenario that cannot be used: the message says where and why."""


# ---- field helpers ---------------------------------------------------------------


def _f(default: Any, doc: str = "", **rules: Any) -> Any:
    """A dataclass field with validation rules in its metadata.

    Rules: gt, ge, le, lt (numeric bounds), choices (allowed strings), integer (bool).
    """
    return field(default=default, metadata={"doc": doc, **rules})


@dataclass(frozen=True, slots=True, kw_only=True)
class SimConfig:
    control_dt_s: float = _f(0.02, "control step", gt=0.0)
    capture_radius_m: float = _f(0.5, "range at which the target counts as caught", gt=0.0)
    stop_on_capture: bool = _f(True, "end the run at capture")
    integrator: str = _f(
        "exact",
        "'exact' integrates unicycles along the arc; 'seed' reproduces the seed's "
        "explicit Euler order (goal moves first, heading set instantly)",
        choices=("exact", "seed"),
    )


@dataclass(frozen=True, slots=True, kw_only=True)
class RobotConfig:
    x_m: float = _f(0.0)
    y_m: float = _f(0.0)
    theta_rad: float = _f(0.0)
    speed_mps: float = _f(1.0, "commanded forward speed", gt=0.0)
    max_turn_rate_radps: float = _f(3.0, "turn-rate saturation; inf for none (the seed)", gt=0.0)
    wheel_radius_m: float = _f(0.05, gt=0.0)
    wheelbase_m: float = _f(0.3, "distance between the wheel contact points", gt=0.0)


@dataclass(frozen=True, slots=True, kw_only=True)
class TargetConfig:
    x_m: float = _f(10.0)
    y_m: float = _f(10.0)
    theta_rad: float = _f(math.pi / 2)
    speed_mps: float = _f(0.5, gt=0.0)
    maneuver: str = _f("straight", choices=("straight", "circle", "weave", "random"))
    turn_rate_radps: float = _f(
        0.2,
        "circle: constant turn rate; random: stationary std of the OU turn rate",
    )
    weave_amplitude_rad: float = _f(0.6, "weave: heading amplitude", ge=0.0)
    weave_period_s: float = _f(8.0, "weave: heading period", gt=0.0)
    random_tau_s: float = _f(3.0, "random: OU turn-rate correlation time", gt=0.0)


@dataclass(frozen=True, slots=True, kw_only=True)
class GuidanceConfig:
    law: str = _f("linear", choices=("linear", "rate", "pursuit"))
    N: float = _f(3.0, "navigation constant", gt=0.0)
    c_rad: float = _f(0.0, "heading offset of the linear law")


@dataclass(frozen=True, slots=True, kw_only=True)
class SensorConfig:
    enabled: bool = _f(True)
    rate_hz: float = _f(10.0, gt=0.0)
    range_sigma_m: float = _f(0.5, ge=0.0)
    bearing_sigma_rad: float = _f(0.05, ge=0.0)
    bearing_frame: str = _f("robot", choices=("robot", "world"))
    max_range_m: float = _f(INF, gt=0.0)
    dropout_probability: float = _f(0.0, "chance that a due observation is lost", ge=0.0, lt=1.0)


@dataclass(frozen=True, slots=True, kw_only=True)
class OdometryConfig:
    ticks_per_rev: int = _f(2048, gt=0, integer=True)
    k_left_m: float = _f(1e-5, "variance per metre of left-wheel travel (m^2/m)", ge=0.0)
    k_right_m: float = _f(1e-5, "variance per metre of right-wheel travel (m^2/m)", ge=0.0)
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
        "persistent small bias shows in the sum)", gt=0.0)
    slip_gyro_sigma_radps: float = _f(0.005, "gyro yaw-rate noise assumed by that test",
                                      ge=0.0)
    slip_error_sigmas: float = _f(
        1.0, "the heading error accumulated in a slip episode is covered at this many sigmas",
        gt=0.0)
    slip_episode_end_s: float = _f(0.5, "a slip episode ends after this long without a "
                                   "disagreement", gt=0.0)
    slip_innovation_probability: float = _f(
        0.99, "a target observation whose NIS exceeds this chi-square (2 dof) quantile starts "
        "an inflation hold (straight-line wheelspin, which the gyro cannot see)",
        gt=0.0, lt=1.0)
    slip_innovation_k_scale: float = _f(25.0, "k multiplier during an innovation hold",
                                        ge=1.0)
    slip_innovation_hold_s: float = _f(1.0, "length of an innovation hold", ge=0.0)


@dataclass(frozen=True, slots=True, kw_only=True)
class LandmarkConfig:
    x_m: float = _f(0.0)
    y_m: float = _f(0.0)


@dataclass(frozen=True, slots=True, kw_only=True)
class EstimationConfig:
    enabled: bool = _f(True)
    guidance_uses_estimate: bool = _f(False)
    target_model: str = _f("cv", "constant velocity or constant turn rate and velocity",
                           choices=("cv", "ctrv"))
    target_accel_sigma_mps2: float = _f(
        0.3, "target process noise: white acceleration, std of the velocity change over 1 s",
        ge=0.0)
    target_turn_accel_sigma_radps2: float = _f(
        0.1, "ctrv: white yaw acceleration, std of the turn-rate change over 1 s", ge=0.0)
    gate_probability: float = _f(0.999, "chi-square gate probability", gt=0.0, lt=1.0)
    reinit_after_rejections: int = _f(
        5, "restart the target track after this many gated-out observations in a row; 0 never",
        ge=0, integer=True)
    init_robot_pos_sigma_m: float = _f(0.02, gt=0.0)
    init_robot_theta_sigma_rad: float = _f(0.01, gt=0.0)
    init_target_pos_sigma_m: float = _f(1.0, gt=0.0)
    init_target_vel_sigma_mps: float = _f(0.2, gt=0.0)
    landmarks: tuple[LandmarkConfig, ...] = _f((), "known beacons the robot ranges to")

    #: State dimension of the robot block of the filter: x, y, theta.
    ROBOT_STATE_DIM = 3

    @property
    def target_state_dim(self) -> int:
        """Dimension of the filter's target block: 4 for cv (x, y, vx, vy), 5 for ctrv
        (x, y, theta, v, omega)."""
        return 5 if self.target_model == "ctrv" else 4


@dataclass(frozen=True, slots=True, kw_only=True)
class PatchConfig:
    x_min_m: float = _f(0.0)
    x_max_m: float = _f(1.0)
    y_min_m: float = _f(0.0)
    y_max_m: float = _f(1.0)
    friction: float = _f(0.1, gt=0.0)


@dataclass(frozen=True, slots=True, kw_only=True)
class PhysicsConfig:
    timestep_s: float = _f(0.002, gt=0.0)
    floor_friction: float = _f(1.0, gt=0.0)
    motor_torque_limit_Nm: float = _f(0.6, gt=0.0)
    patches: tuple[PatchConfig, ...] = _f(())
    noslip_iterations: int = _f(0, "MuJoCo noslip solver passes (stops soft-contact creep)",
                                ge=0, integer=True)
    wheel_pi_bandwidth_radps: float = _f(30.0, "wheel-speed PI closed-loop natural frequency",
                                         gt=0.0)
    wheel_pi_damping_ratio: float = _f(0.9, "wheel-speed PI closed-loop damping ratio", gt=0.0)
    left_wheel_radius_error: float = _f(
        0.0, "robot's true left wheel radius relative to robot.wheel_radius_m (0.01 = 1 % "
        "larger); odometry still believes the nominal radius", gt=-0.5, lt=0.5)
    right_wheel_radius_error: float = _f(
        0.0, "as left_wheel_radius_error, right wheel", gt=-0.5, lt=0.5)
    wheelbase_error: float = _f(
        0.0, "robot's true wheelbase relative to robot.wheelbase_m; odometry believes the "
        "nominal", gt=-0.5, lt=0.5)


@dataclass(frozen=True, slots=True, kw_only=True)
class Scenario:
    name: str = _f("unnamed")
    description: str = _f("")
    duration_s: float = _f(30.0, gt=0.0)
    seed: int = _f(0, ge=0, integer=True)
    sim: SimConfig = field(default_factory=SimConfig)
    robot: RobotConfig = field(default_factory=RobotConfig)
    target: TargetConfig = field(default_factory=TargetConfig)
    guidance: GuidanceConfig = field(default_factory=GuidanceConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)
    odometry: OdometryConfig = field(default_factory=OdometryConfig)
    estimation: EstimationConfig = field(default_factory=EstimationConfig)
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)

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


def _fail(source: str, path: tuple[str, ...], value: Any, allowed: str) -> typing.NoReturn:
    shown = repr(value) if not isinstance(value, dict) else "a table"
    raise ScenarioError(f"{source}: {_fmt_path(path)} = {shown}: {allowed}")


def _convert(source: str, path: tuple[str, ...], tp: Any, value: Any, meta: dict) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            _fail(source, path, value, "must be a table")
        return _build(tp, value, source, path)
    if origin is tuple:
        (item_tp, _) = typing.get_args(tp)
        if not isinstance(value, list):
            _fail(source, path, value, "must be an array of tables")
        return tuple(
            _convert(source, (*path[:-1], f"{path[-1]}[{i}]"), item_tp, v, {})
            for i, v in enumerate(value)
        )
    if tp is bool:
        if not isinstance(value, bool):
            _fail(source, path, value, "must be true or false")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            _fail(source, path, value, "must be an integer")
    elif tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            _fail(source, path, value, "must be a number")
        value = float(value)
        if math.isnan(value):
            _fail(source, path, value, "must be a number, not nan")
    elif tp is str:
        if not isinstance(value, str):
            _fail(source, path, value, "must be a string")
    choices = meta.get("choices")
    if choices is not None and value not in choices:
        _fail(source, path, value, "must be one of " + ", ".join(repr(c) for c in choices))
    for rule, ok, words in (
        ("gt", lambda v, b: v > b, "> "),
        ("ge", lambda v, b: v >= b, ">= "),
        ("lt", lambda v, b: v < b, "< "),
        ("le", lambda v, b: v <= b, "<= "),
    ):
        if rule in meta and not ok(value, meta[rule]):
            _fail(source, path, value, f"must be {words}{meta[rule]}")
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
                f"{source}: {_fmt_path((*path, key))}: unknown key in {where}{hint} "
                f"(allowed: {allowed})"
            )
        f = fields[key]
        kwargs[key] = _convert(source, (*path, key), hints[key], value, dict(f.metadata))
    return cls(**kwargs)


def _check_cross(s: Scenario, source: str) -> None:
    dt = s.sim.control_dt_s
    ratio = dt / s.physics.timestep_s
    if abs(ratio - round(ratio)) > 1e-9 * max(1.0, ratio) or round(ratio) < 1:
        _fail(source, ("physics", "timestep_s"), s.physics.timestep_s,
              f"must divide sim.control_dt_s = {dt} a whole number of times")
    every = 1.0 / (s.sensor.rate_hz * dt)
    if abs(every - round(every)) > 1e-6 or round(every) < 1:
        _fail(source, ("sensor", "rate_hz"), s.sensor.rate_hz,
              f"1/rate_hz must be a whole multiple of sim.control_dt_s = {dt}")
    steps = s.duration_s / dt
    if abs(steps - round(steps)) > 1e-6:
        _fail(source, ("duration_s",), s.duration_s,
              f"must be a whole multiple of sim.control_dt_s = {dt}")
    for i, p in enumerate(s.physics.patches):
        if not (p.x_max_m > p.x_min_m and p.y_max_m > p.y_min_m):
            _fail(source, ("physics", f"patches[{i}]"), (p.x_min_m, p.x_max_m, p.y_min_m,
                  p.y_max_m), "needs x_max_m > x_min_m and y_max_m > y_min_m")
    if s.sim.integrator == "seed" and s.estimation.enabled and s.estimation.guidance_uses_estimate:
        _fail(source, ("sim", "integrator"), "seed",
              "the seed's integrator steers on truth: set estimation.guidance_uses_estimate = false")
    if s.estimation.guidance_uses_estimate and not s.estimation.enabled:
        _fail(source, ("estimation", "guidance_uses_estimate"), True,
              "needs estimation.enabled = true")


def from_dict(data: dict, source: str = "<scenario>") -> Scenario:
    """Build and validate a scenario from plain data (as TOML parses it)."""
    scenario = _build(Scenario, data, source)
    _check_cross(scenario, source)
    return scenario


def load(path: str | Path) -> Scenario:
    """Read and validate a scenario file.

    Raises:
      ScenarioError: unreadable file, bad TOML, unknown key or bad value; the message
        names the file, the key path, the value and what is allowed.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read: {exc.strerror or exc}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from None
    return from_dict(data, str(path))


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
    """A copy with dotted keys set (``{"guidance.N": 5}``), validated like a file."""
    data = to_dict(scenario)
    for dotted, value in overrides.items():
        keys = dotted.split(".")
        node = data
        for depth, key in enumerate(keys[:-1]):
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


def key_paths(scenario: Scenario | None = None) -> list[str]:
    """Every scalar key of a scenario as a dotted path (for help texts and --vary)."""
    data = to_dict(scenario or Scenario())
    out: list[str] = []

    def walk(node: dict, prefix: str) -> None:
        for k, v in node.items():
            if isinstance(v, dict):
                walk(v, f"{prefix}{k}.")
            elif not isinstance(v, list):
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
    tables = []
    for key, value in data.items():
        if isinstance(value, dict):
            tables.append((key, value))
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
    return "\n".join(lines) + "\n"


def dump(scenario: Scenario, path: str | Path) -> None:
    Path(path).write_text(dumps(scenario), encoding="utf-8")
