"""The one loop: determinism, table layout, capture, odometry wiring, sensing cadence,
the backend protocol and failures, and the contract's metrics."""

import math

import numpy as np
import pytest
from common import CONTRACT_COLUMNS, CONTRACT_METRICS

from tracker.core import runner, scenario
from tracker.models import odometry
from tracker.worlds.backend import IdealBackend, SimulationError

WALL_CLOCK = ("loop_wall_time_s", "realtime_factor")

#: Every random stream in use: OU target, sensor noise and dropouts, encoders, the
#: estimator's initial draw, landmarks, guidance on the estimate.
BUSY = {
    "duration_s": 12.0,
    "seed": 4,
    "sim": {"control_dt_s": 0.05},
    "physics": {"timestep_s": 0.05},
    "target": {"maneuver": "random", "turn_rate_radps": 0.4},
    "sensor": {"dropout_probability": 0.2, "rate_hz": 10.0},
    "estimation": {"guidance_uses_estimate": True,
                   "landmarks": [{"x_m": 3.0, "y_m": -2.0}, {"x_m": 0.0, "y_m": 9.0}]},
}


def _run(data, **kw):
    return runner.run(scenario.from_dict(data), **kw)


def _same_tables(a, b):
    return a.keys() == b.keys() and all(np.array_equal(a[c], b[c], equal_nan=True) for c in a)


def _clock_free(m):
    return {k: v for k, v in m.items() if k not in WALL_CLOCK}


def test_same_seed_same_run_bit_for_bit_another_seed_differs():
    a, b = _run(BUSY), _run(BUSY)
    assert _same_tables(a.table, b.table)
    assert _clock_free(a.metrics) == _clock_free(b.metrics)
    c = _run({**BUSY, "seed": 5})
    for col in ("target_x_m", "meas_range_m", "encoder_left_ticks", "est_robot_x_m"):
        assert not np.array_equal(a.table[col], c.table[col], equal_nan=True), col


def test_streams_are_independent():
    # A change that draws more sensor numbers (landmarks) leaves the target's path alone.
    a = _run(BUSY)
    b = _run({**BUSY, "estimation": {**BUSY["estimation"], "landmarks": [],
                                     "guidance_uses_estimate": False}})
    n = min(a.table["t_s"].size, b.table["t_s"].size)
    assert np.array_equal(a.table["target_theta_rad"][:n], b.table["target_theta_rad"][:n])


def test_table_layout_row_zero_is_the_initial_state():
    sc = scenario.from_dict({**BUSY, "sim": {**BUSY["sim"], "stop_on_capture": False}})
    res = runner.run(sc)
    t = res.table
    assert set(CONTRACT_COLUMNS) <= set(t)
    assert tuple(t) == runner.COLUMNS
    assert t["t_s"].size == sc.n_control_steps + 1 == res.metrics["n_control_steps"] + 1
    assert np.allclose(t["t_s"], np.arange(t["t_s"].size) * sc.sim.control_dt_s)
    assert (t["robot_x_m"][0], t["robot_y_m"][0], t["robot_theta_rad"][0]) == (
        sc.robot.x_m, sc.robot.y_m, sc.robot.theta_rad)
    assert (t["target_x_m"][0], t["target_y_m"][0]) == (sc.target.x_m, sc.target.y_m)
    assert t["range_m"] == pytest.approx(np.hypot(t["target_x_m"] - t["robot_x_m"],
                                                  t["target_y_m"] - t["robot_y_m"]))
    assert np.all(t["cmd_v_mps"][:-1] == sc.robot.speed_mps)
    assert np.all(np.abs(t["cmd_omega_radps"][:-1]) <= sc.robot.max_turn_rate_radps)
    assert np.all(np.isfinite(t["nees_robot"])) and np.all(np.isfinite(t["nees_target"]))


def test_capture_stops_the_run_or_not():
    data = {"duration_s": 60.0, "target": {"x_m": 6.0, "y_m": 2.0, "speed_mps": 0.3},
            "estimation": {"enabled": False}, "sensor": {"enabled": False}}
    res = _run(data)
    t, m = res.table, res.metrics
    assert m["captured"] and t["range_m"][-1] <= 0.5 < t["range_m"][-2]
    # Capture is found within the step: the range crosses the radius between the rows.
    assert t["t_s"][-2] < m["capture_time_s"] <= t["t_s"][-1]
    assert m["final_range_m"] == t["range_m"][-1]
    assert m["min_range_m"] <= t["range_m"].min()
    cont = _run({**data, "sim": {"stop_on_capture": False}})
    assert cont.metrics["capture_time_s"] == m["capture_time_s"]
    assert cont.table["t_s"].size == 60.0 / 0.02 + 1
    assert cont.metrics["path_length_m"] == pytest.approx(60.0 * 1.0, rel=1e-3)


def test_a_pass_between_two_steps_is_a_capture():
    # 1 m/s and 0.2 s steps: 0.2 m a step against a 0.05 m capture radius, aimed so that
    # no row lands inside the circle.
    data = {"duration_s": 10.0, "sim": {"control_dt_s": 0.2, "capture_radius_m": 0.05},
            "robot": {"x_m": 0.0, "y_m": 0.0, "theta_rad": 0.0, "speed_mps": 1.0,
                      "max_turn_rate_radps": 1e-6},
            "target": {"x_m": 3.1, "y_m": 0.0, "theta_rad": 0.0, "speed_mps": 1e-6},
            "estimation": {"enabled": False}, "sensor": {"enabled": False, "rate_hz": 5.0}}
    res = _run(data)
    assert res.table["range_m"].min() > 0.05
    assert res.metrics["captured"]
    assert res.metrics["capture_time_s"] == pytest.approx(3.05, abs=1e-4)
    assert res.metrics["min_range_m"] <= 0.05


def test_dead_reckoning_is_the_encoder_ticks_through_odometry_propagate():
    res = _run(BUSY)
    t = res.table
    sc = scenario.from_dict(BUSY)
    mpt = 2 * math.pi * sc.robot.wheel_radius_m / sc.odometry.ticks_per_rev
    pose = np.array([t["odo_x_m"][0], t["odo_y_m"][0], t["odo_theta_rad"][0]])
    cov = np.zeros((3, 3))
    cov[0, 0], cov[0, 1], cov[1, 0], cov[1, 1] = (t["odo_cov_xx_m2"][0], t["odo_cov_xy_m2"][0],
                                                  t["odo_cov_xy_m2"][0], t["odo_cov_yy_m2"][0])
    cov[2, 2] = sc.estimation.init_robot_theta_sigma_rad ** 2
    for i in range(1, t["t_s"].size):
        dl = (t["encoder_left_ticks"][i] - t["encoder_left_ticks"][i - 1]) * mpt
        dr = (t["encoder_right_ticks"][i] - t["encoder_right_ticks"][i - 1]) * mpt
        pose, cov = odometry.propagate(pose, cov, dl, dr, wheelbase_m=sc.robot.wheelbase_m,
                                       k_left_m=sc.odometry.k_left_m,
                                       k_right_m=sc.odometry.k_right_m)
        assert (t["odo_x_m"][i], t["odo_y_m"][i], t["odo_theta_rad"][i]) == pytest.approx(
            tuple(pose), abs=1e-12)
        assert t["odo_cov_yy_m2"][i] == pytest.approx(cov[1, 1], rel=1e-9)
    # With no slip, the encoders see the commanded wheel travel plus noise.
    assert np.all(t["gyro_z_radps"][1:] == pytest.approx(t["cmd_omega_radps"][:-1]))


def test_sensing_cadence_dropouts_and_range_limit():
    data = {"duration_s": 20.0, "sim": {"control_dt_s": 0.02, "stop_on_capture": False},
            "sensor": {"rate_hz": 5.0, "dropout_probability": 0.3},
            "target": {"x_m": 30.0, "y_m": 0.0, "theta_rad": 0.0, "speed_mps": 0.9}}
    t = _run(data).table
    seen = np.flatnonzero(np.isfinite(t["meas_range_m"]))
    assert np.all(seen % 10 == 0)  # 5 Hz at 50 Hz control
    due = t["t_s"].size // 10 + 1
    # 101 due observations, each lost with p = 0.3: the count is Binomial(101, 0.7);
    # 99.9 % two-sided bounds are 56..84.
    assert 56 <= seen.size <= 84
    assert due == 101
    assert np.all(np.isfinite(t["nis"][seen])) and np.all(np.isnan(np.delete(t["nis"], seen)))
    far = _run({**data, "sensor": {**data["sensor"], "max_range_m": 29.0,
                                   "dropout_probability": 0.0}}).table
    due = np.arange(far["t_s"].size) % 10 == 0
    assert np.all(np.isnan(far["meas_range_m"][far["range_m"] > 29.0]))
    assert np.all(np.isfinite(far["meas_range_m"][(far["range_m"] < 29.0) & due]))
    assert np.any(far["range_m"] > 29.0) and np.any(far["range_m"] < 29.0)


def test_without_estimation_the_estimate_is_dead_reckoning():
    res = _run({**BUSY, "estimation": {"enabled": False}})
    t, m = res.table, res.metrics
    for a, b in (("est_robot_x_m", "odo_x_m"), ("est_robot_y_m", "odo_y_m"),
                 ("est_robot_theta_rad", "odo_theta_rad"),
                 ("est_robot_cov_xx_m2", "odo_cov_xx_m2")):
        assert np.array_equal(t[a], t[b])
    assert np.all(np.isnan(t["nees_robot"])) and np.all(np.isnan(t["est_target_x_m"]))
    assert m["nees_robot_mean"] is None and m["nis_mean"] is None
    assert m["target_pos_rmse_m"] is None
    assert m["robot_pos_rmse_m"] == pytest.approx(m["odometry_pos_rmse_m"])


def test_metrics_keys_and_values():
    res = _run(BUSY)
    m, t = res.metrics, res.table
    assert set(CONTRACT_METRICS) <= set(m)
    assert m["n_physics_steps"] == 0 and m["backend"] == "ideal" and m["failure"] is None
    assert m["robot_pos_rmse_m"] == pytest.approx(np.sqrt(np.mean(
        (t["est_robot_x_m"] - t["robot_x_m"]) ** 2 + (t["est_robot_y_m"] - t["robot_y_m"]) ** 2)))
    assert m["nees_robot_mean"] == pytest.approx(np.mean(t["nees_robot"]))
    assert m["nis_mean"] == pytest.approx(np.nanmean(t["nis"]))
    assert 0.0 <= m["ellipse95_coverage_robot"] <= 1.0
    assert m["n_target_accepted"] + m["n_target_rejected"] == np.sum(np.isfinite(t["nis"]))
    assert m["n_landmark_accepted"] > 0
    assert m["realtime_factor"] > 1.0


class RecordingBackend:
    """A backend object that forwards to the ideal world and counts the calls."""

    name = "ideal"

    def __init__(self, sc, fail_at=None):
        self._inner = IdealBackend(sc, runner.rng_streams(sc.seed)["encoders"])
        self.wheel_radius_m = self._inner.wheel_radius_m
        self.wheelbase_m = self._inner.wheelbase_m
        self.max_wheel_speed_radps = self._inner.max_wheel_speed_radps
        self.extra_columns = self._inner.extra_columns
        self.resets, self.steps, self._fail_at = 0, 0, fail_at

    def reset(self):
        self.resets += 1
        return self._inner.reset()

    def step(self, command):
        self.steps += 1
        if self.steps == self._fail_at:
            raise SimulationError("diverged on purpose")
        return self._inner.step(command)


def test_runner_drives_any_backend_object_through_the_protocol():
    sc = scenario.from_dict(BUSY)
    be = RecordingBackend(sc)
    res = runner.run(sc, be)
    assert be.resets == 1 and be.steps == res.metrics["n_control_steps"]
    assert _same_tables(res.table, runner.run(sc).table)


def test_simulation_error_ends_the_run_with_a_failure_and_keeps_the_rows():
    sc = scenario.from_dict(BUSY)
    res = runner.run(sc, RecordingBackend(sc, fail_at=50))
    assert not res.ok and "diverged on purpose" in res.failure and "t = 2.500 s" in res.failure
    assert res.table["t_s"].size == 50 and res.metrics["failed"]
    assert _same_tables(res.table, {c: v[:50] for c, v in runner.run(sc).table.items()})


def test_unknown_backend_name():
    with pytest.raises(ValueError, match="backend must be one of"):
        runner.run(scenario.Scenario(), "mujoco")
