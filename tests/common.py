"""What several test files share: the contract's names, a short bundled scenario, and a
Monte Carlo of the ideal encoder noise through the odometry update."""

import math

import numpy as np

from tracker.cli import SCENARIO_DIR
from tracker.core import scenario
from tracker.worlds.backend import EncoderModel

# ../shared/DESIGN.md, "The contract": trajectory.csv columns and metrics.json keys.
CONTRACT_COLUMNS = (
    "t_s, robot_x_m, robot_y_m, robot_theta_rad, target_x_m, target_y_m, target_theta_rad, "
    "est_robot_x_m, est_robot_y_m, est_robot_theta_rad, est_target_x_m, est_target_y_m, "
    "est_robot_cov_xx_m2, est_robot_cov_xy_m2, est_robot_cov_yy_m2, odo_x_m, odo_y_m, "
    "odo_theta_rad, range_m, los_rad, cmd_v_mps, cmd_omega_radps").split(", ")
CONTRACT_METRICS = (
    "captured", "capture_time_s", "min_range_m", "final_range_m", "path_length_m",
    "robot_pos_rmse_m", "target_pos_rmse_m", "odometry_final_error_m", "nees_robot_mean",
    "nis_mean", "ellipse95_coverage_robot", "n_control_steps", "n_physics_steps",
    "loop_wall_time_s", "realtime_factor")


def short_scenario(duration_s: float, seed: int = 1,
                   name: str = "pn_straight_target") -> scenario.Scenario:
    """A bundled scenario cut to ``duration_s``, with ``seed``."""
    sc = scenario.load(SCENARIO_DIR / f"{name}.toml")
    return scenario.with_overrides(sc, {"duration_s": duration_s, "seed": seed}, source="test")


def monte_carlo_odometry(d_left, d_right, n, k, M, seed, wheelbase_m=0.3):
    """End poses (M, 3) of dead reckoning from EncoderModel ticks over n equal steps."""
    ticks_per_rev = 1 << 40  # 3e-13 m per tick: quantisation far below the noise
    r_w = 0.05
    mpt = 2 * math.pi * r_w / ticks_per_rev
    rng = np.random.default_rng(seed)
    ticks = np.zeros((M, n + 1, 2))
    for m in range(M):
        enc = EncoderModel(wheel_radius_m=r_w, ticks_per_rev=ticks_per_rev, k_left_m=k,
                           k_right_m=k, rng=rng)
        ticks[m, 1:] = [enc.advance(d_left, d_right) for _ in range(n)]
    travel = np.diff(ticks, axis=1) * mpt
    # The midpoint update of odometry.step_pose, vectorised over the M runs.
    pose = np.zeros((M, 3))
    for i in range(n):
        dl, dr = travel[:, i, 0], travel[:, i, 1]
        ds, dth = 0.5 * (dr + dl), (dr - dl) / wheelbase_m
        thm = pose[:, 2] + 0.5 * dth
        pose[:, 0] += ds * np.cos(thm)
        pose[:, 1] += ds * np.sin(thm)
        pose[:, 2] += dth
    return pose
