"""bench/heading_posterior.py, the README's reference for the aligned chart's heading: its
replay is the run, and its particle filter agrees with the filter while both are near the
posterior (the first seconds)."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from tracker.cli import SCENARIO_DIR
from tracker.core import scenario

BENCH = Path(__file__).resolve().parents[1] / "bench" / "heading_posterior.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("heading_posterior", BENCH)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def short_run(bench):
    sc = scenario.load(SCENARIO_DIR / "consistency_robot_frame.toml")
    sc = scenario.with_overrides(sc, {"duration_s": 6.0, "seed": 1003}, source="test")
    res, log, x0 = bench.recorded_run(sc)
    return sc, res, log, x0


def test_the_replay_is_the_run(bench, short_run):
    sc, res, log, x0 = short_run
    xs, ps = bench.replay_filter(sc, log, x0)
    t = res.table
    assert len(xs) == len(t["t_s"])
    for col, k in (("est_robot_x_m", 0), ("est_robot_y_m", 1), ("est_robot_theta_rad", 2),
                   ("est_target_x_m", 3), ("est_target_y_m", 4)):
        np.testing.assert_allclose(xs[:, k], np.asarray(t[col]), rtol=0, atol=1e-9)
    np.testing.assert_allclose(ps[:, 2, 2], np.asarray(t["est_robot_cov_thth_rad2"]), rtol=1e-9)


def test_a_prior_mean_given_starts_the_run_there(bench, short_run):
    sc, _, _, x0 = short_run
    prior = x0 + np.array([0.0, 0.0, 0.005, 0.3, -0.2, 0.05, 0.0])
    res, log, start = bench.recorded_run(sc, prior)
    np.testing.assert_array_equal(start, prior)
    xs, _ = bench.replay_filter(sc, log, prior)
    np.testing.assert_allclose(xs[:, 2], np.asarray(res.table["est_robot_theta_rad"]), atol=1e-9)


def test_the_particle_filter_agrees_with_the_filter_early(bench, short_run):
    # In the first seconds both are near the exact posterior (README: over 0-10 s of 200
    # trials their heading NEES correlate at 0.98): means within a fifth of the filter's sd,
    # variances within 30 %. A sign or frame slip in either moves the mean by a whole sd.
    sc, _, log, x0 = short_run
    xs, ps = bench.replay_filter(sc, log, x0)
    mu, var, ess = bench.rbpf(sc, log, x0, 4000, np.random.default_rng(7))
    sd = np.sqrt(ps[:, 2, 2])
    assert np.max(np.abs(np.angle(np.exp(1j * (mu - xs[:, 2])))) / sd) < 0.2
    ratio = var / ps[:, 2, 2]
    assert 0.7 < ratio.min() and ratio.max() < 1.3
    assert ess.min() > 400
    course = []
    bench.rbpf(sc, log, x0, 4000, np.random.default_rng(7), course=course)
    ours = bench.filter_course(xs, ps)
    theirs = np.array(course)
    assert theirs.shape == ours.shape
    np.testing.assert_allclose(np.sqrt(theirs[:, 1]), np.sqrt(ours[:, 1]), rtol=0.15)
    assert np.max(np.abs(theirs[:, 0] - ours[:, 0]) / np.sqrt(ours[:, 1])) < 0.2
