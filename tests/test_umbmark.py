"""UMBmark: the closed form, its recovery of injected errors, and the command."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from tracker import cli
from tracker.core import scenario
from tracker.studies import umbmark

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"


def _linear_centroids(alpha, beta, side):
    """The linearised return errors of the module docstring (start frame)."""
    cw = np.array([-2 * side * (alpha + beta), -2 * side * (alpha + beta)])
    ccw = np.array([2 * side * (beta - alpha), -2 * side * (beta - alpha)])
    return cw, ccw


@pytest.mark.parametrize("alpha,beta", [(0.02, 0.0), (0.0, 0.03), (-0.01, 0.025), (0.015, -0.02)])
def test_closed_form_inverts_the_linear_model(alpha, beta):
    side, b = 4.0, 0.3
    cw, ccw = _linear_centroids(alpha, beta, side)
    est = umbmark.estimate(cw[None, :], ccw[None, :], side_m=side, wheelbase_m=b)
    assert est.alpha_rad == pytest.approx(alpha, abs=1e-12)
    assert est.beta_rad == pytest.approx(beta, abs=1e-12)
    assert est.alpha_from_x_rad == pytest.approx(est.alpha_from_y_rad, abs=1e-12)
    assert est.Eb == pytest.approx((math.pi / 2) / (math.pi / 2 - alpha), rel=1e-12)
    if beta:
        r = (side / 2) / math.sin(beta / 2)
        assert est.curve_radius_m == pytest.approx(r)
        assert est.Ed == pytest.approx((r + b / 2) / (r - b / 2))
        # Ed > 1 (right wheel larger) curves the legs counter-clockwise: beta > 0.
        assert (est.Ed > 1) == (beta > 0)
    else:
        assert est.Ed == 1.0


def test_correction_keeps_the_mean_scale_and_the_ratio():
    base = umbmark.OdometryCalibration(wheelbase_m=0.3)
    cw, ccw = _linear_centroids(0.02, 0.03, 4.0)
    est = umbmark.estimate(cw, ccw, side_m=4.0, wheelbase_m=0.3)
    cal = umbmark.corrected(base, est)
    assert cal.right_scale / cal.left_scale == pytest.approx(est.Ed)
    assert 0.5 * (cal.left_scale + cal.right_scale) == pytest.approx(1.0, abs=1e-5)
    assert cal.wheelbase_m == pytest.approx(0.3 * est.Eb)


def _injected(**errors):
    return scenario.from_dict({
        "seed": 2, "robot": {"speed_mps": 0.4, "max_turn_rate_radps": 1.0},
        "target": {"x_m": -3.0, "y_m": 0.0},
        "odometry": {"k_left_m": 0.0, "k_right_m": 0.0},
        "physics": errors})


def test_ideal_world_recovers_injected_errors():
    # The kinematic world rolls wheels 0.2 % smaller (left) and larger (right) on a
    # wheelbase 2 % wider than odometry believes; encoders are noise-free, so the
    # estimate is off only by the linearisation (second order in alpha, beta).
    sc = _injected(left_wheel_radius_error=-0.002, right_wheel_radius_error=0.002,
                   wheelbase_error=0.02)
    res = umbmark.run_umbmark(sc, world="ideal", runs_per_direction=1)
    assert not res.failures
    inj = res.injected
    assert inj["Ed"] == pytest.approx(1.002 / 0.998) and inj["Eb"] == pytest.approx(1.02)
    assert res.estimate.Ed == pytest.approx(inj["Ed"], abs=1e-4)
    assert res.estimate.Eb == pytest.approx(inj["Eb"], abs=2e-3)
    data = umbmark.result_data(res)
    assert data["before"]["e_max_syst_m"] > 0.5
    assert data["after"]["e_max_syst_m"] < data["before"]["e_max_syst_m"] / 20


def test_ideal_world_without_errors_returns_home():
    res = umbmark.run_umbmark(_injected(), world="ideal", runs_per_direction=1)
    for run in res.before:
        # The driver ends on the start point (odometry) and the truth agrees.
        assert np.hypot(*run.odo_end[:2]) < 0.01
        assert np.hypot(*run.return_error) < 1e-3  # encoder quantisation alone
    assert res.estimate.Ed == pytest.approx(1.0, abs=1e-4)
    assert res.estimate.Eb == pytest.approx(1.0, abs=1e-4)


def test_physics_world_calibration_shrinks_the_return_error():
    # A 1 m square, once each way: enough to see the errors built into the MuJoCo
    # model (Ed = 1.003) and to cut the return error by an order of magnitude.
    sc = scenario.load(SCENARIOS / "umbmark.toml")
    res = umbmark.run_umbmark(sc, world="physics", runs_per_direction=1, side_m=1.0)
    assert not res.failures
    data = umbmark.result_data(res)
    assert res.estimate.Ed == pytest.approx(res.injected["Ed"], abs=1e-3)
    assert res.estimate.Eb > 1.0  # the wheelbase error (and rolling radius under load) under-turns
    assert data["after"]["e_max_syst_m"] < data["before"]["e_max_syst_m"] / 10


def test_cli_umbmark_writes_its_files(tmp_path):
    out = tmp_path / "u"
    sc = tmp_path / "u.toml"
    sc.write_text(scenario.dumps(_injected(right_wheel_radius_error=0.002, wheelbase_error=0.01)))
    assert cli.main(["umbmark", str(sc), "--world", "ideal", "--runs", "1", "--side", "2",
                     "--out", str(out), "--quiet"]) == 0
    for name in ("umbmark.json", "report.html", "plots/umbmark.png", "scenario.toml"):
        assert (out / name).is_file(), name
    html = (out / "report.html").read_text()
    assert "data:image/png;base64," in html and "Ed = D_R / D_L" in html


def test_cli_umbmark_bad_input_writes_nothing(tmp_path, capsys):
    out = tmp_path / "nothing"
    assert cli.main(["umbmark", "--runs", "0", "--out", str(out)]) == 2
    assert "--runs 0" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text("[physics]\nwheelbase_error = 0.9\n")
    assert cli.main(["umbmark", str(bad), "--out", str(out)]) == 2
    assert "physics.wheelbase_error = 0.9" in capsys.readouterr().err
    assert not out.exists()
