"""The command line as a user meets it: bad input (exit 2, one message naming the key,
nothing written), and run / validate / list end to end against the contract."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from common import CONTRACT_COLUMNS, CONTRACT_METRICS

from tracker import cli
from tracker.core import runner
from tracker.sinks import files as outputs

SHORT = """name = "cli_short"
duration_s = 3.0
seed = 2
[target]
x_m = 6.0
y_m = 3.0
maneuver = "weave"
[estimation]
landmarks = [{ x_m = 2.0, y_m = -1.0 }]
"""

# (file text, extra CLI args, text the message must contain): each must exit 2.
BAD = {
    "unknown_top_key": ("speeed = 1.0\n", [], r"speeed: unknown key in the top level"),
    "unknown_nested_key": ("[robot]\nspeeed_mps = 1.0\n",
                           [], "robot.speeed_mps: unknown key in [robot]; did you mean 'speed_mps'"),
    "unknown_table": ("[robto]\nspeed_mps = 1.0\n", [], "robto: unknown key"),
    "negative_speed": ("[robot]\nspeed_mps = -1.0\n", [], "robot.speed_mps = -1.0: must be > 0"),
    "zero_dt": ("[sim]\ncontrol_dt_s = 0.0\n", [], "sim.control_dt_s = 0.0: must be > 0"),
    "negative_sigma": ("[sensor]\nrange_sigma_m = -0.5\n", [], "sensor.range_sigma_m = -0.5"),
    "bad_choice": ('[guidance]\nlaw = "magic"\n', [], "guidance.law = 'magic': must be one of"),
    "wrong_type": ("[sensor]\nenabled = 1\n", [], "sensor.enabled = 1: must be true or false"),
    "string_for_number": ('duration_s = "long"\n', [], "duration_s = 'long': must be a number"),
    "probability_one": ("[estimation]\ngate_probability = 1.0\n", [],
                        "estimation.gate_probability = 1.0: must be < 1"),
    "rate_not_dividing": ("[sensor]\nrate_hz = 7.0\n", [], "sensor.rate_hz = 7.0"),
    "timestep_not_dividing": ("[physics]\ntimestep_s = 0.003\n", [], "physics.timestep_s = 0.003"),
    "duration_not_multiple": ("duration_s = 1.011\n", [], "duration_s = 1.011"),
    "table_not_value": ("robot = 3\n", [], "robot = 3: must be a table"),
    "bad_toml": ("[robot\nspeed_mps = 1\n", [], "not valid TOML"),
    "cli_duration": ("", ["--duration", "-2"], "duration_s = -2.0: must be > 0"),
    "cli_seed": ("", ["--seed", "-1"], "seed = -1: must be >= 0"),
}


def _main(argv, capsys):
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize("case", list(BAD))
def test_bad_scenario_exits_2_names_the_key_and_writes_nothing(case, tmp_path, capsys):
    text, extra, expected = BAD[case]
    path = tmp_path / "bad.toml"
    path.write_text(text, encoding="utf-8")
    out_dir = tmp_path / "out"
    code, out, err = _main(["run", path, "--out", out_dir, *extra], capsys)
    assert code == 2
    assert err.startswith("error: ") and expected in err and str(path) in err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert not out_dir.exists()
    # validate says the same and exits 2 too.
    if not extra:
        code, _, verr = _main(["validate", path], capsys)
        assert code == 2 and expected in verr


def test_missing_and_unreadable_files(tmp_path, capsys):
    out_dir = tmp_path / "out"
    code, _, err = _main(["run", tmp_path / "nope.toml", "--out", out_dir], capsys)
    assert code == 2 and "nope.toml: no such file, nor a bundled scenario" in err
    folder = tmp_path / "a_folder.toml"
    folder.mkdir()
    code, _, err = _main(["run", folder, "--out", out_dir], capsys)
    assert code == 2 and "a_folder.toml: is a directory" in err
    if os.geteuid() != 0:  # root reads anything
        locked = tmp_path / "locked.toml"
        locked.write_text(SHORT)
        locked.chmod(0)
        code, _, err = _main(["run", locked, "--out", out_dir], capsys)
        assert code == 2 and "cannot read" in err
    assert not out_dir.exists()


def test_out_path_that_is_a_file(tmp_path, capsys):
    path = tmp_path / "s.toml"
    path.write_text(SHORT)
    blocker = tmp_path / "out"
    blocker.write_text("x")
    code, _, err = _main(["run", path, "--out", blocker], capsys)
    assert code == 2 and "exists and is not a directory" in err
    assert blocker.read_text() == "x"


def test_usage_errors_exit_2(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["frobnicate"])
    assert exc.value.code == 2
    with pytest.raises(SystemExit) as exc:
        cli.main(["run"])
    assert exc.value.code == 2
    capsys.readouterr()


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    base = tmp_path_factory.mktemp("cli_run")
    path = base / "short.toml"
    path.write_text(SHORT)
    out = base / "out"
    code = cli.main(["run", str(path), "--out", str(out)])
    assert code == 0
    return out


def test_run_writes_the_contract_files(run_dir):
    for name in ("trajectory.csv", "metrics.json", "scenario.toml", "report.html"):
        assert (run_dir / name).is_file() and (run_dir / name).stat().st_size > 0, name
    assert (run_dir / "plots").is_dir() and any((run_dir / "plots").iterdir())
    header = (run_dir / "trajectory.csv").read_text().splitlines()[0].split(",")
    assert header[: len(CONTRACT_COLUMNS)] == CONTRACT_COLUMNS
    table = outputs.read_csv(run_dir / "trajectory.csv")
    assert table["t_s"].size == 3.0 / 0.02 + 1 and table["t_s"][0] == 0.0
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert set(CONTRACT_METRICS) <= set(metrics)
    assert metrics["n_control_steps"] == 150 and metrics["captured"] is False
    assert metrics["capture_time_s"] is None
    html = (run_dir / "report.html").read_text()
    assert "<img" in html or "data:image" in html


def test_resolved_scenario_reruns_to_the_identical_trajectory(run_dir, tmp_path):
    resolved = (run_dir / "scenario.toml").read_text()
    assert "[odometry]" in resolved and "ticks_per_rev" in resolved  # defaults written out
    # Re-run it as `tracker run` does, without the plots (the slow part; the report
    # cannot change the numbers), and compare the written files byte for byte.
    again = tmp_path / "again"
    sc = cli.load_scenario(str(run_dir / "scenario.toml"))
    outputs.write_run(runner.run(sc), again, report=False)
    assert (again / "trajectory.csv").read_bytes() == (run_dir / "trajectory.csv").read_bytes()
    assert (again / "scenario.toml").read_text() == resolved
    m1 = json.loads((run_dir / "metrics.json").read_text())
    m2 = json.loads((again / "metrics.json").read_text())
    for k in ("loop_wall_time_s", "realtime_factor"):
        m1.pop(k), m2.pop(k)
    assert m1 == m2


def test_validate_and_list(tmp_path, capsys):
    good = tmp_path / "good.toml"
    good.write_text(SHORT)
    code, out, _ = _main(["validate", good], capsys)
    assert code == 0 and "ok (cli_short, 150 control steps of 0.02 s; ideal and physics" in out
    bad = tmp_path / "bad.toml"
    bad.write_text("[robot]\nspeed_mps = 0\n")
    code, _, err = _main(["validate", good, bad], capsys)
    assert code == 2 and "robot.speed_mps = 0.0" in err
    code, out, _ = _main(["list"], capsys)
    lines = out.splitlines()
    bundled = sorted(p.stem for p in cli.bundled_scenarios())
    assert code == 0 and len(lines) == len(bundled) >= 1
    assert [ln.split()[0] for ln in lines] == bundled
    assert all(len(ln.split(maxsplit=1)) == 2 for ln in lines)  # a description each
    assert not any("(invalid" in ln for ln in lines)
    # Every bundled scenario validates.
    code, _, _ = _main(["validate", *[str(p) for p in cli.bundled_scenarios()]], capsys)
    assert code == 0


def test_console_entry_point_exit_codes(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[robot]\nwheelbase_m = -0.3\n")
    proc = subprocess.run([sys.executable, "-m", "tracker", "run", str(bad), "--out",
                           str(tmp_path / "o")], capture_output=True, text=True, timeout=120,
                          cwd=Path(__file__).resolve().parent.parent)
    assert proc.returncode == 2
    assert "robot.wheelbase_m = -0.3: must be >= 0.01 (allowed: a finite number >= 0.01" \
        in proc.stderr
    assert "Traceback" not in proc.stderr and not (tmp_path / "o").exists()


def test_diverged_physics_run_exits_1_with_the_tools_message_alone(tmp_path, capfd, monkeypatch):
    # MuJoCo's own "WARNING: Nan, Inf or huge value ..." goes to the C stderr (capfd sees
    # it); the tool's message names the warning, the time and the settings instead.
    pytest.importorskip("tracker.worlds.physics")
    monkeypatch.chdir(tmp_path)
    path = tmp_path / "wild.toml"
    path.write_text('name = "wild"\nduration_s = 2.0\n[sim]\ncontrol_dt_s = 0.02\n[robot]\n'
                    "speed_mps = 100\nmax_turn_rate_radps = 1000\n[physics]\n"
                    "motor_torque_limit_Nm = 1000\ntimestep_s = 0.02\n")  # diverges at 0.12 s
    code = cli.main(["run", str(path), "--backend", "physics", "--out", str(tmp_path / "out")])
    out, err = capfd.readouterr()
    assert code == 1
    assert "physics diverged" in err and "mjWARN_BADQACC" in err
    assert "WARNING" not in err and "WARNING" not in out
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()
    capfd.readouterr()
