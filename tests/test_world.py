"""The MuJoCo world: models, compile_model, and the physics backend's physics."""

import dataclasses
import math
import re
import subprocess
import sys

import numpy as np
import pytest

mujoco = pytest.importorskip("mujoco")

from tracker.core import scenario  # noqa: E402
from tracker.core.state import WheelCommand, WheelSpeeds  # noqa: E402
from tracker.worlds import physics as world  # noqa: E402
from tracker.worlds.backend import SimulationError  # noqa: E402

STILL = WheelSpeeds(0.0, 0.0)
NO_NOISE = {"k_left_m": 0.0, "k_right_m": 0.0}
ICE = {"x_min_m": 2.0, "x_max_m": 4.0, "y_min_m": -1.0, "y_max_m": 1.0, "friction": 0.05}
CARPET = {"x_min_m": -4.0, "x_max_m": -2.0, "y_min_m": -1.0, "y_max_m": 1.0, "friction": 1.5}
SNAKE = re.compile(r"^[a-z][a-z0-9]*(_[a-z0-9]+)*$")


def _backend(data, seed=0):
    return world.MujocoBackend(scenario.from_dict(data), np.random.default_rng(seed))


def _drive(backend, wheels, n_steps):
    step = backend.reset()
    for _ in range(n_steps):
        step = backend.step(WheelCommand(robot=wheels, target=STILL))
    return step


# ---- models --------------------------------------------------------------------


def test_model_object_counts():
    m = world.compile_model(scenario.Scenario())
    # Two robots, each: free joint (7 qpos, 6 dof) + two wheel hinges; geoms: floor +
    # per robot chassis, heading arrow, 2 casters, 2 visual tyres, 2 contact spheres.
    assert (m.nq, m.nv, m.nu, m.na) == (18, 16, 4, 4)  # one PI integrator per motor
    assert (m.nbody, m.njnt, m.ngeom, m.nsite, m.nsensor) == (7, 6, 17, 6, 14)
    assert (m.ncam, m.nlight) == (3, 2)
    with_patches = world.compile_model(scenario.from_dict({"physics": {"patches": [ICE, CARPET]}}))
    assert with_patches.ngeom == 19


def test_every_element_named_snake_case_and_unique():
    m = world.compile_model(scenario.from_dict({"physics": {"patches": [ICE, CARPET]}}))
    counts = {
        mujoco.mjtObj.mjOBJ_BODY: m.nbody, mujoco.mjtObj.mjOBJ_JOINT: m.njnt,
        mujoco.mjtObj.mjOBJ_GEOM: m.ngeom, mujoco.mjtObj.mjOBJ_SITE: m.nsite,
        mujoco.mjtObj.mjOBJ_ACTUATOR: m.nu, mujoco.mjtObj.mjOBJ_SENSOR: m.nsensor,
        mujoco.mjtObj.mjOBJ_CAMERA: m.ncam, mujoco.mjtObj.mjOBJ_LIGHT: m.nlight,
        mujoco.mjtObj.mjOBJ_MATERIAL: m.nmat, mujoco.mjtObj.mjOBJ_TEXTURE: m.ntex,
    }
    for kind, n in counts.items():
        names = [mujoco.mj_id2name(m, kind, i) for i in range(n)]
        assert all(name and SNAKE.match(name) for name in names), (kind, names)
        assert len(set(names)) == n, (kind, names)


def test_names_in_world_match_the_model():
    m = world.compile_model(scenario.from_dict({"physics": {"patches": [ICE]},
                                                "obstacles": [{"x_m": 3.0, "y_m": -2.0}]}))
    by_suffix = {
        "_BODY": mujoco.mjtObj.mjOBJ_BODY, "_JOINT": mujoco.mjtObj.mjOBJ_JOINT,
        "_GEOM": mujoco.mjtObj.mjOBJ_GEOM, "_SITE": mujoco.mjtObj.mjOBJ_SITE,
        "_SENSOR": mujoco.mjtObj.mjOBJ_SENSOR, "_MATERIAL": mujoco.mjtObj.mjOBJ_MATERIAL,
        "_TEXTURE": mujoco.mjtObj.mjOBJ_TEXTURE, "_CAMERA": mujoco.mjtObj.mjOBJ_CAMERA,
        "_LIGHT": mujoco.mjtObj.mjOBJ_LIGHT,
    }
    scene_names = {world.FLOOR_GEOM, world.TOP_CAMERA, world.SUN_LIGHT, world.FILL_LIGHT,
                   world.SKY_TEXTURE, world.FLOOR_TEXTURE, world.FLOOR_MATERIAL,
                   world.ICE_MATERIAL, world.CARPET_MATERIAL, world.OBSTACLE_MATERIAL}
    checked = 0
    for const, value in vars(world).items():
        kind = next((k for s, k in by_suffix.items() if const.endswith(s)), None)
        if kind is None or not isinstance(value, str) or const in ("PATCH_GEOM_PREFIX",
                                                                    "OBSTACLE_GEOM_PREFIX"):
            continue
        prefixes = [""] if value in scene_names else [world.ROBOT_PREFIX, world.TARGET_PREFIX]
        for p in prefixes:
            assert mujoco.mj_name2id(m, kind, p + value) >= 0, (const, p + value)
            checked += 1
    for motor in (world.LEFT_MOTOR, world.RIGHT_MOTOR):
        assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, world.ROBOT_PREFIX + motor) >= 0
    assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, world.PATCH_GEOM_PREFIX + "0") >= 0
    assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, world.OBSTACLE_GEOM_PREFIX + "0") >= 0
    assert checked > 30


def test_options_and_offscreen_buffer():
    m = world.compile_model(scenario.from_dict({"physics": {"timestep_s": 0.001,
                                                            "noslip_iterations": 2}}))
    assert m.opt.timestep == 0.001 and m.opt.noslip_iterations == 2
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    assert m.opt.enableflags == 0 and not m.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_EULERDAMP
    assert m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    assert m.vis.global_.offwidth >= 1280 and m.vis.global_.offheight >= 960


def test_casters_frictionless_wheels_take_the_floor_friction():
    m = world.compile_model(scenario.from_dict({"physics": {"floor_friction": 0.7}}))
    for name in ("robot_front_caster", "target_back_caster"):
        g = m.geom(name)
        assert g.condim[0] == 1 and g.priority[0] == 1
    assert m.geom(world.FLOOR_GEOM).friction[0] == 0.7
    assert m.geom("robot_left_tyre_contact").friction[0] < 1e-3


def test_each_tyre_touches_the_floor_at_one_point_under_its_hub():
    # The wide visual tyre touches nothing; the contact sphere, of the wheel's radius on
    # the hub, touches the floor once, straight below the hub: no scrub in turns.
    b = _backend({"robot": {"wheel_radius_m": 0.06, "wheelbase_m": 0.4}})
    m = b.model
    for side in ("left", "right"):
        vis, contact = m.geom(f"robot_{side}_tyre"), m.geom(f"robot_{side}_tyre_contact")
        assert vis.contype[0] == 0 and vis.conaffinity[0] == 0
        assert vis.size[:2] == pytest.approx([0.06, world.TYRE_HALF_WIDTH_M])
        assert contact.type[0] == mujoco.mjtGeom.mjGEOM_SPHERE and contact.size[0] == 0.06
        assert contact.rgba[3] == 0.0 and m.body(contact.bodyid[0]).mass[0] > 0.1  # vis mass
    _drive(b, STILL, 25)
    d = b.data
    tyres = {m.geom(f"robot_{s}_tyre_contact").id: s for s in ("left", "right")}
    touching = [(tyres[int(c.geom[i])], c.pos.copy()) for c in d.contact[:d.ncon]
                for i in (0, 1) if int(c.geom[i]) in tyres]
    assert sorted(s for s, _ in touching) == ["left", "right"]
    for side, pos in touching:
        assert pos[1] == pytest.approx(0.2 if side == "left" else -0.2, abs=1e-4)
        assert pos[0] == pytest.approx(0.0, abs=1e-4)


def test_patches_are_boxes_of_their_friction_on_the_floor():
    m = world.compile_model(scenario.from_dict({"physics": {"patches": [ICE, CARPET]}}))
    ice, carpet = m.geom("patch_0"), m.geom("patch_1")
    assert ice.type[0] == mujoco.mjtGeom.mjGEOM_BOX
    assert ice.friction[0] == 0.05 and carpet.friction[0] == 1.5
    assert ice.pos == pytest.approx([3.0, 0.0, world.PATCH_THICKNESS_M / 2])
    assert ice.size == pytest.approx([1.0, 1.0, world.PATCH_THICKNESS_M / 2])
    assert m.mat_rgba[ice.matid[0]] == pytest.approx(m.material(world.ICE_MATERIAL).rgba)
    assert carpet.matid[0] == m.material(world.CARPET_MATERIAL).id


def test_geometry_sized_from_the_scenario_and_read_back():
    b = _backend({"robot": {"wheel_radius_m": 0.06, "wheelbase_m": 0.4}})
    assert b.true_wheel_radii_m == (0.06, 0.06) and b.true_wheelbase_m == pytest.approx(0.4)
    assert (b.wheel_radius_m, b.wheelbase_m) == pytest.approx((0.06, 0.4))
    step = _drive(b, STILL, 25)  # settles on its wheels and casters, level
    assert b.data.qpos[2] == pytest.approx(0.06, abs=5e-4)
    assert step.robot.theta_rad == pytest.approx(0.0, abs=1e-6)


def test_deliberate_geometry_errors_for_umbmark():
    b = _backend({"physics": {"left_wheel_radius_error": 0.01, "right_wheel_radius_error": -0.01,
                              "wheelbase_error": 0.02}})
    assert b.true_wheel_radii_m == pytest.approx((0.0505, 0.0495))
    assert b.true_wheelbase_m == pytest.approx(0.306)
    assert (b.wheel_radius_m, b.wheelbase_m) == pytest.approx((0.05, 0.3))  # odometry's belief
    # Equal wheel speeds now curve right (the left wheel is larger).
    step = _drive(b, WheelSpeeds(10.0, 10.0), 50)
    assert step.robot.theta_rad < -0.02


def test_no_slip_variant():
    sc = scenario.from_dict({"physics": {"floor_friction": 0.1, "patches": [ICE, CARPET]}})
    grippy = world.no_slip_variant(sc)
    assert grippy.physics.floor_friction == 5.0
    assert [p.friction for p in grippy.physics.patches] == [5.0, 5.0]


def test_bad_geometry_and_design_are_refused_as_scenario_errors():
    with pytest.raises(scenario.ScenarioError, match=r"robot\.wheel_radius_m = 0\.5: .* 0\.025"):
        world.compile_model(scenario.from_dict({"robot": {"wheel_radius_m": 0.5}}))
    with pytest.raises(scenario.ScenarioError, match=r"robot\.wheelbase_m = 0\.1: .* at least"):
        world.compile_model(scenario.from_dict({"robot": {"wheelbase_m": 0.1}}))
    with pytest.raises(scenario.ScenarioError, match=r"wheel_pi_bandwidth_radps = 5000\.0: .*unstable"):
        _backend({"physics": {"wheel_pi_bandwidth_radps": 5000.0}})


def test_core_does_not_import_mujoco():
    code = ("import sys, tracker.worlds.backend, tracker.core.runner, tracker.core.scenario, "
            "tracker.models.wheel_control; assert 'mujoco' not in sys.modules, 'mujoco imported'")
    subprocess.run([sys.executable, "-c", code], check=True)


# ---- physics -------------------------------------------------------------------


def test_no_slip_on_grippy_floor_at_gentle_torque():
    # 5 m straight at 1 m/s on mu = 1 with 0.3 N m motors (half the slip threshold):
    # dead reckoning from the encoders within 1 % of the true distance.
    b = _backend({"physics": {"floor_friction": 1.0, "motor_torque_limit_Nm": 0.3},
                  "odometry": NO_NOISE})
    s0 = b.reset()
    slips = []
    step = s0
    while math.hypot(step.robot.x_m - s0.robot.x_m, step.robot.y_m - s0.robot.y_m) < 5.0:
        step = b.step(WheelCommand(robot=WheelSpeeds(20.0, 20.0), target=STILL))
        slips.append(max(abs(step.slip_left), abs(step.slip_right)))
    true_m = math.hypot(step.robot.x_m - s0.robot.x_m, step.robot.y_m - s0.robot.y_m)
    per_tick = 2 * math.pi * b.wheel_radius_m / 2048
    dead_reckoned_m = 0.5 * (step.encoder_left_ticks + step.encoder_right_ticks) * per_tick
    assert dead_reckoned_m == pytest.approx(true_m, rel=0.01)
    assert np.median(slips) < 0.005          # rolling (contact creep ~0.1 %)
    assert max(abs(step.torque_left_Nm), abs(step.torque_right_Nm)) <= 0.3 + 1e-12


def test_clear_slip_on_ice():
    # The same launch on ice (mu = 0.1, 0.6 N m motors): the wheels spin.
    b = _backend({"physics": {"floor_friction": 0.1}, "odometry": NO_NOISE})
    s0 = b.reset()
    slips = []
    for _ in range(50):  # 1 s
        step = b.step(WheelCommand(robot=WheelSpeeds(20.0, 20.0), target=STILL))
        slips.append(0.5 * (step.slip_left + step.slip_right))
    true_m = step.robot.x_m - s0.robot.x_m
    per_tick = 2 * math.pi * b.wheel_radius_m / 2048
    dead_reckoned_m = 0.5 * (step.encoder_left_ticks + step.encoder_right_ticks) * per_tick
    assert np.mean(slips) > 0.3
    assert dead_reckoned_m > 1.5 * true_m


def test_ice_patch_slips_where_it_lies():
    # Launching hard on an ice patch slips; launching on the floor beside it does not.
    on_ice = _backend({"robot": {"x_m": 3.0}, "physics": {"patches": [ICE]}})
    off_ice = _backend({"robot": {"x_m": 6.0}, "physics": {"patches": [ICE]}})
    a = _drive(on_ice, WheelSpeeds(20.0, 20.0), 10)
    b = _drive(off_ice, WheelSpeeds(20.0, 20.0), 10)
    assert a.slip_left > 0.5 and b.slip_left < 0.3
    assert on_ice.data.qpos[2] == pytest.approx(0.05 + world.PATCH_THICKNESS_M, abs=5e-4)


def test_wheel_speed_step_in_mujoco_matches_the_pi_design():
    # The python-control design describes what runs: a small (unsaturated) speed step,
    # 10 -> 11 rad/s while rolling, overshoots and settles as designed. One physics
    # step per control step, so every step is seen.
    b = _backend({"sim": {"control_dt_s": 0.002}, "physics": {"motor_torque_limit_Nm": 0.3}})
    design = b.pi_design
    _drive(b, WheelSpeeds(10.0, 10.0), 500)
    speeds = np.array([b.step(WheelCommand(robot=WheelSpeeds(11.0, 11.0), target=STILL))
                       .wheel_speed_left_radps for _ in range(300)])
    overshoot_pct = 100.0 * (speeds.max() - 11.0)
    settled = next(i for i in range(len(speeds)) if np.all(np.abs(speeds[i:] - 11.0) < 0.02))
    # Within a few percent of python-control's figures (measured: 14.56 % against the
    # design's 14.63 %, settling 0.172 s against 0.172 s).
    assert overshoot_pct == pytest.approx(design.overshoot_pct, rel=0.03)
    # (sample i is the sensor reading of step i: the state i physics steps after the step)
    assert 0.002 * settled == pytest.approx(design.settling_time_s, rel=0.03)


def test_native_wheel_pi_anti_windup_on_a_saturated_step():
    # 0 -> 20 rad/s at a 0.3 N m limit: the torque saturates for ~0.2 s. The integral does
    # not wind up: the speed barely overshoots (a PI without anti-windup overshoots by
    # several percent here), and the torque never exceeds the limit.
    b = _backend({"physics": {"motor_torque_limit_Nm": 0.3}})
    b.reset()
    steps = [b.step(WheelCommand(robot=WheelSpeeds(20.0, 20.0), target=STILL))
             for _ in range(50)]
    speeds = np.array([s.wheel_speed_left_radps for s in steps])
    torques = np.array([s.torque_left_Nm for s in steps])
    assert np.sum(np.abs(torques) >= 0.3 - 1e-9) >= 5  # saturated for a while
    assert np.all(np.abs(torques) <= 0.3 + 1e-12)
    assert speeds.max() < 20.0 * 1.01 and abs(speeds[-1] - 20.0) < 0.05


def test_gyro_and_wheel_speeds_report_a_spin():
    # Pivoting on point contacts: the chassis yaws as the wheel speeds say, within
    # the rolling radius under load (~0.2 %), even on a very grippy floor.
    b = _backend({"physics": {"floor_friction": 5.0}})
    _drive(b, WheelSpeeds(-6.0, 6.0), 25)
    steps = [b.step(WheelCommand(robot=WheelSpeeds(-6.0, 6.0), target=STILL)) for _ in range(25)]
    step = steps[-1]
    assert np.mean([s.gyro_z_radps for s in steps]) == pytest.approx(0.05 * 12 / 0.3, rel=0.01)
    assert np.mean([s.wheel_speed_left_radps for s in steps]) == pytest.approx(-6.0, abs=0.05)
    assert np.mean([s.wheel_speed_right_radps for s in steps]) == pytest.approx(6.0, abs=0.05)
    assert step.qpos.shape == (b.model.nq,) and step.qpos is not b.data.qpos


def test_divergence_raises_simulation_error(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo's own handler would write ./MUJOCO_LOG.TXT
    # 1e9 N m is beyond what validation allows (<= 1000): built around it, to diverge
    sc = scenario.Scenario()
    sc = dataclasses.replace(sc, physics=dataclasses.replace(sc.physics,
                                                             motor_torque_limit_Nm=1e9))
    b = world.MujocoBackend(sc, np.random.default_rng(0))
    b.reset()
    with pytest.raises(SimulationError, match=r"physics diverged .* mjWARN_BADQACC"):
        for _ in range(10):
            b.step(WheelCommand(robot=WheelSpeeds(1e9, -1e9), target=STILL))
    assert list(tmp_path.iterdir()) == []  # no MUJOCO_LOG.TXT


def test_lateral_velocity_shows_a_skid_on_ice():
    # A hard turn at speed (1 m/s, 3.3 rad/s): on the grippy floor the chassis creeps
    # sideways a little (soft contacts, like a tyre's slip angle); on ice it skids.
    def peak_skid(friction):
        b = _backend({"physics": {"floor_friction": friction}})
        _drive(b, WheelSpeeds(20.0, 20.0), 75)
        return max(abs(b.step(WheelCommand(robot=WheelSpeeds(10.0, 30.0), target=STILL))
                       .lateral_velocity_mps) for _ in range(25))

    grippy, ice = peak_skid(1.0), peak_skid(0.05)  # 0.034 and 0.19 m/s
    assert grippy < 0.05 and ice > 0.15 and ice > 4 * grippy


def test_skid_and_side_slip_measure_the_sideways_slide():
    # Rolling straight, nothing slides sideways. In the hard turn of the test above the
    # chassis is a rigid body turning about z, so both hubs (and the contact points under
    # them) share the axle centre's sideways velocity, and the side-slip angle is that
    # velocity against the forward one.
    def turn(friction):
        b = _backend({"physics": {"floor_friction": friction}})
        straight = _drive(b, WheelSpeeds(20.0, 20.0), 75)
        assert abs(straight.skid_left_mps) < 1e-6 and abs(straight.sideslip_rad) < 1e-6
        return [b.step(WheelCommand(robot=WheelSpeeds(10.0, 30.0), target=STILL))
                for _ in range(25)]

    for friction in (1.0, 0.05):
        steps = turn(friction)
        for s in steps[5:]:
            assert s.skid_left_mps == pytest.approx(s.skid_right_mps, abs=2e-3)
            assert s.skid_left_mps == pytest.approx(s.lateral_velocity_mps, abs=0.01)
    grippy = max(abs(s.sideslip_rad) for s in turn(1.0))   # 0.034 rad
    ice = turn(0.05)
    peak = max(abs(s.sideslip_rad) for s in ice)           # 0.28 rad
    assert grippy < 0.05 and peak > 0.2
    # Turning left (right wheel faster), the chassis slides outwards: to its right, -y.
    assert ice[-1].skid_left_mps < -0.1 and ice[-1].sideslip_rad < -0.1
