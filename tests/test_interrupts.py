"""Runs complete or saying they are not: signals end the loop cleanly, folders are
written whole (completeness mark last, swapped into place), readers refuse the rest."""

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from tracker import cli
from tracker.core import interrupts, runner, scenario
from tracker.sinks import files

ROOT = Path(__file__).resolve().parent.parent
LONG = 'name = "long"\nduration_s = 3000.0\n[sim]\nstop_on_capture = false\n'
SHORT = 'name = "short"\nduration_s = 0.5\n'


class _StopAfter:
    """A StopRequest stand-in whose reason appears at the n-th look (one a control step)."""

    def __init__(self, n: int):
        self.n, self.looks = n, 0

    @property
    def reason(self):
        self.looks += 1
        return "interrupted by SIGINT" if self.looks > self.n else None


def test_the_loop_stops_at_the_step_the_request_is_seen():
    sc = scenario.from_dict({"duration_s": 10.0, "sim": {"stop_on_capture": False}})
    result = runner.run(sc, stop=_StopAfter(37))
    assert result.failure == "t = 0.740 s: interrupted by SIGINT"
    assert result.table["t_s"].size == 38 and result.metrics["failed"] is True
    assert result.metrics["n_control_steps"] == 37


def _signal_when_handled(sig: int, delay_s: float) -> threading.Thread:
    """Send ``sig`` to this process once stop_on_signals has installed its handler."""

    def go():
        t0 = time.monotonic()
        while time.monotonic() - t0 < 60:
            h = signal.getsignal(signal.SIGINT)
            if getattr(h, "__self__", None).__class__ is interrupts.StopRequest:
                time.sleep(delay_s)
                os.kill(os.getpid(), sig)
                return
            time.sleep(0.01)

    th = threading.Thread(target=go, daemon=True)
    th.start()
    return th


@pytest.mark.parametrize(("sig", "code"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_writes_what_was_simulated_and_exits_128_plus_n(tmp_path, capsys, sig, code):
    (tmp_path / "long.toml").write_text(LONG)
    out = tmp_path / "out"
    th = _signal_when_handled(sig, 0.5)
    rc = cli.main(["run", str(tmp_path / "long.toml"), "--out", str(out), "--quiet"])
    th.join()
    err = capsys.readouterr().err
    assert rc == code, err
    name = signal.Signals(sig).name
    assert f"interrupted by {name}: the run stopped at t = " in err
    table, metrics = files.read_run(out)
    assert metrics["failed"] is True and metrics["failure"].endswith(f"interrupted by {name}")
    assert 1 <= table["t_s"].size < 150_001 and metrics["complete"] is True
    assert metrics["n_control_steps"] == table["t_s"].size - 1
    # main() gives an in-process caller its Ctrl-C handler back (only the process entry
    # point, cli.entry, ignores a further Ctrl-C while the interpreter exits)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_rerunning_replaces_the_folder_whole(tmp_path, capsys):
    (tmp_path / "s.toml").write_text(SHORT)
    out = tmp_path / "out"
    assert cli.main(["run", str(tmp_path / "s.toml"), "--out", str(out), "--quiet"]) == 0
    (out / "stale.txt").write_text("from an older run")
    first = json.loads((out / "metrics.json").read_text())
    assert cli.main(["run", str(tmp_path / "s.toml"), "--out", str(out), "--quiet",
                     "--seed", "5"]) == 0
    assert not (out / "stale.txt").exists()
    assert json.loads((out / "metrics.json").read_text())["complete"] is True
    assert first["complete"] is True
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out", "s.toml"]  # no staging left


def test_kill_9_during_a_rerun_leaves_the_old_folder_intact(tmp_path, capsys):
    (tmp_path / "s.toml").write_text(LONG.replace("3000.0", "1.0"))
    (tmp_path / "long.toml").write_text(LONG)
    out = tmp_path / "out"
    assert cli.main(["run", str(tmp_path / "s.toml"), "--out", str(out), "--quiet"]) == 0
    before = {p.name: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    proc = subprocess.Popen([sys.executable, "-m", "tracker", "run", str(tmp_path / "long.toml"),
                             "--out", str(out), "--quiet"], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(4.0)
    proc.kill()
    proc.wait()
    after = {p.name: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert after == before and files.is_complete(out)


def test_readers_refuse_a_folder_without_the_mark(tmp_path):
    result = runner.run(scenario.from_dict({"duration_s": 0.2}))
    out = files.write_run(result, tmp_path / "run", report=False)
    assert files.is_complete(out)
    table, metrics = files.read_run(out)
    assert metrics["complete"] is True and table["t_s"].size == result.table["t_s"].size
    files.write_json(out / "metrics.json", result.metrics)  # as a kill before the mark leaves it
    assert not files.is_complete(out)
    with pytest.raises(files.IncompleteRunError, match=r"not a complete run"):
        files.read_run(out)
    (out / "metrics.json").unlink()
    with pytest.raises(files.IncompleteRunError):
        files.read_run(out)
