"""Slip and skid metrics: closed forms on hand-made tables, and the bundled ice corner."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from tracker import scenario
from tracker.core import runner, slip
from tracker.core.slip import SIDESLIP_THRESHOLD_RAD, SLIP_THRESHOLD, slip_metrics


def _table(slip_left, slip_right, skid_left, skid_right, beta):
    n = len(beta)
    return {"t_s": np.arange(n) * 0.02, "slip_left": np.array(slip_left, float),
            "slip_right": np.array(slip_right, float), "skid_left_mps": np.array(skid_left, float),
            "skid_right_mps": np.array(skid_right, float), "sideslip_rad": np.array(beta, float)}


def test_slip_metrics_closed_form():
    t = _table([0.0, 0.5, -0.2, 0.0], [0.05, -0.1, 0.0, 0.0],
               [0.0, -0.3, 0.1, 0.0], [0.0, -0.2, 0.2, 0.0], [0.0, -0.4, 0.01, 0.06])
    m = slip_metrics(t)
    assert m["slip_peak"] == 0.5
    assert m["slip_mean"] == pytest.approx((0.05 + 0.5 + 0.2 + 0.0) / 4)
    assert m["slip_time_share"] == pytest.approx(2 / 4)      # 0.5 and 0.2 exceed 0.1
    assert m["sideslip_peak_rad"] == 0.4
    assert m["sideslip_mean_rad"] == pytest.approx((0.4 + 0.01 + 0.06) / 4)
    assert m["sideslip_time_share"] == pytest.approx(2 / 4)  # 0.4 and 0.06 exceed 0.05
    assert m["skid_peak_mps"] == pytest.approx(0.3)
    assert m["slipping_time_share"] == pytest.approx(3 / 4)  # rows 1, 2 and 3
    assert set(m) == set(slip.SLIP_METRIC_KEYS)
    assert SLIP_THRESHOLD == 0.1 and SIDESLIP_THRESHOLD_RAD == 0.05


def test_slip_metrics_absent_in_the_ideal_world():
    assert slip_metrics({"t_s": np.zeros(3)}) == {}
    r = runner.run(scenario.from_dict({"duration_s": 1.0}), "ideal")
    assert "sideslip_rad" not in r.table and "sideslip_peak_rad" not in r.metrics


def test_bundled_ice_corner_skids_and_the_grippy_floor_does_not():
    # physics_ice_corner turns hard on mu 0.05: the chassis slides at 0.45 rad (26 deg);
    # the same chase with the ice sheet removed stays under 0.03 rad.
    sc = scenario.load(Path(__file__).resolve().parents[1] / "scenarios" / "physics_ice_corner.toml")
    ice = runner.run(sc, "physics")
    dry = runner.run(dataclasses.replace(sc, physics=dataclasses.replace(sc.physics, patches=())),
                     "physics")
    for r in (ice, dry):
        assert {"skid_left_mps", "skid_right_mps", "sideslip_rad"} <= set(r.table)
    assert ice.metrics["sideslip_peak_rad"] > 0.3 and ice.metrics["sideslip_time_share"] > 0.2
    assert dry.metrics["sideslip_peak_rad"] < 0.05
    # What the skid does: dead reckoning drifts and the filter grows overconfident.
    assert ice.metrics["odometry_final_error_m"] > 2 * dry.metrics["odometry_final_error_m"]
    assert ice.metrics["nees_robot_mean"] > 10 * dry.metrics["nees_robot_mean"]
