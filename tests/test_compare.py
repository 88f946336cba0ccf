"""tracker compare end to end on a short physics scenario, and its error handling."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tracker import cli
from tracker.core import scenario
from tracker.studies import compare

# 3 s of the ice-patch idea: the robot starts onto an ice band while turning hard.
SHORT = {
    "name": "short_compare", "duration_s": 3.0, "seed": 4,
    "robot": {"theta_rad": -1.5707963267948966, "speed_mps": 1.0},
    "target": {"x_m": 4.0, "y_m": 2.0, "maneuver": "weave"},
    "physics": {"motor_torque_limit_Nm": 0.6,
                "patches": [{"x_min_m": -1.0, "x_max_m": 1.0, "y_min_m": -3.0, "y_max_m": 3.0,
                             "friction": 0.1}]},
}


def test_compare_end_to_end(tmp_path):
    # One compare for every end-to-end check: a module-scoped fixture would run once
    # per xdist worker, and the compare (7 runs, 2 run reports, 6 figures) is the
    # costly part.
    out = tmp_path / "out"
    path = tmp_path / "short.toml"
    path.write_text(scenario.dumps(scenario.from_dict(SHORT)))
    assert cli.main(["compare", str(path), "--out", str(out), "--quiet"]) == 0
    _check_files_and_divergence(out)
    _check_attribution_chain(out)
    _check_slip_aware_and_slip(out)
    _check_filters(out)
    _check_report(out)


def _check_filters(out):
    """The filter variant: the same seed through the plain EKF beside the default."""
    data = json.loads((out / "comparison.json").read_text())
    for world in ("ideal", "physics"):
        assert (out / "variants" / f"{world}_ekf" / "metrics.json").is_file()
        pair = data["filters"][world]
        assert set(pair) == {"invariant_ekf", "ekf"}
        assert pair["ekf"]["filter"] == "ekf" and pair["invariant_ekf"]["filter"] == "invariant_ekf"
        variant = json.loads((out / "variants" / f"{world}_ekf" / "metrics.json").read_text())
        assert pair["ekf"]["nees_robot_mean"] == pytest.approx(variant["nees_robot_mean"])
    html = (out / "report.html").read_text()
    assert "The filter: plain EKF and its remedy" in html


def _check_files_and_divergence(out):
    for world in ("ideal", "physics"):
        for name in ("trajectory.csv", "metrics.json", "scenario.toml", "report.html"):
            assert (out / world / name).is_file(), f"{world}/{name}"
    for name in ("physics_no_slip", "physics_slip_aware", "ideal_slip_aware"):
        assert (out / "variants" / name / "metrics.json").is_file(), name
    data = json.loads((out / "comparison.json").read_text())
    ideal = json.loads((out / "ideal" / "metrics.json").read_text())
    physics = json.loads((out / "physics" / "metrics.json").read_text())
    assert data["worlds"]["ideal"]["path_length_m"] == pytest.approx(ideal["path_length_m"])
    assert data["difference_physics_minus_ideal"]["path_length_m"] == pytest.approx(
        physics["path_length_m"] - ideal["path_length_m"])
    # Divergence over time: one value per common row, zero at the start.
    div = data["divergence"]
    assert len(div["t_s"]) == len(div["robot_pos_diff_m"]) == div["n_rows_compared"] > 100
    assert div["robot_pos_diff_m"][0] == pytest.approx(0.0, abs=1e-3)
    assert div["summary"]["robot"]["max_m"] == pytest.approx(max(div["robot_pos_diff_m"]))


def _check_attribution_chain(out):
    att = json.loads((out / "comparison.json").read_text())["attribution"]
    assert set(att) >= {"capture_time_s", "min_range_m", "path_length_m", "robot_pos_rmse_m",
                        "odometry_final_error_m", "nees_robot_mean"}
    for key, row in att.items():
        if row["total"] is None:
            continue
        assert row["actuators_and_lag"] + row["slip"] == pytest.approx(row["total"]), key
        assert row["total"] == pytest.approx(row["physics"] - row["ideal"]), key


def _check_slip_aware_and_slip(out):
    data = json.loads((out / "comparison.json").read_text())
    sa = data["slip_aware_odometry"]
    for world in ("ideal", "physics"):
        assert sa[world]["off"]["slip_aware"] is False and sa[world]["on"]["slip_aware"] is True
        for which in ("off", "on"):
            assert sa[world][which]["consistency_robot"] in ("honest", "optimistic", "pessimistic")
            assert 0.0 <= sa[world][which]["consistency_robot_p"] <= 1.0
    # The ideal world's filter is not cried wolf on (it was red in every NEES cell before).
    assert sa["ideal"]["off"]["consistency_robot"] == "honest"
    # On the ice the slip-aware filter is no more overconfident than the nominal one.
    assert sa["physics"]["on"]["nees_robot_mean"] < sa["physics"]["off"]["nees_robot_mean"]
    # Slip is there on the ice band and gone on the floor that does not slip.
    slip = data["slip"]
    assert slip["physics"]["max_abs_slip"] > 0.3
    assert slip["physics_no_slip"]["max_abs_slip"] < slip["physics"]["max_abs_slip"]
    wc = data["wheel_controller"]
    assert wc["phase_margin_deg"] > 30 and np.isfinite(wc["settling_time_s"])


def _check_report(out):
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") >= 6
    assert "src=\"http" not in html and "src='http" not in html
    for heading in ("Error attribution", "Trajectories", "Range and divergence",
                    "Drift and estimation error", "Slip, skid and torque",
                    "NEES and slip-aware odometry", "Wheel-speed controller"):
        assert heading in html, heading
    assert "This plot could not be drawn" not in html


def test_bad_scenario_is_exit_2_and_writes_nothing(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[odometry]\nslip_aware = 3\n")
    out = tmp_path / "out"
    assert cli.main(["compare", str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "odometry.slip_aware = 3" in err and "true or false" in err
    assert not out.exists()


def test_diverging_physics_keeps_its_files_and_exits_1(tmp_path, capsys, monkeypatch):
    # A physics world that breaks at t = 0.2 s (as MuJoCo does on a NaN): the run stops
    # there, its rows are kept, the comparison is still written, and the exit code is 1.
    import tracker.worlds.physics as world
    from tracker.worlds.backend import SimulationError

    class Breaks(world.MujocoBackend):
        def step(self, command):
            if self.data.time > 0.19:
                raise SimulationError("physics diverged (test)")
            return super().step(command)

    monkeypatch.setattr(world, "MujocoBackend", Breaks)
    # The figures are checked end to end above; here only what a failure keeps.
    import tracker.sinks.report as report

    def stub_report(result, out_dir):
        page = report.status_banner(result)
        (Path(out_dir) / "report.html").write_text(page, encoding="utf-8")

    monkeypatch.setattr(report, "write_run_report", stub_report)
    monkeypatch.setattr(compare, "write_figures",
                        lambda comp, out_dir: {n: "skipped in this test" for n, *_ in compare.FIGURES})
    sc = tmp_path / "boom.toml"
    sc.write_text(scenario.dumps(scenario.from_dict({"duration_s": 1.0})))
    out = tmp_path / "out"
    assert cli.main(["compare", str(sc), "--out", str(out), "--quiet"]) == 1
    assert "the physics run failed: t = 0.220 s: physics diverged (test)" in capsys.readouterr().err
    rows = (out / "physics" / "trajectory.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 11  # header, the initial state and 10 steps
    data = json.loads((out / "comparison.json").read_text())
    assert "physics" in data["failures"]
    assert "The run failed" in (out / "physics" / "report.html").read_text()
    assert "Variant runs that failed" in (out / "report.html").read_text()


def test_variant_plan_follows_the_scenario():
    sc = scenario.from_dict({"odometry": {"slip_aware": True},
                             "estimation": {"guidance_uses_estimate": True}})
    plan = compare.variant_scenarios(sc)
    assert "physics_nominal_odometry" in plan and "physics_truth_guided" in plan
    assert plan["physics_nominal_odometry"][0].odometry.slip_aware is False
    assert plan["physics_truth_guided"][0].estimation.guidance_uses_estimate is False
    # The floor that does not slip: 5 x the traction the motors can break.
    mu = compare.no_slip_friction(sc)
    weight = 0.5 * 2.501 * 9.81  # the default robot's chassis subtree, per wheel
    assert mu == pytest.approx(5.0 * sc.physics.motor_torque_limit_Nm / (weight * 0.05), rel=0.01)
    assert plan["physics_no_slip"][0].physics.floor_friction == max(mu, sc.physics.floor_friction)


@pytest.mark.parametrize("flags", [["--fps", "10"], ["--video", "--video-size", "64x"],
                                   ["--video", "--camera", "nowhere"]])
def test_bad_video_flags_on_compare_are_exit_2_before_any_run(tmp_path, capsys, flags):
    out = tmp_path / "cmp"
    assert cli.main(["compare", "physics_grippy_floor", "--out", str(out), *flags]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1
    assert not out.exists()


def test_cli_compare_writes_the_side_by_side_video_and_recording(tmp_path, capsys):
    """The README's newcomer command, on the short scenario: video, recording, and says so."""
    from tracker.sinks import gl

    gl.choose_gl()
    try:
        from tracker.sinks import render
    except ImportError as exc:
        pytest.skip(str(exc))
    ok, why = render.gl_available()
    if not ok:
        pytest.skip(f"no OpenGL context can be made: {why}")
    import imageio.v3 as iio

    out = tmp_path / "out"
    path = tmp_path / "short.toml"
    path.write_text(scenario.dumps(scenario.from_dict(SHORT)))
    rc = cli.main(["compare", str(path), "--out", str(out), "--quiet", "--video",
                   "--video-size", "160x120", "--fps", "5", "--rrd"])
    assert rc == 0
    frames = iio.imread(out / "video.mp4", index=None)
    assert frames.shape == (16, 120, 320, 3)  # 3 s at 5 frames/s and t = 0; ideal | physics
    stdout = capsys.readouterr().out
    assert f"wrote {out / 'video.mp4'} (ideal | physics" in stdout
    assert f"open with: rerun {out / 'run.rrd'}" in stdout
    assert (out / "run.rrd").stat().st_size > 0
