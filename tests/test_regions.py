"""What the sinks draw of the relative ellipse and the dead-reckoning region
(tracker.sinks.overlay), and that the run report, the video and the recording draw them."""

from __future__ import annotations

import math

import numpy as np
import pytest
from common import short_scenario
from matplotlib.path import Path
from scipy.stats import chi2

from tracker.core import scenario
from tracker.core.runner import run
from tracker.models import se2
from tracker.sinks import overlay, report

R2_3DOF = chi2.ppf(0.95, 3)


def test_se2_outline_of_a_small_heading_spread_is_the_cartesian_shadow_ellipse():
    # With a tiny heading variance exp is affine over the region: its shadow is the
    # ellipse of the x, y covariance (rotated into the world) at radius sqrt(chi2_3).
    pose = np.array([1.0, 2.0, 0.5])
    cov = np.array([[0.01, 0.004, 0.0], [0.004, 0.02, 0.0], [0.0, 0.0, 1e-9]])
    (line,) = overlay.se2_region_outline(pose, cov)
    assert np.allclose(line[0], line[-1])
    want = math.pi * R2_3DOF * math.sqrt(np.linalg.det(cov[:2, :2]))
    assert overlay.polygon_area_m2(line) == pytest.approx(want, rel=2e-3)
    rot = np.array([[math.cos(0.5), -math.sin(0.5)], [math.sin(0.5), math.cos(0.5)]])
    body = (line - pose[:2]) @ rot  # back into the pose's axes
    d2 = np.einsum("ni,ij,nj->n", body, np.linalg.inv(cov[:2, :2]), body)
    np.testing.assert_allclose(d2, R2_3DOF, rtol=2e-3)


def test_se2_outline_of_a_banana_holds_every_pose_of_the_region_and_its_area():
    # 50 m of straight driving with a wide heading spread: a curved band.
    pose = np.array([50.0, 0.0, 0.0])
    cov = np.array([[0.025, 0.0, 0.0], [0.0, 0.3, 0.25], [0.0, 0.25, 0.3]])
    lines = overlay.se2_region_outline(pose, cov)
    assert len(lines) == 1
    band = Path(lines[0])
    rng = np.random.default_rng(0)
    u = rng.standard_normal((20_000, 3))
    u *= (rng.random(20_000) ** (1 / 3) / np.linalg.norm(u, axis=1))[:, None]
    w, v = np.linalg.eigh(cov)
    xy = se2.compose(pose, se2.exp(math.sqrt(R2_3DOF) * u @ (v * np.sqrt(w)).T))[:, :2]
    assert band.contains_points(xy, radius=1e-9).mean() == 1.0
    area = overlay.polygon_area_m2(lines[0])
    assert area == pytest.approx(se2.footprint_area_m2(pose, cov), rel=0.02)
    # It is curved: the Cartesian shadow ellipse of the same first-order covariance
    # covers a region of a different shape, and the mean pose is not its centre.
    mid = lines[0].mean(axis=0)
    assert mid[0] < pose[0] - 0.3  # the band bends back: the path is shortened


def _run(**overrides):
    sc = short_scenario(4.0, 3)
    return run(scenario.with_overrides(sc, overrides, source="test") if overrides else sc)


def test_relative_ellipse_axes_are_centred_at_the_true_robot_plus_the_estimated_offset():
    res = _run()
    t = res.table
    axes = overlay.ellipse_axes(t, "relative")
    i = 50
    cx = t["robot_x_m"][i] + t["est_target_x_m"][i] - t["est_robot_x_m"][i]
    cy = t["robot_y_m"][i] + t["est_target_y_m"][i] - t["est_robot_y_m"][i]
    assert axes[i, :2] == pytest.approx((cx, cy))
    cov = np.array([[t["est_rel_cov_xx_m2"][i], t["est_rel_cov_xy_m2"][i]],
                    [t["est_rel_cov_xy_m2"][i], t["est_rel_cov_yy_m2"][i]]])
    a, b, _ = report.error_ellipse(cov, 0.95)
    assert axes[i, 2:4] == pytest.approx((a, b))
    # dead reckoning's shadow ellipse is at the 3-dof scale
    odo = overlay.ellipse_axes(t, "odometry")
    cov = np.array([[t["odo_cov_xx_m2"][i], t["odo_cov_xy_m2"][i]],
                    [t["odo_cov_xy_m2"][i], t["odo_cov_yy_m2"][i]]])
    lam = np.linalg.eigvalsh(cov)
    assert odo[i, 2] == pytest.approx(math.sqrt(R2_3DOF * lam[1]), rel=1e-9)


@pytest.mark.parametrize("uncertainty", ["chong_kleeman", "se2"])
def test_trajectory_plot_draws_the_relative_ellipses_and_the_region(uncertainty):
    res = _run(**{"odometry.uncertainty": uncertainty})
    ax = report.figure_trajectory(res).axes[0]
    labels = ax.get_legend_handles_labels()[1]
    assert any(lab.startswith("relative 95 % ellipse") for lab in labels)
    name = "curved, exp. coordinates" if uncertainty == "se2" else "Chong–Kleeman"
    assert f"dead-reckoning 95 % region ({name})" in labels
    lines = report.plot_dead_reckoning_regions(ax, res, 4)
    assert len(lines) == 3  # the first of the rows (the start) is skipped
    # each drawn outline is the region at its row
    row = report.ellipse_rows(res.table["t_s"].size, 4)[-1]
    (want,) = overlay.dead_reckoning_outline(res.table, int(row), uncertainty)
    np.testing.assert_allclose(np.c_[lines[-1].get_xdata(), lines[-1].get_ydata()], want)


def test_relative_figure_gives_each_coverage_and_is_listed():
    res = _run()
    assert "relative" in [p.name for p in report.plots_for(res)]
    ax = report.figure_relative(res).axes[0]
    labels = ax.get_legend_handles_labels()[1]
    cov = res.metrics["ellipse95_coverage_relative"]
    assert f"relative p_T − p_R: {100 * cov:.1f} % of the run" in labels
    no_filter = _run(**{"estimation.enabled": False})
    assert "relative" not in [p.name for p in report.plots_for(no_filter)]


def test_region_rows_and_outlines_for_the_video_and_the_recording():
    res = _run(**{"odometry.uncertainty": "se2"})
    t = res.table
    rows = overlay.region_rows(t)
    assert rows[0] == 0 and rows[-1] == t["t_s"].size - 1
    assert np.all(np.diff(rows[:-1]) == round(overlay.REGION_EVERY_S / 0.02))
    outlines = overlay.dead_reckoning_outlines(t, "se2", rows)
    assert set(outlines) == set(int(r) for r in rows)
    assert all(o.shape[1] == 2 and len(o) > 10 for o in outlines.values())
