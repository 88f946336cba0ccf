"""The HTML and plotting toolkits every report uses, and the rule that makes them needed:
no module of tracker/ touches pyplot's global state."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest

from tracker.sinks import html, plotting

TRACKER = Path(__file__).resolve().parents[1] / "tracker"


def _pyplot_uses(path: Path, root: Path = TRACKER.parent) -> list[str]:
    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found += [a.name for a in node.names if a.name == "matplotlib.pyplot"]
        elif isinstance(node, ast.ImportFrom):
            if node.module == "matplotlib.pyplot" or (
                    node.module == "matplotlib" and any(a.name == "pyplot" for a in node.names)):
                found.append(f"from {node.module} import ...")
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute):
            f = node.func
            if f.attr == "use" and isinstance(f.value, ast.Name) and f.value.id == "matplotlib":
                found.append("matplotlib.use(...)")
    return [f"{path.relative_to(root)}: {u}" for u in found]


def test_no_module_uses_pyplot_or_switches_the_backend():
    uses = [u for p in sorted(TRACKER.rglob("*.py")) for u in _pyplot_uses(p)]
    assert not uses, uses


def test_the_rule_is_checked(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("import matplotlib\nmatplotlib.use('Agg')\nimport matplotlib.pyplot as plt\n")
    assert sorted(_pyplot_uses(bad, tmp_path)) == ["bad.py: matplotlib.pyplot",
                                                   "bad.py: matplotlib.use(...)"]


@pytest.mark.parametrize("value, kwargs, text", [
    (None, {}, "—"), (True, {}, "yes"), (False, {}, "no"), (3, {}, "3"), (3, {"signed": True}, "+3"),
    (0.123456, {}, "0.1235"), (0.123456, {"unit": "m", "digits": 2}, "0.12 m"),
    (float("nan"), {"missing": "n/a"}, "n/a"), (-1.5, {"signed": True, "unit": "s"}, "-1.5 s"),
    ("ice", {}, "ice")])
def test_fmt(value, kwargs, text):
    assert html.fmt(value, **kwargs) == text


def test_booleans_are_words_and_shares_percentages():
    assert (html.yes_no(True), html.yes_no(False), html.yes_no(None)) == ("yes", "no", "—")
    assert html.pct(0.4567) == "45.7 %" and html.pct(None) == "—"
    assert html.fmt_key_value(True) == "true" and html.fmt_key_value(0.5) == "0.5"


def test_escaping_and_a_page_in_the_one_stylesheet():
    doc = html.page("a <b> & c", [("One & two", "<p>x</p>")], subtitle="<sub>")
    assert "<title>a &lt;b&gt; &amp; c</title>" in doc and "&lt;sub&gt;" in doc
    assert html.STYLESHEET in doc and 'href="#one---two"' in doc and 'id="one---two"' in doc


def test_png_embedded_and_media_linked_only_when_they_exist(tmp_path):
    fig, (ax,) = plotting.new_figure(2.0, 1.5)
    ax.plot([0, 1], [0, 1])
    png = plotting.save_png(fig, tmp_path / "f.png")
    assert png.read_bytes().startswith(b"\x89PNG")
    img = html.embed_png(png, "a plot")
    assert img.startswith('<img src="data:image/png;base64,iVBOR') and 'alt="a plot"' in img
    assert html.media_section(tmp_path) == ""
    (tmp_path / "video.mp4").write_bytes(b"0")
    (tmp_path / "run.rrd").write_bytes(b"0")
    media = html.media_section(tmp_path)
    assert '<video controls' in media and 'src="video.mp4"' in media
    assert 'href="run.rrd"' in media and "rerun run.rrd" in media


def test_patches_drawn_as_the_floor_they_are_in_the_physics_world_only():
    from matplotlib.patches import Rectangle

    from tracker.core import scenario

    sc = scenario.from_dict({"physics": {"floor_friction": 1.0, "patches": [
        {"x_min_m": 0.0, "x_max_m": 2.0, "y_min_m": -1.0, "y_max_m": 1.0, "friction": 0.05},
        {"x_min_m": 3.0, "x_max_m": 4.0, "y_min_m": -1.0, "y_max_m": 1.0, "friction": 2.0}]}})
    called = []
    for backend, n in (("physics", 2), ("ideal", 0)):
        fig, (ax,) = plotting.new_figure(3.0, 3.0)
        plotting.draw_world(ax, sc, backend, (0.0, 5.0, -2.0, 2.0), obstacles=called.append)
        rects = [a for a in ax.get_children() if isinstance(a, Rectangle) and a.get_label()
                 and not a.get_label().startswith("_")]
        assert len(rects) == n
        if n:
            faces = {r.get_label(): r.get_facecolor()[:3] for r in rects}
            np.testing.assert_allclose(faces["ice (μ = 0.05)"],
                                       np.array([0x8C, 0xCC, 0xFF]) / 255, atol=1e-6)
            assert "carpet (μ = 2)" in faces
    assert len(called) == 2  # the obstacle drawer is called for every plot
