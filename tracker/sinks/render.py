"""Offscreen MP4 videos of finished runs (``--video``), rendered with ``mujoco.Renderer``.

Both worlds are drawn with the same MuJoCo models (``tracker.worlds.physics.build_spec``, plus
two flat meshes the overlays use, see :func:`render_model`):
a physics run by setting the ``qpos`` it recorded at every row, the ideal world by
placing the robot and target free joints at the ideal poses (wheels turned by the
distance they rolled) — no stepping, ``mj_kinematics`` only. So both halves of a
comparison look alike. Overlays are drawn into the scene (``mjvScene`` user geoms
after ``update_scene``): the paths so far (truth, estimates, dead reckoning), the
95 % error ellipses of the robot and target estimates, the relative robot-target
ellipse (p_T - p_R, about the true robot plus the estimated offset), dead reckoning's
3-dof 95 % region (an ellipse, or with ``odometry.uncertainty = "se2"`` the curved
outline of the exponential map), the line of sight and the latest measurement. A
caption (time, range, scenario, world) is drawn into the frame from a glyph atlas
made once with matplotlib's FreeType wrapper (well under a millisecond a frame).

Software GL (Mesa llvmpipe) pays per draw call and per lit vertex, so the overlays
are a handful of geoms: every line is a flat ribbon in one of seven skins (one per
colour, vertices rewritten each frame), and two flat meshes are placed by a linear
map (a unit disc becomes an ellipse fill, a unit diamond a marker).

The camera looks straight down and follows the robot and the target (and their
estimates), zooming so that all stay in frame (``camera="tracking"``); ``"oblique"``
is the same from 60 degrees; a camera of the model (``top_down``, ``robot_follow``,
``target_follow``) can be used as is.

Frames go to ffmpeg (imageio-ffmpeg's binary, libx264) from a writer thread, so
encoding overlaps rendering. Sinks observe: nothing here changes a run.
GL is chosen by :func:`tracker.sinks.gl.choose_gl` (EGL unless the user set ``MUJOCO_GL``),
called by the CLI before this module is imported and again before a renderer is made.
"""

from __future__ import annotations

import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path

try:
    import mujoco
except Exception as _exc:  # a GL platform that cannot load fails inside mujoco's import
    raise ImportError(
        f"no OpenGL context for offscreen rendering: mujoco could not be imported with "
        f"MUJOCO_GL={os.environ.get('MUJOCO_GL')!r} ({type(_exc).__name__}: {_exc}); "
        "unset MUJOCO_GL to use EGL, or install the platform's GL libraries") from _exc
import numpy as np

from tracker.core.run_data import RunResult
from tracker.core.state import wrap_angle_array
from tracker.sinks import gl, overlay

CAMERAS = ("tracking", "oblique")  # and any camera named in the model
DEFAULT_SIZE = (640, 480)
DEFAULT_FPS = 30.0

#: Path points kept per body: at most this many, evenly over the run, then those a
#: Douglas-Peucker simplification needs, to PATH_TOLERANCE_PX pixels at the run's
#: median zoom (the current point is added). Every segment is a quad of a ribbon.
PATH_MAX_POINTS = 400
PATH_TOLERANCE_PX = {"robot": 0.6, "target": 0.6, "odometry": 0.6,
                     # estimates jump at each update: 3 px keeps their look, not every jump
                     "robot_estimate": 3.0, "target_estimate": 3.0}
#: Segments of a drawn error-ellipse outline: about one per 8 pixels of its perimeter
#: (the chord then strays under a pixel from the curve), between these bounds.
ELLIPSE_SEGMENTS = 20
ELLIPSE_MIN_SEGMENTS = 8
#: Segments of the dead-reckoning region's outline (an ellipse, or the curved band of
#: odometry.uncertainty = "se2"), likewise about one per 8 pixels.
REGION_SEGMENTS = 64
#: How long (s) the latest measurement stays drawn.
MEASUREMENT_PERSIST_S = 0.4
#: Robot and target never shrink below this many pixels across (the chassis with its
#: wheels, ~0.33 m): the tracking camera zooms out no further, keeps the robot in
#: frame and marks a body outside it at the frame's edge, with its distance.
MIN_BODY_PX = 24.0
BODY_SIZE_M = 0.33
#: The framing follows an estimate only while it is within this far of its truth
#: (or a quarter of the robot-target range, if more): a wild estimate jump does not
#: zoom the camera out.
ESTIMATE_FRAME_TOL_M = 2.0
#: Capture circle segments, and how strongly a wheel is tinted: fully at this slip
#: ratio, or at this sideways skid speed, whichever is reached first.
CAPTURE_SEGMENTS = 24
TINT_FULL_SLIP = 0.5
TINT_FULL_SKID_MPS = 0.2
_TYRE_RGBA = np.array([0.08, 0.08, 0.08, 1.0], np.float32)
_SLIP_RGBA = np.array([1.0, 0.45, 0.0, 1.0], np.float32)
#: Half-diagonals (m) of the flat diamond markers: estimate centres, measurements.
DIAMOND_RADIUS_M = {"estimate": 0.04, "measurement": 0.07}

_RGBA = {k: np.array(v, np.float32) for k, v in {
    "robot": (0.16, 0.35, 0.86, 1.0),
    "target": (0.88, 0.29, 0.16, 1.0),
    "robot_estimate": (0.35, 0.65, 1.0, 1.0),
    "target_estimate": (1.0, 0.62, 0.35, 1.0),
    "odometry": (0.35, 0.35, 0.35, 1.0),
    "relative": (0.48, 0.2, 0.58, 1.0),
    "line_of_sight": (0.12, 0.63, 0.24, 1.0),
    "line_of_sight_hidden": (0.45, 0.45, 0.45, 1.0),  # an obstacle hides the target
    "accepted": (0.12, 0.63, 0.24, 1.0),
    "rejected": (0.78, 0.16, 0.78, 1.0),
}.items()}
#: The light fills of the ellipses: the estimate's colour, mostly transparent.
_FILL_RGBA = {b: np.array([*_RGBA[f"{b}_estimate"][:3], 0.18], np.float32)
              for b in ("robot", "target")}
_PATH_BODIES = {
    "robot": ("robot_x_m", "robot_y_m"),
    "target": ("target_x_m", "target_y_m"),
    "odometry": ("odo_x_m", "odo_y_m"),
    "robot_estimate": ("est_robot_x_m", "est_robot_y_m"),
    "target_estimate": ("est_target_x_m", "est_target_y_m"),
}
_LINE_PX = {"robot": 3.0, "target": 3.0, "odometry": 2.0, "robot_estimate": 2.0,
            "target_estimate": 2.0}
_Z_PATH_M = 0.004      # paths and line of sight, just above the floor and patches
_Z_ELLIPSE_M = 0.11    # ellipse outlines above the chassis, so a small one is not hidden
_Z_FILL_M = 0.003      # ellipse fills on the floor
_MESH = int(mujoco.mjtGeom.mjGEOM_MESH)
_SKIN = int(mujoco.mjtGeom.mjGEOM_SKIN)


class RenderError(RuntimeError):
    """No video can be made here (no GL context, no models); the message says why."""


@dataclass(frozen=True, slots=True, kw_only=True)
class VideoConfig:
    """How a video is made.

    Attributes:
      width, height: pixels of one panel (a comparison puts panels side by side);
        even numbers (H.264 with yuv420p).
      fps: frames per second of video; the video plays in real time.
      camera: "tracking" (top-down, following both bodies), "oblique", or the name
        of a camera in the model.
      shadows: shadows and reflections (about 5x slower in software rendering).
      progress: show a progress bar on stderr.
      crf: x264 constant rate factor (lower = better and bigger).
      preset: x264 preset; "superfast" costs about a tenth of a software-rendered
        frame, "veryfast" makes files 2-3x smaller for about twice the encoding work.
    """

    width: int = DEFAULT_SIZE[0]
    height: int = DEFAULT_SIZE[1]
    fps: float = DEFAULT_FPS
    camera: str = "tracking"
    shadows: bool = False
    progress: bool = True
    crf: int = 23
    preset: str = "superfast"

    def __post_init__(self):
        for name in ("width", "height"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 16 or v % 2:
                raise ValueError(f"--video-size: {name} must be an even integer >= 16, "
                                 f"got {v!r}")
        if not (isinstance(self.fps, int | float) and 1.0 <= self.fps <= 240.0):
            raise ValueError(f"--fps {self.fps!r}: must be between 1 and 240 frames per second")

    def ffmpeg_output_params(self) -> list[str]:
        """libx264 options after the input: quality, preset, one encoder thread.

        One thread because software rendering already keeps both cores busy. The
        RGB to yuv420p conversion uses swscale's fast bilinear chroma filter: on the
        bundled scenes it is 0.2-0.3 ms a frame cheaper than the default and, at the
        same crf, gives a 5 % smaller file with 0.4 dB more PSNR.
        """
        return ["-crf", str(self.crf), "-preset", self.preset, "-threads", "1",
                "-sws_flags", "fast_bilinear"]


@dataclass(frozen=True, slots=True)
class VideoStats:
    """What :func:`write_video` made: frames, seconds of wall time, file size."""

    path: Path
    n_frames: int
    width: int
    height: int
    wall_time_s: float
    size_bytes: int
    setup_time_s: float = 0.0

    @property
    def fps_frames(self) -> float:
        """Frames per second of the frame loop alone (render, overlays, caption, encode)."""
        loop = self.wall_time_s - self.setup_time_s
        return self.n_frames / loop if loop > 0 else math.inf

    @property
    def fps_rendered(self) -> float:
        return self.n_frames / self.wall_time_s if self.wall_time_s > 0 else math.inf


def offscreen_limit() -> tuple[int, int]:
    """The largest frame (width, height) the scene's offscreen buffer holds.

    Read from ``<visual><global offwidth offheight>`` of models/scene.xml (MuJoCo's
    default, 640x480, where the scene does not say).
    """
    import xml.etree.ElementTree as ET

    from tracker.worlds import physics as world

    node = ET.parse(world.SCENE_XML).getroot().find("visual/global")
    get = (lambda k, d: int(node.get(k, d))) if node is not None else (lambda k, d: d)
    return get("offwidth", 640), get("offheight", 480)


def parse_size(text: str) -> tuple[int, int]:
    """"WxH" -> (width, height) of one video panel.

    Raises:
      ValueError: not two even integers joined by 'x', between 16 and the scene's
        offscreen buffer (:func:`offscreen_limit`).
    """
    parts = text.strip().lower().split("x")
    try:
        w, h = (int(p) for p in parts)
    except ValueError:
        raise ValueError(f"--video-size {text!r}: expected WIDTHxHEIGHT such as 640x480") from None
    max_w, max_h = offscreen_limit()
    if w < 16 or h < 16 or w % 2 or h % 2 or w > max_w or h > max_h:
        raise ValueError(f"--video-size {text!r}: width and height must be even, from 16x16 "
                         f"to {max_w}x{max_h} (the offscreen buffer of models/scene.xml, "
                         "<visual><global offwidth offheight>)")
    return w, h


#: Every line overlay (paths, tails, line of sight, ellipse outlines) is a flat ribbon
#: of quads in one of these skins, one per colour: a skin is a single draw call for
#: all its triangles, and its vertices are rewritten each frame (so the ribbons keep
#: their width in pixels as the camera zooms). RIBBON_QUADS is each skin's capacity:
#: a path's vertices, its tail, an ellipse outline.
RIBBONS = ("robot", "target", "odometry", "robot_estimate", "target_estimate",
           "line_of_sight", "line_of_sight_hidden", "relative")
RIBBON_QUADS = PATH_MAX_POINTS + max(ELLIPSE_SEGMENTS, REGION_SEGMENTS) + 4
_RIBBON_GROUP = 5  # a skin group update_scene does not draw (mjvOption hides 3-5)

#: Flat unit meshes the overlays draw with, added to the rendered model (no bodies,
#: no geoms: the model's qpos and physics are unchanged): an ELLIPSE_SEGMENTS-gon disc
#: (the ellipse fills, scaled per frame) and a diamond (markers). One draw call each,
#: where a fan of triangle geoms is one per triangle.
OVERLAY_MESHES = ("overlay_disc", "overlay_diamond")


def _unit_fan(n: int, phase: float = 0.0) -> tuple[list[float], list[int]]:
    """Vertices (centre first) and faces of a regular n-gon of radius 1 in z = 0, facing +z."""
    u = phase + np.arange(n) * (2.0 * math.pi / n)
    vert = np.concatenate([[0.0, 0.0, 0.0], np.stack([np.cos(u), np.sin(u), np.zeros(n)],
                                                     axis=-1).ravel()])
    face = [[0, 1 + k, 1 + (k + 1) % n] for k in range(n)]  # counter-clockwise from above
    return vert.tolist(), np.ravel(face).tolist()


def render_model(scenario) -> mujoco.MjModel:
    """The scenario's model (``tracker.worlds.physics.build_spec``) plus the overlay meshes."""
    from tracker.worlds import physics as world

    spec = world.build_spec(scenario)
    for name, (vert, face) in zip(OVERLAY_MESHES, (_unit_fan(ELLIPSE_SEGMENTS), _unit_fan(4)),
                                  strict=True):
        mesh = spec.add_mesh(name=name, uservert=vert, userface=face)
        mesh.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL  # flat: no volume
    nv = 4 * RIBBON_QUADS
    quad = np.array([0, 2, 1, 1, 2, 3])  # counter-clockwise from above, see _ribbon_quads
    faces = (quad[None, :] + 4 * np.arange(RIBBON_QUADS)[:, None]).ravel().tolist()
    for name in RIBBONS:
        skin = spec.add_skin(name=f"overlay_ribbon_{name}")
        skin.vert = [0.0] * (3 * nv)
        skin.face = faces
        skin.bodyname = ["world"]  # skins need a bone; the vertices are set per frame
        skin.bindpos = [0.0, 0.0, 0.0]
        skin.bindquat = [1.0, 0.0, 0.0, 0.0]
        skin.vertid = [list(range(nv))]
        skin.vertweight = [[1.0] * nv]
        skin.group = _RIBBON_GROUP
        skin.rgba = [float(c) for c in _RGBA[name]]
    return spec.compile()


def _resample_closed(points_xy: np.ndarray, px_per_m: float) -> np.ndarray:
    """A polyline resampled evenly by length to about one segment per 8 pixels
    (ELLIPSE_MIN_SEGMENTS to REGION_SEGMENTS), at the ellipse height: (k + 1, 3)."""
    p = np.asarray(points_xy, dtype=float)
    seg = np.hypot(*np.diff(p, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n_seg = min(max(round(s[-1] * min(px_per_m, 1e6) / 8.0), ELLIPSE_MIN_SEGMENTS),
                REGION_SEGMENTS)
    at = np.linspace(0.0, s[-1], n_seg + 1)
    out = np.empty((n_seg + 1, 3))
    out[:, 0], out[:, 1] = np.interp(at, s, p[:, 0]), np.interp(at, s, p[:, 1])
    out[:, 2] = _Z_ELLIPSE_M
    return out


def _ribbon_quads(a: np.ndarray, b: np.ndarray, half_width_m: np.ndarray) -> np.ndarray:
    """(n, 4, 3) corners of flat quads from a[k] to b[k], half_width_m[k] either side.

    Corners a - w n, a + w n, b - w n, b + w n with n the left normal of b - a in the
    x-y plane, so faces (0, 2, 1) and (1, 2, 3) turn counter-clockwise seen from
    above. A zero-length segment gives a zero-area quad.
    """
    d = b[:, :2] - a[:, :2]
    length = np.sqrt(np.einsum("ij,ij->i", d, d))
    scale = np.divide(half_width_m, length, out=np.zeros_like(length), where=length > 0)
    off = np.zeros_like(a)
    off[:, 0] = -d[:, 1] * scale
    off[:, 1] = d[:, 0] * scale
    return np.stack([a - off, a + off, b - off, b + off], axis=1)


class _MeshFrame:
    """A mesh of the model drawn as a user geom: its id and the frame it was stored in.

    MuJoCo stores a mesh's vertices in its principal inertia frame (a flat disc ends
    up in the y-z plane), with ``mesh_pos``/``mesh_quat`` mapping them back to the
    frame they were given in; a user geom places them with pos + mat @ v, so the
    geom's mat and pos are composed with that map.
    """

    def __init__(self, model: mujoco.MjModel, name: str):
        mid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MESH, name)
        if mid < 0:
            raise RenderError(f"the model has no mesh {name!r}: build it with "
                              "tracker.sinks.render.render_model")
        self.dataid = 2 * mid  # mjvGeom.dataid of a mesh: 2 * id (2 * id + 1 is its hull)
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, model.mesh_quat[mid])
        self.rot = rot.reshape(3, 3)
        self.offset = np.array(model.mesh_pos[mid], dtype=float)


def check_camera(config: VideoConfig, scenario) -> None:
    """Raise ValueError unless ``config.camera`` is a mode or a camera in the scenario's model."""
    if config.camera in CAMERAS:
        return
    from tracker.worlds import physics as world

    model = world.compile_model(scenario)
    names = [model.camera(i).name for i in range(model.ncam)]
    if config.camera not in names:
        raise ValueError(f"--camera {config.camera!r}: must be one of {', '.join(CAMERAS)} or a "
                         f"camera in the model ({', '.join(names) or 'none'})")


# ---- GL ----------------------------------------------------------------------------


def make_renderer(model: mujoco.MjModel, width: int, height: int, *,
                  max_geom: int = 10000) -> mujoco.Renderer:
    """A ``mujoco.Renderer``, or RenderError saying why no GL context could be made."""
    gl.choose_gl()
    if width > model.vis.global_.offwidth or height > model.vis.global_.offheight:
        raise RenderError(
            f"video size {width}x{height} exceeds the model's offscreen buffer "
            f"{model.vis.global_.offwidth}x{model.vis.global_.offheight} "
            "(<visual><global offwidth offheight> in models/scene.xml)")
    try:
        return mujoco.Renderer(model, height, width, max_geom=max_geom)
    except Exception as exc:  # noqa: BLE001 - EGL/GLFW raise many types
        raise RenderError(
            f"no OpenGL context for offscreen rendering (MUJOCO_GL="
            f"{os.environ.get('MUJOCO_GL')!r}): {exc}. On a headless Linux machine "
            "install EGL (Mesa: libegl1, libgl1) or set MUJOCO_GL=osmesa") from exc


def gl_available() -> tuple[bool, str]:
    """(True, "") if an offscreen GL context can be made here, else (False, why)."""
    try:
        model = mujoco.MjModel.from_xml_string("<mujoco><worldbody/></mujoco>")
        r = make_renderer(model, 32, 32)
        r.close()
        return True, ""
    except RenderError as exc:
        return False, str(exc)


# ---- text ----------------------------------------------------------------------------


class _Text:
    """Monospace text as an alpha mask, from a glyph atlas drawn once with FreeType.

    matplotlib's FreeType wrapper renders each printable ASCII glyph once into a
    cell of the font's advance width; a caption is then a row of cells (tens of
    microseconds, against a millisecond for laying out the string each frame).
    """

    _FIRST, _LAST = 32, 126
    _PAD = 4  # glyphs may overhang their cell; cells overlap by this much

    def __init__(self, size_px: float):
        from matplotlib import font_manager, ft2font

        path = font_manager.findfont(font_manager.FontProperties(family="DejaVu Sans Mono"))
        font = ft2font.FT2Font(path)
        size = round(size_px)
        font.set_size(size, 72)
        asc = math.ceil(font.ascender * size / font.units_per_EM)
        desc = math.ceil(-font.descender * size / font.units_per_EM)
        self.advance = max(1, round(font.load_char(ord("M")).horiAdvance / 64))
        self.height = asc + desc
        n = self._LAST - self._FIRST + 1
        atlas = np.zeros((n, self.height, self.advance + 2 * self._PAD), np.uint8)
        for k in range(n):
            glyph = font.load_char(self._FIRST + k)
            top = max(0, asc - round(glyph.horiBearingY / 64))
            font.draw_glyph_to_bitmap(atlas[k], self._PAD, top, glyph)
        self._atlas = atlas.astype(np.uint16)

    def mask(self, text: str) -> np.ndarray:
        """(height, width) uint16 alpha in 0..255 of ``text`` (non-ASCII shown as '?')."""
        codes = np.frombuffer(text.encode("ascii", "replace"), np.uint8).astype(int)
        codes = np.clip(codes, self._FIRST, self._LAST) - self._FIRST
        adv, pad, h = self.advance, self._PAD, self.height
        cell = adv + 2 * pad
        out = np.zeros((h, adv * len(codes) + 2 * pad), np.uint16)
        # Cells overlap their neighbours; every m-th cell does not, so each of the m
        # phases is one row of abutting tiles, laid in with a single maximum.
        m = -(-cell // adv)
        for phase in range(min(m, len(codes))):
            tiles = self._atlas[codes[phase::m]]  # (q, h, cell)
            q = tiles.shape[0]
            row = np.zeros((h, q, m * adv), np.uint16)
            row[:, :, :cell] = tiles.transpose(1, 0, 2)
            x0 = phase * adv
            w = min(row.shape[1] * row.shape[2], out.shape[1] - x0)
            np.maximum(out[:, x0:x0 + w], row.reshape(h, -1)[:, :w], out=out[:, x0:x0 + w])
        return out


def _blit(frame: np.ndarray, mask: np.ndarray, x: int, y: int, rgb) -> None:
    """Composite ``mask`` (alpha 0..255, uint16) of colour ``rgb`` into ``frame`` at (x, y).

    Exactly ``(pixel * (255 - a) + rgb * a) // 255``; the division is the shift form
    ``(v + 1 + (v >> 8)) >> 8``, exact for v <= 255 * 255.
    """
    h = min(mask.shape[0], frame.shape[0] - y)
    w = min(mask.shape[1], frame.shape[1] - x)
    if h <= 0 or w <= 0:
        return
    a = np.repeat(mask[:h, :w], 3, axis=1).reshape(h, w, 3)  # no broadcasting in the loop
    region = frame[y:y + h, x:x + w]
    v = region * (255 - a)
    v += np.asarray(rgb, np.uint16) * a
    v += 1 + (v >> 8)
    v >>= 8
    region[:] = v


# ---- one panel: one world's run --------------------------------------------------


def _yaw_quat_wxyz(theta: np.ndarray) -> np.ndarray:
    h = 0.5 * theta
    z = np.zeros_like(h)
    return np.stack([np.cos(h), z, z, np.sin(h)], axis=-1)


def _moving(values: np.ndarray, half: int, fn) -> np.ndarray:
    """Centred moving ``fn`` (np.max or np.mean) over +-half samples, edges clamped."""
    if half <= 0 or values.size == 0:
        return values.copy()
    padded = np.concatenate([np.full(half, values[0]), values, np.full(half, values[-1])])
    windows = np.lib.stride_tricks.sliding_window_view(padded, 2 * half + 1)
    return fn(windows, axis=-1)


def ideal_qpos(model: mujoco.MjModel, result: RunResult) -> np.ndarray:
    """qpos per table row placing the model's robot and target at the run's poses.

    Free joints take the true planar poses (height from the model's ``qpos0``);
    wheels turn by the distance each rolled (from the pose increments). Nothing
    is stepped.

    Returns:
      (n_rows, nq) array.
    """
    from tracker.worlds import physics as world

    t = result.table
    n = t["t_s"].size
    q = np.tile(model.qpos0, (n, 1))
    base = result.scenario.robot.wheelbase_m
    radius = result.scenario.robot.wheel_radius_m
    for prefix, body in ((world.ROBOT_PREFIX, "robot"), (world.TARGET_PREFIX, "target")):
        jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, prefix + world.ROOT_JOINT)
        a = int(model.jnt_qposadr[jid])
        x, y, th = t[f"{body}_x_m"], t[f"{body}_y_m"], t[f"{body}_theta_rad"]
        q[:, a], q[:, a + 1] = x, y
        q[:, a + 3:a + 7] = _yaw_quat_wxyz(th)
        # wheel angles from the increments: forward travel and turn of each step
        dx, dy = np.diff(x, prepend=x[0]), np.diff(y, prepend=y[0])
        ds = dx * np.cos(th) + dy * np.sin(th)
        dth = wrap_angle_array(np.diff(th, prepend=th[0]))
        for joint, sign in ((world.LEFT_WHEEL_JOINT, -1.0), (world.RIGHT_WHEEL_JOINT, 1.0)):
            wid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, prefix + joint)
            travel = np.cumsum(ds + sign * 0.5 * base * dth)
            q[:, int(model.jnt_qposadr[wid])] = travel / radius
    return q


class _Panel:
    """One world's run, ready to be drawn frame by frame."""

    def __init__(self, result: RunResult, model: mujoco.MjModel, cfg: VideoConfig,
                 frame_times: np.ndarray, label: str, caption_px: int = 0):
        self.result, self.model, self.cfg, self.label = result, model, cfg, label
        self.data = mujoco.MjData(model)
        t = result.table
        self.table = t
        n = t["t_s"].size
        dt = result.scenario.sim.control_dt_s
        self.rows = np.minimum(np.round(frame_times / dt).astype(int), n - 1)
        # the frame that shows a row (the last of them, if several do): captions and
        # edge markers are drawn from the row alone, on the writer thread
        self.frame_of_row = {int(r): k for k, r in enumerate(self.rows)}
        if result.qpos is not None:
            qpos = np.asarray(result.qpos, dtype=float)
            if qpos.shape != (n, model.nq):
                raise RenderError(f"{label}: recorded qpos has shape {qpos.shape}, the "
                                  f"model needs ({n}, {model.nq})")
            self.qpos = qpos
        else:
            self.qpos = ideal_qpos(model, result)
        # overlay geometry, precomputed for the whole run
        self.paths = {b: _fill_gaps(np.stack([t[cx], t[cy], np.full(n, _Z_PATH_M)], axis=-1))
                      for b, (cx, cy) in _PATH_BODIES.items()}
        self.ellipses = {b: overlay.ellipse_axes(t, b) for b in ("robot", "target", "relative")}
        self.regions = overlay.dead_reckoning_outlines(
            t, result.scenario.odometry.uncertainty, overlay.region_rows(t))
        self.region_rows = np.array(sorted(self.regions), dtype=int)
        self.meas = overlay.measured_points(t, result.scenario.sensor.bearing_frame)
        self.meas_rows = np.flatnonzero(np.all(np.isfinite(self.meas), axis=1))
        self.meas_persist = max(1, round(MEASUREMENT_PERSIST_S / dt))
        self.disc_mesh = _MeshFrame(model, OVERLAY_MESHES[0])
        self.diamond_mesh = _MeshFrame(model, OVERLAY_MESHES[1])
        self.skin_emission = _unlit_emission(model)
        self.ribbons: dict[str, tuple[int, int, int]] = {}  # skin id, vertex adr, count
        for name in RIBBONS:
            sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SKIN, f"overlay_ribbon_{name}")
            if sid < 0:
                raise RenderError(f"the model has no skin overlay_ribbon_{name}: build it "
                                  "with tracker.sinks.render.render_model")
            self.ribbons[name] = (sid, int(model.skin_vertadr[sid]), int(model.skin_vertnum[sid]))
        self.caption_px = caption_px
        self.framing = self._framing()
        self.apply_scale(self.framing["half_h"])
        self.named_camera = None
        if cfg.camera not in CAMERAS:
            cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, cfg.camera)
            if cid < 0:
                names = [model.camera(i).name for i in range(model.ncam)]
                raise ValueError(f"--camera {cfg.camera!r}: not one of {CAMERAS} nor a camera "
                                 f"in the model ({', '.join(names) or 'none'})")
            self.named_camera = cid
        self.captured_at = result.metrics.get("capture_time_s")
        a = np.linspace(0.0, 2.0 * math.pi, CAPTURE_SEGMENTS + 1)
        radius = result.scenario.sim.capture_radius_m
        self.capture_ring = np.stack([radius * np.cos(a), radius * np.sin(a), 0 * a], axis=-1)
        # the robot's visual tyres, tinted by slip (physics runs), and their tint per row
        from tracker.worlds import physics as world

        self.tyre_geoms = tuple(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM,
                                                  world.ROBOT_PREFIX + g)
                                for g in (world.LEFT_TYRE_GEOM, world.RIGHT_TYRE_GEOM))
        self.tyre_rgba = None
        if "slip_left" in t and "skid_left_mps" in t:
            tint = [np.clip(np.maximum(np.abs(np.nan_to_num(t[f"slip_{side}"])) / TINT_FULL_SLIP,
                                       np.abs(np.nan_to_num(t[f"skid_{side}_mps"]))
                                       / TINT_FULL_SKID_MPS), 0.0, 1.0)
                    for side in ("left", "right")]
            self.tyre_rgba = np.stack([_TYRE_RGBA + f[:, None] * (_SLIP_RGBA - _TYRE_RGBA)
                                       for f in tint], axis=1).astype(np.float32)  # (n, 2, 4)

    def _framing(self) -> dict[str, np.ndarray]:
        """Per frame: where the camera would look and the half height it would show.

        Frames the true robot and target, and their estimates while they stay near
        the truth (:data:`ESTIMATE_FRAME_TOL_M`), below the caption band, with a
        margin; centre and zoom are smoothed over +-1 s (the zoom as a moving mean of
        a moving max, so it never cuts a body). The zoom is capped so that a body is
        at least :data:`MIN_BODY_PX` across: see :meth:`apply_scale`.
        """
        t, rows, cfg = self.table, self.rows, self.cfg
        pts_x = [t["robot_x_m"][rows], t["target_x_m"][rows]]
        pts_y = [t["robot_y_m"][rows], t["target_y_m"][rows]]
        rng = np.hypot(pts_x[1] - pts_x[0], pts_y[1] - pts_y[0])
        tol = np.maximum(ESTIMATE_FRAME_TOL_M, 0.25 * rng)
        for who in ("robot", "target"):
            ex, ey = t[f"est_{who}_x_m"][rows], t[f"est_{who}_y_m"][rows]
            with np.errstate(invalid="ignore"):
                near = np.hypot(ex - t[f"{who}_x_m"][rows], ey - t[f"{who}_y_m"][rows]) <= tol
            pts_x.append(np.where(near, ex, np.nan))
            pts_y.append(np.where(near, ey, np.nan))
        xs, ys = np.stack(pts_x), np.stack(pts_y)
        with np.errstate(invalid="ignore"):
            lo_x, hi_x = np.nanmin(xs, axis=0), np.nanmax(xs, axis=0)
            lo_y, hi_y = np.nanmin(ys, axis=0), np.nanmax(ys, axis=0)
        half_s = max(1, round(1.0 * cfg.fps))
        cx = _moving(0.5 * (lo_x + hi_x), half_s, np.mean)
        cy = _moving(0.5 * (lo_y + hi_y), half_s, np.mean)
        aspect = cfg.width / cfg.height
        margin = 1.2
        need_x = np.maximum(hi_x - cx, cx - lo_x)
        need_y = np.maximum(hi_y - cy, cy - lo_y)
        half_h = 1.1 * self.caption_factor * np.maximum(need_y, need_x / aspect) + margin
        half_h = _moving(_moving(half_h, half_s, np.max), half_s, np.mean)
        return {"x": cx, "y": cy, "half_h": np.minimum(half_h, self.max_half_h)}

    @property
    def caption_factor(self) -> float:
        """Full frame height over the height left below the caption band (and its mirror)."""
        h = self.cfg.height
        return h / max(h - 2 * self.caption_px, 1)

    @property
    def max_half_h(self) -> float:
        """The widest view (half height, m) at which a body is MIN_BODY_PX across."""
        return 0.5 * self.cfg.height * BODY_SIZE_M / MIN_BODY_PX

    def apply_scale(self, half_h: np.ndarray) -> None:
        """Set the camera of every frame for this half height (m) of the view.

        A comparison gives every panel the same ``half_h`` (the larger of the two), so
        the panels share one scale. Where robot and target do not both fit, the view
        is moved just enough to keep the robot (with a body's margin) in frame.
        """
        t, rows, cfg = self.table, self.rows, self.cfg
        half_h = np.minimum(np.asarray(half_h, float), self.max_half_h)
        # the view below the caption band, less a margin of one body and a half
        pad = 1.5 * BODY_SIZE_M
        vis_h = np.maximum(half_h / self.caption_factor - pad, 0.0)
        vis_w = np.maximum(half_h * cfg.width / cfg.height - pad, 0.0)
        rx, ry = t["robot_x_m"][rows], t["robot_y_m"][rows]
        cx = rx + np.clip(self.framing["x"] - rx, -vis_w, vis_w)
        cy = ry + np.clip(self.framing["y"] - ry, -vis_h, vis_h)
        fovy = math.radians(self.model.vis.global_.fovy)
        dist = half_h / math.tan(0.5 * fovy)
        if cfg.camera == "oblique":
            dist = dist * 1.25
        self.camera = {"x": cx, "y": cy, "distance": dist}
        # on-floor scale of every frame seen by the tracking (or oblique) camera
        cam_half = self.camera["distance"] * math.tan(0.5 * fovy)
        self.px_per_m_tracking = 0.5 * cfg.height / cam_half
        self._path_segments()

    def offscreen_markers(self, k: int) -> list[tuple[str, int, int, float]]:
        """Bodies outside frame k (tracking camera only): (who, u, v, range_m) at the edge.

        (u, v) is where the line from the frame's centre to the body leaves the view
        below the caption band, in pixels.
        """
        if self.named_camera is not None or self.cfg.camera != "tracking":
            return []
        t, i, cfg = self.table, int(self.rows[k]), self.cfg
        s = float(self.px_per_m_tracking[k])
        w, h = cfg.width, cfg.height
        cx, cy = float(self.camera["x"][k]), float(self.camera["y"][k])
        top, edge = self.caption_px + 4, 10
        out = []
        for who in ("robot", "target"):
            du = (float(t[f"{who}_x_m"][i]) - cx) * s
            dv = -(float(t[f"{who}_y_m"][i]) - cy) * s
            u, v = 0.5 * w + du, 0.5 * h + dv
            if edge <= u <= w - edge and top + edge <= v <= h - edge:
                continue
            # scale the offset back onto the border of the visible box
            lim_u, lim_v = 0.5 * w - edge, (0.5 * h - edge) if dv > 0 else (0.5 * h - top - edge)
            f = min(lim_u / abs(du) if du else math.inf, lim_v / abs(dv) if dv else math.inf)
            out.append((who, int(0.5 * w + du * f), int(0.5 * h + dv * f),
                        float(t["range_m"][i])))
        return out

    # -- per frame ---------------------------------------------------------------

    def set_state(self, k: int) -> int:
        """Put the model at frame k's row; returns the row."""
        i = int(self.rows[k])
        self.data.qpos[:] = self.qpos[i]
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)
        return i

    def mjv_camera(self, k: int, cam: mujoco.MjvCamera) -> mujoco.MjvCamera | int:
        if self.named_camera is not None:
            return self.named_camera
        cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        cam.lookat[:] = (self.camera["x"][k], self.camera["y"][k], 0.0)
        cam.distance = float(self.camera["distance"][k])
        cam.azimuth = 90.0
        cam.elevation = -90.0 if self.cfg.camera == "tracking" else -60.0
        return cam

    def _path_segments(self) -> None:
        """Each body's path vertices (rows), simplified to PATH_TOLERANCE_PX at the median zoom."""
        n = self.table["t_s"].size
        rows = overlay.decimate(n, PATH_MAX_POINTS)
        px_per_m = float(np.median(self.px_per_m_tracking))
        self.vertices: dict[str, np.ndarray] = {}
        for body, pts in self.paths.items():
            tolerance_m = PATH_TOLERANCE_PX[body] / px_per_m
            self.vertices[body] = rows[overlay.simplify(pts[rows, :2], tolerance_m)]
        self.vertex_xyz = {b: self.paths[b][v] for b, v in self.vertices.items()}

    def pixels_per_metre(self, k: int) -> float:
        """On-floor scale of frame k (inf for a named camera: draw at full detail)."""
        if self.named_camera is not None:
            return math.inf
        return float(self.px_per_m_tracking[k])

    def line_scale(self, k: int) -> float:
        """Pixels per metre that sets line widths in frame k (after set_state(k)).

        The tracking and oblique cameras know their zoom; a model camera is taken
        at its distance to the nearer of robot and target, which it frames.
        """
        if self.named_camera is None:
            return float(self.px_per_m_tracking[k])
        cam = self.data.cam_xpos[self.named_camera]
        i = int(self.rows[k])
        t = self.table
        dist = min(math.dist(cam[:2], (t[f"{b}_x_m"][i], t[f"{b}_y_m"][i])) for b in
                   ("robot", "target"))
        dist = math.hypot(dist, cam[2])
        fovy = math.radians(float(self.model.cam_fovy[self.named_camera]))
        return 0.5 * self.cfg.height / max(dist * math.tan(0.5 * fovy), 1e-6)

    def tint_tyres(self, scene: mujoco.MjvScene, k: int) -> None:
        """Colour the robot's tyres in the scene by their slip at frame k (black: gripping,
        orange: slipping along the wheel by TINT_FULL_SLIP or skidding sideways at
        TINT_FULL_SKID_MPS). A no-op for runs without slip columns."""
        if self.tyre_rgba is None:
            return
        rgba = self.tyre_rgba[int(self.rows[k])]
        geom_type = int(mujoco.mjtObj.mjOBJ_GEOM)
        for j in range(scene.ngeom):
            g = scene.geoms[j]
            if g.objtype == geom_type and g.objid in self.tyre_geoms:
                g.rgba[:] = rgba[self.tyre_geoms.index(g.objid)]

    def add_overlays(self, scene: mujoco.MjvScene, k: int) -> int:
        """Append frame k's overlays to ``scene`` (after update_scene); returns its row.

        The lines (paths so far, tails to now, line of sight, ellipse outlines) are
        written as quads into the ribbon skins' vertices of the scene, one skin per
        colour, then a geom per non-empty ribbon, the ellipse fills and the markers
        are appended: a handful of draw calls however long the paths.
        """
        i = int(self.rows[k])
        lines, meshes = self.frame_overlays(i, self.pixels_per_metre(k))
        counts = [len(lines[name][0]) for name in RIBBONS]
        if max(counts) > RIBBON_QUADS:
            raise RenderError(f"{max(counts)} line segments, a ribbon holds {RIBBON_QUADS}")
        a, b, width_px = (np.concatenate([lines[name][j] for name in RIBBONS]) for j in range(3))
        quads = _ribbon_quads(a, b, (0.5 / self.line_scale(k)) * width_px).reshape(-1, 3)
        # update_scene zeroes the vertices and normals of skins in hidden groups: the
        # unused quads of a ribbon collapse to a point (no fragments), and the zero
        # normals leave emission and ambient light only (see _unlit_emission)
        vert = scene.skinvert.reshape(-1, 3)
        ids, anchors, colours = [], [], []
        start = 0
        for name, n in zip(RIBBONS, counts, strict=True):
            if n:
                sid, adr, _ = self.ribbons[name]
                vert[adr:adr + 4 * n] = quads[4 * start:4 * (start + n)]
                ids.append(sid)
                anchors.append(a[start])
                colours.append(_RGBA[name])
            start += n
        parts = [_Geoms.skins(np.array(ids, np.int32), np.array(anchors).reshape(-1, 3),
                              np.array(colours).reshape(-1, 4))]
        for mesh, placed in meshes:
            if placed:
                pos, maps, rgba = (np.array(x) for x in zip(*placed, strict=True))
                parts.append(_Geoms.meshes(mesh, pos, maps, rgba))
        geoms = _Geoms.concat(parts)
        base = scene.ngeom
        if base + len(geoms) > scene.maxgeom:
            raise RenderError(f"scene has room for {scene.maxgeom} geoms, overlays need "
                              f"{len(geoms)} more than the model's {base}")
        _write_geoms(scene, base, geoms, self.skin_emission)
        scene.ngeom = base + len(geoms)
        return i

    def frame_overlays(self, i: int, px_per_m: float = math.inf):
        """What frame row ``i`` shows, as line segments per ribbon and mesh placements.

        Returns:
          ({ribbon: (a (n, 3), b (n, 3), width_px (n,))},
           [(disc mesh, [(pos, 3x3 map, rgba), ...]), (diamond mesh, [...])]):
          the paths so far and their tails to row i, the line of sight, the 95 %
          ellipses' outlines, fills and centre markers, and for a moment the latest
          measurement.
        """
        t = self.table
        segs: dict[str, list[list[np.ndarray]]] = {n: [[], [], []] for n in RIBBONS}

        def add(name, a, b, width_px):
            segs[name][0].append(a)
            segs[name][1].append(b)
            segs[name][2].append(np.full(len(a), width_px))

        for body, pts in self.paths.items():
            v, at = self.vertices[body], self.vertex_xyz[body]
            m = int(np.searchsorted(v, i, side="right"))  # vertices passed
            if m > 1:
                add(body, at[:m - 1], at[1:m], _LINE_PX[body])
            last = v[m - 1] if m else v[0]
            if last != i:
                add(body, pts[last][None], pts[i][None], _LINE_PX[body])
        z = _Z_PATH_M + 0.002
        hidden = "target_occluded" in t and t["target_occluded"][i] > 0.5
        add("line_of_sight_hidden" if hidden else "line_of_sight",
            np.array([[t["robot_x_m"][i], t["robot_y_m"][i], z]]),
            np.array([[t["target_x_m"][i], t["target_y_m"][i], z]]), 1.0 if hidden else 2.0)
        ring = self.capture_ring + (t["target_x_m"][i], t["target_y_m"][i], z)
        add("line_of_sight", ring[:-1], ring[1:], 2.0)  # the capture circle
        discs, diamonds = [], []  # (pos, 3x3 linear map, rgba) of each mesh drawn
        for body in ("robot", "target"):
            cx, cy, sa, sb, ang = self.ellipses[body][i]
            if not math.isfinite(cx):
                continue
            rgba = _RGBA[f"{body}_estimate"]
            perimeter_px = math.pi * (sa + sb) * min(px_per_m, 1e6)
            n_seg = min(max(round(perimeter_px / 8.0), ELLIPSE_MIN_SEGMENTS), ELLIPSE_SEGMENTS)
            rim = np.empty((n_seg + 1, 3))
            rim[:, :2] = overlay.ellipse_outlines(self.ellipses[body][i:i + 1], n_seg + 1)[0]
            rim[:, 2] = _Z_ELLIPSE_M
            ca, sn = math.cos(ang), math.sin(ang)
            add(f"{body}_estimate", rim[:-1], rim[1:], 2.0)
            # the fill lies on the floor, under the bodies, so it does not tint them
            stretch = np.array([[ca * sa, -sn * sb, 0.0], [sn * sa, ca * sb, 0.0],
                                [0.0, 0.0, 1.0]])
            discs.append(((cx, cy, _Z_FILL_M), stretch, _FILL_RGBA[body]))
            r_ = DIAMOND_RADIUS_M["estimate"]
            diamonds.append(((cx, cy, _Z_ELLIPSE_M), np.diag([r_, r_, 1.0]), rgba))
        # the relative ellipse (p_T - p_R, about the true robot + estimated offset): outline
        cx, cy, sa, sb, _ang = self.ellipses["relative"][i]
        if math.isfinite(cx):
            perimeter_px = math.pi * (sa + sb) * min(px_per_m, 1e6)
            n_seg = min(max(round(perimeter_px / 8.0), ELLIPSE_MIN_SEGMENTS), ELLIPSE_SEGMENTS)
            rim = np.empty((n_seg + 1, 3))
            rim[:, :2] = overlay.ellipse_outlines(self.ellipses["relative"][i:i + 1],
                                                  n_seg + 1)[0]
            rim[:, 2] = _Z_ELLIPSE_M
            add("relative", rim[:-1], rim[1:], 2.0)
        # dead reckoning's 3-dof region, as computed at the latest region row
        j = np.searchsorted(self.region_rows, i, side="right") - 1
        if j >= 0:
            rim = _resample_closed(self.regions[int(self.region_rows[j])], px_per_m)
            add("odometry", rim[:-1], rim[1:], 1.5)
        j = np.searchsorted(self.meas_rows, i, side="right") - 1
        if j >= 0 and i - self.meas_rows[j] < self.meas_persist:
            r = self.meas_rows[j]
            ok = t["gate_accepted"][r] != 0.0
            r_ = DIAMOND_RADIUS_M["measurement"]
            diamonds.append(((self.meas[r, 0], self.meas[r, 1], 0.06), np.diag([r_, r_, 1.0]),
                             _RGBA["accepted" if ok else "rejected"]))
        empty = np.zeros((0, 3))
        lines = {n: (np.concatenate(a), np.concatenate(b), np.concatenate(w)) if a else
                 (empty, empty, np.zeros(0)) for n, (a, b, w) in segs.items()}
        return lines, [(self.disc_mesh, discs), (self.diamond_mesh, diamonds)]

    def caption(self, i: int) -> tuple[str, str]:
        t = self.table
        top = (f"t = {t['t_s'][i]:6.2f} s   range {t['range_m'][i]:6.2f} m   "
               f"{self.result.scenario.name} [{self.label}]")
        cap = self.captured_at
        if cap is not None and t["t_s"][i] >= cap - 1e-9:
            status = f"captured at {cap:.2f} s"
        elif i == t["t_s"].size - 1:
            status = (f"run failed: {self.result.failure}" if self.result.failure else
                      f"end of run, not captured (min range {np.min(t['range_m']):.2f} m)")
        else:
            status = f"v {t['cmd_v_mps'][i]:+.2f} m/s w {t['cmd_omega_radps'][i]:+.2f} rad/s"
        if "slip_left" in t and math.isfinite(t["slip_left"][i]):
            status += f" | slip L{t['slip_left'][i]:+.2f} R{t['slip_right'][i]:+.2f}"
        if "sideslip_rad" in t and math.isfinite(t["sideslip_rad"][i]):
            skid = max(abs(t["skid_left_mps"][i]), abs(t["skid_right_mps"][i]))
            status += (f" | side slip {math.degrees(t['sideslip_rad'][i]):+.0f} deg,"
                       f" skid {skid:.2f} m/s")
        status += "".join(text for col, text in (
            ("guidance_mode", "   AVOIDING"), ("target_occluded", "   TARGET HIDDEN"),
            ("collided", "   COLLISION")) if col in t and t[col][i] > 0.5)
        return top, status


def _fill_gaps(points: np.ndarray) -> np.ndarray:
    """Rows with NaN take the previous finite row (the first finite one at the start)."""
    out = points.copy()
    ok = np.all(np.isfinite(out), axis=1)
    if not np.any(ok):
        return np.zeros_like(out)
    idx = np.where(ok, np.arange(len(out)), 0)
    np.maximum.accumulate(idx, out=idx)
    idx[: int(np.argmax(ok))] = int(np.argmax(ok))
    return out[idx]


@dataclass(frozen=True, slots=True)
class _Geoms:
    """User geoms as arrays, one row each: what ``mjv_initGeom`` takes, and ids."""

    type: np.ndarray    # (n,) int32 mjtGeom
    size: np.ndarray    # (n, 3)
    pos: np.ndarray     # (n, 3)
    mat: np.ndarray     # (n, 9) row-major
    rgba: np.ndarray    # (n, 4)
    dataid: np.ndarray  # (n,) int32: a mesh's 2 * id, else -1
    objid: np.ndarray   # (n,) int32: a skin's id, else -1

    FIELDS = ("type", "size", "pos", "mat", "rgba", "dataid", "objid")

    def __len__(self) -> int:
        return int(self.type.size)

    @staticmethod
    def concat(parts: list[_Geoms]) -> _Geoms:
        return _Geoms(*(np.concatenate([getattr(g, f) for g in parts]) for f in _Geoms.FIELDS))

    @staticmethod
    def skins(ids: np.ndarray, anchors: np.ndarray, rgba: np.ndarray) -> _Geoms:
        """mjGEOM_SKIN geoms drawing skins ``ids`` (their vertices are global, in the scene)."""
        n = len(ids)
        return _Geoms(np.full(n, _SKIN, np.int32), np.ones((n, 3)), anchors,
                      np.tile(np.eye(3).ravel(), (n, 1)), rgba, np.full(n, -1, np.int32),
                      np.asarray(ids, np.int32))

    @staticmethod
    def meshes(mesh: _MeshFrame, pos: np.ndarray, maps: np.ndarray, rgba: np.ndarray) -> _Geoms:
        """A model mesh drawn at pos[k] (n, 3) through the linear map maps[k] (n, 3, 3).

        A vertex v given to the mesh lands at pos + maps @ v: a unit disc becomes an
        ellipse, a unit diamond a marker. One draw call for the whole mesh.
        """
        n = len(pos)
        mat = maps @ mesh.rot
        place = pos + maps @ mesh.offset
        return _Geoms(np.full(n, _MESH, np.int32), np.ones((n, 3)), place, mat.reshape(n, 9),
                      rgba, np.full(n, mesh.dataid, np.int32), np.full(n, -1, np.int32))


def _write_geoms(scene: mujoco.MjvScene, start: int, g: _Geoms,
                 skin_emission: float = 1.0) -> None:
    """Write ``g`` into the scene's geoms from slot ``start`` on, as decor.

    Skins get ``skin_emission`` and no specular light (see :func:`_unlit_emission`).
    """
    for k in range(len(g)):
        geom = scene.geoms[start + k]
        mujoco.mjv_initGeom(geom, int(g.type[k]), g.size[k], g.pos[k], g.mat[k],
                            np.asarray(g.rgba[k], np.float32))
        geom.category = int(mujoco.mjtCatBit.mjCAT_DECOR)
        geom.objtype = int(mujoco.mjtObj.mjOBJ_SKIN if g.type[k] == _SKIN else
                           mujoco.mjtObj.mjOBJ_UNKNOWN)
        geom.objid = int(g.objid[k])
        geom.dataid = int(g.dataid[k])
        geom.segid = -1
        if g.type[k] == _SKIN:
            geom.emission, geom.specular = skin_emission, 0.0


def _unlit_emission(model: mujoco.MjModel) -> float:
    """The emission that shows a geom with zero normals in its own colour.

    With zero normals only emission and ambient light remain: colour = rgba *
    (emission + ambient), ambient being the headlight's and the lights' (0.25 in
    models/scene.xml). Ribbons drawn so look like the unlit lines they replace.
    """
    ambient = float(np.mean(model.vis.headlight.ambient)) if model.vis.headlight.active else 0.0
    for j in range(model.nlight):
        if model.light_active[j]:
            ambient += float(np.mean(model.light_ambient[j]))
    return max(0.0, 1.0 - ambient)


# ---- the video -------------------------------------------------------------------


def _frame_times(results: list[RunResult], fps: float) -> np.ndarray:
    end = max(float(r.table["t_s"][-1]) for r in results)
    n = int(math.ceil(end * fps - 1e-9)) + 1  # the last frame shows the end of the run
    return np.minimum(np.arange(n) / fps, end)


def frame_count(results: list[RunResult] | RunResult, fps: float = DEFAULT_FPS) -> int:
    """Frames :func:`write_video` makes: one per 1/fps of the longest run, t = 0 included."""
    results = [results] if isinstance(results, RunResult) else list(results)
    return int(_frame_times(results, fps).size)


class VideoRenderer:
    """Draws frames of one or more runs side by side (all panels the same size).

    Made once, then :meth:`frame` (an (H, W * n_panels, 3) uint8 image) for
    k in range(n_frames). :func:`write_video` is the usual entry point.
    """

    def __init__(self, results: list[RunResult], config: VideoConfig,
                 labels: list[str] | None = None):

        if not results:
            raise ValueError("a video needs at least one run")
        self.cfg = config
        self.times = _frame_times(results, config.fps)
        labels = labels or [r.backend for r in results]
        self._text = _Text(max(9.0, config.height / 34.0))
        self._band = band = 2 * self._text.height + 8  # the caption's height in pixels
        models: list[tuple] = []  # (scenario, compiled model): one model per scenario
        self.panels = []
        for r, label in zip(results, labels, strict=True):
            model = next((m for sc, m in models if sc == r.scenario), None)
            if model is None:
                model = render_model(r.scenario)
                models.append((r.scenario, model))
            self.panels.append(_Panel(r, model, config, self.times, label, caption_px=band))
        if len(self.panels) > 1:
            # side by side at one scale: every panel shows as much as the widest needs
            shared = np.max([p.framing["half_h"] for p in self.panels], axis=0)
            for p in self.panels:
                p.apply_scale(shared)
        # one renderer per panel: each keeps its overlays in its own scene
        self._renderers = [make_renderer(p.model, config.width, config.height)
                           for p in self.panels]
        for rd in self._renderers:
            self._set_flags(rd.scene)
        self._cam = mujoco.MjvCamera()
        self._opt = mujoco.MjvOption()

    @property
    def n_frames(self) -> int:
        return int(self.times.size)

    def renderer(self, panel: _Panel) -> mujoco.Renderer:
        return self._renderers[self.panels.index(panel)]

    def _set_flags(self, scene: mujoco.MjvScene) -> None:
        on = 1 if self.cfg.shadows else 0
        scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = on
        scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = on

    def prepare(self, panel: _Panel, k: int) -> int:
        """Pose, camera and overlays of frame k in the panel's scene; returns its row."""
        panel.set_state(k)
        rd = self.renderer(panel)
        rd.update_scene(panel.data, camera=panel.mjv_camera(k, self._cam),
                        scene_option=self._opt)
        self._set_flags(rd.scene)
        panel.tint_tyres(rd.scene, k)
        return panel.add_overlays(rd.scene, k)

    def panel_image(self, panel: _Panel, k: int) -> tuple[np.ndarray, int]:
        """Frame k of one panel without its caption, and the table row it shows."""
        i = self.prepare(panel, k)
        return self.renderer(panel).render(), i

    def _draw_caption(self, img: np.ndarray, panel: _Panel, i: int) -> None:
        band = self._band
        img[:band] >>= 2  # darken the caption band to a quarter
        top, status = panel.caption(i)
        pad = 6
        _blit(img, self._text.mask(top), pad, 3, (255, 255, 255))
        if status:
            _blit(img, self._text.mask(status), pad, 5 + self._text.height, (215, 215, 215))
        for who, u, v, rng in panel.offscreen_markers(panel.frame_of_row.get(i, 0)):
            self._draw_marker(img, who, u, v, rng)

    def _draw_marker(self, img: np.ndarray, who: str, u: int, v: int, range_m: float) -> None:
        """A body outside the frame: a disc in its colour at the edge, and its range."""
        rgb = tuple(int(255 * c) for c in _RGBA[who][:3])
        r = 7
        h, w = img.shape[:2]
        y0, y1, x0, x1 = max(v - r, 0), min(v + r + 1, h), max(u - r, 0), min(u + r + 1, w)
        yy, xx = np.mgrid[y0:y1, x0:x1]
        disc = (yy - v) ** 2 + (xx - u) ** 2 <= r * r
        img[y0:y1, x0:x1][disc] = rgb
        label = self._text.mask(f"{who} {range_m:.1f} m")
        lx = min(max(u - label.shape[1] // 2, 2), w - label.shape[1] - 2)
        ly = v + r + 2 if v < h // 2 else v - r - 2 - label.shape[0]
        _blit(img, label, lx, min(max(ly, 0), h - label.shape[0]), (255, 255, 255))

    def render_frame(self, k: int) -> tuple[list[np.ndarray], list[int]]:
        """The rendered panels of frame k (no captions yet) and their rows.

        Rendering needs the GL contexts, so it runs where they were made;
        :meth:`finish_frame` (captions, side by side) can run on another thread.
        """
        rendered = [self.panel_image(p, k) for p in self.panels]
        return [img for img, _ in rendered], [i for _, i in rendered]

    def finish_frame(self, imgs: list[np.ndarray], rows: list[int]) -> np.ndarray:
        """Captions on each panel, panels side by side: the (H, W * n, 3) frame."""
        for img, panel, i in zip(imgs, self.panels, rows, strict=True):
            self._draw_caption(img, panel, i)
        if len(imgs) == 1:
            return imgs[0]
        for img in imgs[1:]:
            img[:, :2] = 0  # a thin divider
        return np.concatenate(imgs, axis=1)

    def frame(self, k: int) -> np.ndarray:
        """Frame k, finished: an (H, W * n_panels, 3) uint8 image."""
        return self.finish_frame(*self.render_frame(k))

    def close(self) -> None:
        for rd in self._renderers:
            rd.close()
        self._renderers = []


class H264Writer:
    """An ffmpeg process (imageio-ffmpeg's binary) encoding raw RGB frames to H.264 MP4.

    Frames go down ffmpeg's stdin; its messages are kept and shown if it fails, it
    is killed (not waited for) when a video is abandoned, and the MP4 index is put
    first (``+faststart``) so a report can play the file while it loads.
    """

    def __init__(self, path: str | os.PathLike, width: int, height: int, config: VideoConfig):
        import subprocess
        import tempfile
        from fractions import Fraction

        import imageio_ffmpeg

        self.shape = (height, width, 3)
        fps = Fraction(config.fps).limit_denominator(1001)
        cmd = [imageio_ffmpeg.get_ffmpeg_exe(), "-hide_banner", "-loglevel", "error", "-y",
               "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{width}x{height}",
               "-r", str(fps), "-i", "pipe:0", "-an", "-c:v", "libx264", "-pix_fmt", "yuv420p",
               *config.ffmpeg_output_params(), "-movflags", "+faststart", "-f", "mp4",
               str(path)]
        self._log = tempfile.TemporaryFile()
        try:
            self._proc = subprocess.Popen(cmd, stdin=subprocess.PIPE,
                                          stdout=subprocess.DEVNULL, stderr=self._log,
                                          start_new_session=True)  # Ctrl-C is ours to handle
        except OSError as exc:
            self._log.close()
            raise RenderError(f"cannot start ffmpeg ({cmd[0]}): {exc}") from exc

    def _failure(self) -> str:
        self._log.seek(0)
        text = self._log.read().decode("utf-8", "replace").strip()
        return text[-2000:] or "no message"

    def write(self, frame: np.ndarray) -> None:
        """Send one (height, width, 3) uint8 frame (C-contiguous is written without a copy)."""
        if frame.shape != self.shape or frame.dtype != np.uint8:
            raise ValueError(f"frame is {frame.shape} {frame.dtype}, the video needs "
                             f"{self.shape} uint8")
        try:
            self._proc.stdin.write(np.ascontiguousarray(frame))
        except (BrokenPipeError, OSError) as exc:
            self._proc.wait()
            raise RenderError(f"ffmpeg stopped (exit {self._proc.returncode}): "
                              f"{self._failure()}") from exc

    def close(self, abort: bool = False) -> None:
        """Finish the file and wait for ffmpeg (abort: stop it, the file is left unfinished)."""
        try:
            if abort:
                self._proc.kill()
                self._proc.wait()
                return
            try:
                self._proc.stdin.close()
            except (BrokenPipeError, OSError):
                pass
            if self._proc.wait() != 0:
                raise RenderError(f"ffmpeg failed (exit {self._proc.returncode}): "
                                  f"{self._failure()}")
        finally:
            if self._proc.stdin and not self._proc.stdin.closed:
                try:
                    self._proc.stdin.close()
                except OSError:
                    pass
            self._log.close()


class _BackgroundWriter:
    """Feeds frames to an :class:`H264Writer` from a thread, a few frames behind.

    Writing a frame blocks until ffmpeg has read it, and ffmpeg reads the next frame
    only when it has encoded the last: written inline, rendering and encoding take
    turns. From a thread (the pipe write releases the GIL) the encoder works on frame
    k while frame k + 1 is rendered; ``finish`` (the captions) runs there too.
    """

    def __init__(self, writer: H264Writer, finish=None, depth: int = 4):
        import queue
        import threading

        self._writer = writer
        self._finish = finish
        self._queue: queue.Queue = queue.Queue(maxsize=depth)
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="video-encoder", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            frame = self._queue.get()
            if frame is None:
                return
            if self._error is None:
                try:
                    if self._finish is not None:
                        frame = self._finish(*frame)
                    self._writer.write(frame)
                except BaseException as exc:  # noqa: BLE001 - re-raised in the caller
                    self._error = exc

    def append(self, frame) -> None:
        """Queue a frame (or the arguments of ``finish``, which makes one on the thread)."""
        if self._error is not None:
            raise self._error
        self._queue.put(frame)

    def close(self, abort: bool = False) -> None:
        """Wait for every frame to be written and close the file (abort: drop the rest)."""
        if abort:
            self._error = self._error or RuntimeError("aborted")
        self._queue.put(None)
        self._thread.join()
        self._writer.close(abort=abort or self._error is not None)
        if self._error is not None and not abort:
            raise self._error


def write_video(results: list[RunResult] | RunResult, path: str | os.PathLike,
                config: VideoConfig | None = None, *, labels: list[str] | None = None,
                n_frames: int | None = None) -> VideoStats:
    """Render one run, or runs side by side (``[ideal, physics]``), to an H.264 MP4.

    Args:
      results: a finished run, or a list of them (one panel each, left to right).
      path: the ``.mp4`` to write; written to a temporary file and renamed.
      config: size (of one panel), fps, camera, shadows, progress bar.
      labels: panel labels in the caption; default the runs' backends.
      n_frames: render only the first n frames (benchmarks, tests).

    Returns:
      VideoStats (frames, size, wall time).

    Raises:
      RenderError: no GL context, or a size beyond the model's offscreen buffer.
      ValueError: a camera the model does not have.
    """
    import time

    from tqdm import tqdm

    config = config or VideoConfig()
    results = [results] if isinstance(results, RunResult) else list(results)
    from tracker.core import safe_io

    path = Path(path)
    tmp = safe_io.temp_name(path)  # exclusive, unpredictable: ffmpeg overwrites only it
    t0 = time.perf_counter()
    vr = VideoRenderer(results, config, labels)
    total = vr.n_frames if n_frames is None else min(n_frames, vr.n_frames)
    setup = time.perf_counter() - t0
    try:
        writer = _BackgroundWriter(
            H264Writer(tmp, config.width * len(results), config.height, config),
            finish=vr.finish_frame)
    except BaseException:
        vr.close()
        tmp.unlink(missing_ok=True)
        raise
    try:
        bar = tqdm(total=total, unit="frame", desc=f"video {path.name}",
                   disable=not config.progress, leave=False,
                   mininterval=0.2 if sys.stderr.isatty() else 10.0)
        with bar:
            # Frame k - 1 goes to the writer thread (captions, then the pipe) just
            # before frame k is rendered: mjr_render releases the GIL, so the thread's
            # numpy work overlaps rendering instead of holding up this thread's
            # Python between renders (0.5 ms a frame of GIL waits when handed over
            # right after rendering).
            pending = None
            for k in range(total):
                imgs, rows = [], []
                for panel in vr.panels:
                    rows.append(vr.prepare(panel, k))
                    if pending is not None:
                        writer.append(pending)
                        pending = None
                    imgs.append(vr.renderer(panel).render())
                pending = (imgs, rows)
                bar.update()
            if pending is not None:
                writer.append(pending)
        writer.close()
    except BaseException:
        writer.close(abort=True)
        tmp.unlink(missing_ok=True)
        raise
    finally:
        vr.close()
    os.chmod(tmp, safe_io.FILE_MODE)
    os.replace(tmp, path)
    wall = time.perf_counter() - t0
    return VideoStats(path=path, n_frames=total, width=config.width * len(results),
                      height=config.height, wall_time_s=wall, size_bytes=path.stat().st_size,
                      setup_time_s=setup)
