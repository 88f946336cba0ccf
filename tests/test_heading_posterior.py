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


def _target_params(sc):
    t = sc.target
    return np.array([t.x_m, t.y_m, t.speed_mps * np.cos(t.theta_rad),
                     t.speed_mps * np.sin(t.theta_rad)])


def test_the_robot_given_the_true_target_is_where_the_robot_is(bench, short_run):
    # Given the target's true path the robot is well observed: its EKF's heading holds the
    # truth within 3 sd at every row's end of the run, and the data's likelihood prefers the
    # true path to the same path turned by 0.3 rad about the robot's start (a frame or sign
    # slip in the observation model fails one of the two).
    sc, res, log, x0 = short_run
    rows = len(res.table["t_s"]) - 1
    true = _target_params(sc)
    c, s = np.cos(0.3), np.sin(0.3)
    r = np.array([[c, -s], [s, c]])
    start = np.array([sc.robot.x_m, sc.robot.y_m])
    turned = np.concatenate([start + r @ (true[:2] - start), r @ true[2:]])
    m, p, loglik = bench._robot_ekf_given_target(sc, log, x0, np.array([true, turned]), rows)
    err = np.angle(np.exp(1j * (m[0, 2] - res.table["robot_theta_rad"][rows])))
    assert abs(err) < 3.0 * np.sqrt(p[0, 2, 2])
    assert loglik[0] > loglik[1] + 10.0


def test_the_sampled_posterior_agrees_with_the_filter_early(bench, short_run):
    # At 5 s the filter is near the exact posterior (the particle filter agrees with it,
    # above): the importance-sampled reference (the state drawn in the filter's chart and
    # mapped to the world) puts the heading's and the world course's means within a fifth
    # of the filter's sd of it and their sd within 15 %. A slip in the chart's map (the
    # target turned the wrong way with the heading) moves or widens both.
    sc, _, log, x0 = short_run
    xs, ps = bench.replay_filter(sc, log, x0)
    row = 250
    ref = bench.marginal_reference(sc, log, x0, xs, ps, row, 3000, np.random.default_rng(3))
    fc = bench.filter_course(xs, ps)[row]
    for (rm, rv), (fm, fv) in ((ref["heading"], (xs[row, 2], ps[row, 2, 2])),
                               (ref["course"], fc)):
        assert abs(np.angle(np.exp(1j * (rm - fm)))) < 0.2 * np.sqrt(fv)
        assert 0.85 < np.sqrt(rv / fv) < 1.15
    assert ref["ess"] > 500


def test_the_batch_estimate_agrees_with_the_filter_early(bench, short_run):
    # At 5 s the posterior is near Gaussian and the filter near it: the batch estimate (the
    # target's four numbers at the posterior's mode, the robot given them) puts the heading
    # within a third of the filter's sd of the filter's, and it is a mode, not the start:
    # starting BFGS with the target a metre off does not move the answer (without the
    # search it moves it by 0.4-0.7 sd).
    sc, _, log, x0 = short_run
    xs, ps = bench.replay_filter(sc, log, x0)
    row = 250
    sd = np.sqrt(ps[row, 2, 2])
    h = bench.batch_heading(sc, log, x0, xs, row, variance=False)[0]
    assert abs(np.angle(np.exp(1j * (h - xs[row, 2])))) < sd / 3.0
    for shift in ((1.0, 0.0), (0.0, 1.0)):
        off = xs.copy()
        off[row, 3:5] += shift
        assert abs(bench.batch_heading(sc, log, x0, off, row, variance=False)[0] - h) < 0.02 * sd
