"""Every kind of report, opened in a real browser: headless Chromium driven by Playwright.

Each report (run, run with its video and recording, compare, sweep, UMBmark,
reproduce) is loaded at 1280 x 900 and fails on a console error or an uncaught page
error, an image that does not decode, anything wider than the window (the page or any
table), or an embedded video whose duration is not a positive number. A full-page
screenshot is saved in the test's temporary folder.

Chromium comes from the system (Debian's ``chromium`` package; ``.ci/run`` installs
it), never from a Playwright download: ``TRACKER_CHROMIUM`` names the executable, else
``chromium`` or ``chromium-browser`` on PATH. The tests skip, saying why, only when no
Chromium can be found.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest
from common import short_scenario

from tracker import cli
from tracker.core import scenario

sync_api = pytest.importorskip("playwright.sync_api", reason="pip install playwright "
                               "(the test extra) to check the reports in a browser")

WINDOW = {"width": 1280, "height": 900}


def chromium_executable() -> str | None:
    """The Chromium to drive: $TRACKER_CHROMIUM, or chromium / chromium-browser on PATH."""
    given = os.environ.get("TRACKER_CHROMIUM")
    if given:
        return given if Path(given).is_file() else None
    for name in ("chromium", "chromium-browser"):
        found = shutil.which(name)
        if found:
            return found
    return None


CHROMIUM = chromium_executable()
pytestmark = pytest.mark.skipif(
    CHROMIUM is None, reason="no Chromium found (apt-get install -y chromium, or set "
    "TRACKER_CHROMIUM to its executable)")

# 3 s on an ice band while turning: slip, skid and a patch in every view.
ICE = {"name": "browser_ice", "duration_s": 3.0, "seed": 4,
       "robot": {"theta_rad": -1.5707963267948966, "speed_mps": 1.0},
       "target": {"x_m": 4.0, "y_m": 2.0, "maneuver": "weave"},
       "physics": {"motor_torque_limit_Nm": 0.6, "patches": [
           {"x_min_m": -1.0, "x_max_m": 1.0, "y_min_m": -3.0, "y_max_m": 3.0,
            "friction": 0.1}]}}


def _main(*argv) -> None:
    assert cli.main([str(a) for a in argv]) == 0, argv


@pytest.fixture(scope="module")
def browser():
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, headless=True,
                              args=["--no-sandbox", "--disable-gpu"])
        yield b
        b.close()


def check_page(browser, report: Path, shot: Path) -> dict:
    """Load ``report``; assert it is clean at 1280 px; save a screenshot. Returns facts."""
    page = browser.new_page(viewport=WINDOW)
    problems: list[str] = []
    page.on("console", lambda m: problems.append(f"console {m.type}: {m.text}")
            if m.type == "error" else None)
    page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
    page.goto(report.resolve().as_uri(), wait_until="load")
    images = page.evaluate("""async () => Promise.all(Array.from(document.images).map(
        async (img) => { try { await img.decode(); } catch (e) { return [img.alt, false]; }
                         return [img.alt, img.naturalWidth > 0 && img.naturalHeight > 0]; }))""")
    bad = [alt for alt, ok in images if not ok]
    assert not bad, f"{report}: images that do not decode: {bad}"
    widths = page.evaluate("""() => ({
        page: document.documentElement.scrollWidth, window: window.innerWidth,
        tables: Array.from(document.querySelectorAll('table')).map(
            t => [t.querySelector('th, td') ? t.querySelector('th, td').innerText.slice(0, 40) : '',
                  Math.ceil(t.getBoundingClientRect().right)])})""")
    assert widths["page"] <= widths["window"], (
        f"{report}: the page is {widths['page']} px wide in a {widths['window']} px window")
    wide = [(head, right) for head, right in widths["tables"] if right > widths["window"]]
    assert not wide, f"{report}: tables wider than the window: {wide}"
    durations = page.evaluate("""async () => Promise.all(Array.from(
        document.querySelectorAll('video')).map(v => new Promise(resolve => {
            const done = () => resolve(v.duration);
            if (v.readyState >= 1) { done(); return; }
            v.addEventListener('loadedmetadata', done);
            v.addEventListener('error', () => resolve(-1));
            setTimeout(() => resolve(-2), 10000); v.load(); })))""")
    for d in durations:
        assert d is not None and d > 0 and d != float("inf"), (
            f"{report}: an embedded video has duration {d} (-1 error, -2 no metadata)")
    page.screenshot(path=str(shot), full_page=True)
    assert shot.stat().st_size > 10_000
    page.close()
    assert not problems, f"{report}: {problems}"
    return {"images": len(images), "videos": durations}


def test_run_reports(browser, tmp_path):
    ideal = tmp_path / "ideal"
    _main("run", "pn_straight_target", "--duration", 6, "--out", ideal, "--quiet")
    facts = check_page(browser, ideal / "report.html", tmp_path / "run_ideal.png")
    assert facts["images"] >= 6 and not facts["videos"]


def test_run_report_with_video_and_recording(browser, tmp_path):
    from tracker.sinks import render

    ok, why = render.gl_available()
    if not ok:
        pytest.skip(f"no offscreen GL for the video: {why}")
    path = tmp_path / "ice.toml"
    path.write_text(scenario.dumps(scenario.from_dict(ICE)))
    out = tmp_path / "physics"
    _main("run", path, "--backend", "physics", "--out", out, "--video", "--rrd",
          "--video-size", "320x240", "--quiet")
    html = (out / "report.html").read_text(encoding="utf-8")
    assert '<video' in html and 'href="run.rrd"' in html and "rerun run.rrd" in html
    facts = check_page(browser, out / "report.html", tmp_path / "run_physics.png")
    assert len(facts["videos"]) == 1 and facts["videos"][0] == pytest.approx(3.0, abs=0.2)


def test_compare_report(browser, tmp_path):
    path = tmp_path / "ice.toml"
    path.write_text(scenario.dumps(scenario.from_dict(ICE)))
    out = tmp_path / "cmp"
    _main("compare", path, "--out", out, "--quiet")
    facts = check_page(browser, out / "report.html", tmp_path / "compare.png")
    assert facts["images"] >= 7


def test_sweep_report(browser, tmp_path):
    path = tmp_path / "s.toml"
    scenario.dump(short_scenario(20.0), path)  # long enough to capture
    out = tmp_path / "sweep"
    _main("sweep", path, "--vary", "guidance.N=1,3", "--vary", "guidance.c_rad=0,0.3",
          "--trials", 3, "--workers", 1, "--out", out, "--quiet")
    check_page(browser, out / "report.html", tmp_path / "sweep.png")


def test_umbmark_report(browser, tmp_path):
    out = tmp_path / "umb"
    _main("umbmark", "--world", "ideal", "--runs", 1, "--side", 1.0, "--out", out)
    html = (out / "report.html").read_text(encoding="utf-8")
    assert "tracker umbmark --world ideal" in html and "<code>tracker run" not in html
    check_page(browser, out / "report.html", tmp_path / "umbmark.png")


def test_reproduce_report(browser, tmp_path):
    from tracker.studies import reproduce

    reproduce.reproduce(tmp_path / "rep", progress=False, n_samples=20_000, n_ekf_runs=5)
    facts = check_page(browser, tmp_path / "rep" / "report.html", tmp_path / "reproduce.png")
    assert facts["images"] >= 9
