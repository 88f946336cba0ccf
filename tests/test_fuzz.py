"""Fuzzing the input surface: scenario dictionaries drawn from the field metadata (valid,
mutated and hostile values for every key) and command lines. Every case must end in
exit 0 or 2 (or 1 with a failed run), never a traceback, a hang or a file outside its
output folder. Seeded (derandomised) and bounded: a few seconds per test on 2 cores.
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import signal
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tracker import cli
from tracker.core import scenario
from tracker.core.scenario import KeySpec

SPECS = [s for s in scenario.key_specs() if s.kind not in ("table",)]
SCALARS = [s for s in SPECS if s.kind in ("float", "int", "bool", "str")]
HOSTILE_NUMBERS = [math.inf, -math.inf, math.nan, 1e308, -1e308, 5e-324, 2**63 - 1, 2**64,
                   -(2**63), 10**400, 0, -0.0, -1]
HOSTILE_TEXT = ["", " ", "\x00", "../../escaped", "/etc/passwd", "x" * 5000, "\u202e\u0000",
                "名前", "a\nb", "\u2028"]
SETTINGS = dict(derandomize=True, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                       HealthCheck.function_scoped_fixture])
TIME_LIMIT_S = 60


class _Hang(Exception):
    pass


@contextlib.contextmanager
def time_limit(seconds: int):
    """Fail a case that runs longer than ``seconds`` (a hang), by SIGALRM."""

    def on_alarm(signum, frame):
        raise _Hang(f"no answer within {seconds} s")

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def _valid(spec: KeySpec) -> st.SearchStrategy:
    if spec.kind == "bool":
        return st.booleans()
    if spec.kind == "str":
        if spec.choices:
            return st.sampled_from(spec.choices)
        return st.text(st.characters(blacklist_categories=("Cc", "Cs")), max_size=20)
    if spec.kind == "int":
        lo = int(math.ceil(spec.lo)) + (1 if spec.lo_open and float(spec.lo).is_integer() else 0)
        hi = int(math.floor(spec.hi)) - (1 if spec.hi_open and float(spec.hi).is_integer() else 0)
        return st.integers(min_value=lo, max_value=min(hi, lo + 10_000))
    if spec.kind == "float":
        return st.floats(min_value=spec.lo, max_value=spec.hi, exclude_min=spec.lo_open,
                         exclude_max=spec.hi_open, allow_nan=False, allow_infinity=False)
    return st.just([])  # arrays: none


def _mutated(spec: KeySpec) -> st.SearchStrategy:
    """Values at and just beyond the edges, and values of the wrong type."""
    out: list = [True, "1.0", [], {}, [1, 2], {"x": 1}]
    if spec.kind in ("float", "int"):
        for b in (spec.lo, spec.hi):
            out += [b, b * (1 + 1e-12) + 1e-300, b - abs(b) * 1e-12 - 1e-300]
        if spec.kind == "int":
            out += [1.5, int(spec.lo) - 1, int(spec.hi) + 1]
    if spec.kind == "str":
        out += [1, 2.5, (spec.choices[0].upper() if spec.choices else "x" * (spec.max_len + 1))]
    if spec.kind == "bool":
        out += [0, 1, "true", "yes"]
    return st.sampled_from(out)


def _hostile(spec: KeySpec) -> st.SearchStrategy:
    return st.sampled_from(HOSTILE_NUMBERS + HOSTILE_TEXT + [[{}] * 2000, [{"x_m": math.nan}]])


def _value(spec: KeySpec) -> st.SearchStrategy:
    return st.one_of(_valid(spec), _mutated(spec), _hostile(spec))


def _set(data: dict, path: str, value) -> None:
    node = data
    parts = path.split(".")
    for part in parts[:-1]:
        if part.endswith("[]"):
            items = node.setdefault(part[:-2], [{}])
            if not isinstance(items, list) or not items or not isinstance(items[0], dict):
                return
            node = items[0]
        else:
            nxt = node.setdefault(part, {})
            if not isinstance(nxt, dict):
                return
            node = nxt
    node[parts[-1]] = value


@st.composite
def scenario_dicts(draw, max_keys: int = 5) -> dict:
    """A scenario: a few keys of the metadata, each valid, mutated or hostile."""
    data: dict = {}
    for spec in draw(st.lists(st.sampled_from(SPECS), max_size=max_keys, unique_by=id)):
        _set(data, spec.path, draw(_value(spec)))
    if draw(st.booleans()):  # an unknown key now and then
        _set(data, draw(st.sampled_from(["robto.x_m", "sim.dt", "extra", "physics.patches[].z"])),
             1.0)
    return data


def _toml(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf") \
            if math.isinf(value) else repr(value)
    if isinstance(value, str):
        return '"' + "".join(c if c.isprintable() and c not in '"\\' else f"\\u{ord(c):04x}"
                             for c in value) + '"'
    if isinstance(value, list):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k} = {_toml(v)}" for k, v in value.items()) + "}"
    raise TypeError(value)


def to_toml(data: dict) -> str:
    """TOML text for fuzzed data (inline tables, so any shape writes)."""
    return "".join(f"{k} = {_toml(v)}\n" for k, v in data.items())


def _files(root: Path) -> set[Path]:
    return {p for p in root.rglob("*")}


def call(argv: list[str], cwd: Path) -> tuple[int, str]:
    """Run the CLI in this process in ``cwd``; (exit code, stderr)."""
    err = io.StringIO()
    old = os.getcwd()
    os.chdir(cwd)
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()), \
                time_limit(TIME_LIMIT_S):
            try:
                code = cli.main(argv)
            except SystemExit as exc:  # argparse: usage errors
                code = exc.code if isinstance(exc.code, int) else 2
    finally:
        os.chdir(old)
    return code, err.getvalue()


def check_outcome(code: int, err: str, cwd: Path, before: set[Path], allowed: list[Path]) -> None:
    assert "Traceback" not in err, err
    assert code in (0, 1, 2), (code, err)
    if code == 2:
        assert "error" in err or "usage" in err, err
    if code == 1:  # a failed run (or a failed sink), said so
        assert err.strip().splitlines()[-1].startswith(("error:", "warning:")), err
    new = _files(cwd) - before
    outside = [p for p in new if not any(p == a or a in p.parents for a in allowed)]
    assert not outside, f"files outside the output folder: {sorted(outside)[:5]}"
    if code == 2:
        assert not [p for p in new if p.is_file()], f"exit 2 wrote {sorted(new)[:5]}"


# ---- scenario dictionaries ----------------------------------------------------------


@settings(max_examples=300, **SETTINGS)
@given(data=scenario_dicts())
def test_scenario_data_validates_or_names_the_problem(data):
    try:
        sc = scenario.from_dict(data, "fuzz.toml")
    except scenario.ScenarioError as exc:
        msg = str(exc)
        assert msg.startswith("fuzz.toml: "), msg
        assert len(msg) < 2000
        return
    assert sc.n_control_steps <= scenario.MAX_CONTROL_STEPS
    assert scenario.from_dict(scenario.to_dict(sc)) == sc  # what validates round-trips
    for spec in SCALARS:
        if spec.kind == "float":
            node = sc
            for part in spec.path.split("."):
                if part.endswith("[]"):
                    node = None
                    break
                node = getattr(node, part)
            if node is not None:
                assert math.isfinite(node) or (node == math.inf and spec.inf), spec.path


@settings(max_examples=40, **SETTINGS)
@given(data=scenario_dicts(max_keys=4))
def test_validate_on_fuzzed_files_exits_0_or_2(tmp_path_factory, data):
    cwd = tmp_path_factory.mktemp("v")
    path = cwd / "s.toml"
    path.write_text(to_toml(data), encoding="utf-8")
    before = _files(cwd)
    code, err = call(["validate", str(path), "--backend", "ideal"], cwd)
    assert code in (0, 2), err
    check_outcome(code, err, cwd, before, [])


# ---- command lines ------------------------------------------------------------------

BASE = 'name = "fz"\nduration_s = 0.2\n[target]\nx_m = 0.3\ny_m = 0.0\n'
NUMBERS = ["0", "-1", "1", "2", "1e9", "inf", "-inf", "nan", "1e308", str(2**64), "0.1",
           "x", ""]


@st.composite
def command_lines(draw) -> list[str]:
    cmd = draw(st.sampled_from(["run", "validate", "sweep", "umbmark", "keys", "list",
                                "bogus"]))
    argv = [cmd]
    if cmd in ("run", "validate", "sweep", "umbmark"):
        argv.append(draw(st.sampled_from(["s.toml", "s.toml", "s.toml", "nope", "../pyproject",
                                          "", "/dev/zero", "pn_straight_target.toml/.."])))
    opts = {
        "run": ["--seed", "--duration", "--out", "--backend", "--video-size", "--fps", "--camera",
                "--rrd", "--quiet"],
        "validate": ["--backend"],
        "sweep": ["--vary", "--trials", "--workers", "--out", "--scheduler", "--backend",
                  "--quiet"],
        "umbmark": ["--side", "--runs", "--seed", "--out", "--quiet"],
        "keys": ["--markdown"], "list": [], "bogus": [],
    }[cmd]
    for opt in (draw(st.lists(st.sampled_from(opts), max_size=4, unique=True)) if opts else []):
        if opt in ("--rrd", "--quiet", "--markdown"):
            argv.append(opt)
        elif opt == "--out":
            argv += [opt, draw(st.sampled_from(["out", "out", "", "/proc/fz", "out/../out2",
                                                "s.toml", "x" * 300]))]
        elif opt == "--backend":
            argv += [opt, draw(st.sampled_from(["ideal", "ideal", "both", "magic"]))]
        elif opt == "--vary":
            key = draw(st.sampled_from(["guidance.N", "seed", "robot.x_m", "nope.key",
                                        "sensor.enabled", "target.maneuver"]))
            vals = draw(st.sampled_from(["1,3", "1:3:2", "1:5:100000000", "inf", "nan",
                                         "true,false", "", "1,,2", "circle"]))
            argv += [opt, f"{key}={vals}"]
        elif opt == "--video-size":
            argv += [opt, draw(st.sampled_from(["64x48", "3840x2160", "0x0", "641x480", "x"]))]
        elif opt == "--camera":
            argv += [opt, draw(st.sampled_from(["tracking", "", "nope", "\x00"]))]
        elif opt == "--scheduler":
            argv += [opt, draw(st.sampled_from(["", "tcp://", "http://x:1", "tcp://h:99999"]))]
        elif opt in ("--trials", "--workers", "--runs"):
            argv += [opt, draw(st.sampled_from(["0", "-1", "1", "1", "2", "1000000000", "x"]))]
        elif opt == "--side":
            argv += [opt, draw(st.sampled_from(["0.3", "0", "-1", "inf", "nan", "1e6"]))]
        else:
            argv += [opt, draw(st.sampled_from(NUMBERS))]
    if cmd == "run" and "--video-size" in argv and "--video" not in argv and draw(st.booleans()):
        argv.append("--video")
    if cmd == "umbmark":
        argv += ["--world", "ideal"]
    if cmd == "sweep" and "--workers" not in argv and "--scheduler" not in argv:
        argv += ["--workers", "1"]
    return argv


@settings(max_examples=30, **SETTINGS)
@given(argv=command_lines())
def test_command_lines_end_in_0_1_or_2_and_write_only_their_output(tmp_path_factory, argv):
    cwd = tmp_path_factory.mktemp("c")
    (cwd / "s.toml").write_text(BASE)
    before = _files(cwd)
    code, err = call(argv, cwd)
    out = [cwd / "out", cwd / "out2", cwd / "runs"]
    if "--out" in argv:
        given_out = argv[argv.index("--out") + 1]
        if given_out:
            out.append((cwd / given_out).resolve())
    check_outcome(code, err, cwd, before, out)
    if code == 0 and argv[0] == "run":
        folder = next(p.parent for p in _files(cwd) - before if p.name == "metrics.json")
        from tracker.sinks import files

        assert files.is_complete(folder)


@pytest.mark.parametrize("text", ["\x00", "a" * 5000, "../" * 50 + "x"])
def test_hostile_scenario_argument(tmp_path, text):
    code, err = call(["validate", text], tmp_path)
    assert code == 2 and "Traceback" not in err
