"""Wheel odometry with the Chong-Kleeman covariance model.

Encoder ticks -> wheel travel s = 2 pi r_w n / ticks_per_rev. For one step with wheel
travels dsL, dsR and wheelbase b (Siegwart & Nourbakhsh eq. 5.7-5.11):

  ds = (dsR + dsL)/2,  dth = (dsR - dsL)/b,  th_m = th + dth/2,
  x += ds cos th_m,  y += ds sin th_m,  th += dth,

  P' = Fp P Fp^T + Fd diag(kR |dsR|, kL |dsL|) Fd^T,

with Fp = d(pose')/d(pose) and Fd = d(pose')/d(dsR, dsL); k is a variance per metre
of wheel travel (m^2/m).
"""

from __future__ import annotations

import math

import numpy as np

from tracker.state import wrap_angle


def ticks_to_travel_m(delta_ticks: int, *, wheel_radius_m: float, ticks_per_rev: int) -> float:
    """Wheel travel (m) for a change in encoder count."""
    return 2.0 * math.pi * wheel_radius_m * delta_ticks / ticks_per_rev


def step_pose(pose: np.ndarray, d_left_m: float, d_right_m: float,
              wheelbase_m: float) -> np.ndarray:
    """The midpoint pose update alone; returns a new (3,) array [x_m, y_m, theta_rad]."""
    ds = 0.5 * (d_right_m + d_left_m)
    dth = (d_right_m - d_left_m) / wheelbase_m
    thm = pose[2] + 0.5 * dth
    return np.array([pose[0] + ds * math.cos(thm), pose[1] + ds * math.sin(thm),
                     wrap_angle(pose[2] + dth)])


def jacobians(theta_rad: float, d_left_m: float, d_right_m: float,
              wheelbase_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Fp (3x3, d pose'/d pose) and Fd (3x2, d pose'/d(dsR, dsL)) at one step."""
    b = wheelbase_m
    ds = 0.5 * (d_right_m + d_left_m)
    thm = theta_rad + 0.5 * (d_right_m - d_left_m) / b
    c, s = math.cos(thm), math.sin(thm)
    fp = np.array([[1.0, 0.0, -ds * s], [0.0, 1.0, ds * c], [0.0, 0.0, 1.0]])
    a = ds / (2.0 * b)
    fd = np.array([
        [0.5 * c - a * s, 0.5 * c + a * s],
        [0.5 * s + a * c, 0.5 * s - a * c],
        [1.0 / b, -1.0 / b],
    ])
    return fp, fd


def wheel_noise(d_left_m: float, d_right_m: float, k_left_m: float,
                k_right_m: float) -> np.ndarray:
    """diag(kR |dsR|, kL |dsL|): the wheel-travel covariance, ordered (right, left)."""
    # (np.array rather than np.diag: the same matrix, a third of the cost in the loop)
    return np.array([[k_right_m * abs(d_right_m), 0.0], [0.0, k_left_m * abs(d_left_m)]])


def propagate(pose, cov, d_left_m: float, d_right_m: float, *, wheelbase_m: float,
              k_left_m: float, k_right_m: float) -> tuple[np.ndarray, np.ndarray]:
    """One odometry step: pose and its covariance through the Chong-Kleeman model.

    Args:
      pose: (3,) [x_m, y_m, theta_rad] in the world frame. Not modified.
      cov: (3, 3) pose covariance (m^2, m rad, rad^2). Not modified.
      d_left_m, d_right_m: wheel travel over the step (m), forward positive.
      wheelbase_m: distance between the wheels (m), > 0.
      k_left_m, k_right_m: wheel-travel variance per metre (m^2/m), >= 0.

    Returns:
      (pose', cov'): new (3,) and (3, 3) arrays.
    """
    pose = np.asarray(pose, dtype=float)
    cov = np.asarray(cov, dtype=float)
    fp, fd = jacobians(float(pose[2]), d_left_m, d_right_m, wheelbase_m)
    # np.dot gives the same bits as @ on these small matrices and costs less per call.
    dot = np.dot
    new_cov = (dot(dot(fp, cov), fp.T)
               + dot(dot(fd, wheel_noise(d_left_m, d_right_m, k_left_m, k_right_m)), fd.T))
    return step_pose(pose, d_left_m, d_right_m, wheelbase_m), new_cov
