"""Offscreen video: decodes with the right frames and size, not blank, moving; never changes a run.

Video tests skip only where no OpenGL context can be made (the skip reason says why).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
import pytest
from common import short_scenario

from tracker import cli
from tracker.cli import SCENARIO_DIR
from tracker.core import runner, scenario
from tracker.sinks import gl

gl.choose_gl()  # EGL unless MUJOCO_GL is set, before mujoco loads
try:
    from tracker.sinks import render
except ImportError as exc:  # its message says why no GL context can be made
    pytest.skip(str(exc), allow_module_level=True)
import imageio.v3 as iio  # noqa: E402
import mujoco  # noqa: E402

_GL_OK, _GL_WHY = render.gl_available()
needs_gl = pytest.mark.skipif(not _GL_OK, reason=f"no OpenGL context can be made: {_GL_WHY}")

SMALL = dict(width=160, height=120, fps=10.0, progress=False)


_short = functools.partial(short_scenario, duration_s=2.0)


@pytest.fixture(scope="module")
def ideal() -> runner.RunResult:
    return runner.run(_short())


@pytest.fixture(scope="module")
def physics() -> runner.RunResult:
    return runner.run(_short(), "physics")


def _assert_watchable(frames: np.ndarray, n: int, width: int, height: int) -> None:
    assert frames.shape == (n, height, width, 3)
    assert frames.dtype == np.uint8
    for f in (frames[0], frames[-1]):
        assert f.std() > 10.0, "a blank frame"
    change = np.abs(frames[-1].astype(float) - frames[0].astype(float)).mean()
    assert change > 1.0, f"frames do not change over time (mean abs diff {change:.2f})"


@needs_gl
def test_video_decodes_with_expected_frames_and_size(ideal, tmp_path):
    cfg = render.VideoConfig(**SMALL)
    stats = render.write_video(ideal, tmp_path / "v.mp4", cfg)
    n = math.ceil(float(ideal.table["t_s"][-1]) * cfg.fps - 1e-9) + 1
    assert stats.n_frames == n == render.frame_count(ideal, cfg.fps) == 21
    assert stats.path.exists() and not list(tmp_path.glob("*.tmp*"))
    frames = iio.imread(stats.path, index=None)
    _assert_watchable(frames, n, 160, 120)
    assert stats.size_bytes == stats.path.stat().st_size > 0


@needs_gl
def test_side_by_side_ideal_and_physics(ideal, physics, tmp_path):
    cfg = render.VideoConfig(**SMALL)
    stats = render.write_video([ideal, physics], tmp_path / "c.mp4", cfg,
                               labels=["ideal", "physics"])
    frames = iio.imread(stats.path, index=None)
    n = render.frame_count([ideal, physics], cfg.fps)
    _assert_watchable(frames, n, 320, 120)
    # both halves are drawn (neither blank)
    assert frames[-1, :, :160].std() > 10.0 and frames[-1, :, 160:].std() > 10.0


@needs_gl
def test_shadows_and_named_camera(ideal, tmp_path):
    cfg = render.VideoConfig(**SMALL, shadows=True, camera="top_down")
    stats = render.write_video(ideal, tmp_path / "s.mp4", cfg, n_frames=3)
    frames = iio.imread(stats.path, index=None)
    assert frames.shape == (3, 120, 160, 3) and frames[0].std() > 10.0


def test_ideal_world_is_posed_not_stepped(ideal):
    from tracker.worlds import physics as world

    model = world.compile_model(ideal.scenario)
    q = render.ideal_qpos(model, ideal)
    data = mujoco.MjData(model)
    t = ideal.table
    for i in (0, len(q) // 2, len(q) - 1):
        data.qpos[:] = q[i]
        mujoco.mj_kinematics(model, data)
        for prefix, body in (("robot_", "robot"), ("target_", "target")):
            xpos = data.body(prefix + world.CHASSIS_BODY).xpos
            np.testing.assert_allclose(xpos[:2], [t[f"{body}_x_m"][i], t[f"{body}_y_m"][i]],
                                       atol=1e-12)
            quat = data.body(prefix + world.CHASSIS_BODY).xquat
            assert world.yaw_from_quat(*quat) == pytest.approx(
                math.remainder(t[f"{body}_theta_rad"][i], 2 * math.pi), abs=1e-9)


def test_physics_panel_uses_the_recorded_qpos(physics):

    model = render.render_model(physics.scenario)
    cfg = render.VideoConfig(**SMALL)
    panel = render._Panel(physics, model, cfg, render._frame_times([physics], cfg.fps), "physics")
    assert panel.qpos is physics.qpos or np.array_equal(panel.qpos, physics.qpos)
    k = len(panel.rows) - 1
    i = panel.set_state(k)
    np.testing.assert_array_equal(panel.data.qpos, physics.qpos[i])


def _panel(res, cfg):
    model = render.render_model(res.scenario)
    return render._Panel(res, model, cfg, render._frame_times([res], cfg.fps), res.backend,
                         caption_px=20)


def test_tracking_camera_keeps_the_robot_big_and_marks_a_body_out_of_frame():
    # 640x480: a body is never under MIN_BODY_PX across, so the camera zooms out no
    # further than ~3.3 m of half height; robot and target start 12.6 m apart, so the
    # target begins outside the frame, marked at the edge, and comes in as they close.
    res = runner.run(_short(duration_s=14.0))
    cfg = render.VideoConfig(width=640, height=480, fps=10.0, progress=False)
    panel = _panel(res, cfg)
    assert np.all(panel.px_per_m_tracking * render.BODY_SIZE_M >= render.MIN_BODY_PX - 1e-9)
    cam, t = panel.camera, res.table
    half_h = 0.5 * cfg.height / panel.px_per_m_tracking
    half_w = half_h * cfg.width / cfg.height
    rx, ry = t["robot_x_m"][panel.rows], t["robot_y_m"][panel.rows]
    assert np.all(np.abs(rx - cam["x"]) < half_w) and np.all(np.abs(ry - cam["y"]) < half_h)
    tx, ty = t["target_x_m"][panel.rows], t["target_y_m"][panel.rows]
    inside = (np.abs(tx - cam["x"]) < half_w - 0.1) & (np.abs(ty - cam["y"]) < half_h - 0.1)
    assert not inside[0] and inside[-1]
    for k in range(0, panel.rows.size, 7):
        marks = {who: (u, v) for who, u, v, _r in panel.offscreen_markers(k)}
        assert "robot" not in marks
        if "target" in marks:
            u, v = marks["target"]
            assert u <= 12 or u >= cfg.width - 12 or v <= 36 or v >= cfg.height - 12, (k, u, v)
        if inside[k]:
            assert "target" not in marks, k


@needs_gl
def test_side_by_side_panels_share_one_scale(ideal, physics):
    vr = render.VideoRenderer([ideal, physics], render.VideoConfig(**SMALL), ["ideal", "physics"])
    try:
        a, b = vr.panels
        np.testing.assert_array_equal(a.camera["distance"], b.camera["distance"])
        np.testing.assert_array_equal(a.px_per_m_tracking, b.px_per_m_tracking)
    finally:
        vr.close()


def test_framing_ignores_estimate_outliers():
    res = runner.run(_short(duration_s=6.0))
    t = dict(res.table)
    for c in ("est_target_x_m", "est_robot_y_m"):
        wild = t[c].copy()
        wild[40:60] += 500.0  # a filter that jumped far away for 0.4 s
        t[c] = wild
    cfg = render.VideoConfig(width=640, height=480, fps=10.0, progress=False)
    calm, jumpy = _panel(res, cfg), _panel(dataclasses.replace(res, table=t), cfg)
    np.testing.assert_allclose(jumpy.camera["distance"], calm.camera["distance"])


def test_capture_circle_is_drawn_around_the_target(ideal):
    panel = _panel(ideal, render.VideoConfig(**SMALL))
    i = 30
    lines, _meshes = panel.frame_overlays(i)
    a, _b, _w = lines["line_of_sight"]
    assert len(a) == 1 + render.CAPTURE_SEGMENTS
    t = ideal.table
    r = np.hypot(a[1:, 0] - t["target_x_m"][i], a[1:, 1] - t["target_y_m"][i])
    np.testing.assert_allclose(r, ideal.scenario.sim.capture_radius_m, rtol=1e-12)


@needs_gl
def test_tyres_are_tinted_by_slip_in_the_scene(physics):
    t = dict(physics.table)
    n = t["t_s"].size
    late = np.arange(n) > n // 2
    t["slip_left"] = np.where(late, 0.8, 0.0)           # the left wheel spins, late on
    t["slip_right"] = np.zeros(n)
    t["skid_left_mps"] = np.zeros(n)
    t["skid_right_mps"] = np.where(late, 0.05, 0.0)     # a quarter of the full tint
    res = dataclasses.replace(physics, table=t)
    vr = render.VideoRenderer([res], render.VideoConfig(**SMALL))
    try:
        panel = vr.panels[0]
        geom = int(mujoco.mjtObj.mjOBJ_GEOM)
        for k, left, right in ((0, 0.0, 0.0), (vr.n_frames - 1, 1.0, 0.25)):
            vr.prepare(panel, k)
            scene = vr.renderer(panel).scene
            colours = {g.objid: np.array(g.rgba) for g in scene.geoms[:scene.ngeom]
                       if g.objtype == geom and g.objid in panel.tyre_geoms}
            for gid, f in zip(panel.tyre_geoms, (left, right), strict=True):
                want = render._TYRE_RGBA + f * (render._SLIP_RGBA - render._TYRE_RGBA)
                np.testing.assert_allclose(colours[gid], want, atol=1e-6)
    finally:
        vr.close()


@needs_gl
def test_video_never_changes_the_run(tmp_path):
    plain = runner.run(_short())
    rendered = runner.run(_short())
    render.write_video(rendered, tmp_path / "v.mp4", render.VideoConfig(**SMALL), n_frames=4)
    assert plain.table.keys() == rendered.table.keys()
    for k in plain.table:
        np.testing.assert_array_equal(rendered.table[k], plain.table[k], err_msg=k)


def test_caption_text_is_drawn():
    text = render._Text(14)
    m = text.mask("t = 1.00 s")
    assert m.shape[0] == text.height and m.shape[1] >= 10 * text.advance
    assert m.min() >= 0 and m.max() > 230


@pytest.mark.parametrize("text", ["640", "640x", "axb", "641x480", "8x8", "640x-480"])
def test_bad_video_size_is_refused(text):
    with pytest.raises(ValueError, match="--video-size"):
        render.parse_size(text)


def test_bad_fps_and_camera_are_refused(ideal):
    with pytest.raises(ValueError, match="--fps"):
        render.VideoConfig(fps=0)
    with pytest.raises(ValueError, match="--camera 'nope'"):
        render.check_camera(render.VideoConfig(camera="nope"), ideal.scenario)


@pytest.mark.parametrize("argv", [
    ["--video", "--video-size", "641x480"],
    ["--video", "--fps", "0"],
    ["--video", "--camera", "nope"],
    ["--fps", "10"],
])
def test_cli_bad_video_flags_exit_2_and_write_nothing(tmp_path, capsys, argv):
    out = tmp_path / "run"
    rc = cli.main(["run", "pn_straight_target", "--duration", "1", "--out", str(out), *argv])
    assert rc == cli.EXIT_BAD_INPUT
    assert not out.exists()
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1


@needs_gl
@pytest.mark.parametrize("quiet", [False, True])
def test_cli_run_video_progress_bar_unless_quiet(tmp_path, capsys, quiet):
    out = tmp_path / "run"
    rc = cli.main(["run", "pn_straight_target", "--duration", "1", "--out", str(out),
                   "--video", "--video-size", "160x120", "--fps", "10",
                   *(["--quiet"] if quiet else [])])
    assert rc == cli.EXIT_OK and (out / "video.mp4").exists()
    err = capsys.readouterr().err
    assert ("video video.mp4" in err) is not quiet  # tqdm's bar, on stderr


@needs_gl
def test_cli_run_writes_video_and_recording(tmp_path):
    out = tmp_path / "run"
    rc = cli.main(["run", "pn_straight_target", "--duration", "1.5", "--out", str(out),
                   "--video", "--video-size", "160x120", "--fps", "10", "--rrd"])
    assert rc == cli.EXIT_OK
    frames = iio.imread(out / "video.mp4", index=None)
    assert frames.shape == (16, 120, 160, 3)
    assert (out / "run.rrd").stat().st_size > 0
    assert (out / "trajectory.csv").exists()


# -- overlay geoms: closed forms, and the bulk writer against mjv_initGeom ------------


def test_ribbon_quads_are_the_segments_widened_counter_clockwise():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(40, 3))
    b = a + rng.normal(size=(40, 3))
    b[5] = a[5]  # a zero-length segment
    w = rng.uniform(0.01, 0.1, 40)
    q = render._ribbon_quads(a, b, w)
    np.testing.assert_allclose(0.5 * (q[:, 0] + q[:, 1]), a, atol=1e-12)  # centred on a
    np.testing.assert_allclose(0.5 * (q[:, 2] + q[:, 3]), b, atol=1e-12)  # and on b
    keep = np.arange(40) != 5
    half = np.linalg.norm(q[:, 1] - q[:, 0], axis=1) / 2
    np.testing.assert_allclose(half[keep], w[keep], rtol=1e-12)
    assert half[5] == 0.0
    d = (b - a)[:, :2]
    across = (q[:, 1] - q[:, 0])[:, :2]
    np.testing.assert_allclose(np.einsum("ij,ij->i", d, across)[keep], 0.0, atol=1e-12)
    # faces (0, 2, 1) and (1, 2, 3) are counter-clockwise seen from +z
    for f in ((0, 2, 1), (1, 2, 3)):
        e1, e2 = q[:, f[1], :2] - q[:, f[0], :2], q[:, f[2], :2] - q[:, f[0], :2]
        assert np.all((e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])[keep] > 0)


def test_overlay_meshes_land_on_the_ellipse_and_the_diamond():
    """pos + mat @ v of the stored (re-framed) mesh vertices: the drawn shapes, exactly."""
    model = render.render_model(_short())
    a, b, ang, centre = 3.0, 0.5, 0.7, np.array([2.0, -1.0, 0.003])
    rot = np.array([[math.cos(ang), -math.sin(ang), 0], [math.sin(ang), math.cos(ang), 0],
                    [0, 0, 1]])
    for name, maps, on_shape in (
            ("overlay_disc", rot @ np.diag([a, b, 1.0]),
             lambda p: (p[:, 0] / a) ** 2 + (p[:, 1] / b) ** 2),   # 1 on the rim
            ("overlay_diamond", np.diag([0.07, 0.07, 1.0]),
             lambda p: (np.abs(p[:, 0]) + np.abs(p[:, 1])) / 0.07)):  # 1 on the rim
        mesh = render._MeshFrame(model, name)
        g = render._Geoms.meshes(mesh, centre[None], maps[None], np.ones((1, 4)))
        mid = mesh.dataid // 2
        v = model.mesh_vert[model.mesh_vertadr[mid]:][:model.mesh_vertnum[mid]]
        world_v = g.pos[0] + v @ g.mat[0].reshape(3, 3).T
        np.testing.assert_allclose(world_v[:, 2], centre[2], atol=1e-6)  # flat, in its plane
        local = (world_v - centre) @ (rot if name == "overlay_disc" else np.eye(3))
        r = on_shape(local)
        assert np.sum(r < 1e-6) == 1  # the centre
        np.testing.assert_allclose(np.sort(r)[1:], 1.0, atol=1e-5)
        assert g.type[0] == mujoco.mjtGeom.mjGEOM_MESH and g.dataid[0] == 2 * mid
    # the meshes add no bodies or joints: recorded physics qpos still fits
    from tracker.worlds import physics as world

    assert model.nq == world.compile_model(_short()).nq


@pytest.mark.parametrize("k", [0, 7, 25, 60])
def test_overlays_write_the_paths_into_the_ribbons_and_a_few_geoms(k):
    """Frame k's scene: each ribbon's quads follow its polyline; few geoms (no GL needed)."""
    sc = scenario.load(SCENARIO_DIR / "circling_target.toml")
    result = runner.run(scenario.with_overrides(sc, {"duration_s": 3.0}, source="test"))
    model = render.render_model(result.scenario)
    panel = render._Panel(result, model, render.VideoConfig(fps=20.0), np.arange(61) / 20.0,
                          "ideal")
    scene = mujoco.MjvScene(model, maxgeom=1000)
    panel.set_state(k)
    mujoco.mjv_updateScene(model, panel.data, mujoco.MjvOption(), None,
                           panel.mjv_camera(k, mujoco.MjvCamera()),
                           mujoco.mjtCatBit.mjCAT_ALL, scene)
    base = scene.ngeom
    i = panel.add_overlays(scene, k)
    assert i == panel.rows[k]
    added = [scene.geoms[j] for j in range(base, scene.ngeom)]
    assert len(added) <= len(render.RIBBONS) + 5  # ribbons, 2 fills, 3 markers at most
    skins = {int(g.objid): g for g in added if g.type == mujoco.mjtGeom.mjGEOM_SKIN}
    sid, adr, nv = panel.ribbons["robot"]
    block = scene.skinvert.reshape(-1, 3)[adr:adr + nv]
    los = panel.ribbons["line_of_sight"][0]
    assert los in skins
    if k == 0:  # no path yet: the robot's ribbon is empty, collapsed and not drawn
        assert sid not in skins and np.all(block == 0.0)
        return
    assert sid in skins
    np.testing.assert_allclose(skins[sid].rgba, render._RGBA["robot"], atol=1e-7)
    quads = block.reshape(-1, 4, 3)
    lines, _ = panel.frame_overlays(i, panel.pixels_per_metre(k))
    a, b, width_px = lines["robot"]
    n = len(a)
    assert n >= 1 and np.allclose(b[-1, :2], (result.table["robot_x_m"][i],
                                              result.table["robot_y_m"][i]))
    np.testing.assert_allclose(0.5 * (quads[:n, 0] + quads[:n, 1]), a, atol=1e-6)
    np.testing.assert_allclose(0.5 * (quads[:n, 2] + quads[:n, 3]), b, atol=1e-6)
    half_m = np.linalg.norm(quads[:n, 1] - quads[:n, 0], axis=1) / 2
    long = np.linalg.norm(b - a, axis=1) > 1e-6
    np.testing.assert_allclose(half_m[long], 0.5 * width_px[long] / panel.line_scale(k),
                               rtol=1e-4)
    assert np.all(quads[n:] == 0.0)  # the unused capacity collapses to a point
    assert np.all(scene.skinnormal == 0.0)  # unlit: emission and ambient only


def test_overlays_draw_the_relative_ellipse_and_the_dead_reckoning_region():
    """The relative ellipse's outline and dead reckoning's curved se2 region (no GL needed)."""
    sc = scenario.with_overrides(_short(), {"odometry.uncertainty": "se2"}, source="test")
    result = runner.run(sc)
    model = render.render_model(result.scenario)
    panel = render._Panel(result, model, render.VideoConfig(fps=10.0), np.arange(21) / 10.0,
                          "ideal")
    i = int(panel.rows[15])
    lines, _ = panel.frame_overlays(i, panel.pixels_per_metre(15))
    a, b, _w = lines["relative"]
    rim = np.vstack([a[:, :2], b[-1:, :2]])
    want = render.overlay.ellipse_outlines(panel.ellipses["relative"][i:i + 1], len(rim))[0]
    np.testing.assert_allclose(rim, want, atol=1e-9)
    # the odometry ribbon carries the path and the region computed at the latest region row
    j = int(panel.region_rows[np.searchsorted(panel.region_rows, i, side="right") - 1])
    region = panel.regions[j]
    a, b, _w = lines["odometry"]
    ring = a[np.isclose(a[:, 2], render._Z_ELLIPSE_M)]
    assert len(ring) >= render.ELLIPSE_MIN_SEGMENTS
    want = render._resample_closed(region, panel.pixels_per_metre(15))[:-1]
    np.testing.assert_allclose(ring, want, atol=1e-12)
    # resampled along the outline itself: every point is on one of its segments
    p0, p1 = region[:-1, None, :], region[1:, None, :]
    s = np.clip(np.sum((ring[None, :, :2] - p0) * (p1 - p0), -1)
                / np.maximum(np.sum((p1 - p0) ** 2, -1), 1e-300), 0, 1)
    d = np.linalg.norm(p0 + s[..., None] * (p1 - p0) - ring[None, :, :2], axis=-1).min(axis=0)
    assert np.max(d) < 1e-9


def test_h264_writer_refuses_a_wrong_frame_and_reports_ffmpeg_failures(tmp_path):
    cfg = render.VideoConfig(**SMALL)
    w = render.H264Writer(tmp_path / "ok.mp4", 160, 120, cfg)
    with pytest.raises(ValueError, match=r"\(120, 160, 3\) uint8"):
        w.write(np.zeros((120, 161, 3), np.uint8))
    w.write(np.zeros((120, 160, 3), np.uint8))
    w.close()
    assert (tmp_path / "ok.mp4").stat().st_size > 0
    bad = render.H264Writer(tmp_path / "no" / "such" / "dir.mp4", 160, 120, cfg)
    with pytest.raises(render.RenderError, match="ffmpeg"):
        for _ in range(200):  # ffmpeg fails to open its output; a write or the close says so
            bad.write(np.zeros((120, 160, 3), np.uint8))
        bad.close()
