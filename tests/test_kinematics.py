"""Unicycle kinematics and line-of-sight geometry against closed forms and fine integration."""

import math

import numpy as np
import pytest

from tracker.core.state import Pose2D, Twist2D, wrap_angle, wrap_angle_array
from tracker.models import kinematics


def fine_euler(pose: Pose2D, twist: Twist2D, duration_s: float, n: int = 1_000_000):
    """Explicit Euler with n substeps, vectorised: heading at the start of each substep."""
    h = duration_s / n
    th = pose.theta_rad + twist.omega_radps * h * np.arange(n)
    return (pose.x_m + twist.v_mps * h * np.cos(th).sum(),
            pose.y_m + twist.v_mps * h * np.sin(th).sum(),
            wrap_angle(pose.theta_rad + twist.omega_radps * duration_s))


@pytest.mark.parametrize(("pose", "twist", "duration"), [
    (Pose2D(0.0, 0.0, 0.0), Twist2D(1.0, 0.5), 2.0),
    (Pose2D(1.0, -2.0, 2.5), Twist2D(0.7, -1.3), 1.5),
    (Pose2D(-3.0, 4.0, -3.0), Twist2D(2.0, 4.0), 0.25),
    (Pose2D(0.5, 0.5, 1.0), Twist2D(1.0, 1e-10), 3.0),   # below the straight-line threshold
    (Pose2D(0.5, 0.5, 1.0), Twist2D(1.0, 1e-6), 3.0),    # just above it
])
def test_exact_arc_matches_fine_euler(pose, twist, duration):
    # Euler's global error is O(h): |v| |omega| T^2 / (2 n) <= 2 * 4 * 0.0625 / 2e6 ~ 1e-6
    # for these cases, so 1e-5 separates a correct arc from any wrong term (>= 1e-3).
    got = kinematics.integrate_unicycle(pose, twist, duration)
    want = fine_euler(pose, twist, duration)
    assert got.x_m == pytest.approx(want[0], abs=1e-5)
    assert got.y_m == pytest.approx(want[1], abs=1e-5)
    assert wrap_angle(got.theta_rad - want[2]) == pytest.approx(0.0, abs=1e-12)


def test_full_circle_returns_to_start_and_radius_is_v_over_omega():
    start = Pose2D(2.0, 1.0, 0.3)
    v, w = 1.5, 0.75
    period = 2 * math.pi / w
    back = kinematics.integrate_unicycle(start, Twist2D(v, w), period)
    assert (back.x_m, back.y_m) == pytest.approx((start.x_m, start.y_m), abs=1e-12)
    half = kinematics.integrate_unicycle(start, Twist2D(v, w), period / 2)
    # Half a turn puts the robot a diameter 2 v / w away, perpendicular to the start heading.
    assert math.hypot(half.x_m - start.x_m, half.y_m - start.y_m) == pytest.approx(2 * v / w)
    assert wrap_angle(half.theta_rad - start.theta_rad - math.pi) == pytest.approx(0.0, abs=1e-12)


def test_straight_branch_is_continuous_with_the_arc_branch():
    # The arc branch, (v/w)(sin(th + w T) - sin(th)), cancels catastrophically as w T -> 0:
    # its absolute error is about eps v / w ~ 1e-16 / 1e-9 = 1e-7 m at the 1e-9 rad
    # threshold (measured 5.8e-8 m here). Physically negligible, so the bound is 1e-6 m.
    pose = Pose2D(0.0, 0.0, 0.7)
    a = kinematics.integrate_unicycle(pose, Twist2D(1.0, 0.9e-9), 1.0)
    b = kinematics.integrate_unicycle(pose, Twist2D(1.0, 1.1e-9), 1.0)
    assert (a.x_m, a.y_m) == pytest.approx((b.x_m, b.y_m), abs=1e-6)


def test_integrate_rejects_non_positive_duration():
    with pytest.raises(ValueError, match="duration_s must be > 0"):
        kinematics.integrate_unicycle(Pose2D(0, 0, 0), Twist2D(1, 0), 0.0)


def test_seed_and_euler_orders():
    pose, twist, h = Pose2D(1.0, 2.0, 0.0), Twist2D(2.0, math.pi / 2 / 0.5), 0.5
    # The seed turns first (to pi/2), then moves v h along the new heading.
    s = kinematics.integrate_seed(pose, twist, h)
    assert (s.x_m, s.y_m, s.theta_rad) == pytest.approx((1.0, 3.0, math.pi / 2))
    # Euler moves along the old heading, then turns.
    e = kinematics.integrate_euler(pose, twist, h)
    assert (e.x_m, e.y_m, e.theta_rad) == pytest.approx((2.0, 2.0, math.pi / 2))


def test_line_of_sight_and_its_rate_against_finite_differences():
    robot, target = Pose2D(1.0, 1.0, 0.4), Pose2D(4.0, 5.0, 2.0)
    r, psi = kinematics.line_of_sight(robot, target)
    assert r == pytest.approx(5.0)
    assert psi == pytest.approx(math.atan2(4.0, 3.0))
    vr, vt = (0.8, -0.3), (-0.5, 0.9)
    rate = kinematics.los_rate(r, psi, vr, vt)
    h = 1e-6
    fwd = kinematics.line_of_sight(Pose2D(1.0 + vr[0] * h, 1.0 + vr[1] * h, 0.0),
                                   Pose2D(4.0 + vt[0] * h, 5.0 + vt[1] * h, 0.0))[1]
    back = kinematics.line_of_sight(Pose2D(1.0 - vr[0] * h, 1.0 - vr[1] * h, 0.0),
                                    Pose2D(4.0 - vt[0] * h, 5.0 - vt[1] * h, 0.0))[1]
    assert rate == pytest.approx((fwd - back) / (2 * h), rel=1e-7)
    assert kinematics.los_rate(0.0, psi, vr, vt) == 0.0


def test_wrap_angle_range_and_vector_form():
    angles = np.array([-7.0, -math.pi, -1.0, 0.0, 1.0, math.pi, 7.0, 100.0])
    wrapped = wrap_angle_array(angles)
    assert np.all(wrapped >= -math.pi) and np.all(wrapped < math.pi)
    assert np.allclose(np.cos(wrapped), np.cos(angles)) and np.allclose(np.sin(wrapped), np.sin(angles))
    assert [wrap_angle(a) for a in angles] == pytest.approx(list(wrapped), abs=1e-15)
    assert wrap_angle(math.pi) == -math.pi
