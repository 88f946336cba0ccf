"""Bad input: every key finite and bounded, files read safely, outputs only where asked.

Each case ends in one message naming the file (or option), the key and the value,
exit 2 and nothing written; the scenario reference is generated from the same
field metadata and must be up to date.
"""

import math
import os
from pathlib import Path

import pytest

from tracker import cli
from tracker.core import reference, scenario

ROOT = Path(__file__).resolve().parent.parent
SPECS = [s for s in scenario.key_specs() if s.kind in ("float", "int")]
SHORT = 'name = "short"\nduration_s = 1.0\n'


def _data(path: str, value) -> dict:
    """Scenario data with one dotted key set (array items: the first of one item)."""
    data: dict = {}
    node = data
    parts = path.split(".")
    for part in parts[:-1]:
        if part.endswith("[]"):
            item: dict = {}
            node[part[:-2]] = [item]
            node = item
        else:
            node = node.setdefault(part, {})
    node[parts[-1]] = value
    return data


def _main(argv, capsys):
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


# ---- 1. total validation -----------------------------------------------------------


def test_every_numeric_key_has_finite_bounds_and_a_meaning():
    for s in SPECS:
        assert math.isfinite(s.lo) and math.isfinite(s.hi) and s.lo < s.hi, s.path
        assert s.doc, f"{s.path}: give the field a meaning (its doc)"


@pytest.mark.parametrize("spec", SPECS, ids=[s.path for s in SPECS])
@pytest.mark.parametrize("value", [math.inf, -math.inf, math.nan, 1e308, -1e308, 10**400])
def test_non_finite_and_huge_values_are_refused_naming_file_key_and_range(spec, value):
    if spec.kind == "int" and isinstance(value, float):
        value = 10**30 if value > 0 else -10**30
    if value == math.inf and spec.inf:
        scenario.from_dict(_data(spec.path, value), "s.toml")  # inf means "none" here
        return
    with pytest.raises(scenario.ScenarioError) as info:
        scenario.from_dict(_data(spec.path, value), "s.toml")
    msg = str(info.value)
    key = spec.path.replace("[]", "[0]")
    assert msg.startswith(f"s.toml: {key} = "), msg
    assert "allowed:" in msg, msg


@pytest.mark.parametrize(("data", "match"), [
    ({"duration_s": 2e4}, r"duration_s = 20000\.0: 1000000 control steps .* budget of 500000"),
    ({"duration_s": 1e9}, r"duration_s = 1000000000\.0: must be <= 86400"),
    ({"physics": {"timestep_s": 1e-300}}, r"physics\.timestep_s = 1e-300: must be >= 1e-05"),
    ({"duration_s": 3000.0, "physics": {"timestep_s": 2e-5}},
     r"physics\.timestep_s = 2e-05: .* beyond the budget of 20000000 physics steps"),
    ({"physics": {"noslip_iterations": 2**63 - 1}}, r"noslip_iterations = 9223372036854775807"),
    ({"duration_s": 3000.0, "sim": {"control_dt_s": 0.01}, "sensor": {"rate_hz": 100.0},
      "estimation": {"landmarks": [{"x_m": float(i)} for i in range(10)]}},
     r"sensor\.rate_hz = 100\.0: 3300011 observations .* budget of 2000000"),
    ({"estimation": {"landmarks": [{}] * 101}}, r"landmarks = an array of 101: must have at most 100"),
    ({"name": "a\x00b"}, r"name = 'a\\x00b': must not hold control character"),
    ({"name": "x" * 300}, r"name = 'xxx.*\(300 characters\): must be at most 100 characters"),
    ({"target": {"weave_period_s": math.inf}}, r"target\.weave_period_s = inf: must be finite"),
    ({"sim": {"capture_radius_m": math.inf}}, r"sim\.capture_radius_m = inf: must be finite"),
    ({"physics": {"motor_torque_limit_Nm": math.inf}}, r"motor_torque_limit_Nm = inf"),
    ({"guidance": {"law": "lineer"}}, r"must be one of 'linear', 'rate', 'pursuit'; did you mean"),
])
def test_budget_and_hostile_values(data, match):
    with pytest.raises(scenario.ScenarioError, match=match):
        scenario.from_dict(data, "s.toml")


def test_bundled_scenarios_stay_valid():
    for path in cli.bundled_scenarios():
        scenario.load(path)


def test_validate_runs_the_physics_worlds_rules_too(tmp_path, capsys):
    path = tmp_path / "big_wheels.toml"
    path.write_text(SHORT + "[robot]\nwheel_radius_m = 5.0\n")
    code, _, err = _main(["validate", path], capsys)
    assert code == 2 and f"{path}: the physics world cannot be built" in err
    assert "robot.wheel_radius_m = 5.0" in err
    code, out, _ = _main(["validate", path, "--backend", "ideal"], capsys)
    assert code == 0 and "ok" in out


@pytest.mark.parametrize(("argv", "match"), [
    (["sweep", "S", "--trials", "1000000000"], "--trials 1000000000: must be an integer from 1"),
    (["sweep", "S", "--trials", "0"], "--trials 0: must be an integer from 1"),
    (["sweep", "S", "--workers", "0"], "--workers 0: must be an integer from 1"),
    (["sweep", "S", "--workers", "100000"], "--workers 100000"),
    (["sweep", "S", "--vary", "guidance.N=1:5:100000000"], "count must be from 1 to 10000"),
    (["sweep", "S", "--vary", "guidance.N=1:5:1000", "--vary", "guidance.c_rad=0:1:1000"],
     r"1000000 cells \(1000 guidance\.N x 1000 guidance\.c_rad\) exceed 10000"),
    (["sweep", "S", "--vary", "guidance.N=1:5:1000", "--trials", "1000"],
     "1000000 trials exceed the campaign budget"),
    (["sweep", "S", "--vary", "guidance.N=inf"], r"guidance\.N = inf: must be finite"),
    (["sweep", "S", "--vary", "guidance.N=nan"], r"guidance\.N = nan: must be a number"),
    (["sweep", "S", "--scheduler", ""], "--scheduler '': expected tcp://HOST:PORT"),
    (["sweep", "S", "--scheduler", "tcp://host:99999"], "expected tcp://HOST:PORT"),
    (["umbmark", "S", "--side", "1e6"], "--side 1000000.0: must be > 0 and <= 100"),
    (["umbmark", "S", "--side", "nan"], "--side nan"),
    (["umbmark", "S", "--runs", "1000000"], "--runs 1000000: must be an integer from 1 to 100"),
    (["umbmark", "S", "--side", "100", "--runs", "100"], "exceed the run budget"),
    (["run", "S", "--duration", "inf"], r"duration_s = inf: must be finite"),
    (["run", "S", "--seed", "-1"], r"seed = -1: must be >= 0"),
    (["run", "S", "--seed", str(2**64)], r"seed = 18446744073709551616: must be <= "),
    (["run", "S", "--out", ""], "--out '': give a directory"),
    (["run", "S", "--video", "--video-size", "3840x2160"], r"from 16x16 to 1920x1440"),
    (["run", "S", "--video", "--fps", "nan"], "--fps nan"),
    (["run", "../pyproject"], r"\.\./pyproject: no such file, nor a bundled scenario"),
    (["run", "../../pyproject.toml"], r"no such file, nor a bundled scenario"),
    (["run", ""], "scenario '': give a scenario file"),
    (["run", "a\x00b"], r"'a\\x00b': no such file"),
])
def test_options_are_checked_before_anything_runs(tmp_path, monkeypatch, capsys, argv, match):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "S").write_text(SHORT)
    code, out, err = _main(argv, capsys)
    assert code == 2, err
    assert err.startswith("error: ") and "Traceback" not in err
    import re

    assert re.search(match, err), err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["S"]  # nothing written


def test_camera_and_scenario_text_that_is_not_a_name(tmp_path, capsys):
    with pytest.raises(SystemExit) as info:
        cli.main(["run", "pn_straight_target", "--video", "--camera", ""])
    assert info.value.code == 2
    assert "a camera name" in capsys.readouterr().err


# ---- 2. files read safely ----------------------------------------------------------


def test_files_that_are_not_small_utf8_text(tmp_path):
    latin = tmp_path / "latin1.toml"
    latin.write_bytes(b'name = "x"\n# caf\xe9\n')
    with pytest.raises(scenario.ScenarioError,
                       match=r"latin1\.toml: not UTF-8 text: byte 0xe9 at line 2, column 6"):
        scenario.load(latin)
    binary = tmp_path / "binary.toml"
    binary.write_bytes(bytes(range(256)))
    with pytest.raises(scenario.ScenarioError, match=r"binary\.toml: not UTF-8 text"):
        scenario.load(binary)
    huge = tmp_path / "huge.toml"
    huge.write_bytes(b"# " + b"x" * scenario.MAX_SCENARIO_BYTES)
    with pytest.raises(scenario.ScenarioError, match=r"huge\.toml: \d+ bytes; .* at most 1048576"):
        scenario.load(huge)
    deep = tmp_path / "deep.toml"
    deep.write_text("a = " + "[" * 100_000 + "]" * 100_000 + "\n")
    with pytest.raises(scenario.ScenarioError, match=r"deep\.toml: .*nested too deeply"):
        scenario.load(deep)
    bom = tmp_path / "bom.toml"
    bom.write_bytes(b"\xef\xbb\xbf" + SHORT.encode())
    assert scenario.load(bom).name == "short"


def test_special_files_are_refused_without_blocking(tmp_path):
    fifo = tmp_path / "pipe.toml"
    os.mkfifo(fifo)  # nobody writes: reading it would block forever
    with pytest.raises(scenario.ScenarioError, match=r"pipe\.toml: is a FIFO"):
        scenario.load(fifo)
    with pytest.raises(scenario.ScenarioError, match=r"/dev/zero: is a device"):
        scenario.load("/dev/zero")
    with pytest.raises(scenario.ScenarioError, match=r"is a directory"):
        scenario.load(tmp_path)


# ---- 3. outputs only where asked ---------------------------------------------------


@pytest.mark.parametrize(("name", "folder"), [
    ("../../escaped", "_.._escaped"),
    ("/etc/passwd", "_etc_passwd"),
    ("..", "unnamed"),
    ("my run: 1", "my_run__1"),
    ("x" * 100, "x" * 100),
])
def test_scenario_names_become_one_safe_folder(name, folder):
    assert cli.safe_folder_name(name) == folder


def test_a_hostile_name_writes_under_runs_only(tmp_path, monkeypatch, capsys):
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    (work / "s.toml").write_text('name = "../../escaped"\nduration_s = 0.2\n')
    code, _, err = _main(["run", "s.toml", "--quiet"], capsys)
    assert code == 0, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["work"]
    assert [p.name for p in (work / "runs").iterdir()] == ["_.._escaped-ideal"]


def test_planted_symlinks_under_temporary_names_are_never_followed(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "metrics.json").write_text("{}")  # an earlier run's folder, with links planted
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    for name in ("metrics.json.tmp", "trajectory.csv.tmp", ".metrics.json.tmp",
                 "report.html.tmp", "scenario.toml.tmp"):
        (out / name).symlink_to(victim)
    (tmp_path / "s.toml").write_text(SHORT)
    code, _, err = _main(["run", tmp_path / "s.toml", "--out", out, "--quiet"], capsys)
    assert code == 0, err
    assert victim.read_text() == "keep me"
    assert not [p for p in tmp_path.rglob("*") if p.name.endswith((".tmp", ".partial"))]


def test_a_folder_that_is_not_tracker_output_is_never_replaced(tmp_path, capsys):
    (tmp_path / "s.toml").write_text(SHORT)
    mine = tmp_path / "documents"
    mine.mkdir()
    (mine / "thesis.tex").write_text("precious")
    code, _, err = _main(["run", tmp_path / "s.toml", "--out", mine], capsys)
    assert code == 2 and "holds other files (thesis.tex) and no tracker output" in err
    assert [p.name for p in mine.iterdir()] == ["thesis.tex"]


def test_an_unwritable_out_is_refused_up_front(tmp_path, capsys):
    (tmp_path / "s.toml").write_text(SHORT)
    blocker = tmp_path / "file"
    blocker.write_text("")
    code, _, err = _main(["run", tmp_path / "s.toml", "--out", blocker / "sub"], capsys)
    assert code == 2 and "is not a directory" in err
    code, _, err = _main(["run", tmp_path / "s.toml", "--out", "/proc/tracker-out"], capsys)
    assert code == 2 and "--out /proc/tracker-out" in err and "not writable" in err


# ---- the reference -----------------------------------------------------------------


def test_docs_scenarios_md_is_generated_from_the_metadata():
    path = ROOT / "docs" / "scenarios.md"
    assert path.read_text(encoding="utf-8") == reference.markdown(), (
        f"docs/scenarios.md is out of date with tracker/core/scenario.py; regenerate it: "
        f"{reference.REGENERATE}")


def test_the_reference_names_every_key_with_unit_default_and_range(capsys):
    code, out, _ = _main(["keys"], capsys)
    assert code == 0
    lines = {line.split()[0]: line for line in out.splitlines()}
    for s in scenario.key_specs():
        if s.kind == "table":
            continue
        assert s.path in lines, s.path
    assert "(0, 100]" in lines["robot.speed_mps"] and "m/s" in lines["robot.speed_mps"]
    assert "or inf: no limit" in lines["sensor.max_range_m"]
    assert '"straight", "circle"' in lines["target.maneuver"]
    assert "m^2/m" in lines["odometry.k_left_m"]
    assert "keys" in cli.build_parser().format_help()
