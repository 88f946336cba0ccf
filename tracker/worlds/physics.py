"""The physics world: robot and target as MuJoCo models, stepped by the runner.

:func:`compile_model` builds the scene of a scenario from ``models/scene.xml`` and
two copies of ``models/robot.xml`` (prefixes ``robot_`` and ``target_``) with
MjSpec: wheels sized from ``[robot]``, initial poses, floor friction, patches of
other friction, torque limits, and the deliberate geometry errors of ``[physics]``
(for UMBmark). :class:`MujocoBackend` implements :class:`tracker.worlds.backend.Backend`.

Wheel-speed control runs inside MuJoCo. Each wheel motor is a general actuator whose
control is the wheel-speed target w_ref and whose activation integrates it
(``dyntype="integrator"``); with gain ki on the activation and affine bias
(0, -ki, -kp) on the joint angle and speed, its torque is
``kp (w_ref - w) + ki I``, clamped to the torque limit (``forcerange``), where the
integral of the speed error I = act - q - (kp / ki) w_ref. Evaluated at every physics
step on the step's state and held over it (the scene integrates with ``Euler``, which
takes the speed term explicitly, see models/scene.xml), this is the sampled PI of
:func:`wheel_pi_design` (period = physics timestep, ZOH), and the physics steps of one
control step run in one ``mj_step(model, data, nstep)`` call. Once per control step
the backend moves the activation so that I carries over a change of w_ref (the
kp w_ref term is carried in it, and the first step's error is integrated with the new
target, as the sampled PI does) and applies the anti-windup: when the step ended
saturated with the error pushing further into saturation, I keeps its value from the
start of the step and is held over the next one (conditional integration, decided at
the control rate; the Python :class:`tracker.models.wheel_control.WheelPI` decides it
every physics step).
Why not once per control step in Python: a PI at 50 Hz would have to be slowed from
30 to about 8 rad/s to stay stable on a slipping wheel, whose inertia is ~5x smaller
than the rolling one (``design_wheel_pi`` reports ``free_wheel_stable``).

Geometry is read back from the compiled model (``true_*`` attributes); the geometry
the robot *believes* (``wheel_radius_m``, ``wheelbase_m``, what odometry uses) is
that with the scenario's deliberate errors removed — the same thing when they are 0.

This module imports mujoco; the core imports it only when the physics backend is
asked for (``tracker.core.runner.make_backend``).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math

import mujoco
import numpy as np

from tracker import assets
from tracker.core.run_data import PHYSICS_COLUMNS
from tracker.core.scenario import ObstacleConfig, PatchConfig, Scenario, ScenarioError
from tracker.core.state import BackendStep, Pose2D, WheelCommand
from tracker.models.obstacles import TYRE_HALF_WIDTH_M, chassis_half_width_m
from tracker.models.wheel_control import PIGains, WheelPIDesign, WheelPlant, design_wheel_pi
from tracker.worlds.backend import OBSTACLE_HEIGHT_M, EncoderModel, SimulationError

MODELS_DIR = assets.models_dir()
SCENE_XML = MODELS_DIR / "scene.xml"
ROBOT_XML = MODELS_DIR / "robot.xml"
_LOG = logging.getLogger("tracker.mujoco")

# ---- names in models/robot.xml (unprefixed) -------------------------------------
CHASSIS_BODY = "chassis"
ROOT_JOINT = "root"
CHASSIS_GEOM = "chassis_box"
HEADING_GEOM = "heading_arrow"
FRONT_CASTER_GEOM = "front_caster"
BACK_CASTER_GEOM = "back_caster"
IMU_SITE = "imu"
FOLLOW_CAMERA = "follow"  # robot_follow, target_follow: top-down, following each robot
LEFT_HUB_SITE = "left_hub"
RIGHT_HUB_SITE = "right_hub"
LEFT_WHEEL_BODY = "left_wheel"
RIGHT_WHEEL_BODY = "right_wheel"
LEFT_WHEEL_JOINT = "left_wheel_joint"
RIGHT_WHEEL_JOINT = "right_wheel_joint"
LEFT_TYRE_GEOM = "left_tyre"    # visual only (contype = conaffinity = 0): mass, inertia, looks
RIGHT_TYRE_GEOM = "right_tyre"
LEFT_TYRE_CONTACT_GEOM = "left_tyre_contact"   # the sphere that touches the floor
RIGHT_TYRE_CONTACT_GEOM = "right_tyre_contact"
LEFT_MOTOR = "left_motor"
RIGHT_MOTOR = "right_motor"
LEFT_ENCODER_SENSOR = "left_encoder"
RIGHT_ENCODER_SENSOR = "right_encoder"
LEFT_WHEEL_SPEED_SENSOR = "left_wheel_speed"
RIGHT_WHEEL_SPEED_SENSOR = "right_wheel_speed"
GYRO_SENSOR = "gyro"
LEFT_HUB_VELOCITY_SENSOR = "left_hub_velocity"
RIGHT_HUB_VELOCITY_SENSOR = "right_hub_velocity"
BODY_MATERIAL = "body_paint"
TYRE_MATERIAL = "tyre_rubber"
CASTER_MATERIAL = "caster_steel"
HEADING_MATERIAL = "heading_mark"

# ---- names in models/scene.xml, and what compile_model adds ----------------------
FLOOR_GEOM = "floor"
TOP_CAMERA = "top_down"
SUN_LIGHT = "sun"
FILL_LIGHT = "fill"
SKY_TEXTURE = "sky_gradient"
FLOOR_TEXTURE = "floor_grid"
FLOOR_MATERIAL = "floor_tiles"
ICE_MATERIAL = "ice_sheet"
CARPET_MATERIAL = "carpet_pile"
PATCH_GEOM_PREFIX = "patch_"  # patch_0, patch_1, ... in [[physics.patches]] order
OBSTACLE_GEOM_PREFIX = "obstacle_"  # obstacle_<i>, i the index in [[obstacles]]
OBSTACLE_MATERIAL = "obstacle_stone"
OBSTACLE_FRICTION = 0.5

ROBOT_PREFIX = "robot_"
TARGET_PREFIX = "target_"
TARGET_RGBA = (0.85, 0.25, 0.15, 1.0)

PATCH_THICKNESS_M = 0.002   # a patch is a box whose top is this far above the floor
PATCH_EXTENT_LIMIT_M = 1e3  # infinite patch bounds are clipped to this
CASTER_RADIUS_M = 0.02
SLIP_SPEED_FLOOR_MPS = 0.01  # below this rim and hub speed, slip is reported as 0
SIDESLIP_SPEED_FLOOR_MPS = 0.05  # below this axle-centre speed, side slip is reported as 0
WHEEL_RADIUS_RANGE_M = (0.025, 0.3)
MIN_CHASSIS_HALF_WIDTH_M = 0.03

def _yaw_quat(theta_rad: float) -> list[float]:
    return [math.cos(0.5 * theta_rad), 0.0, 0.0, math.sin(0.5 * theta_rad)]


def yaw_from_quat(w: float, x: float, y: float, z: float) -> float:
    """Yaw (rad, CCW about world z, in [-pi, pi]) of a MuJoCo wxyz quaternion."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _robot_spec(radius_left_m: float, radius_right_m: float, wheelbase_m: float,
                torque_limit_Nm: float, rgba: tuple[float, ...] | None) -> mujoco.MjSpec:
    """models/robot.xml, its wheels sized and its motors limited (sizes checked).

    Each wheel's contact sphere has the wheel's radius, centred on the hub: one contact
    point right under the hub, so the rolling radius is the wheel radius, the
    wheelbase is the distance between the two contact points, and a turn does not
    scrub (a cylinder on its side touches at both edges, which fight in a turn).
    """
    spec = mujoco.MjSpec.from_file(str(ROBOT_XML))
    chassis = spec.body(CHASSIS_BODY)
    half_y = 0.5 * wheelbase_m
    box = spec.geom(CHASSIS_GEOM)
    box.size = [box.size[0], chassis_half_width_m(box.size[1], wheelbase_m), box.size[2]]
    axle_z = 0.5 * (radius_left_m + radius_right_m)
    chassis.pos = [0.0, 0.0, axle_z]
    for name in (FRONT_CASTER_GEOM, BACK_CASTER_GEOM):
        caster = spec.geom(name)
        caster.size = [CASTER_RADIUS_M, 0.0, 0.0]
        caster.pos = [caster.pos[0], 0.0, CASTER_RADIUS_M - axle_z]
    for side, radius in ((1.0, radius_left_m), (-1.0, radius_right_m)):
        body, geom, contact, site = (
            (LEFT_WHEEL_BODY, LEFT_TYRE_GEOM, LEFT_TYRE_CONTACT_GEOM, LEFT_HUB_SITE) if side > 0
            else (RIGHT_WHEEL_BODY, RIGHT_TYRE_GEOM, RIGHT_TYRE_CONTACT_GEOM, RIGHT_HUB_SITE))
        # Unequal radii tilt the axle slightly; the hub sits on its own tyre.
        spec.body(body).pos = [0.0, side * half_y, radius - axle_z]
        spec.site(site).pos = [0.0, side * half_y, radius - axle_z]
        spec.geom(geom).size = [radius, TYRE_HALF_WIDTH_M, 0.0]
        spec.geom(contact).size = [radius, 0.0, 0.0]
    for name in (LEFT_MOTOR, RIGHT_MOTOR):
        # The control is a wheel-speed target (unlimited here: the runner saturates
        # it); the torque is what the motor limit clamps.
        spec.actuator(name).forcerange = [-torque_limit_Nm, torque_limit_Nm]
    if rgba is not None:
        spec.material(BODY_MATERIAL).rgba = list(rgba)
    return spec


def _add_patch(spec: mujoco.MjSpec, index: int, patch: PatchConfig, floor_friction: float
               ) -> None:
    lim = PATCH_EXTENT_LIMIT_M
    x0, x1 = max(patch.x_min_m, -lim), min(patch.x_max_m, lim)
    y0, y1 = max(patch.y_min_m, -lim), min(patch.y_max_m, lim)
    half_z = 0.5 * PATCH_THICKNESS_M
    spec.worldbody.add_geom(
        name=f"{PATCH_GEOM_PREFIX}{index}", type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[0.5 * (x1 - x0), 0.5 * (y1 - y0), half_z],
        pos=[0.5 * (x0 + x1), 0.5 * (y0 + y1), PATCH_THICKNESS_M - half_z],
        friction=[patch.friction, 0.005, 0.0001], contype=1, conaffinity=2,
        material=ICE_MATERIAL if patch.friction < floor_friction else CARPET_MATERIAL)


def _add_obstacle(spec: mujoco.MjSpec, index: int, obstacle: ObstacleConfig) -> None:
    """A static prism on the floor: a cylinder (circle) or a box, colliding with both robots.

    contype 1 / conaffinity 2, as the floor: robot geoms (contype 2 / conaffinity 1)
    touch it; world geoms never touch each other.
    """
    half_z = 0.5 * OBSTACLE_HEIGHT_M
    if obstacle.shape == "circle":
        kind, size, quat = mujoco.mjtGeom.mjGEOM_CYLINDER, [obstacle.radius_m, half_z, 0.0], \
            [1.0, 0.0, 0.0, 0.0]
    else:
        kind, size = mujoco.mjtGeom.mjGEOM_BOX, [obstacle.half_length_m, obstacle.half_width_m,
                                                  half_z]
        quat = _yaw_quat(obstacle.theta_rad)
    spec.worldbody.add_geom(
        name=f"{OBSTACLE_GEOM_PREFIX}{index}", type=kind, size=size,
        pos=[obstacle.x_m, obstacle.y_m, half_z], quat=quat, contype=1, conaffinity=2,
        friction=[OBSTACLE_FRICTION, 0.005, 0.0001], material=OBSTACLE_MATERIAL)


def _check_geometry(scenario: Scenario) -> None:
    """Refuse wheel sizes models/robot.xml cannot carry, naming the scenario key."""
    phys, robot = scenario.physics, scenario.robot
    lo, hi = WHEEL_RADIUS_RANGE_M
    where = f"scenario {scenario.name!r}"
    for err_key, err in (("left_wheel_radius_error", phys.left_wheel_radius_error),
                         ("right_wheel_radius_error", phys.right_wheel_radius_error)):
        r = robot.wheel_radius_m * (1.0 + err)
        if not lo <= r <= hi:
            scaled = f" (x (1 + physics.{err_key}) = {r:.4g} m)" if err else ""
            raise ScenarioError(
                f"{where}: robot.wheel_radius_m = {robot.wheel_radius_m}{scaled}: the physics "
                f"world's robot model carries wheel radii from {lo} to {hi} m")
    narrowest = 2.0 * (MIN_CHASSIS_HALF_WIDTH_M + TYRE_HALF_WIDTH_M + 0.01)
    b = robot.wheelbase_m * (1.0 + min(phys.wheelbase_error, 0.0))
    if b < narrowest:
        raise ScenarioError(
            f"{where}: robot.wheelbase_m = {robot.wheelbase_m}: the physics world's robot "
            f"model needs a wheelbase of at least {narrowest:.3f} m")


def _mujoco_warning(message: str) -> None:
    _LOG.debug("MuJoCo: %s", message)


def keep_mujoco_log_out_of_cwd() -> None:
    """Send MuJoCo's warnings to the ``tracker.mujoco`` logger (debug level).

    MuJoCo's default warning handler prints and appends to ./MUJOCO_LOG.TXT in
    whatever directory the process runs in; a diverged run's warning is already in
    its SimulationError (the warning's name and count), so the text goes nowhere
    unless that logger is configured. Process-wide (MuJoCo has one handler); called
    by :func:`build_spec`, which every model this package makes goes through.
    """
    if mujoco.get_mju_user_warning() is not _mujoco_warning:
        mujoco.set_mju_user_warning(_mujoco_warning)


def build_spec(scenario: Scenario) -> mujoco.MjSpec:
    """The scene of a scenario as an (uncompiled) MjSpec; see :func:`compile_model`.

    Raises:
      tracker.core.scenario.ScenarioError: wheel geometry models/robot.xml cannot carry.
    """
    keep_mujoco_log_out_of_cwd()
    _check_geometry(scenario)
    phys, robot, target = scenario.physics, scenario.robot, scenario.target
    spec = mujoco.MjSpec.from_file(str(SCENE_XML))
    spec.option.timestep = phys.timestep_s
    spec.option.noslip_iterations = phys.noslip_iterations
    floor = spec.geom(FLOOR_GEOM)
    floor.friction = [phys.floor_friction, floor.friction[1], floor.friction[2]]
    for i, patch in enumerate(phys.patches):
        _add_patch(spec, i, patch, phys.floor_friction)
    for i, obstacle in enumerate(scenario.obstacles):
        if obstacle.enabled:
            _add_obstacle(spec, i, obstacle)
    r, b = robot.wheel_radius_m, robot.wheelbase_m
    bodies = (
        (ROBOT_PREFIX, robot.x_m, robot.y_m, robot.theta_rad,
         _robot_spec(r * (1.0 + phys.left_wheel_radius_error),
                     r * (1.0 + phys.right_wheel_radius_error),
                     b * (1.0 + phys.wheelbase_error), phys.motor_torque_limit_Nm, None)),
        (TARGET_PREFIX, target.x_m, target.y_m, target.theta_rad,
         _robot_spec(r, r, b, phys.motor_torque_limit_Nm, TARGET_RGBA)),
    )
    for prefix, x, y, theta, child in bodies:
        frame = spec.worldbody.add_frame(pos=[x, y, 0.0], quat=_yaw_quat(theta))
        frame.attach_body(child.body(CHASSIS_BODY), prefix, "")
    # Camera straight down over both starting points, wide enough for both and a margin.
    cx, cy = 0.5 * (robot.x_m + target.x_m), 0.5 * (robot.y_m + target.y_m)
    half_extent = 0.5 * max(abs(robot.x_m - target.x_m), abs(robot.y_m - target.y_m)) + 3.0
    camera = spec.camera(TOP_CAMERA)
    camera.pos = [cx, cy, half_extent / math.tan(math.radians(0.5 * camera.fovy))]
    return spec


def compile_model(scenario: Scenario) -> mujoco.MjModel:
    """The MuJoCo model the physics backend steps for ``scenario``.

    Robot and target are models/robot.xml attached with prefixes ``robot_`` and
    ``target_`` at their initial poses; wheels sized from ``robot.wheel_radius_m``
    and ``robot.wheelbase_m`` (the robot's also scaled by ``physics.*_error``);
    floor friction, patches (``patch_<i>`` boxes) and torque limits from
    ``[physics]``; the wheel motors carry the gains of :func:`wheel_pi_design`.
    Variants (a floor that does not slip, say) are scenario variants:
    see :func:`no_slip_variant`.

    Raises:
      tracker.core.scenario.ScenarioError: wheel geometry models/robot.xml cannot carry,
        or a wheel PI that is unstable at the physics timestep.
    """
    return _compile(scenario)[0]


def _compile(scenario: Scenario) -> tuple[mujoco.MjModel, WheelPIDesign]:
    model = build_spec(scenario).compile()
    try:
        design = wheel_pi_design(scenario, model)
    except ValueError as exc:
        raise ScenarioError(
            f"scenario {scenario.name!r}: physics.wheel_pi_bandwidth_radps = "
            f"{scenario.physics.wheel_pi_bandwidth_radps}: {exc}") from None
    set_wheel_pi_gains(model, design.gains)
    return model, design


def set_wheel_pi_gains(model: mujoco.MjModel, gains: PIGains) -> None:
    """Write the PI gains into every wheel motor of a compiled model (in place).

    Torque = gainprm[0] act + biasprm[1] q + biasprm[2] dq/dt = ki (act - q) - kp dq/dt.
    """
    model.actuator_gainprm[:, 0] = gains.ki_Nm_per_rad
    model.actuator_biasprm[:, :3] = (0.0, -gains.ki_Nm_per_rad, -gains.kp_Nms_per_rad)


def robot_weight_N(scenario: Scenario) -> float:
    """The robot's weight in the compiled model (N): its whole body tree's mass times g."""
    model = compile_model(scenario)
    body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, ROBOT_PREFIX + CHASSIS_BODY)
    return float(model.body_subtreemass[body]) * abs(float(model.opt.gravity[2]))


def no_slip_variant(scenario: Scenario, friction: float = 5.0) -> Scenario:
    """The same scenario on a floor (and patches) too grippy for the motors to slip."""
    phys = scenario.physics
    patches = tuple(dataclasses.replace(p, friction=max(p.friction, friction))
                    for p in phys.patches)
    return dataclasses.replace(scenario, physics=dataclasses.replace(
        phys, floor_friction=max(phys.floor_friction, friction), patches=patches))


# ---- reading the compiled model ------------------------------------------------


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class _RobotIds:
    qpos_root: int
    dof_root: int
    qpos_wheels: tuple[int, int]
    dof_wheels: tuple[int, int]
    actuators: tuple[int, int]
    gyro: int
    encoders: tuple[int, int]
    hub_velocity: tuple[int, int]
    wheel_speed: tuple[int, int]
    tyres: tuple[int, int]  # the contact spheres: their radius is the rolling radius
    wheel_bodies: tuple[int, int]
    chassis: int


def _ids(model: mujoco.MjModel, prefix: str) -> _RobotIds:
    def obj(kind: mujoco.mjtObj, name: str) -> int:
        i = mujoco.mj_name2id(model, kind, prefix + name)
        if i < 0:
            raise ValueError(f"compiled model has no {kind.name} named {prefix + name!r}")
        return i

    j = mujoco.mjtObj.mjOBJ_JOINT
    joints = (obj(j, LEFT_WHEEL_JOINT), obj(j, RIGHT_WHEEL_JOINT))
    s = mujoco.mjtObj.mjOBJ_SENSOR
    g = mujoco.mjtObj.mjOBJ_GEOM
    b = mujoco.mjtObj.mjOBJ_BODY
    a = mujoco.mjtObj.mjOBJ_ACTUATOR
    return _RobotIds(
        qpos_root=int(model.jnt_qposadr[obj(j, ROOT_JOINT)]),
        dof_root=int(model.jnt_dofadr[obj(j, ROOT_JOINT)]),
        qpos_wheels=tuple(int(model.jnt_qposadr[i]) for i in joints),
        dof_wheels=tuple(int(model.jnt_dofadr[i]) for i in joints),
        actuators=(obj(a, LEFT_MOTOR), obj(a, RIGHT_MOTOR)),
        gyro=int(model.sensor_adr[obj(s, GYRO_SENSOR)]),
        encoders=(int(model.sensor_adr[obj(s, LEFT_ENCODER_SENSOR)]),
                  int(model.sensor_adr[obj(s, RIGHT_ENCODER_SENSOR)])),
        wheel_speed=(int(model.sensor_adr[obj(s, LEFT_WHEEL_SPEED_SENSOR)]),
                     int(model.sensor_adr[obj(s, RIGHT_WHEEL_SPEED_SENSOR)])),
        hub_velocity=(int(model.sensor_adr[obj(s, LEFT_HUB_VELOCITY_SENSOR)]),
                      int(model.sensor_adr[obj(s, RIGHT_HUB_VELOCITY_SENSOR)])),
        tyres=(obj(g, LEFT_TYRE_CONTACT_GEOM), obj(g, RIGHT_TYRE_CONTACT_GEOM)),
        wheel_bodies=(obj(b, LEFT_WHEEL_BODY), obj(b, RIGHT_WHEEL_BODY)),
        chassis=obj(b, CHASSIS_BODY),
    )


def wheel_plant(model: mujoco.MjModel, prefix: str = ROBOT_PREFIX) -> WheelPlant:
    """The wheel-speed plant of one robot, from the compiled model.

    The wheel's own inertia about its axle (armature included) is the diagonal of
    the joint-space inertia at that dof; the chassis mass it pushes is half the
    robot's, reflected through the mean wheel radius: J = J_wheel + m r^2 / 2.
    """
    ids = _ids(model, prefix)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    dense = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, dense)
    dof = ids.dof_wheels[0]
    free = float(dense[dof, dof])
    radius = float(np.mean([model.geom_size[g, 0] for g in ids.tyres]))
    mass = float(model.body_subtreemass[ids.chassis])
    act = ids.actuators[0]
    return WheelPlant(inertia_kgm2=free + 0.5 * mass * radius**2, free_inertia_kgm2=free,
                      damping_Nms_per_rad=float(model.dof_damping[dof]),
                      torque_limit_Nm=float(model.actuator_forcerange[act, 1]))


def wheel_pi_design(scenario: Scenario, model: mujoco.MjModel | None = None) -> WheelPIDesign:
    """The wheel-speed PI the physics backend runs for ``scenario``, with its checks."""
    model = build_spec(scenario).compile() if model is None else model
    return design_wheel_pi(wheel_plant(model), period_s=float(model.opt.timestep),
                           bandwidth_radps=scenario.physics.wheel_pi_bandwidth_radps,
                           damping_ratio=scenario.physics.wheel_pi_damping_ratio)


def _drop_warning(_message: str) -> None:
    """MuJoCo's warning text, dropped: :meth:`MujocoBackend._check` reports it instead."""


def route_warnings() -> None:
    """Stop MuJoCo printing its raw "WARNING: Nan, Inf ..." to stderr (process-wide).

    MuJoCo's default handler prints every warning (and appends it to MUJOCO_LOG.TXT);
    the backend already reads ``data.warning`` after every control step and raises a
    :class:`SimulationError` that names the warning, the time, the timestep and the
    torque limit, so the raw line would only repeat it less clearly. Called by
    :class:`MujocoBackend` when it is built; idempotent.
    """
    mujoco.set_mju_user_warning(_drop_warning)


class MujocoBackend:
    """Robot and target as MuJoCo robots on a floor with friction patches.

    Per control step it sets the four wheel-speed targets as the motors' controls,
    carries the PI integrals across the change (anti-windup included, see the module
    docstring), steps the model ``control_dt / timestep`` times in one
    ``mj_step(model, data, nstep)`` call, then reads encoders, gyro, wheel speeds and
    slip from the MJCF sensors, and true chassis poses and torques from the state.

    Truth (poses, torques) is the state at the end of the control step. The sensors
    are MuJoCo sensor samples, which mj_step takes before it integrates: 1 physics
    step older, all of one instant, as a real IMU and encoder sample is never quite
    at the control instant.

    Slip, per wheel: (rim speed - hub speed) / max(|rim|, |hub|) along the chassis'
    forward axis, clipped to [-1, 1]: 0 rolling, 1 spinning in place, -1 locked and
    sliding (0 when both speeds are below 1 cm/s).

    Skid, per wheel: the sideways (body y) velocity of the wheel's contact point over
    the floor, from the same hub velocimeter: the hub's own y velocity plus the roll
    rate times the wheel radius (the contact point is one radius below the hub; the
    wheel's spin about its axle moves the contact point along x only). Side slip: the
    angle from the chassis' longitudinal axis to the velocity of the axle centre (the
    mean of the two hubs', a rigid body), ``atan2(v_lat, |v_long|)`` (0 below 5 cm/s). Both are 0 for a
    differential drive that rolls and grows as a turn outruns the tyres' grip.

    Attributes:
      model, data: the compiled model and its state (the renderer reads them).
      wheel_radius_m, wheelbase_m: the geometry the robot believes (odometry's).
      true_wheel_radii_m, true_wheelbase_m: the robot's compiled geometry.
      max_wheel_speed_radps: the speed at which axle damping takes half the motor
        torque, leaving the other half to accelerate and turn.
      pi_design: the wheel-speed PI in use and its python-control figures.
    """

    name = "physics"
    extra_columns = PHYSICS_COLUMNS

    def __init__(self, scenario: Scenario, encoder_rng: np.random.Generator):
        route_warnings()
        self._scenario = scenario
        self.model, self.pi_design = _compile(scenario)
        self.data = mujoco.MjData(self.model)
        d = self.data
        # Views of the state, kept: each attribute access of MjData builds a new array
        # view (~1 us), and a control step reads these a dozen times.
        self._qpos, self._qvel, self._act, self._ctrl = d.qpos, d.qvel, d.act, d.ctrl
        self._sensordata, self._force = d.sensordata, d.actuator_force
        self._warnings = d.warning.number
        m, phys = self.model, scenario.physics
        self._robot = _ids(m, ROBOT_PREFIX)
        self._target = _ids(m, TARGET_PREFIX)
        r = self._robot
        self.true_wheel_radii_m = tuple(float(m.geom_size[g, 0]) for g in r.tyres)
        pos_l, pos_r = (m.body_pos[i] for i in r.wheel_bodies)
        self.true_wheelbase_m = float(pos_l[1] - pos_r[1])
        self.wheel_radius_m = 0.5 * (
            self.true_wheel_radii_m[0] / (1.0 + phys.left_wheel_radius_error)
            + self.true_wheel_radii_m[1] / (1.0 + phys.right_wheel_radius_error))
        self.wheelbase_m = self.true_wheelbase_m / (1.0 + phys.wheelbase_error)
        gains = self.pi_design.gains
        self.max_wheel_speed_radps = (0.5 * gains.torque_limit_Nm
                                      / self.pi_design.plant.damping_Nms_per_rad)
        self._n_sub = scenario.physics_steps_per_control
        # Control order = actuator order; speeds and targets are gathered in that order.
        wheels = [(a, d, q, k) for ids, k0 in ((r, 0), (self._target, 2))
                  for a, d, q, k in zip(ids.actuators, ids.dof_wheels, ids.qpos_wheels,
                                        (k0, k0 + 1), strict=True)]
        wheels.sort()
        if [w[0] for w in wheels] != list(range(m.nu)) or m.na != m.nu:
            raise ValueError(f"expected 4 wheel motors with one activation each as the only "
                             f"actuators, nu = {m.nu}, na = {m.na}")
        self._dofs = tuple(w[1] for w in wheels)
        self._qpos_adr = tuple(w[2] for w in wheels)
        self._command_slot = tuple(w[3] for w in wheels)
        # (actuator, qpos address, dof) per wheel; the command in actuator order is the
        # command's own order when the slots are 0..3 (the models this module builds).
        self._wheels = tuple((i, w[2], w[1]) for i, w in enumerate(wheels))
        self._slots_in_order = self._command_slot == tuple(range(len(wheels)))
        self._kp, self._ki = gains.kp_Nms_per_rad, gains.ki_Nm_per_rad
        self._limit = gains.torque_limit_Nm
        self._period = float(m.opt.timestep)
        # What a control step's Python reads, as tuples unpacked once a step: an
        # attribute lookup (and a frozen dataclass's field) costs about as much as the
        # arithmetic it feeds, and a control step has only ~20 us of Python beside
        # ~80 us of MuJoCo to keep within issue 12's 0.8.
        self._pi = (self._kp, self._ki, self._limit, self._kp / self._ki, self._period)
        t = self._target
        self._layout = (
            r.qpos_root, r.dof_root, t.qpos_root, r.gyro, r.wheel_speed[0], r.wheel_speed[1],
            r.hub_velocity[0], r.hub_velocity[1], r.actuators[0], r.actuators[1],
            *self.true_wheel_radii_m)
        self._encoder_layout = (*r.encoders, self.wheel_radius_m)
        self._mj_step = functools.partial(mujoco.mj_step, m, d, self._n_sub)
        self._encoders = EncoderModel(
            wheel_radius_m=self.wheel_radius_m, ticks_per_rev=scenario.odometry.ticks_per_rev,
            k_left_m=scenario.odometry.k_left_m, k_right_m=scenario.odometry.k_right_m,
            rng=encoder_rng)
        self._wheel_angle = [0.0, 0.0]
        self._reference = [0.0] * 4
        self._integral = [0.0] * 4
        self._obstacle_geoms = np.array(
            [i for i in range(m.ngeom) if (mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, i)
                                           or "").startswith(OBSTACLE_GEOM_PREFIX)], dtype=int)
        self._has_obstacles = bool(self._obstacle_geoms.size)
        self._geom_root = m.body_rootid[m.geom_bodyid]

    def _obstacle_contacts(self) -> tuple[bool, bool]:
        """(robot, target) has a MuJoCo contact with an obstacle geom now."""
        d = self.data
        if self._obstacle_geoms.size == 0 or d.ncon == 0:
            return False, False
        pairs = d.contact.geom[: d.ncon]
        hit = np.isin(pairs, self._obstacle_geoms)
        other = np.where(hit[:, 0], pairs[:, 1], pairs[:, 0])[hit.any(axis=1)]
        roots = set(self._geom_root[other].tolist())
        return self._robot.chassis in roots, self._target.chassis in roots

    # -- protocol -------------------------------------------------------------------

    def reset(self) -> BackendStep:
        mujoco.mj_resetData(self.model, self.data)
        mujoco.mj_forward(self.model, self.data)
        self._encoders.reset()
        self._wheel_angle = [0.0, 0.0]
        self._reference = [0.0] * 4
        self._integral = [0.0] * 4
        self._control_steps = 0
        return self._report(0, 0, 0, self._sensordata.tolist())

    def step(self, command: WheelCommand) -> BackendStep:
        robot, target = command.robot, command.target
        c = (robot.left_radps, robot.right_radps, target.left_radps, target.right_radps)
        reference = c if self._slots_in_order else tuple(c[k] for k in self._command_slot)
        self._act[:], self._ctrl[:] = self._carry_integrals(reference)
        self._mj_step()
        self._control_steps += 1
        if any(self._warnings.tolist()):
            self._check()
        sensors = self._sensordata.tolist()
        enc_l, enc_r, r = self._encoder_layout
        angle_l, angle_r = sensors[enc_l], sensors[enc_r]
        last_l, last_r = self._wheel_angle
        left, right = self._encoders.advance((angle_l - last_l) * r, (angle_r - last_r) * r)
        self._wheel_angle = (angle_l, angle_r)
        return self._report(left, right, self._n_sub, sensors)

    # -- internals ------------------------------------------------------------------

    def _carry_integrals(self, reference: list[float]) -> tuple[list[float], list[float]]:
        """Activations and their rates for the next control step.

        The motor torque is ki (act - q) - kp w = kp (w_ref - w) + ki I with
        I = act - q - (kp / ki) w_ref, and d act/dt = ctrl. At the end of a control step I
        is read back from the state and the PI's update of the next physics step is
        applied under the new reference: if that step would start saturated with the
        error pushing further into saturation, I keeps its value from the start of the
        control step that just ended and is held over the next one (ctrl = the wheel's
        speed now, so act - q moves only by what the wheel's speed changes over the step),
        otherwise it integrates (ctrl = w_ref): conditional integration, decided once per
        control step (unsaturated, with one physics step per control step, it is
        :class:`WheelPI` exactly; a saturated 0 -> 20 rad/s step overshoots 0.003 % with
        10 physics steps per control step, 0.11 % with one, WheelPI's 0.15 %).

        Args:
          reference: the four wheel-speed targets (rad/s), in actuator order.

        Returns:
          The four activations (rad) for ``data.act`` and rates (rad/s) for ``data.ctrl``.
        """
        q, v, act = self._qpos.tolist(), self._qvel.tolist(), self._act.tolist()
        kp, ki, lim, ratio, period = self._pi
        old, integral = self._reference, self._integral
        out, rates = [], []
        for i, qa, dof in self._wheels:
            angle, speed, target, before = q[qa], v[dof], reference[i], old[i]
            e = target - speed
            # The integral the state holds, with the last physics step's error
            # period * (old - w) taken under the new target, as the sampled PI
            # integrates the error of the step it computes.
            candidate = act[i] - angle - ratio * before + period * (target - before)
            u = kp * e + ki * candidate
            if (u > lim and e > 0.0) or (u < -lim and e < 0.0):
                rates.append(speed)
            else:
                integral[i] = candidate
                rates.append(target)
            out.append(angle + integral[i] + ratio * target)
        self._reference = reference
        return out, rates

    def _check(self) -> None:
        """Raise if MuJoCo warned since reset.

        MuJoCo checks qpos, qvel and qacc itself (NaN, or beyond 1e10) and, when they
        are bad, warns and resets the state: so any warning means the run diverged.
        :meth:`step` calls this only when a warning count is non-zero (one ``tolist``
        of the eight counters a step; the message is built only then).
        """
        d = self.data
        if any(self._warnings.tolist()):
            raised = [f"{mujoco.mjtWarning(i).name} x{n} (index {d.warning[i].lastinfo})"
                      for i, n in enumerate(d.warning.number) if n]
            t_end = self._control_steps * self._scenario.sim.control_dt_s
            raise SimulationError(
                f"physics diverged in the control step ending at t = {t_end:.3f} s: MuJoCo "
                f"warned {', '.join(raised)}; timestep {self.model.opt.timestep} s, torque "
                f"limit {self.pi_design.plant.torque_limit_Nm} N m")

    def _report(self, left_ticks: int, right_ticks: int, n_steps: int,
                sensors: list[float]) -> BackendStep:
        # Plain lists, read once a control step: indexing numpy arrays one scalar at a
        # time costs more than this. The step record is built once, positionally (a
        # frozen dataclass's keyword call costs more), with the collision flags in it.
        q, v, force = self._qpos.tolist(), self._qvel.tolist(), self._force.tolist()
        (a, dof, a_t, gyro, wheel_l, wheel_r, hub_l, hub_r, act_l, act_r, r_left,
         r_right) = self._layout
        roll_rate = sensors[gyro]  # chassis x, rad/s (the hub sites share its frame)
        # Sensor pairs of one instant: jointvel and the hub's velocimeter (body x, y).
        speed_l, speed_r = sensors[wheel_l], sensors[wheel_r]
        long_l, lat_l, long_r, lat_r = (sensors[hub_l], sensors[hub_l + 1], sensors[hub_r],
                                        sensors[hub_r + 1])
        rim = speed_l * r_left
        scale = max(abs(rim), abs(long_l))
        slip_l = 0.0 if scale < SLIP_SPEED_FLOOR_MPS else (rim - long_l) / scale
        rim = speed_r * r_right
        scale = max(abs(rim), abs(long_r))
        slip_r = 0.0 if scale < SLIP_SPEED_FLOOR_MPS else (rim - long_r) / scale
        v_long = 0.5 * (long_l + long_r)
        v_lat = 0.5 * (lat_l + lat_r)
        sideslip = (0.0 if math.hypot(v_long, v_lat) < SIDESLIP_SPEED_FLOOR_MPS
                    else math.atan2(v_lat, abs(v_long)))
        theta = yaw_from_quat(*q[a + 3:a + 7])
        vx, vy = v[dof], v[dof + 1]  # world frame
        lateral = -vx * math.sin(theta) + vy * math.cos(theta)
        hits = (self._obstacle_contacts() if self._has_obstacles and n_steps
                else (False, False))
        return BackendStep(
            Pose2D(q[a], q[a + 1], theta),
            Pose2D(q[a_t], q[a_t + 1], yaw_from_quat(*q[a_t + 3:a_t + 7])),
            left_ticks, right_ticks, sensors[gyro + 2],
            min(1.0, max(-1.0, slip_l)), min(1.0, max(-1.0, slip_r)),
            force[act_l], force[act_r], speed_l, speed_r,
            n_steps, self._qpos.copy(), lateral,
            lat_l + roll_rate * r_left, lat_r + roll_rate * r_right, sideslip, *hits)
