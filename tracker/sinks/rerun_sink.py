"""Rerun recordings of finished runs (``--rrd``): every signal of a run, scrubbable in time.

The only module that imports ``rerun``. It reads a finished
:class:`tracker.core.run_data.RunResult` and writes an ``.rrd`` file headless (no viewer is
spawned); it cannot change the run. Open a recording with ``rerun run.rrd`` (the
viewer comes with ``pip install rerun-sdk``).

Layout, under one root per world (``/ideal``, ``/physics``; ``compare`` logs both
into one recording)::

    ROOT/scenario                      the resolved scenario (TOML text)
    ROOT/metrics                       metrics.json (text)
    ROOT/world/robot                   true pose (Transform3D), body box and heading arrow
    ROOT/world/target                  true pose of the target, likewise
    ROOT/world/robot_estimate          the EKF's robot pose (Transform3D), outline box
    ROOT/world/target_estimate         the EKF's target position (point)
    ROOT/world/odometry                dead reckoning alone (point)
    ROOT/world/paths/<body>            paths so far (line strips), body as above
    ROOT/world/ellipses/robot|target   95 % error ellipses of the estimates (line strips)
    ROOT/world/ellipses/relative       95 % ellipse of p_T - p_R (joint covariance with its
                                       cross terms), about the true robot + estimated offset
    ROOT/world/regions/odometry        dead reckoning's 3-dof 95 % region seen from above:
                                       an ellipse, or the curved outline of the exponential
                                       map with odometry.uncertainty = "se2"
    ROOT/world/line_of_sight           robot -> target (line strip; grey while an
                                       obstacle hides the target)
    ROOT/world/obstacles               [[obstacles]]: cylinders and boxes, static
    ROOT/world/collisions              where the robot (target) first touched one
    ROOT/world/measurements            where each range/bearing reading puts the target
    ROOT/world/floor                   the floor (a flat box around everything the run
                                       touched), and in the physics world
    ROOT/world/patches/<i>             each friction patch (ice light blue, carpet brown,
                                       as in the video)
    ROOT/signals/...                   scalars: range, NEES and NIS with their 95 %
                                       bounds, position errors, commands, wheel speeds,
                                       gyro, for physics runs slip, skid (sideways
                                       contact speeds, side-slip angle) and torques,
                                       and obstacles/ (clearances, target hidden,
                                       avoiding, collided)

Timelines: ``step`` (control step, the table's row) and ``sim_time`` (seconds).
Quaternions are converted here from yaw to rerun's ``xyzw``.
"""

from __future__ import annotations

import json
import os
import uuid
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from tracker.core import safe_io
from tracker.core import scenario as scenario_mod
from tracker.core.run_data import RunResult
from tracker.estimation.consistency import nees_bounds
from tracker.sinks import overlay

try:
    import rerun as rr
    import rerun.blueprint as rrb
except ImportError as exc:  # pragma: no cover - rerun-sdk is a declared dependency
    raise ImportError("--rrd needs rerun-sdk: pip install rerun-sdk") from exc

APPLICATION_ID = "tracker"
#: Longest wait (s) for rerun to encode a recording in memory before giving up.
RECORDING_FLUSH_TIMEOUT_S = 120.0
TIMELINES = ("step", "sim_time")

#: Most times a growing path is re-logged, and most points it keeps (bounded file size).
PATH_MAX_UPDATES = 250
PATH_MAX_POINTS = 600

# Chassis half-sizes for the drawn body, as in models/robot.xml for the default
# 0.3 m wheelbase; scaled with the scenario's wheelbase.
_CHASSIS_HALF_M = np.array([0.15, 0.12, 0.025])
_DEFAULT_WHEELBASE_M = 0.3

COLORS = {
    "robot": (40, 90, 220),
    "target": (225, 75, 40),
    "robot_estimate": (120, 170, 255),
    "target_estimate": (255, 165, 120),
    "odometry": (120, 120, 120),
    "relative": (123, 50, 148),
    "line_of_sight": (30, 160, 60),
    "line_of_sight_hidden": (115, 115, 115),
    "obstacle": (140, 133, 122),
    "collision": (214, 39, 40),
    "accepted": (30, 160, 60),
    "rejected": (200, 40, 200),
    "bound": (150, 150, 150),
}

#: World entities under ROOT/world (for tests and for ``tracker compare``'s blueprint).
WORLD_ENTITIES = (
    "robot", "target", "robot_estimate", "target_estimate", "odometry",
    "paths/robot", "paths/target", "paths/robot_estimate", "paths/target_estimate",
    "paths/odometry", "ellipses/robot", "ellipses/target", "ellipses/relative",
    "regions/odometry", "line_of_sight", "measurements",
)
#: Logged only when the scenario has obstacles.
OBSTACLE_ENTITIES = ("obstacles", "collisions")

# Signal groups: group -> [(leaf, column or None for computed)]; one time-series view each.
_SIGNALS = {
    "range": [("true", "range_m"), ("measured", "meas_range_m")],
    "nees_robot": [("value", "nees_robot")],
    "nees_target": [("value", "nees_target")],
    "nis": [("value", "nis")],
    "position_error": [("robot_estimate_m", None), ("target_estimate_m", None),
                       ("odometry_m", None)],
    "command": [("v_mps", "cmd_v_mps"), ("omega_radps", "cmd_omega_radps")],
    "wheel_speed": [("left_radps", "wheel_speed_left_radps"),
                    ("right_radps", "wheel_speed_right_radps"),
                    ("cmd_left_radps", "cmd_wheel_left_radps"),
                    ("cmd_right_radps", "cmd_wheel_right_radps")],
    "gyro": [("z_radps", "gyro_z_radps")],
    "bearing": [("los_rad", "los_rad"), ("measured_rad", "meas_bearing_rad")],
    "slip": [("left", "slip_left"), ("right", "slip_right")],
    "skid": [("left_mps", "skid_left_mps"), ("right_mps", "skid_right_mps"),
             ("sideslip_rad", "sideslip_rad")],
    "torque": [("left_Nm", "torque_left_Nm"), ("right_Nm", "torque_right_Nm")],
    "obstacles": [("robot_clearance_m", "clearance_m"),
                  ("target_clearance_m", "target_clearance_m"),
                  ("target_hidden", "target_occluded"), ("avoiding", "guidance_mode"),
                  ("collided", "collided")],
}


#: Signal groups only physics runs have.
PHYSICS_SIGNALS = ("slip", "skid", "torque")
#: Colours of the world geometry: the floor, and patches as the video draws them
#: (models/scene.xml's ice_sheet and carpet_pile materials).
FLOOR_RGB = (150, 150, 146)
ICE_RGB = (140, 204, 255)
CARPET_RGB = (140, 77, 51)
#: How far the floor box reaches beyond everything the run touched, m.
FLOOR_MARGIN_M = 3.0


def _target_state_dim(result: RunResult) -> int:
    return result.scenario.estimation.target_state_dim


def _yaw_quaternions_xyzw(theta_rad: np.ndarray) -> np.ndarray:
    """(n, 4) rerun xyzw quaternions of rotations by theta about +z."""
    h = 0.5 * np.asarray(theta_rad, dtype=float)
    z = np.zeros_like(h)
    return np.stack([z, z, np.sin(h), np.cos(h)], axis=-1)


def _xyz(x: np.ndarray, y: np.ndarray, z: float) -> np.ndarray:
    return np.stack([x, y, np.full_like(x, z)], axis=-1)


class _Logger:
    """Logs one world's run under one root of a recording stream."""

    def __init__(self, rec: rr.RecordingStream, root: str, result: RunResult):
        self.rec, self.root, self.result = rec, root.strip("/"), result
        self.t = result.table
        self.n = self.t["t_s"].size
        self.sim_time = np.asarray(self.t["t_s"], dtype=float)
        self.z_m = result.scenario.robot.wheel_radius_m

    def path(self, leaf: str) -> str:
        return f"/{self.root}/{leaf}"

    def indexes(self, rows: np.ndarray) -> list:
        return [rr.TimeColumn("step", sequence=rows.astype(np.int64)),
                rr.TimeColumn("sim_time", duration=self.sim_time[rows])]

    def send(self, leaf: str, rows: np.ndarray, columns) -> None:
        if rows.size:
            self.rec.send_columns(self.path(leaf), indexes=self.indexes(rows), columns=columns)

    # -- static --------------------------------------------------------------------

    def log_static(self) -> None:
        rec, sc = self.rec, self.result.scenario
        rec.log(self.path("world"), rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log(self.path("scenario"), rr.TextDocument(scenario_mod.dumps(sc),
                                                       media_type="text/plain"), static=True)
        metrics = json.dumps(self.result.metrics, indent=2,
                             default=lambda v: v.item() if hasattr(v, "item") else str(v))
        rec.log(self.path("metrics"), rr.TextDocument(metrics, media_type="text/plain"),
                static=True)
        half = _CHASSIS_HALF_M * (sc.robot.wheelbase_m / _DEFAULT_WHEELBASE_M)
        for body in ("robot", "target"):
            rec.log(self.path(f"world/{body}/body"),
                    rr.Boxes3D(half_sizes=[half], colors=[COLORS[body]],
                               fill_mode=rr.components.FillMode.Solid, labels=[body]),
                    static=True)
            rec.log(self.path(f"world/{body}/heading"),
                    rr.Arrows3D(origins=[[0, 0, half[2]]], vectors=[[1.5 * half[0], 0, 0]],
                                colors=[(240, 240, 240)]), static=True)
        self.log_geometry()
        self.log_obstacles()
        rec.log(self.path("world/robot_estimate/body"),
                rr.Boxes3D(half_sizes=[half], colors=[COLORS["robot_estimate"]],
                           fill_mode=rr.components.FillMode.MajorWireframe), static=True)
        rec.log(self.path("world/robot_estimate/heading"),
                rr.Arrows3D(origins=[[0, 0, 0]], vectors=[[1.5 * half[0], 0, 0]],
                            colors=[COLORS["robot_estimate"]]), static=True)

    def log_geometry(self) -> None:
        """The floor and the friction patches as static boxes under ROOT/world/.

        Patches exist only in the physics world: the ideal world drives on one floor.
        """
        from tracker.sinks import plotting

        sc, physics = self.result.scenario, "slip_left" in self.t
        patches = plotting.patches_in(sc, self.result.backend)
        t, rec = self.t, self.rec
        x0, x1, y0, y1 = plotting.track_bounds(t)
        m = FLOOR_MARGIN_M
        floor = f"floor, mu = {sc.physics.floor_friction:g}" if physics else "floor"
        rec.log(self.path("world/floor"), rr.Boxes3D(
            centers=[[0.5 * (x0 + x1), 0.5 * (y0 + y1), -0.001]],
            half_sizes=[[0.5 * (x1 - x0) + m, 0.5 * (y1 - y0) + m, 0.001]], colors=[FLOOR_RGB],
            fill_mode=rr.components.FillMode.Solid, labels=[floor]), static=True)
        for i, p in enumerate(patches):
            px0, px1, py0, py1 = plotting.clip_box((p.x_min_m, p.x_max_m, p.y_min_m, p.y_max_m),
                                                   (x0 - m, x1 + m, y0 - m, y1 + m))
            if px0 >= px1 or py0 >= py1:
                continue  # nowhere near the run
            rgb = ICE_RGB if p.friction < sc.physics.floor_friction else CARPET_RGB
            rec.log(self.path(f"world/patches/{i}"), rr.Boxes3D(
                centers=[[0.5 * (px0 + px1), 0.5 * (py0 + py1), 0.001]],
                half_sizes=[[0.5 * (px1 - px0), 0.5 * (py1 - py0), 0.001]], colors=[rgb],
                fill_mode=rr.components.FillMode.Solid, labels=[f"mu = {p.friction:g}"]),
                static=True)

    def log_obstacles(self) -> None:
        """The scenario's obstacles as the prisms they are (static)."""
        from tracker.models import obstacles as geometry
        from tracker.worlds.backend import OBSTACLE_HEIGHT_M

        shapes = geometry.shapes_from_config(self.result.scenario.obstacles)
        half_z = 0.5 * OBSTACLE_HEIGHT_M
        discs = [s for s in shapes if isinstance(s, geometry.Disc)]
        boxes = [s for s in shapes if isinstance(s, geometry.Rect)]
        if discs:
            self.rec.log(self.path("world/obstacles/circles"), rr.Cylinders3D(
                lengths=[OBSTACLE_HEIGHT_M] * len(discs), radii=[d.radius_m for d in discs],
                centers=[[d.x_m, d.y_m, half_z] for d in discs],
                colors=[COLORS["obstacle"]] * len(discs),
                fill_mode=rr.components.FillMode.Solid), static=True)
        if boxes:
            self.rec.log(self.path("world/obstacles/boxes"), rr.Boxes3D(
                half_sizes=[[b.half_length_m, b.half_width_m, half_z] for b in boxes],
                centers=[[b.x_m, b.y_m, half_z] for b in boxes],
                quaternions=_yaw_quaternions_xyzw(np.array([b.theta_rad for b in boxes])),
                colors=[COLORS["obstacle"]] * len(boxes),
                fill_mode=rr.components.FillMode.Solid), static=True)

    def log_collisions(self) -> None:
        t = self.t
        for who, col in (("robot", "collided"), ("target", "target_collided")):
            flags = np.nan_to_num(t[col]) > 0.5 if col in t else np.zeros(0, bool)
            if not flags.any():
                continue
            i = int(np.flatnonzero(flags)[0])
            self.send(f"world/collisions/{who}", np.array([i]), rr.Points3D.columns(
                positions=_xyz(t[f"{who}_x_m"][i:i + 1], t[f"{who}_y_m"][i:i + 1],
                               3 * self.z_m),
                colors=[COLORS["collision"]], radii=[0.15]))

    # -- world -----------------------------------------------------------------------

    def log_world(self) -> None:
        t, z, allrows = self.t, self.z_m, np.arange(self.n)
        poses = {
            "robot": ("robot_x_m", "robot_y_m", "robot_theta_rad"),
            "target": ("target_x_m", "target_y_m", "target_theta_rad"),
            "robot_estimate": ("est_robot_x_m", "est_robot_y_m", "est_robot_theta_rad"),
        }
        for body, (cx, cy, cth) in poses.items():
            ok = np.isfinite(t[cx]) & np.isfinite(t[cy]) & np.isfinite(t[cth])
            rows = allrows[ok]
            self.send(f"world/{body}", rows, rr.Transform3D.columns(
                translation=_xyz(t[cx][ok], t[cy][ok], z),
                quaternion=_yaw_quaternions_xyzw(t[cth][ok])))
        points = {
            "target_estimate": ("est_target_x_m", "est_target_y_m"),
            "odometry": ("odo_x_m", "odo_y_m"),
        }
        for body, (cx, cy) in points.items():
            ok = np.isfinite(t[cx]) & np.isfinite(t[cy])
            self.send(f"world/{body}", allrows[ok], rr.Points3D.columns(
                positions=_xyz(t[cx][ok], t[cy][ok], 2 * z),
                colors=np.tile(COLORS[body], (int(ok.sum()), 1)),
                radii=np.full(int(ok.sum()), 0.06)))
        self.log_paths()
        self.log_ellipses()
        # line of sight
        strips = np.stack([_xyz(t["robot_x_m"], t["robot_y_m"], z),
                           _xyz(t["target_x_m"], t["target_y_m"], z)], axis=1)
        hidden = (np.nan_to_num(t["target_occluded"]) > 0.5 if "target_occluded" in t
                  else np.zeros(self.n, bool))
        colors = np.where(hidden[:, None], COLORS["line_of_sight_hidden"],
                          COLORS["line_of_sight"])
        self.send("world/line_of_sight", allrows, rr.LineStrips3D.columns(
            strips=list(strips), colors=colors, radii=np.full(self.n, 0.01)))
        self.log_collisions()
        # measurements
        pts = overlay.measured_points(t, self.result.scenario.sensor.bearing_frame)
        ok = np.all(np.isfinite(pts), axis=1)
        if np.any(ok):
            accepted = t["gate_accepted"][ok]
            colors = np.where((accepted == 0.0)[:, None], COLORS["rejected"], COLORS["accepted"])
            self.send("world/measurements", allrows[ok], rr.Points3D.columns(
                positions=_xyz(pts[ok, 0], pts[ok, 1], z), colors=colors,
                radii=np.full(int(ok.sum()), 0.08)))

    def log_paths(self) -> None:
        t, z = self.t, self.z_m
        bodies = {
            "robot": ("robot_x_m", "robot_y_m"), "target": ("target_x_m", "target_y_m"),
            "robot_estimate": ("est_robot_x_m", "est_robot_y_m"),
            "target_estimate": ("est_target_x_m", "est_target_y_m"),
            "odometry": ("odo_x_m", "odo_y_m"),
        }
        stops = overlay.path_stops(self.n, PATH_MAX_UPDATES)
        keep = overlay.decimate(self.n, PATH_MAX_POINTS)
        for body, (cx, cy) in bodies.items():
            xyz = _xyz(t[cx], t[cy], 0.5 * z)
            strips, rows = [], []
            for s in stops:
                idx = keep[keep < s]
                strip = np.concatenate([xyz[idx], xyz[s:s + 1]])
                strip = strip[np.all(np.isfinite(strip), axis=1)]
                if len(strip) >= 1:
                    strips.append(strip)
                    rows.append(s)
            if rows:
                k = len(rows)
                self.send(f"world/paths/{body}", np.asarray(rows), rr.LineStrips3D.columns(
                    strips=strips, colors=np.tile(COLORS[body], (k, 1)),
                    radii=np.full(k, 0.015)))

    def log_ellipses(self) -> None:
        """95 % ellipses of the robot and target estimates and of the relative vector
        (about the true robot plus the estimated offset), every row; dead reckoning's
        3-dof region (ellipse, or the curved outline for ``se2``) every
        ``overlay.REGION_EVERY_S``."""
        colors = {"robot": COLORS["robot_estimate"], "target": COLORS["target_estimate"],
                  "relative": COLORS["relative"]}
        for body, color in colors.items():
            axes = overlay.ellipse_axes(self.t, body)
            ok = np.all(np.isfinite(axes), axis=1)
            if not np.any(ok):
                continue
            xy = overlay.ellipse_outlines(axes[ok])
            xyz = np.concatenate([xy, np.full(xy.shape[:2] + (1,), 0.6 * self.z_m)], axis=-1)
            k = int(ok.sum())
            self.send(f"world/ellipses/{body}", np.arange(self.n)[ok], rr.LineStrips3D.columns(
                strips=list(xyz), colors=np.tile(color, (k, 1)), radii=np.full(k, 0.01)))
        regions = overlay.dead_reckoning_outlines(
            self.t, self.result.scenario.odometry.uncertainty, overlay.region_rows(self.t))
        if regions:
            rows = np.array(sorted(regions))
            strips = [_xyz(regions[r][:, 0], regions[r][:, 1], 0.55 * self.z_m) for r in rows]
            self.send("world/regions/odometry", rows, rr.LineStrips3D.columns(
                strips=strips, colors=np.tile(COLORS["odometry"], (len(rows), 1)),
                radii=np.full(len(rows), 0.01)))

    # -- signals -----------------------------------------------------------------------

    def scalar(self, group: str, leaf: str, values: np.ndarray, color=None) -> None:
        """One time series at ROOT/signals/GROUP/LEAF (rows with NaN are left out)."""
        values = np.asarray(values, dtype=float)
        ok = np.isfinite(values)
        if not np.any(ok):
            return
        entity = f"signals/{group}/{leaf}"
        self.send(entity, np.arange(self.n)[ok], rr.Scalars.columns(scalars=values[ok]))
        style = {"names": f"{self.root} {leaf}"}
        if color is not None:
            style["colors"] = [color]
        self.rec.log(self.path(entity), rr.SeriesLines(**style), static=True)

    def log_signals(self) -> None:
        t = self.t
        errors = {
            "robot_estimate_m": np.hypot(t["est_robot_x_m"] - t["robot_x_m"],
                                         t["est_robot_y_m"] - t["robot_y_m"]),
            "target_estimate_m": np.hypot(t["est_target_x_m"] - t["target_x_m"],
                                          t["est_target_y_m"] - t["target_y_m"]),
            "odometry_m": np.hypot(t["odo_x_m"] - t["robot_x_m"], t["odo_y_m"] - t["robot_y_m"]),
        }
        for group, leaves in _SIGNALS.items():
            for leaf, col in leaves:
                if col is None:
                    values = errors[leaf]
                elif col in t:
                    values = t[col]
                else:
                    continue
                self.scalar(group, leaf, values)
        dims = {"nees_robot": 3, "nees_target": _target_state_dim(self.result), "nis": 2}
        for group, dim in dims.items():
            col = group
            if col not in t or not np.any(np.isfinite(t[col])):
                continue
            lo, hi = nees_bounds(dim)
            rows = np.isfinite(t[col])
            for leaf, value in (("lower_95", lo), ("upper_95", hi)):
                self.scalar(group, leaf, np.where(rows, value, np.nan), color=COLORS["bound"])


def blueprint(roots: list[str], physics_roots: list[str] | None = None) -> rrb.Blueprint:
    """The default layout: a 3D view per world, and a tab of time series per signal group."""
    physics_roots = physics_roots or []
    views_3d = [rrb.Spatial3DView(origin=f"/{r}/world", name=f"{r} world") for r in roots]
    tabs = []
    for group in _SIGNALS:
        owners = physics_roots if group in PHYSICS_SIGNALS else roots
        if not owners:
            continue
        tabs.append(rrb.TimeSeriesView(origin="/", name=group,
                                       contents=[f"/{r}/signals/{group}/**" for r in owners]))
    return rrb.Blueprint(
        rrb.Vertical(rrb.Horizontal(*views_3d), rrb.Tabs(*tabs), row_shares=[3, 2]),
        collapse_panels=False)


def write_recording(results: Mapping[str, RunResult], path: str | os.PathLike, *,
                    recording_name: str | None = None) -> Path:
    """Log one or more finished runs into one ``.rrd`` file, each under its own root.

    Args:
      results: root name -> run, e.g. ``{"ideal": a, "physics": b}`` for a comparison
        (roots must be distinct, simple entity names).
      path: the ``.rrd`` file to write (its directory must exist). The recording is
        encoded in memory and written by :mod:`tracker.core.safe_io` (temporary file,
        rename), so a full disk is an OSError here and leaves no half file; rerun's
        own file writer (a thread that can fail on its own) is not used.
      recording_name: shown by the viewer; defaults to the scenario names.

    Returns:
      The path written.

    Raises:
      ValueError: no results, or a root that is not a simple name.
    """
    if not results:
        raise ValueError("write_recording needs at least one run")
    for root in results:
        if not root or "/" in root or root.strip() != root:
            raise ValueError(f"root {root!r} must be a simple entity name such as 'ideal'")
    path = Path(path)
    roots = list(results)
    physics_roots = [r for r, res in results.items() if "slip_left" in res.table]
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=uuid.uuid4(), send_properties=True)
    try:
        stream = rec.binary_stream()
        rec.send_blueprint(blueprint(roots, physics_roots), make_active=False, make_default=True)
        names = sorted({res.scenario.name for res in results.values()})
        rec.send_recording_name(recording_name or f"{', '.join(names)} [{', '.join(roots)}]")
        for root, result in results.items():
            log = _Logger(rec, root, result)
            log.log_static()
            log.log_world()
            log.log_signals()
        data = stream.read(flush=True, flush_timeout_sec=RECORDING_FLUSH_TIMEOUT_S) or b""
    finally:
        rec.disconnect()
    data += stream.read(flush=False) or b""
    safe_io.write_bytes(path, data)
    return path


def write_run_recording(result: RunResult, path: str | os.PathLike) -> Path:
    """One run's recording, under the root named for its backend (``/ideal`` or ``/physics``)."""
    return write_recording({result.backend: result}, path)
