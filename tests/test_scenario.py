import tomllib

import pytest

from tracker.core import scenario


def test_defaults_round_trip_through_toml():
    sc = scenario.Scenario()
    assert scenario.from_dict(tomllib.loads(scenario.dumps(sc))) == sc


def test_round_trip_keeps_arrays_of_tables_and_infinity():
    sc = scenario.from_dict({
        "robot": {"max_turn_rate_radps": float("inf")},
        "estimation": {"landmarks": [{"x_m": 1.0, "y_m": 2.0}, {"x_m": -3.0, "y_m": 0.5}]},
        "physics": {"patches": [{"x_min_m": 0, "x_max_m": 2, "y_min_m": -1, "y_max_m": 1,
                                 "friction": 0.05}]},
    })
    again = scenario.from_dict(tomllib.loads(scenario.dumps(sc)))
    assert again == sc
    assert len(again.estimation.landmarks) == 2


def test_unknown_key_suggests_closest():
    with pytest.raises(scenario.ScenarioError, match=r"robot\.speeed_mps.*did you mean 'speed_mps'"):
        scenario.from_dict({"robot": {"speeed_mps": 1.0}})


@pytest.mark.parametrize(("data", "match"), [
    ({"robot": {"speed_mps": -1.0}}, r"robot\.speed_mps = -1\.0: must be > 0"),
    ({"sensor": {"range_sigma_m": -0.1}}, r"sensor\.range_sigma_m .* must be >= 0"),
    ({"guidance": {"N": 0}}, r"guidance\.N = 0\.0: must be > 0"),
    ({"guidance": {"law": "magic"}}, r"guidance\.law = 'magic': must be one of 'linear'"),
    ({"estimation": {"gate_probability": 1.0}}, r"gate_probability = 1\.0: must be < 1"),
    ({"sim": {"control_dt_s": 0.02}, "physics": {"timestep_s": 0.003}}, r"physics\.timestep_s"),
    ({"sensor": {"rate_hz": 7.0}}, r"sensor\.rate_hz = 7\.0: 1/rate_hz must be a whole multiple"),
    ({"duration_s": "long"}, r"duration_s = 'long': must be a number"),
    ({"seed": 1.5}, r"seed = 1\.5: must be an integer"),
    ({"sensor": {"enabled": 1}}, r"sensor\.enabled = 1: must be true or false"),
])
def test_bad_values_name_key_value_and_rule(data, match):
    with pytest.raises(scenario.ScenarioError, match=match):
        scenario.from_dict(data, "s.toml")


def test_with_overrides_validates_and_suggests():
    sc = scenario.Scenario()
    assert scenario.with_overrides(sc, {"guidance.N": 5}).guidance.N == 5.0
    with pytest.raises(scenario.ScenarioError, match=r"guidance\.n: no such key; did you mean 'N'"):
        scenario.with_overrides(sc, {"guidance.n": 5})
    with pytest.raises(scenario.ScenarioError, match=r"gudance: no such table; did you mean 'guidance'"):
        scenario.with_overrides(sc, {"gudance.N": 5})


# ---- added with the ideal-core test suite ----------------------------------------------

CONTRACT_KEYS = (
    "name", "duration_s", "seed",
    "sim.control_dt_s", "sim.capture_radius_m", "sim.stop_on_capture", "sim.integrator",
    "robot.x_m", "robot.y_m", "robot.theta_rad", "robot.speed_mps",
    "robot.max_turn_rate_radps", "robot.wheel_radius_m", "robot.wheelbase_m",
    "target.x_m", "target.y_m", "target.theta_rad", "target.speed_mps", "target.maneuver",
    "target.turn_rate_radps", "guidance.law", "guidance.N", "guidance.c_rad",
    "sensor.enabled", "sensor.rate_hz", "sensor.range_sigma_m", "sensor.bearing_sigma_rad",
    "sensor.bearing_frame", "odometry.ticks_per_rev", "odometry.k_left_m",
    "odometry.k_right_m", "estimation.enabled", "estimation.guidance_uses_estimate",
    "physics.timestep_s", "physics.floor_friction", "physics.motor_torque_limit_Nm",
)


def test_every_contract_key_exists():
    assert set(CONTRACT_KEYS) <= set(scenario.key_paths())


def test_every_bundled_scenario_loads_and_round_trips(tmp_path):
    from tracker.cli import bundled_scenarios

    paths = bundled_scenarios()
    assert paths
    for path in paths:
        sc = scenario.load(path)
        out = tmp_path / path.name
        scenario.dump(sc, out)
        assert scenario.load(out) == sc, path.name


def test_load_reports_unreadable_files_and_bad_toml(tmp_path):
    with pytest.raises(scenario.ScenarioError, match=r"missing\.toml: cannot read"):
        scenario.load(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[robot\n")
    with pytest.raises(scenario.ScenarioError, match=r"bad\.toml: not valid TOML"):
        scenario.load(bad)


def test_cross_checks_name_the_key():
    with pytest.raises(scenario.ScenarioError, match=r"duration_s = 1\.011: must be a whole multiple"):
        scenario.from_dict({"duration_s": 1.011})
    with pytest.raises(scenario.ScenarioError, match=r"sim\.integrator = 'seed'"):
        scenario.from_dict({"sim": {"integrator": "seed"},
                            "estimation": {"guidance_uses_estimate": True}})
    with pytest.raises(scenario.ScenarioError, match=r"estimation\.guidance_uses_estimate"):
        scenario.from_dict({"estimation": {"enabled": False, "guidance_uses_estimate": True}})
    with pytest.raises(scenario.ScenarioError, match=r"physics\.patches\[0\]"):
        scenario.from_dict({"physics": {"patches": [{"x_min_m": 1.0, "x_max_m": 0.0}]}})
    with pytest.raises(scenario.ScenarioError, match=r"estimation\.landmarks\[1\]\.z_m: unknown key"):
        scenario.from_dict({"estimation": {"landmarks": [{"x_m": 0}, {"z_m": 1}]}})


def test_counts_derived_from_the_rates():
    sc = scenario.from_dict({"duration_s": 2.0, "sim": {"control_dt_s": 0.01},
                             "sensor": {"rate_hz": 20.0}, "physics": {"timestep_s": 0.002}})
    assert (sc.n_control_steps, sc.sensor_every_n_steps, sc.physics_steps_per_control) == (200, 5, 5)
