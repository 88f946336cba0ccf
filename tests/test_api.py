"""The Python API: the README's example runs as written; exports and errors."""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest

import tracker

README = Path(__file__).resolve().parents[1] / "README.md"


def _api_example() -> str:
    text = README.read_text(encoding="utf-8")
    section = text.split("## Python API", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, flags=re.S)
    assert len(blocks) == 1, "the Python API section holds one runnable example"
    return blocks[0]


def test_readme_python_api_example_runs_as_written(tmp_path, capsys):
    cwd = os.getcwd()
    os.chdir(tmp_path)  # nothing it writes lands in the checkout
    try:
        exec(compile(_api_example(), str(README) + ":Python API", "exec"), {"__name__": "__main__"})
    finally:
        os.chdir(cwd)
    printed = capsys.readouterr().out
    assert printed.splitlines()[0].startswith("True ")
    assert "metrics.json" in printed and "report.html" in printed


def test_everything_exported_exists_and_is_documented():
    for name in tracker.__all__:
        obj = getattr(tracker, name)
        if callable(obj):
            assert obj.__doc__, f"tracker.{name} has no docstring"


def test_load_takes_names_paths_and_overrides():
    sc = tracker.load("pn_straight_target", {"guidance.N": 5.0})
    assert sc.guidance.N == 5.0
    path = tracker.bundled_scenarios()["pn_straight_target"]
    assert tracker.load(path) == tracker.load("pn_straight_target")
    assert tracker.load(sc) is sc


@pytest.mark.parametrize(("args", "match"), [
    (("no_such_scenario",), "no such file, nor a bundled scenario"),
    (("../pyproject",), "no such file, nor a bundled scenario"),
    (("pn_straight_target", {"guidance.NN": 1.0}), "guidance.NN"),
    (("pn_straight_target", {"guidance.N": "three"}), "guidance.N"),
])
def test_load_errors_name_what_is_wrong(args, match):
    with pytest.raises(tracker.ScenarioError, match=re.escape(match)):
        tracker.load(*args)


def test_import_tracker_is_light():
    import subprocess
    import sys

    code = ("import sys, tracker; heavy = [m for m in ('filterpy', 'mujoco', 'matplotlib', "
            "'scipy.stats', 'rerun', 'dask') if m in sys.modules]; print(heavy)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, cwd=Path(tracker.__file__).resolve().parents[1])
    assert out.stdout.strip() == "[]"
