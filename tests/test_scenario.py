import tomllib

import pytest

from tracker import scenario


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
