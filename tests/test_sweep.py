"""Campaigns: --vary parsing, seeds, identical results across executors, resume, stats."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import chi2

from tracker import cli
from tracker.campaigns import stats as sweep_stats
from tracker.campaigns import sweep
from tracker.core import scenario as scenario_mod
from tracker.core.scenario import ScenarioError

# A short chase: capture within a few seconds, so a trial costs ~20 ms.
SMALL = {
    "name": "small_chase", "duration_s": 6.0, "seed": 11,
    "target": {"x_m": 3.0, "y_m": 1.0, "speed_mps": 0.3, "maneuver": "random",
               "turn_rate_radps": 0.3},
    "estimation": {"guidance_uses_estimate": True},
}


@pytest.fixture(scope="module")
def base():
    return scenario_mod.from_dict(SMALL, "small")


def campaign(base, vary=("guidance.N=1,3", "guidance.c_rad=-0.3,0.3"), trials=3,
             backends=("ideal",)):
    return sweep.Campaign(base=base, axes=sweep.parse_vary(list(vary), base), trials=trials,
                          backends=backends)


def rows_of(out_dir):
    return sweep.comparable(sweep.read_results(out_dir / sweep.RESULTS_FILE))


@pytest.fixture(scope="module")
def reference(base, tmp_path_factory):
    """The 2 x 2 x 3 campaign in this process: the rows every executor must reproduce."""
    out = tmp_path_factory.mktemp("ref")
    outcome = sweep.run_campaign(campaign(base), out, workers=1, progress=False, report=True)
    return out, outcome


# ---- --vary ---------------------------------------------------------------------


def test_vary_lists_ranges_and_types(base):
    axes = sweep.parse_vary(["guidance.N=1,3", "guidance.c_rad=-0.5:0.5:3",
                             "odometry.ticks_per_rev=512:2048:4", "target.maneuver=straight,weave",
                             "estimation.guidance_uses_estimate=true,false"], base)
    assert axes[0].values == (1.0, 3.0)
    assert axes[1].values == (-0.5, 0.0, 0.5)
    assert axes[2].values == (512, 1024, 1536, 2048)
    assert all(isinstance(v, int) for v in axes[2].values)
    assert axes[3].values == ("straight", "weave")
    assert axes[4].values == (True, False)
    assert len(sweep.grid(axes)) == 2 * 3 * 4 * 2 * 2


@pytest.mark.parametrize(("text", "match"), [
    ("guidance.NN=1,2", r"guidance\.NN: no such key; did you mean 'N'"),
    ("guidnce.N=1", r"guidnce: no such table; did you mean 'guidance'"),
    ("guidance.N=0,1", r"guidance\.N = 0\.0: must be > 0"),
    ("target.maneuver=zigzag", r"target\.maneuver = 'zigzag': must be one of"),
    ("odometry.ticks_per_rev=100:201:3", r"odometry\.ticks_per_rev = 100\.0: must be an integer"),
])
def test_vary_rejects_bad_keys_and_values(base, text, match):
    with pytest.raises(ScenarioError, match=match):
        sweep.parse_vary([text], base)


@pytest.mark.parametrize(("texts", "match"), [
    (["guidance.N"], "expected KEY=V1,V2"),
    (["guidance.N=1,,2"], "empty value"),
    (["guidance.N=1:2:x"], "a range is start:stop:count"),
    (["guidance.N=1:2:0"], "count must be from 1 to 10000"),
    (["guidance.N=1:5:100000000"], "count must be from 1 to 10000"),
    (["guidance.N=1:inf:3"], "start and stop must be finite"),
    (["guidance.N=1", "guidance.N=2"], "given twice"),
    (["guidance.N=1,1.0"], r"value 1\.0 given twice"),
    (["seed=1,2"], "use --trials"),
])
def test_vary_rejects_bad_syntax(base, texts, match):
    with pytest.raises(sweep.SweepInputError, match=match):
        sweep.parse_vary(texts, base)


def test_cli_bad_vary_exits_2_naming_the_key_and_writes_nothing(tmp_path, capsys):
    path = tmp_path / "s.toml"
    scenario_mod.dump(scenario_mod.from_dict(SMALL), path)
    out = tmp_path / "out"
    code = cli.main(["sweep", str(path), "--vary", "guidance.Nx=1,2", "--trials", "2",
                     "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2
    assert "guidance.Nx" in err and "Traceback" not in err
    assert not out.exists()
    for argv in (["--vary", "guidance.N=1:2"], ["--trials", "0"],
                 ["--workers", "2", "--scheduler", "tcp://127.0.0.1:1"]):
        assert cli.main(["sweep", str(path), *argv, "--out", str(out), "--quiet"]) == 2
        assert not out.exists()


# ---- seeds ----------------------------------------------------------------------


def test_trial_seed_depends_on_values_and_index_not_on_key_order():
    a = sweep.trial_seed(11, {"guidance.N": 1.0, "guidance.c_rad": 0.3}, 2)
    assert a == sweep.trial_seed(11, {"guidance.c_rad": 0.3, "guidance.N": 1.0}, 2)
    assert 0 <= a < 2**63
    others = {sweep.trial_seed(11, {"guidance.N": 1.0, "guidance.c_rad": 0.3}, 3),
              sweep.trial_seed(11, {"guidance.N": 3.0, "guidance.c_rad": 0.3}, 2),
              sweep.trial_seed(12, {"guidance.N": 1.0, "guidance.c_rad": 0.3}, 2)}
    assert a not in others and len(others) == 3


def test_plan_pairs_backends_and_applies_values(base):
    plan = campaign(base, trials=2, backends=("ideal", "physics")).plan()
    assert len(plan) == 2 * 2 * 2 * 2
    by = {(t.cell, t.trial, t.backend): t for t in plan}
    for (cell, i, _b), t in by.items():
        assert t.scenario.seed == t.seed == by[(cell, i, "ideal")].seed
        assert t.scenario.guidance.N == t.values["guidance.N"]
    assert len({t.seed for t in plan}) == 2 * 2 * 2


# ---- executors ------------------------------------------------------------------


def test_local_run_writes_rows_summary_and_report(reference, base):
    out, outcome = reference
    assert (outcome.n_planned, outcome.n_run, outcome.n_done) == (12, 12, 12)
    assert not outcome.interrupted and outcome.n_failed == 0
    rows = sweep.read_results(out / sweep.RESULTS_FILE)
    assert [(r["guidance.N"], r["guidance.c_rad"], r["trial"]) for r in rows][:4] == [
        (1.0, -0.3, 0), (1.0, -0.3, 1), (1.0, -0.3, 2), (1.0, 0.3, 0)]
    for key in ("seed", "backend", "captured", "capture_time_s", "min_range_m",
                "nees_robot_mean", "ellipse95_coverage_robot", "nees_robot_series"):
        assert key in rows[0]
    r = rows[0]
    assert r["nees_dt_s"] == pytest.approx(0.1) and r["nees_target_dof"] == 4
    steps = int(round(r["sim_time_s"] / 0.02))
    assert r["nees_robot_series"].size == steps // 5 + 1
    assert not (out / sweep.JOURNAL_FILE).exists()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] and len(summary["cells"]) == 4
    for c in summary["cells"]:
        cap = c["capture"]
        assert cap["n"] == 3 and cap["wilson95"][0] <= cap["probability"] <= cap["wilson95"][1]
        assert c["nees"]["robot"]["dof"] == 3 and c["nees"]["target"]["dof"] == 4
        # the trials' single-run verdicts, as shares of the cell's trials
        v = c["verdicts"]["robot"]
        assert v["n"] == 3
        assert v["honest"] + v["optimistic"] + v["pessimistic"] == pytest.approx(1.0)
        calls = [r["consistency_robot"] for r in rows if r["cell"] == c["cell"]]
        assert v["honest"] == pytest.approx(calls.count("honest") / 3)
    page = (out / "report.html").read_text()
    assert "Answers" in page and "data:image/png;base64," in page
    assert "single-run verdicts, robot" in page and "not that the values are chi-square" in page
    assert 'src="http' not in page and (out / "plots" / "capture_probability_map.png").exists()


def test_two_workers_give_identical_rows(reference, base, tmp_path):
    out, _ = reference
    outcome = sweep.run_campaign(campaign(base), tmp_path, workers=2, progress=False,
                                 report=False)
    assert outcome.n_run == 12
    assert rows_of(tmp_path) == rows_of(out)


def test_dask_cluster_on_localhost_gives_identical_rows(reference, base, tmp_path):
    distributed = pytest.importorskip("distributed")
    out, _ = reference
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                                  protocol="tcp", host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        addr = cluster.scheduler_address
        assert addr.startswith("tcp://127.0.0.1:")
        outcome = sweep.run_campaign(campaign(base), tmp_path, scheduler=addr, progress=False,
                                     report=False)
    assert outcome.n_run == 12
    assert rows_of(tmp_path) == rows_of(out)


# ---- resume ---------------------------------------------------------------------


def test_interrupt_keeps_finished_trials_and_rerun_completes(reference, base, tmp_path,
                                                             monkeypatch):
    out, _ = reference
    real = sweep.run_trial
    calls = {"n": 0}

    def flaky(trial):
        calls["n"] += 1
        if calls["n"] == 6:
            raise KeyboardInterrupt
        return real(trial)

    monkeypatch.setattr(sweep, "run_trial", flaky)
    first = sweep.run_campaign(campaign(base), tmp_path, workers=1, progress=False, report=True)
    assert first.interrupted and first.n_done == 5
    assert len(sweep.read_results(tmp_path / sweep.RESULTS_FILE)) == 5
    assert not json.loads((tmp_path / "summary.json").read_text())["complete"]
    monkeypatch.setattr(sweep, "run_trial", real)
    again = sweep.run_campaign(campaign(base), tmp_path, workers=1, progress=False, report=False)
    assert (again.n_done_before, again.n_run, again.interrupted) == (5, 7, False)
    assert rows_of(tmp_path) == rows_of(out)


def test_journal_of_a_killed_run_is_recovered(reference, base, tmp_path):
    out, _ = reference
    plan = campaign(base).plan()
    store = sweep.ResultStore(tmp_path)
    for t in plan[:4]:
        store.add(sweep.run_trial(t))  # journalled, never consolidated: as after kill -9
    store.add(sweep.run_trial(plan[4]))
    store.close()
    journal = tmp_path / sweep.JOURNAL_FILE
    text = journal.read_text()
    journal.write_text(text[: len(text) - 100])  # the fifth line torn mid-write
    again = sweep.run_campaign(campaign(base), tmp_path, workers=1, progress=False, report=False)
    assert (again.n_done_before, again.n_run) == (4, 8)
    assert rows_of(tmp_path) == rows_of(out)
    assert not journal.exists()


def test_more_trials_run_only_the_new_ones_and_other_scenario_is_refused(base, tmp_path):
    one = campaign(base, vary=("guidance.N=1,3",), trials=2)
    sweep.run_campaign(one, tmp_path, workers=1, progress=False, report=False)
    more = campaign(base, vary=("guidance.N=1,3",), trials=3)
    got = sweep.run_campaign(more, tmp_path, workers=1, progress=False, report=False)
    assert (got.n_done_before, got.n_run, got.n_done) == (4, 2, 6)
    other = dataclasses.replace(base, duration_s=4.0)
    with pytest.raises(sweep.SweepInputError, match="another scenario"):
        sweep.run_campaign(campaign(other, vary=("guidance.N=1,3",), trials=2), tmp_path,
                           workers=1, progress=False)


# ---- statistics with known answers ----------------------------------------------


@pytest.mark.parametrize(("k", "n", "lo", "hi"), [
    (0, 10, 0.0, 0.2775), (10, 10, 0.7225, 1.0), (5, 10, 0.2366, 0.7634),
    (81, 263, 0.2553, 0.3662),  # Wilson (1927) style textbook example, z = 1.96
])
def test_wilson_interval_known_values(k, n, lo, hi):
    got = sweep_stats.wilson_interval(k, n)
    assert got == pytest.approx((lo, hi), abs=1e-4)


@settings(max_examples=400, deadline=None, derandomize=True)
@given(n=st.integers(min_value=0, max_value=100_000), data=st.data(),
       probability=st.sampled_from([0.5, 0.9, 0.95, 0.99]))
def test_wilson_interval_is_ordered_and_clamped(n, data, probability):
    k = data.draw(st.integers(min_value=0, max_value=max(n, 0)))
    lo, hi = sweep_stats.wilson_interval(k, n, probability)
    p = k / n if n else 0.5
    assert 0.0 <= lo <= hi <= 1.0
    if n:
        assert lo <= p <= hi
        assert (lo == 0.0) == (k == 0) and (hi == 1.0) == (k == n)


def test_nees_bounds_are_the_chi2_band():
    # the bounds the sweep statistics use are consistency.nees_bounds(dof, n)
    lo, hi = sweep_stats.nees_bounds(3, 50)
    assert lo == pytest.approx(chi2.ppf(0.025, 150) / 50)
    assert hi == pytest.approx(chi2.ppf(0.975, 150) / 50)
    assert lo < 3 < hi
    lo1, hi1 = sweep_stats.nees_bounds(4, 1)
    assert (lo1, hi1) == pytest.approx((0.4844, 11.1433), abs=1e-4)


def test_averaged_nees_on_honest_optimistic_pessimistic_samples():
    rng = np.random.default_rng(3)
    dof, n_trials, n_steps = 3, 40, 400
    samples = rng.chisquare(dof, size=(n_trials, n_steps))
    honest = sweep_stats.averaged_nees(list(samples), dof, 0.1)
    # Steps are independent here: inside ~ Binomial(400, 0.95); 4 sigma either side.
    sigma = math.sqrt(0.95 * 0.05 / n_steps)
    assert abs(honest["share_inside"] - 0.95) < 4 * sigma
    assert honest["verdict"] == "honest"
    assert honest["time_mean"] == pytest.approx(dof, rel=0.02)
    assert honest["n"] == [n_trials] * n_steps
    opt = sweep_stats.averaged_nees(list(2.0 * samples), dof, 0.1)
    assert opt["verdict"] == "optimistic" and opt["share_above"] > 0.99
    pes = sweep_stats.averaged_nees(list(0.5 * samples), dof, 0.1)
    assert pes["verdict"] == "pessimistic" and pes["share_below"] > 0.99


def test_averaged_nees_counts_trials_still_running():
    series = [np.array([1.0, 2.0, 3.0]), np.array([3.0, np.nan]), np.array([5.0])]
    d = sweep_stats.averaged_nees(series, 2, 0.5)
    assert d["n"] == [3, 1, 1]
    assert d["mean"] == pytest.approx([3.0, 2.0, 3.0])
    assert d["t_s"] == pytest.approx([0.0, 0.5, 1.0])
    assert d["lower"][0] == pytest.approx(chi2.ppf(0.025, 6) / 3, rel=1e-4)


def test_distribution_quantiles():
    d = sweep_stats.distribution(list(range(1, 102)) + [None, math.nan])
    assert d["n"] == 101 and d["q50"] == 51 and d["q05"] == 6 and d["q95"] == 96
    assert d["mean"] == 51 and d["min"] == 1 and d["max"] == 101
    assert sweep_stats.distribution([None]) is None


def test_capture_is_certain_or_impossible_by_construction(base, tmp_path):
    """Guidance on truth, a slow straight target: always caught at 6 s, never at 0.5 s."""
    sure = scenario_mod.with_overrides(base, {"target.maneuver": "straight",
                                              "estimation.guidance_uses_estimate": False})
    c = sweep.Campaign(base=sure, axes=sweep.parse_vary(["duration_s=0.5,6"], sure), trials=4,
                       backends=("ideal",))
    got = sweep.run_campaign(c, tmp_path, workers=1, progress=False, report=True)
    never, always = got.summary["cells"]
    assert never["capture"]["probability"] == 0.0 and always["capture"]["probability"] == 1.0
    assert never["capture"]["wilson95"] == pytest.approx((0.0, 0.4899), abs=1e-4)
    assert always["capture_time_s"]["n"] == 4 and never["capture_time_s"] is None
    assert always["min_range_m"]["max"] <= sure.sim.capture_radius_m


def test_one_key_sweep_whose_cells_all_capture_writes_its_report(base, tmp_path):
    """10 trials all caught: the old Wilson bound came out 0.9999999999999999 < p = 1 and the
    capture-probability plot's error bar was negative (a crash before the report)."""
    sure = scenario_mod.with_overrides(base, {"target.maneuver": "straight",
                                              "estimation.guidance_uses_estimate": False})
    c = sweep.Campaign(base=sure, axes=sweep.parse_vary(["guidance.N=1,3"], sure), trials=10,
                       backends=("ideal",))
    got = sweep.run_campaign(c, tmp_path, workers=1, progress=False, report=True)
    for cell in got.summary["cells"]:
        assert cell["capture"]["probability"] == 1.0
        assert cell["capture"]["wilson95"][1] == 1.0
    assert (tmp_path / "report.html").stat().st_size > 0
    assert (tmp_path / "plots" / "capture_probability.png").stat().st_size > 0


# ---- the CLI and the physics world ----------------------------------------------


def test_cli_sweep_then_resume(tmp_path, capsys):
    path = tmp_path / "s.toml"
    scenario_mod.dump(scenario_mod.from_dict(SMALL), path)
    out = tmp_path / "out"
    argv = ["sweep", str(path), "--vary", "guidance.c_rad=-0.2:0.2:2", "--trials", "2",
            "--out", str(out), "--workers", "1", "--quiet"]
    assert cli.main(argv) == 0
    assert "4 of 4 trials done (0 before)" in capsys.readouterr().out
    assert cli.main(argv) == 0
    assert "4 of 4 trials done (4 before); nothing to run" in capsys.readouterr().out
    for name in ("results.parquet", "summary.json", "report.html", "sweep.json", "scenario.toml"):
        assert (out / name).exists()


def test_physics_and_ideal_trials_are_paired(base, tmp_path):
    pytest.importorskip("mujoco")
    short = scenario_mod.with_overrides(base, {"duration_s": 2.0})
    c = sweep.Campaign(base=short, axes=(), trials=2, backends=("ideal", "physics"))
    got = sweep.run_campaign(c, tmp_path, workers=1, progress=False, report=True)
    assert got.n_done == 4 and got.n_failed == 0
    rows = sweep.read_results(tmp_path / sweep.RESULTS_FILE)
    assert [r["backend"] for r in rows] == ["ideal", "ideal", "physics", "physics"]
    assert [r["seed"] for r in rows[:2]] == [r["seed"] for r in rows[2:]]
    assert rows[2]["n_physics_steps"] > rows[2]["n_control_steps"]
    assert {c["backend"] for c in got.summary["cells"]} == {"ideal", "physics"}


def test_campaign_without_a_filter_has_no_nees_but_a_report(base, tmp_path):
    blind = scenario_mod.with_overrides(base, {"estimation.guidance_uses_estimate": False,
                                               "estimation.enabled": False})
    c = sweep.Campaign(base=blind, axes=sweep.parse_vary(["guidance.N=1,3"], blind), trials=2,
                       backends=("ideal",))
    got = sweep.run_campaign(c, tmp_path, workers=1, progress=False, report=True)
    assert got.n_done == 4
    for cell in got.summary["cells"]:
        assert cell["nees"] == {"robot": None, "target": None}
        assert cell["capture"]["n"] == 2
    assert "Answers" in (tmp_path / "report.html").read_text()


def test_capture_region_sweep_linked_law_axis_outcomes_and_polar_maps(tmp_path):
    """The bundled capture-region base, cut short: a linked law axis, the obstacle switch by
    index, outcome counts per cell and the polar maps in the report."""
    base = scenario_mod.load(cli.SCENARIO_DIR / "sweep_capture_region.toml")
    base = scenario_mod.with_overrides(base, {"duration_s": 4.0, "target.range_m": 3.0,
                                              "obstacles[0].x_m": 1.4,
                                              "obstacles[0].radius_m": 0.3})
    axes = sweep.parse_vary(["target.bearing_rad=0,3.141592653589793",
                             "guidance.law+guidance.reference=linear+world,rate+initial",
                             "obstacles[0].enabled=false,true"], base)
    assert axes[1].values == ("linear+world", "rate+initial")
    plan = sweep.Campaign(base=base, axes=axes, trials=1, backends=("ideal",)).plan()
    rate_on = next(t for t in plan if t.values["guidance.law+guidance.reference"] ==
                   "rate+initial" and t.values["obstacles[0].enabled"])
    assert rate_on.scenario.guidance.law == "rate"
    assert rate_on.scenario.guidance.reference == "initial"
    assert rate_on.scenario.obstacles[0].enabled
    got = sweep.run_campaign(sweep.Campaign(base=base, axes=axes, trials=1, backends=("ideal",)),
                             tmp_path, workers=1, progress=False, report=True)
    for cell in got.summary["cells"]:
        assert sum(cell["outcomes"].values()) == cell["n_trials"] == 1
        with_pillar = cell["values"]["obstacles[0].enabled"]
        assert (cell["min_clearance_m"] is not None) == with_pillar
    # dead ahead behind the pillar, the target is caught in both laws (avoidance on)
    ahead = [c for c in got.summary["cells"] if c["values"]["target.bearing_rad"] == 0.0]
    assert all(c["outcomes"]["captured"] == 1 for c in ahead)
    for name in ("capture_region_probability.png", "capture_region_time.png"):
        assert (tmp_path / "plots" / name).stat().st_size > 10_000
    assert "capture_region_probability" in (tmp_path / "report.html").read_text()
    with pytest.raises(ScenarioError, match="one value per key"):
        sweep.parse_vary(["guidance.law+guidance.reference=linear"], base)
