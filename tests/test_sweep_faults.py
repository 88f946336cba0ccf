"""Sweeps that survive their own files: damaged results quarantined and recovered, other
grids refused, one sweep per --out at a time, a second Ctrl-C that never hangs."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tracker.campaigns import sweep
from tracker.core import scenario as scenario_mod

ROOT = Path(__file__).resolve().parent.parent
SMALL = {
    "name": "small_chase", "duration_s": 6.0, "seed": 11,
    "target": {"x_m": 3.0, "y_m": 1.0, "speed_mps": 0.3, "maneuver": "random",
               "turn_rate_radps": 0.3},
}


@pytest.fixture(scope="module")
def base():
    return scenario_mod.from_dict(SMALL, "small")


def campaign(base, vary=("guidance.N=1,3",), trials=2, backends=("ideal",)):
    return sweep.Campaign(base=base, axes=sweep.parse_vary(list(vary), base), trials=trials,
                          backends=backends)


def run(c, out, stream=None):
    return sweep.run_campaign(c, out, workers=1, progress=False, report=False, stream=stream)


@pytest.fixture(scope="module")
def clean(base, tmp_path_factory):
    out = tmp_path_factory.mktemp("clean")
    run(campaign(base), out)
    return sweep.comparable(sweep.read_results(out / sweep.RESULTS_FILE))


@pytest.mark.parametrize("damage", ["garbage", "empty", "truncated"])
def test_a_damaged_results_file_is_quarantined_and_its_trials_rerun(base, clean, tmp_path,
                                                                     damage, capsys):
    run(campaign(base), tmp_path)
    results = tmp_path / sweep.RESULTS_FILE
    data = results.read_bytes()
    results.write_bytes({"garbage": b"not parquet at all", "empty": b"",
                         "truncated": data[: len(data) // 2]}[damage])
    again = run(campaign(base), tmp_path, stream=sys.stderr)
    err = capsys.readouterr().err
    assert f"warning: {results}: unreadable" in err and "will run again" in err
    kept = list(tmp_path.glob("results.parquet.damaged-*"))
    assert len(kept) == 1 and kept[0].read_bytes() != data
    assert (again.n_done_before, again.n_run) == (0, 4)
    assert sweep.comparable(sweep.read_results(results)) == clean


def test_damaged_journal_rows_are_skipped_and_the_rest_recovered(base, clean, tmp_path,
                                                                  capsys):
    plan = campaign(base).plan()
    store = sweep.ResultStore(tmp_path)
    rows = [sweep.run_trial(t) for t in plan[:3]]
    for r in rows:
        store.add(r)  # journalled only: as after kill -9
    store.close()
    journal = tmp_path / sweep.JOURNAL_FILE
    bad_value = json.loads(journal.read_text().splitlines()[2])
    bad_value["captured"] = "yes"  # the wrong type for its column
    lines = journal.read_text().splitlines()[:2] + [
        json.dumps(bad_value), "{not json}", json.dumps({"trial_id": "x|ideal|0"}),
        json.dumps({**json.loads(lines_0 := journal.read_text().splitlines()[0]),
                    "trial": 7})]  # identity that does not match its trial_id
    journal.write_text("\n".join(lines) + "\n")
    assert lines_0
    again = run(campaign(base), tmp_path, stream=sys.stderr)
    err = capsys.readouterr().err
    assert "4 damaged row(s) skipped" in err and "2 finished trials recovered" in err
    assert len(list(tmp_path.glob("results.journal.jsonl.damaged-*"))) == 1
    assert (again.n_done_before, again.n_run) == (2, 2)
    assert sweep.comparable(sweep.read_results(tmp_path / sweep.RESULTS_FILE)) == clean


@pytest.mark.parametrize(("vary", "trials", "backends", "why"), [
    (("guidance.N=1,5",), 2, ("ideal",), r"guidance\.N there has 3\.0, which this --vary"),
    (("guidance.c_rad=0,1",), 2, ("ideal",), "it varies guidance.N, this one guidance.c_rad"),
    (("guidance.N=1,3",), 1, ("ideal",), "it has --trials 2, this one 1"),
    (("guidance.N=1,3",), 2, ("physics",), "it ran backend ideal, this one does not"),
])
def test_another_grid_in_the_same_out_is_refused_naming_the_difference(base, tmp_path, vary,
                                                                       trials, backends, why):
    run(campaign(base), tmp_path)
    before = sorted(p.name for p in tmp_path.iterdir())
    with pytest.raises(sweep.SweepInputError, match=why):
        run(campaign(base, vary=vary, trials=trials, backends=backends), tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == before


def test_a_grown_grid_resumes(base, tmp_path):
    run(campaign(base), tmp_path)
    got = run(campaign(base, vary=("guidance.N=1,3,5",), trials=3), tmp_path)
    assert (got.n_done_before, got.n_run, got.n_done) == (4, 5, 9)


def test_a_second_sweep_into_a_locked_out_is_refused(base, tmp_path):
    lock = sweep._take_lock(tmp_path)  # as a sweep running there holds it
    try:
        with pytest.raises(sweep.SweepInputError,
                           match=rf"another sweep \(pid {os.getpid()}\) is running there"):
            run(campaign(base), tmp_path)
    finally:
        lock.close()
    assert run(campaign(base), tmp_path).n_done == 4  # free again


def test_two_ctrl_c_end_a_pool_sweep_promptly(tmp_path):
    scen = tmp_path / "slow.toml"
    scen.write_text('name = "slow"\nduration_s = 200.0\n[sim]\nstop_on_capture = false\n')
    proc = subprocess.Popen(
        [sys.executable, "-m", "tracker", "sweep", str(scen), "--vary", "guidance.N=1,2,3,4",
         "--trials", "2", "--workers", "2", "--out", str(tmp_path / "o"), "--quiet"],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while not (tmp_path / "o" / sweep.LOCK_FILE).exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    time.sleep(1.5)  # the pool's workers are running trials of several seconds
    proc.send_signal(signal.SIGINT)
    time.sleep(0.3)
    proc.send_signal(signal.SIGINT)
    t0 = time.monotonic()
    try:
        _, err = proc.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        pytest.fail("a second Ctrl-C did not end the sweep within 30 s")
    assert time.monotonic() - t0 < 30
    # 130, or killed by the second SIGINT itself if it lands as the interpreter exits
    assert proc.returncode in (130, -signal.SIGINT) and "Traceback" not in err, err
    assert "interrupted" in err
