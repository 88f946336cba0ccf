"""Obstacles through the loop: the frame-invariant law, avoidance in both worlds, MuJoCo
contacts as collisions, occlusion and the coasting filter, outcomes, scenario keys."""

import dataclasses
import math
import tomllib

import numpy as np
import pytest

from tests.common import short_scenario
from tracker import cli
from tracker.core import outcome, runner, scenario
from tracker.core.state import WheelCommand, WheelSpeeds


def rigid_motion(sc: scenario.Scenario, angle: float, dx: float, dy: float) -> scenario.Scenario:
    """The whole scenario (robot, target, obstacles) rotated by ``angle`` about the origin,
    then shifted by (dx, dy)."""
    c, s = math.cos(angle), math.sin(angle)

    def move(x, y):
        return c * x - s * y + dx, s * x + c * y + dy

    def pose(p):
        x, y = move(p.x_m, p.y_m)
        return dataclasses.replace(p, x_m=x, y_m=y,
                                   theta_rad=math.remainder(p.theta_rad + angle, 2 * math.pi))

    obstacles = []
    for ob in sc.obstacles:
        x, y = move(ob.x_m, ob.y_m)
        obstacles.append(dataclasses.replace(ob, x_m=x, y_m=y, theta_rad=ob.theta_rad + angle))
    return dataclasses.replace(sc, robot=pose(sc.robot), target=pose(sc.target),
                               obstacles=tuple(obstacles))


def truth_only(sc: scenario.Scenario, **over) -> scenario.Scenario:
    return scenario.with_overrides(sc, {"estimation.enabled": False, "sensor.enabled": False,
                                        **over}, source="test")


@pytest.mark.parametrize("angle", [math.pi / 2, 2.5, -1.0])
def test_initial_reference_rotates_and_shifts_with_the_scenario(angle):
    sc = truth_only(scenario.load(cli.SCENARIO_DIR / "obstacle_wall.toml"),
                    **{"estimation.guidance_uses_estimate": False, "duration_s": 20.0})
    a = runner.run(sc)
    b = runner.run(rigid_motion(sc, angle, 3.0, -7.0))
    assert a.metrics["captured"] and a.metrics["guidance_mode_switches"] >= 2
    ta, tb = a.table, b.table
    assert ta["t_s"].size == tb["t_s"].size
    c, s = math.cos(angle), math.sin(angle)
    for who in ("robot", "target"):
        x, y = ta[f"{who}_x_m"], ta[f"{who}_y_m"]
        np.testing.assert_allclose(tb[f"{who}_x_m"], c * x - s * y + 3.0, rtol=0, atol=1e-9)
        np.testing.assert_allclose(tb[f"{who}_y_m"], s * x + c * y - 7.0, rtol=0, atol=1e-9)
    assert b.metrics["capture_time_s"] == pytest.approx(a.metrics["capture_time_s"], abs=1e-9)
    np.testing.assert_array_equal(ta["guidance_mode"], tb["guidance_mode"])


def test_world_reference_depends_on_the_frame_as_the_issue_found():
    # pn_straight_target is the seed's law theta = 3 psi: captured at 16.96 s as bundled,
    # never within 40 s when the same geometry is turned by 90 degrees.
    sc = truth_only(scenario.load(cli.SCENARIO_DIR / "pn_straight_target.toml"),
                    **{"guidance.reference": "world"})
    a, b = runner.run(sc), runner.run(rigid_motion(sc, math.pi / 2, 0.0, 0.0))
    assert a.metrics["capture_time_s"] == pytest.approx(16.96, abs=0.01)
    assert not b.metrics["captured"] and b.metrics["min_range_m"] > 1.0


def pillar(avoid: bool, duration_s: float = 10.0) -> scenario.Scenario:
    sc = scenario.load(cli.SCENARIO_DIR / "obstacle_pillar.toml")
    return scenario.with_overrides(sc, {"guidance.avoid_obstacles": avoid,
                                        "duration_s": duration_s}, source="test")


@pytest.mark.parametrize("backend", ["ideal", "physics"])
def test_avoidance_clears_a_pillar_the_plain_law_hits(backend):
    plain = runner.run(pillar(False), backend)
    assert plain.metrics["outcome"] == "collided"
    assert 3.5 < plain.metrics["collision_time_s"] < 5.0
    assert plain.metrics["min_clearance_m"] <= 0.0
    assert plain.table["t_s"][-1] == pytest.approx(plain.metrics["collision_time_s"])  # stopped

    avoid = runner.run(pillar(True), backend)
    m, t = avoid.metrics, avoid.table
    assert m["collision_time_s"] is None and m["outcome"] == "timeout"  # 10 s: not yet caught
    # the margin (0.3 m) is kept to within the turn-rate lag
    assert m["min_clearance_m"] > 0.25
    assert 4.0 < m["time_avoiding_s"] < 8.0
    # One avoidance episode. In the physics world (native wheel PI, issue 12) the
    # course leaves the cone at 5.98 s, grazes its edge again for one control step at
    # 6.02 s and leaves for good at 6.04 s: a re-entry of at most 0.1 s is allowed there.
    switch_t = t["t_s"][1:][np.diff(np.nan_to_num(t["guidance_mode"])) != 0]
    assert m["guidance_mode_switches"] == 2 or (
        backend == "physics" and m["guidance_mode_switches"] == 4
        and switch_t[-1] - switch_t[-3] <= 0.1)
    assert m["max_switch_jump_rad"] < 0.05  # the heading command is continuous at the switches
    assert t["robot_x_m"][-1] > 7.0  # past the pillar at x = 5
    # while avoiding, the command is theta0 + N (psi - psi0) + c with c retuned
    avoiding = np.nan_to_num(t["guidance_mode"]) > 0.5
    assert np.all(np.abs(t["guidance_c_rad"][avoiding]) > 0.0)
    assert np.all(t["guidance_c_rad"][~avoiding & np.isfinite(t["guidance_mode"])] == 0.0)


def test_a_mujoco_contact_with_an_obstacle_is_a_collision():
    pytest.importorskip("mujoco")
    from tracker.worlds.physics import OBSTACLE_GEOM_PREFIX, MujocoBackend

    sc = scenario.from_dict({"obstacles": [{"shape": "box", "x_m": 1.0, "y_m": 0.0,
                                            "half_length_m": 0.1, "half_width_m": 1.0}]})
    world = MujocoBackend(sc, np.random.default_rng(0))
    world.reset()
    forward = WheelSpeeds(10.0, 10.0)  # 0.5 m/s
    steps = []
    for _ in range(150):
        steps.append(world.step(WheelCommand(forward, WheelSpeeds(0.0, 0.0))))
    hit = [i for i, s in enumerate(steps) if s.collided]
    assert hit, "the robot never touched the wall"
    first = hit[0]
    # the chassis front (x + 0.15) meets the wall face at x = 0.9
    assert steps[first].robot.x_m + 0.15 == pytest.approx(0.9, abs=0.03)
    assert not any(s.collided for s in steps[:first]) and not steps[first].target_collided
    # really blocked: it stays at the wall, it does not drive through
    assert max(s.robot.x_m for s in steps) < 0.9 - 0.15 + 0.03
    d = world.data
    names = {world.model.geom(int(g)).name for g in d.contact.geom[: d.ncon].ravel()}
    assert any(n.startswith(OBSTACLE_GEOM_PREFIX) for n in names)


def test_occlusion_hides_the_target_and_the_filter_coasts():
    sc = short_scenario(12.0, name="obstacle_wall")
    res = runner.run(sc)
    t, m = res.table, res.metrics
    hidden = t["target_occluded"] > 0.5
    assert m["occluded_time_s"] > 2.0 and m["n_occluded_observations"] >= 20
    every = sc.sensor_every_n_steps
    due = np.zeros(hidden.size, bool)
    due[::every] = True
    assert not np.any(np.isfinite(t["meas_range_m"][hidden]))  # no observation while hidden
    assert np.all(np.isfinite(t["meas_range_m"][due & ~hidden]))  # and every due one otherwise
    # coasting: the target's position variance only grows through a hidden span
    rows = np.flatnonzero(hidden)
    span = rows[: np.argmax(np.diff(rows) > 1)] if np.any(np.diff(rows) > 1) else rows
    var = t["est_target_cov_xx_m2"][span] + t["est_target_cov_yy_m2"][span]
    assert np.all(np.diff(var) > 0)


def test_target_steers_clear_of_the_pillars():
    res = runner.run(truth_only(scenario.load(cli.SCENARIO_DIR / "obstacle_field.toml"),
                                **{"estimation.guidance_uses_estimate": False}))
    assert res.metrics["target_collision_time_s"] is None
    assert res.metrics["target_min_clearance_m"] > 0.25
    assert res.metrics["outcome"] == "captured"


@pytest.mark.parametrize(("captured", "collided", "failed", "want"), [
    (None, None, False, "timeout"), (5.0, None, False, "captured"),
    (None, 3.0, False, "collided"), (5.0, 3.0, False, "collided"),
    (2.0, 3.0, False, "captured"), (5.0, 3.0, True, "failed")])
def test_outcome_precedence(captured, collided, failed, want):
    assert outcome.outcome_of(captured_at=captured, collision_at=collided, failed=failed) == want


def test_runs_without_obstacles_report_an_outcome_and_no_clearance():
    res = runner.run(short_scenario(3.0))
    assert res.metrics["outcome"] == "timeout"
    assert res.metrics["min_clearance_m"] is None and res.metrics["collision_time_s"] is None
    assert res.metrics["guidance_mode_switches"] == 0 and res.metrics["occluded_time_s"] == 0.0


def test_stop_on_collision_false_drives_on():
    sc = scenario.with_overrides(pillar(False, 6.0), {"sim.stop_on_collision": False})
    res = runner.run(sc)
    assert res.metrics["outcome"] == "collided" and res.table["t_s"][-1] == pytest.approx(6.0)


BAD_OBSTACLES = {
    "shape": ('[[obstacles]]\nshape = "triangle"\n', "obstacles[0].shape = 'triangle'"),
    "radius": ("[[obstacles]]\nradius_m = 0.0\n", "obstacles[0].radius_m = 0.0: must be > 0"),
    "unknown": ("[[obstacles]]\nradius = 1.0\n", "did you mean 'radius_m'"),
    "overlap": ("[[obstacles]]\nx_m = 0.1\ny_m = 0.0\n", "overlaps the robot's footprint"),
    "second": ('[[obstacles]]\nx_m = 4.0\n\n[[obstacles]]\nshape = "box"\nhalf_width_m = -1.0\n',
               "obstacles[1].half_width_m = -1.0: must be > 0"),
    "reference": ('[guidance]\nreference = "robot"\n',
                  "guidance.reference = 'robot': must be one of 'world', 'initial'"),
    "margin": ("[guidance]\nsafety_margin_m = -0.1\n", "guidance.safety_margin_m = -0.1"),
}


@pytest.mark.parametrize("case", list(BAD_OBSTACLES))
def test_bad_obstacle_keys_exit_2_naming_the_key(case, tmp_path, capsys):
    text, expected = BAD_OBSTACLES[case]
    path = tmp_path / "bad.toml"
    path.write_text(text, encoding="utf-8")
    out = tmp_path / "out"
    assert cli.main(["run", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert expected in err and str(path) in err and "Traceback" not in err
    assert not out.exists()


def test_obstacles_round_trip_and_vary_by_index():
    sc = scenario.load(cli.SCENARIO_DIR / "obstacle_field.toml")
    assert scenario.from_dict(tomllib.loads(scenario.dumps(sc))) == sc
    off = scenario.with_overrides(sc, {"obstacles[7].enabled": False, "obstacles[0].x_m": 3.0})
    assert not off.obstacles[7].enabled and off.obstacles[0].x_m == 3.0
    with pytest.raises(scenario.ScenarioError, match=r"obstacles\[8\]: no such element"):
        scenario.with_overrides(sc, {"obstacles[8].x_m": 1.0})
    assert "obstacles[7].enabled" in scenario.key_paths(sc)


def test_relative_target_placement():
    sc = scenario.from_dict({"robot": {"x_m": 1.0, "y_m": 2.0, "theta_rad": 0.5},
                             "target": {"placement": "relative", "range_m": 10.0,
                                        "bearing_rad": 0.25}})
    assert (sc.target.x_m, sc.target.y_m) == pytest.approx(
        (1.0 + 10.0 * math.cos(0.75), 2.0 + 10.0 * math.sin(0.75)))
    moved = scenario.with_overrides(sc, {"target.bearing_rad": -0.5})
    assert moved.target.y_m == pytest.approx(2.0)
