"""The run report: files, self-contained HTML, valid PNGs, chi-square bounds, ellipses,
failed runs, physics extras, speed."""

from __future__ import annotations

import base64
import dataclasses
import io
import math
import re
from pathlib import Path

import numpy as np
import pytest
from matplotlib.lines import Line2D
from matplotlib.patches import Ellipse, Rectangle
from PIL import Image

from tracker.core import runner, scenario
from tracker.estimation.ekf import error_ellipse
from tracker.sinks import report
from tracker.worlds.backend import IdealBackend, SimulationError

SCENARIO_DIR = Path(__file__).resolve().parent.parent / "scenarios"
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
BASE_PLOTS = ("capture_geometry", "trajectory", "range", "errors", "consistency", "relative",
              "drift")


def _scenario(**over) -> scenario.Scenario:
    data = {"name": "report_test", "duration_s": 30.0, "seed": 4,
            "target": {"x_m": 8.0, "y_m": 3.0, "speed_mps": 0.4, "maneuver": "straight"}}
    for key, value in over.items():
        if isinstance(value, dict):
            data.setdefault(key, {}).update(value)
        else:
            data[key] = value
    return scenario.from_dict(data)


@pytest.fixture(scope="module")
def captured_run() -> runner.RunResult:
    result = runner.run(_scenario())
    assert result.metrics["captured"] and result.ok
    return result


@pytest.fixture(scope="module")
def written(captured_run, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("report")
    path = report.write_run_report(captured_run, out)
    assert path == out / "report.html"
    return out


def _attributes(doc: str, name: str) -> list[str]:
    return re.findall(rf'\b{name}\s*=\s*["\']([^"\']*)["\']', doc, flags=re.IGNORECASE)


def _assert_self_contained(doc: str) -> None:
    srcs, hrefs = _attributes(doc, "src"), _attributes(doc, "href")
    assert srcs, "no images in the report"
    assert all(s.startswith("data:image/png;base64,") for s in srcs), srcs[:3]
    assert all(h.startswith("#") for h in hrefs), hrefs
    for tag in ("<script", "<link", "<iframe", "@import", "url("):
        assert tag not in doc.lower()


# ---- files and HTML ---------------------------------------------------------------


def test_run_report_writes_every_plot_and_a_self_contained_page(written, captured_run):
    for name in BASE_PLOTS:
        assert (written / "plots" / f"{name}.png").is_file(), name
    assert not (written / "plots" / "wheels.png").exists()  # ideal run: no wheel plot
    doc = (written / "report.html").read_text(encoding="utf-8")
    _assert_self_contained(doc)
    assert len(_attributes(doc, "src")) == len(BASE_PLOTS)
    # the nav links point at sections that exist
    ids = set(_attributes(doc, "id"))
    assert {h[1:] for h in _attributes(doc, "href")} <= ids
    # metrics table with units, groups, the resolved scenario
    for text in ("Outcome", "Estimation quality", "Consistency", "Gate counts", "Performance",
                 "capture_time_s", "nees_robot_mean", "n_target_accepted", "Resolved scenario",
                 f"{captured_run.metrics['capture_time_s']:.4g} s"):
        assert text in doc, text
    assert 'name = &quot;report_test&quot;' in doc  # the TOML, escaped


def test_embedded_images_are_valid_pngs_and_the_written_files(written):
    doc = (written / "report.html").read_text(encoding="utf-8")
    embedded = [base64.b64decode(s.split(",", 1)[1]) for s in _attributes(doc, "src")]
    files = {(written / "plots" / f"{n}.png").read_bytes() for n in BASE_PLOTS}
    assert set(embedded) == files
    for data in embedded:
        assert data.startswith(PNG_SIGNATURE)
        with Image.open(io.BytesIO(data)) as im:
            im.verify()
        with Image.open(io.BytesIO(data)) as im:
            assert im.format == "PNG" and im.width >= 800 and im.height >= 300
            # not blank: a plot has many distinct colours
            assert len(im.convert("RGB").getcolors(maxcolors=1 << 20) or ()) > 50


def test_consistency_flags_in_the_table(captured_run):
    checks = report.consistency_checks(captured_run)
    m = captured_run.metrics
    for key, vkey in (("nees_robot_mean", "consistency_robot"),
                      ("nees_target_mean", "consistency_target"), ("nis_mean", "consistency_nis")):
        assert checks[key].verdict == m[vkey] and checks[key].p_value == m[f"{vkey}_p"]
        assert checks[key].passes(m[key]) == (m[vkey] == "honest")
    # The badge says the verdict; an optimistic one is flagged.
    html = report.metrics_table({"run": m}, checks={"run": checks})
    assert f'badge {"ok" if m["consistency_robot"] == "honest" else "bad"}">' \
           f'{m["consistency_robot"]}' in html
    bad = dict(checks, nees_robot_mean=dataclasses.replace(checks["nees_robot_mean"],
                                                           verdict="optimistic", p_value=1e-4))
    html = report.metrics_table({"run": m}, checks={"run": bad})
    assert '<span class="badge bad">optimistic</span>' in html
    assert "OUTSIDE" not in html and "effective samples" in html


def test_metrics_table_columns_units_and_unknown_keys():
    a = {"captured": True, "capture_time_s": 12.5, "robot_heading_rmse_rad": math.radians(2.0),
         "ellipse95_coverage_robot": 0.954, "realtime_factor": 250.0, "brand_new_metric": 7}
    b = dict(a, captured=False, capture_time_s=None)
    doc = report.metrics_table({"ideal": a, "physics": b})
    assert "<th>ideal</th><th>physics</th>" in doc
    assert "12.5 s" in doc and "—" in doc and "yes" in doc and "no" in doc
    assert "(2.00°)" in doc and "95.4 %" in doc and "250×" in doc
    assert doc.index("Other") < doc.index("brand_new_metric")


def test_html_page_is_self_contained_with_anchored_sections(tmp_path):
    from matplotlib.figure import Figure

    fig = Figure(figsize=(2, 2))
    fig.add_subplot().plot([0, 1], [1, 0])
    png = tmp_path / "x.png"
    fig.savefig(png)
    doc = report.html_page("A & B", [("First part", report.figure_html(png, "cap <1>")),
                                     ("Second", "<p>x</p>")], subtitle="sub")
    _assert_self_contained(doc)
    assert "<title>A &amp; B</title>" in doc and "cap &lt;1&gt;" in doc
    assert 'href="#first-part"' in doc and 'id="first-part"' in doc
    assert report.embed_png(png).startswith('<img src="data:image/png;base64,iVBOR')


def test_moving_mean_skips_nan_and_needs_full_windows():
    t = np.arange(7.0)
    v = np.array([1.0, np.nan, 3.0, 5.0, np.nan, 7.0, 9.0])
    tw, m = report.moving_mean(t, v, 2)
    np.testing.assert_array_equal(tw, [2.0, 3.0, 5.0, 6.0])
    np.testing.assert_allclose(m, [2.0, 4.0, 6.0, 8.0])
    assert report.moving_mean(t, v, 6)[0].size == 0


# ---- what the plots contain -----------------------------------------------------------


def test_trajectory_plot_draws_95_percent_ellipses_every_few_steps(captured_run):
    fig = report.figure_trajectory(captured_run)
    ax = fig.axes[0]
    ellipses = [p for p in ax.patches if type(p) is Ellipse]  # not the capture Circle
    t = captured_run.table
    rows = report.ellipse_rows(t["t_s"].size)
    assert rows[0] == 0 and rows[-1] == t["t_s"].size - 1
    assert 10 <= rows.size <= report.N_ELLIPSES + 1 < t["t_s"].size / 10
    assert len(ellipses) == 3 * rows.size  # robot, target and relative at the same rows
    # the last robot ellipse: centred on the estimate, axes from error_ellipse at 95 %
    i = rows[-1]
    cov = np.array([[t["est_robot_cov_xx_m2"][i], t["est_robot_cov_xy_m2"][i]],
                    [t["est_robot_cov_xy_m2"][i], t["est_robot_cov_yy_m2"][i]]])
    a, b, ang = error_ellipse(cov, 0.95)
    robot = [e for e in ellipses if e.center == pytest.approx(
        (t["est_robot_x_m"][i], t["est_robot_y_m"][i]))]
    assert len(robot) == 1
    assert robot[0].width == pytest.approx(2 * a) and robot[0].height == pytest.approx(2 * b)
    assert robot[0].angle == pytest.approx(math.degrees(ang))
    labels = ax.get_legend_handles_labels()[1]
    for want in ("robot truth", "robot estimate", "robot dead reckoning", "target truth",
                 "target estimate", "robot 95 % ellipse", "target 95 % ellipse", "capture",
                 "relative 95 % ellipse (true robot + estimated offset)"):
        assert want in labels, want


def test_consistency_plot_has_chi_square_bound_lines(captured_run):
    fig = report.figure_consistency(captured_run)
    robot_ax, target_ax, nis_ax = fig.axes
    lo, hi = report.nees_bounds(3, 1)
    levels = [ln.get_ydata()[0] for ln in robot_ax.get_lines() if len(ln.get_ydata()) == 2]
    assert any(v == pytest.approx(lo) for v in levels)
    assert any(v == pytest.approx(hi) for v in levels)
    verdict = captured_run.metrics["consistency_target"]
    assert f": {verdict} (p = " in target_ax.get_title(loc="right")
    assert robot_ax.get_yscale() == "log"
    assert any("moving mean" in lab for lab in nis_ax.get_legend_handles_labels()[1])


def test_landmarks_and_ctrv_target(tmp_path):
    sc = _scenario(duration_s=3.0, estimation={
        "target_model": "ctrv", "landmarks": [{"x_m": 2.0, "y_m": 5.0}, {"x_m": 6.0, "y_m": -1.0}]})
    result = runner.run(sc)
    ax = report.figure_trajectory(result).axes[0]
    marks = [ln for ln in ax.get_lines() if ln.get_marker() == "^"]
    assert sum(len(ln.get_xdata()) for ln in marks) == 2
    cons = report.figure_consistency(result)
    assert "5 dof" in cons.axes[1].get_title(loc="left")
    assert report.consistency_checks(result)["nees_target_mean"].expected == 5.0


# ---- failed, filterless and physics runs -------------------------------------------------


class _FailingBackend:
    """The ideal world, until it 'diverges' at a given step."""

    name = "ideal"

    def __init__(self, sc: scenario.Scenario, fail_at_step: int):
        self._inner = IdealBackend(sc, np.random.default_rng(0))
        self.wheel_radius_m = self._inner.wheel_radius_m
        self.wheelbase_m = self._inner.wheelbase_m
        self.max_wheel_speed_radps = self._inner.max_wheel_speed_radps
        self.extra_columns = self._inner.extra_columns
        self._fail_at, self._n = fail_at_step, 0

    def reset(self):
        return self._inner.reset()

    def step(self, command):
        self._n += 1
        if self._n >= self._fail_at:
            raise SimulationError("qacc is <NaN> at body 'robot_chassis'")
        return self._inner.step(command)


@pytest.mark.parametrize("fail_at", [1, 40])
def test_failed_run_still_gets_a_report_with_its_message(tmp_path, fail_at):
    result = runner.run(_scenario(), _FailingBackend(_scenario(), fail_at))
    assert result.failure and result.table["t_s"].size == fail_at
    path = report.write_run_report(result, tmp_path)
    doc = path.read_text(encoding="utf-8")
    _assert_self_contained(doc)
    assert "The run failed" in doc
    assert "qacc is &lt;NaN&gt; at body &#x27;robot_chassis&#x27;" in doc
    assert "could not be drawn" not in doc
    for name in BASE_PLOTS:
        assert (tmp_path / "plots" / f"{name}.png").read_bytes().startswith(PNG_SIGNATURE)


def test_run_without_filter_gets_a_report(tmp_path):
    result = runner.run(_scenario(duration_s=4.0, estimation={"enabled": False}))
    doc = report.write_run_report(result, tmp_path).read_text(encoding="utf-8")
    _assert_self_contained(doc)
    assert "could not be drawn" not in doc
    cons = report.figure_consistency(result)
    assert any("no values" in t.get_text() for ax in cons.axes for t in ax.texts)


def _as_physics(result: runner.RunResult, sc: scenario.Scenario) -> runner.RunResult:
    """An ideal run dressed as a physics run: the physics columns, made up."""
    t = dict(result.table)
    ts = t["t_s"]
    t["slip_left"] = np.clip(0.3 * np.sin(ts), 0, None)
    t["slip_right"] = np.clip(0.3 * np.cos(ts), 0, None)
    t["torque_left_Nm"] = 0.5 * np.sin(2 * ts)
    t["torque_right_Nm"] = 0.5 * np.cos(2 * ts)
    t["skid_left_mps"] = t["skid_right_mps"] = -0.2 * np.sin(ts) ** 2
    t["sideslip_rad"] = -0.3 * np.sin(ts) ** 2
    return dataclasses.replace(result, scenario=sc, backend="physics", table=t)


def test_physics_run_gets_wheel_plot_and_friction_patches(tmp_path):
    sc = _scenario(duration_s=4.0, physics={"patches": [
        {"x_min_m": 1.0, "x_max_m": 3.0, "y_min_m": -1.0, "y_max_m": 1.0, "friction": 0.1}]})
    result = _as_physics(runner.run(sc), sc)
    assert report.has_physics_columns(result)
    doc = report.write_run_report(result, tmp_path).read_text(encoding="utf-8")
    assert (tmp_path / "plots" / "wheels.png").read_bytes().startswith(PNG_SIGNATURE)
    assert len(_attributes(doc, "src")) == len(BASE_PLOTS) + 1
    assert "Wheels (physics)" in doc
    ax = report.figure_trajectory(result).axes[0]
    assert sum(isinstance(p, Rectangle) and p.get_label() == "ice (μ = 0.1)"
               for p in ax.patches) == 1
    wheels = report.figure_wheels(result)
    slip_ax, sideslip_ax, torque_ax, _speed_ax = wheels.axes
    beta = next(ln for ln in sideslip_ax.get_lines() if ln.get_label() == "chassis side slip (°)")
    np.testing.assert_allclose(beta.get_ydata(), np.degrees(result.table["sideslip_rad"]))
    limit = sc.physics.motor_torque_limit_Nm
    levels = {round(float(ln.get_ydata()[0]), 9) for ln in torque_ax.get_lines()
              if isinstance(ln, Line2D) and len(ln.get_ydata()) == 2}
    assert {limit, -limit} <= levels
    assert len(slip_ax.get_lines()) == 2
    # slip-aware odometry that inflated the wheel noise gets a fifth panel
    k = np.ones_like(result.table["t_s"])
    k[50:80] = 25.0
    inflated = dataclasses.replace(result, table=dict(result.table, odo_k_scale=k))
    assert len(report.figure_wheels(inflated).axes) == 5


# ---- a long run --------------------------------------------------------------------------


def test_report_of_a_1500_step_run_is_written_whole(tmp_path):
    """Every plot of a long run is written and embedded (its speed is a benchmark's business,
    not a timed unit test's: the machines are shared)."""
    sc = _scenario(sim={"stop_on_capture": False})
    result = runner.run(sc)
    assert result.table["t_s"].size == 1501
    page = report.write_run_report(result, tmp_path).read_text(encoding="utf-8")
    pngs = sorted((tmp_path / "plots").glob("*.png"))
    assert len(pngs) >= 4 and all(p.stat().st_size > 1000 for p in pngs)
    assert page.count("data:image/png;base64,") >= len(pngs)


def test_zoom_inset_only_when_robot_ellipses_are_too_small_to_see(captured_run):
    def with_cov_scale(f):
        t = dict(captured_run.table)
        for c in ("est_robot_cov_xx_m2", "est_robot_cov_xy_m2", "est_robot_cov_yy_m2"):
            t[c] = t[c] * f
        return dataclasses.replace(captured_run, table=t)

    small = report.figure_trajectory(with_cov_scale(1e-6))
    assert len(small.axes) == 1 and len(small.axes[0].child_axes) == 1
    inset = small.axes[0].child_axes[0]
    assert sum(type(p) is Ellipse for p in inset.patches) == 1
    # the stated zoom is the real one: metres per pixel of the main axes over the inset's
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(small).draw()
    main = small.axes[0]

    def px_per_m(a):
        (x0, _), (x1, _) = a.transData.transform([(0.0, 0.0), (1.0, 0.0)])
        return x1 - x0

    stated = float(inset.get_title().rsplit("×", 1)[1])
    assert px_per_m(inset) / px_per_m(main) == pytest.approx(stated, rel=0.1)
    assert stated >= report.MIN_ZOOM
    large = report.figure_trajectory(with_cov_scale(1.0e2))
    assert not large.axes[0].child_axes


def test_rows_of_nan_at_the_end_do_not_break_the_plots(tmp_path):
    result = runner.run(_scenario(duration_s=3.0))
    t = {k: v.copy() for k, v in result.table.items()}
    for k, v in t.items():
        if k != "t_s":
            v[-5:] = np.nan
    broken = dataclasses.replace(result, table=t, failure="t = 3.000 s: the state is NaN")
    doc = report.write_run_report(broken, tmp_path).read_text(encoding="utf-8")
    assert "could not be drawn" not in doc and "the state is NaN" in doc
