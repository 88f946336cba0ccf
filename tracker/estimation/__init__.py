"""State estimation: the joint robot-target filter (``ekf``; the one filterpy user) and
the slip-aware odometry hook (``slip_aware``).

``tracker.estimation.error_ellipse`` is part of the contract (DESIGN.md)."""

from tracker.estimation.ekf import (  # noqa: F401  (re-exported: the contract's path)
    JointEstimator,
    ModelEKF,
    ellipse_scale,
    error_ellipse,
    nees,
)
