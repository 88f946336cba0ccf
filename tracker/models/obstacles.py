"""Obstacle geometry: shapes, the robot's footprint, clearance, occlusion, collision cones.

Pure functions of plain data (no world, no state), used alike by both worlds, the
guidance, the sensor and the report, so that the two worlds stay comparable.

Shapes are planar and live in the world frame (REP-103): a :class:`Disc` (a circular
pillar) or a :class:`Rect` (an oriented box: half-length along its own x axis, which
is turned ``theta_rad`` from world +x, half-width along its own y). Obstacles are
tall prisms on these shapes (in MuJoCo: a cylinder or a box standing on the floor).

The robot's **footprint** is read from ``models/robot.xml`` with the sizing rules
the physics world applies to it (:func:`footprint`): the chassis box, the two wheel
contact spheres (radius = wheel radius, centred on the hubs; in plan a disc) and the
casters, i.e. exactly the geoms that collide in MuJoCo. Its clearance to a shape is
the signed distance between the two sets (negative = overlapping, by the penetration
depth), minimised over its parts.

**Occlusion** is one test: the segment from the sensor (robot centre) to the target
centre crosses an obstacle's shape.

**Collision cone** (Chakravarthy & Ghose 1998; Belkhouche & Belkhouche): seen from a
point P, an obstacle grown by a radius g (the footprint's bounding radius plus a
safety margin) subtends an angular interval; a course (the direction of the robot's
velocity; the obstacles are static) inside it leads into the grown obstacle. For a
disc of radius R at range d the half-angle is asin((R + g) / d); for a box it is the
angular extent of the box's corners grown by g (the Minkowski sum of a convex
polygon and a disc is the convex hull of the discs on its corners). From inside the
grown shape the cone is the half-plane towards the obstacle.
"""

from __future__ import annotations

import functools
import math
import xml.etree.ElementTree as ET
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tracker.core.state import wrap_angle

#: The visual tyre's half-width (m); models/robot.xml's chassis keeps clear of it.
TYRE_HALF_WIDTH_M = 0.0125
#: Clearance between the chassis box side and the tyre (m), as the physics world builds it.
CHASSIS_TYRE_GAP_M = 0.01
#: Caster sphere radius (m) the physics world gives the casters.
CASTER_RADIUS_M = 0.02


@dataclass(frozen=True, slots=True)
class Disc:
    """A disc: centre (m, world or body frame) and radius (m, > 0)."""

    x_m: float
    y_m: float
    radius_m: float


@dataclass(frozen=True, slots=True)
class Rect:
    """An oriented rectangle: centre (m), half-sizes along its own x and y (m), yaw (rad)."""

    x_m: float
    y_m: float
    half_length_m: float
    half_width_m: float
    theta_rad: float = 0.0

    def corners(self) -> np.ndarray:
        """The four corners, counter-clockwise, shape (4, 2), metres."""
        c, s = math.cos(self.theta_rad), math.sin(self.theta_rad)
        hl, hw = self.half_length_m, self.half_width_m
        local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
        rot = np.array([[c, -s], [s, c]])
        return local @ rot.T + np.array([self.x_m, self.y_m])


Shape = Disc | Rect


def bounding_radius(shape: Shape) -> float:
    """Radius of the smallest circle about the shape's centre that holds it (m)."""
    if isinstance(shape, Disc):
        return shape.radius_m
    return math.hypot(shape.half_length_m, shape.half_width_m)


# ---- the footprint --------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Footprint:
    """The parts of a robot that collide, in its body frame (x forward, y left, m).

    Attributes:
      parts: the chassis box (a :class:`Rect`) and discs for the wheel contact spheres
        and the casters.
      bounding_radius_m: the largest distance of any part's point from the body origin
        (the radius the collision cone grows an obstacle by, before the margin).
    """

    parts: tuple[Shape, ...]
    bounding_radius_m: float


def chassis_half_width_m(box_half_width_m: float, wheelbase_m: float) -> float:
    """The chassis box's half-width in a robot of this wheelbase: it keeps clear of the tyres.

    The one sizing rule for the chassis, shared by the physics world's model builder
    and :func:`footprint`.
    """
    return min(box_half_width_m, 0.5 * wheelbase_m - TYRE_HALF_WIDTH_M - CHASSIS_TYRE_GAP_M)


def _floats(text: str | None, n: int) -> list[float]:
    values = [float(v) for v in (text or "").split()]
    return (values + [0.0] * n)[:n]


@functools.lru_cache(maxsize=64)
def footprint(wheel_radius_m: float, wheelbase_m: float,
              robot_xml: str | Path | None = None) -> Footprint:
    """The colliding parts of models/robot.xml, sized as the physics world sizes them.

    Args:
      wheel_radius_m: wheel (contact sphere) radius, m.
      wheelbase_m: distance between the wheel contact points, m.
      robot_xml: the robot model (MJCF) to read the chassis box and casters from; the
        bundled models/robot.xml by default.

    Returns:
      The footprint: the chassis box (half-sizes and x offset from the MJCF, the
      half-width by :func:`chassis_half_width_m`), wheel discs of ``wheel_radius_m`` at
      (0, +/- wheelbase/2) and caster discs at their MJCF x positions.
    """
    if robot_xml is None:
        from tracker import assets

        robot_xml = assets.models_dir() / "robot.xml"
    root = ET.parse(robot_xml).getroot()
    geoms = {g.get("name"): g for g in root.iter("geom")}
    box = geoms["chassis_box"]
    hx, hy, _ = _floats(box.get("size"), 3)
    bx, by, _ = _floats(box.get("pos"), 3)
    parts: list[Shape] = [Rect(bx, by, hx, chassis_half_width_m(hy, wheelbase_m), 0.0)]
    half_b = 0.5 * wheelbase_m
    parts += [Disc(0.0, half_b, wheel_radius_m), Disc(0.0, -half_b, wheel_radius_m)]
    for name in ("front_caster", "back_caster"):
        cx, _, _ = _floats(geoms[name].get("pos"), 3)
        parts.append(Disc(cx, 0.0, CASTER_RADIUS_M))
    radius = 0.0
    for p in parts:
        if isinstance(p, Disc):
            radius = max(radius, math.hypot(p.x_m, p.y_m) + p.radius_m)
        else:
            radius = max(radius, float(np.max(np.hypot(*p.corners().T))))
    return Footprint(parts=tuple(parts), bounding_radius_m=radius)


def shapes_from_config(obstacles: Iterable) -> tuple[Shape, ...]:
    """World shapes of ``[[obstacles]]`` tables (:class:`tracker.core.scenario.ObstacleConfig`)."""
    out: list[Shape] = []
    for ob in obstacles:
        if not getattr(ob, "enabled", True):
            continue
        if ob.shape == "circle":
            out.append(Disc(ob.x_m, ob.y_m, ob.radius_m))
        else:
            out.append(Rect(ob.x_m, ob.y_m, ob.half_length_m, ob.half_width_m, ob.theta_rad))
    return tuple(out)


# ---- distances (vectorised over poses) ------------------------------------------


def _to_local(rect_x, rect_y, rect_theta, px, py):
    """Points into a rectangle's frame; every argument broadcasts."""
    c, s = np.cos(rect_theta), np.sin(rect_theta)
    dx, dy = px - rect_x, py - rect_y
    return c * dx + s * dy, -s * dx + c * dy


def _rect_sdf_local(lx, ly, hl, hw):
    qx, qy = np.abs(lx) - hl, np.abs(ly) - hw
    outside = np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0))
    return outside + np.minimum(np.maximum(qx, qy), 0.0)


def signed_distance(shape: Shape, px, py) -> np.ndarray:
    """Signed distance (m) from points to a shape: > 0 outside, < 0 inside.

    Args:
      shape: a world shape.
      px, py: point coordinates (m), any broadcastable shapes.
    """
    px, py = np.asarray(px, float), np.asarray(py, float)
    if isinstance(shape, Disc):
        return np.hypot(px - shape.x_m, py - shape.y_m) - shape.radius_m
    lx, ly = _to_local(shape.x_m, shape.y_m, shape.theta_rad, px, py)
    return _rect_sdf_local(lx, ly, shape.half_length_m, shape.half_width_m)


def _part_in_world(part: Shape, x, y, theta):
    """A body-frame part's centre (and yaw) in the world, for poses (x, y, theta) arrays."""
    c, s = np.cos(theta), np.sin(theta)
    wx = x + c * part.x_m - s * part.y_m
    wy = y + s * part.x_m + c * part.y_m
    return wx, wy


def _rect_rect_distance(a_x, a_y, a_th, a_hl, a_hw, b: Rect) -> np.ndarray:
    """Signed distance between oriented rectangles A (arrays, one per pose) and B (fixed).

    Separated: the smallest distance of a corner of either to the other (exact for
    convex polygons). Overlapping: minus the penetration depth, which for convex
    polygons is the smallest overlap along the four edge normals (separating axes).
    """
    # Corners of A per pose, shape (n, 4, 2); corners of B, (4, 2).
    a_th = np.broadcast_to(a_th, np.shape(a_x))
    ca, sa = np.cos(a_th)[..., None], np.sin(a_th)[..., None]
    ux = np.array([1.0, -1.0, -1.0, 1.0]) * a_hl
    uy = np.array([1.0, 1.0, -1.0, -1.0]) * a_hw
    ax_c = a_x[..., None] + ca * ux - sa * uy
    ay_c = a_y[..., None] + sa * ux + ca * uy
    bc = b.corners()
    d_a_in_b = np.min(signed_distance(b, ax_c, ay_c), axis=-1)
    lx, ly = _to_local(a_x[..., None], a_y[..., None], a_th[..., None], bc[:, 0], bc[:, 1])
    d_b_in_a = np.min(_rect_sdf_local(lx, ly, a_hl, a_hw), axis=-1)
    separated = np.minimum(d_a_in_b, d_b_in_a)
    # Separating-axis test: the gap along each edge normal (negative = overlap).
    axes = [np.stack([np.cos(a_th), np.sin(a_th)], -1), np.stack([-np.sin(a_th), np.cos(a_th)], -1),
            np.broadcast_to([math.cos(b.theta_rad), math.sin(b.theta_rad)], (*np.shape(a_x), 2)),
            np.broadcast_to([-math.sin(b.theta_rad), math.cos(b.theta_rad)], (*np.shape(a_x), 2))]
    a_pts = np.stack([ax_c, ay_c], -1)  # (n, 4, 2)
    b_pts = np.broadcast_to(bc, (*np.shape(a_x), 4, 2))
    gaps = []
    for n in axes:
        pa = np.einsum("...kj,...j->...k", a_pts, n)
        pb = np.einsum("...kj,...j->...k", b_pts, n)
        gaps.append(np.maximum(pb.min(-1) - pa.max(-1), pa.min(-1) - pb.max(-1)))
    sat = np.max(np.stack(gaps, -1), axis=-1)
    return np.where(sat > 0.0, separated, sat)


def footprint_distance(fp: Footprint, x, y, theta, shape: Shape) -> np.ndarray:
    """Signed distance (m) from a footprint at poses (x, y, theta) to one world shape.

    Args:
      fp: the footprint (body frame).
      x, y, theta: poses (m, m, rad), arrays of one shape (or scalars).
      shape: an obstacle.

    Returns:
      An array of the poses' shape: the smallest signed distance over the footprint's
      parts (< 0: overlapping by that depth).
    """
    x, y, theta = (np.asarray(v, float) for v in (x, y, theta))
    best = np.full(np.broadcast(x, y, theta).shape, np.inf)
    for part in fp.parts:
        wx, wy = _part_in_world(part, x, y, theta)
        if isinstance(part, Disc):
            d = signed_distance(shape, wx, wy) - part.radius_m
        elif isinstance(shape, Disc):
            lx, ly = _to_local(wx, wy, theta + part.theta_rad, shape.x_m, shape.y_m)
            d = _rect_sdf_local(lx, ly, part.half_length_m, part.half_width_m) - shape.radius_m
        else:
            d = _rect_rect_distance(np.atleast_1d(wx), np.atleast_1d(wy),
                                    np.atleast_1d(theta + part.theta_rad),
                                    part.half_length_m, part.half_width_m, shape)
            d = d.reshape(best.shape)
        best = np.minimum(best, d)
    return best


def clearance(fp: Footprint, x, y, theta, shapes: Sequence[Shape]) -> np.ndarray:
    """Smallest signed distance (m) of a footprint at poses to any of ``shapes`` (inf: none)."""
    x, y, theta = (np.asarray(v, float) for v in (x, y, theta))
    best = np.full(np.broadcast(x, y, theta).shape, np.inf)
    for shape in shapes:
        best = np.minimum(best, footprint_distance(fp, x, y, theta, shape))
    return best


def may_touch(fp: Footprint, x: float, y: float, shapes: Sequence[Shape]) -> bool:
    """Cheap test: could the footprint at (x, y) touch any shape (bounding circles overlap)?"""
    r = fp.bounding_radius_m
    return any(math.hypot(x - s.x_m, y - s.y_m) <= r + bounding_radius(s) for s in shapes)


# ---- occlusion ------------------------------------------------------------------


def segment_blocked(shape: Shape, ax, ay, bx, by) -> np.ndarray:
    """Does the segment A -> B cross the shape (touching its boundary counts)?

    Args:
      shape: an obstacle.
      ax, ay, bx, by: segment ends (m), broadcastable arrays.

    Returns:
      A boolean array. Disc: the distance from the centre to the segment <= radius.
      Rect: the segment, in the box's frame, clipped by the two slabs |x| <= hl and
      |y| <= hw (Liang-Barsky) keeps a non-empty part.
    """
    ax, ay, bx, by = (np.asarray(v, float) for v in (ax, ay, bx, by))
    if isinstance(shape, Disc):
        dx, dy = bx - ax, by - ay
        a = dx * dx + dy * dy
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.where(a > 0, ((shape.x_m - ax) * dx + (shape.y_m - ay) * dy) / a, 0.0)
        s = np.clip(s, 0.0, 1.0)
        return np.hypot(ax + s * dx - shape.x_m, ay + s * dy - shape.y_m) <= shape.radius_m
    p0x, p0y = _to_local(shape.x_m, shape.y_m, shape.theta_rad, ax, ay)
    p1x, p1y = _to_local(shape.x_m, shape.y_m, shape.theta_rad, bx, by)
    lo = np.zeros(np.broadcast(p0x, p1x).shape)
    hi = np.ones_like(lo)
    ok = np.ones(lo.shape, bool)
    for p0, p1, h in ((p0x, p1x, shape.half_length_m), (p0y, p1y, shape.half_width_m)):
        d = p1 - p0
        parallel = np.abs(d) < 1e-15
        ok &= ~(parallel & (np.abs(p0) > h))
        with np.errstate(invalid="ignore", divide="ignore"):
            t0 = np.where(parallel, -np.inf, (-h - p0) / d)
            t1 = np.where(parallel, np.inf, (h - p0) / d)
        lo = np.maximum(lo, np.minimum(t0, t1))
        hi = np.minimum(hi, np.maximum(t0, t1))
    return ok & (lo <= hi)


def segment_hits(shape: Shape, ax: float, ay: float, bx: float, by: float) -> bool:
    """:func:`segment_blocked` for one segment, in plain floats (the sensor's per-call test)."""
    if isinstance(shape, Disc):
        dx, dy = bx - ax, by - ay
        a = dx * dx + dy * dy
        s = ((shape.x_m - ax) * dx + (shape.y_m - ay) * dy) / a if a > 0 else 0.0
        s = min(1.0, max(0.0, s))
        return math.hypot(ax + s * dx - shape.x_m, ay + s * dy - shape.y_m) <= shape.radius_m
    c, sn = math.cos(shape.theta_rad), math.sin(shape.theta_rad)
    lo, hi = 0.0, 1.0
    for p0, p1, h in (
            (c * (ax - shape.x_m) + sn * (ay - shape.y_m),
             c * (bx - shape.x_m) + sn * (by - shape.y_m), shape.half_length_m),
            (-sn * (ax - shape.x_m) + c * (ay - shape.y_m),
             -sn * (bx - shape.x_m) + c * (by - shape.y_m), shape.half_width_m)):
        d = p1 - p0
        if abs(d) < 1e-15:
            if abs(p0) > h:
                return False
            continue
        t0, t1 = (-h - p0) / d, (h - p0) / d
        lo, hi = max(lo, min(t0, t1)), min(hi, max(t0, t1))
    return lo <= hi


def point_distance(shape: Shape, px: float, py: float) -> float:
    """:func:`signed_distance` for one point, in plain floats."""
    if isinstance(shape, Disc):
        return math.hypot(px - shape.x_m, py - shape.y_m) - shape.radius_m
    c, s = math.cos(shape.theta_rad), math.sin(shape.theta_rad)
    dx, dy = px - shape.x_m, py - shape.y_m
    qx = abs(c * dx + s * dy) - shape.half_length_m
    qy = abs(-s * dx + c * dy) - shape.half_width_m
    return math.hypot(max(qx, 0.0), max(qy, 0.0)) + min(max(qx, qy), 0.0)


def line_of_sight_blocked(shapes: Sequence[Shape], ax, ay, bx, by) -> np.ndarray:
    """Is the segment A -> B blocked by any shape? (boolean array; False with no shapes)."""
    ax, ay, bx, by = (np.asarray(v, float) for v in (ax, ay, bx, by))
    out = np.zeros(np.broadcast(ax, ay, bx, by).shape, bool)
    for shape in shapes:
        out |= segment_blocked(shape, ax, ay, bx, by)
    return out


# ---- collision cones -------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Cone:
    """The directions from a point that lead into a grown obstacle.

    Attributes:
      lo_rad, hi_rad: the cone's right and left edges (rad, world, lo < hi, hi - lo
        <= pi), unwrapped around the direction to the obstacle.
      distance_m: distance from the point to the grown obstacle's boundary (m; <= 0 inside).
    """

    lo_rad: float
    hi_rad: float
    distance_m: float

    def contains(self, course_rad: float) -> bool:
        mid = 0.5 * (self.lo_rad + self.hi_rad)
        return abs(wrap_angle(course_rad - mid)) < 0.5 * (self.hi_rad - self.lo_rad)


def collision_cone(shape: Shape, grow_m: float, px: float, py: float) -> Cone:
    """The collision cone of ``shape`` grown by ``grow_m``, seen from (px, py).

    Args:
      shape: an obstacle (world).
      grow_m: footprint bounding radius plus safety margin (m, >= 0).
      px, py: the robot's position (m).
    """
    dist = point_distance(shape, px, py) - grow_m
    toward = math.atan2(shape.y_m - py, shape.x_m - px)
    if dist <= 0.0:
        # Inside the grown shape: every course with a component towards it is blocked.
        toward = _direction_to_nearest(shape, px, py)
        return Cone(toward - 0.5 * math.pi, toward + 0.5 * math.pi, dist)
    if isinstance(shape, Disc):
        d = math.hypot(shape.x_m - px, shape.y_m - py)
        half = math.asin(min(1.0, (shape.radius_m + grow_m) / d))
        return Cone(toward - half, toward + half, dist)
    lo, hi = math.inf, -math.inf
    for cx, cy in shape.corners():
        d = math.hypot(cx - px, cy - py)
        rel = wrap_angle(math.atan2(cy - py, cx - px) - toward)
        half = math.asin(min(1.0, grow_m / d)) if d > 0 else 0.5 * math.pi
        lo, hi = min(lo, rel - half), max(hi, rel + half)
    return Cone(toward + lo, toward + hi, dist)


def _direction_to_nearest(shape: Shape, px: float, py: float) -> float:
    """Direction (rad) from P to the nearest point of the shape (to its centre if inside)."""
    if isinstance(shape, Rect):
        lx, ly = _to_local(shape.x_m, shape.y_m, shape.theta_rad, px, py)
        qx = float(np.clip(lx, -shape.half_length_m, shape.half_length_m))
        qy = float(np.clip(ly, -shape.half_width_m, shape.half_width_m))
        if (qx, qy) != (float(lx), float(ly)):
            c, s = math.cos(shape.theta_rad), math.sin(shape.theta_rad)
            nx = shape.x_m + c * qx - s * qy
            ny = shape.y_m + s * qx + c * qy
            return math.atan2(ny - py, nx - px)
    if (shape.x_m, shape.y_m) == (px, py):
        return 0.0
    return math.atan2(shape.y_m - py, shape.x_m - px)


def blocked_interval(course_rad: float, cones: Sequence[Cone]) -> tuple[float, float] | None:
    """The union of overlapping cones that holds ``course_rad``, relative to it.

    Returns:
      (lo, hi) in radians relative to the course (lo < 0 < hi): turning by ``hi``
      (left) or ``lo`` (right) reaches the nearest free direction on that side; None
      when the course is in no cone. Cones that overlap the growing interval are merged
      in, so the edge found is free of every cone given (unless they close the circle,
      when the interval is wider than 2 pi).
    """
    rel = []
    for c in cones:
        mid = wrap_angle(0.5 * (c.lo_rad + c.hi_rad) - course_rad)
        half = 0.5 * (c.hi_rad - c.lo_rad)
        rel.append((mid - half, mid + half))
    inside = [iv for iv in rel if iv[0] < 0.0 < iv[1]]
    if not inside:
        return None
    lo, hi = min(iv[0] for iv in inside), max(iv[1] for iv in inside)
    grown = True
    while grown and hi - lo < 2.0 * math.pi:
        grown = False
        for a, b in rel:
            for shift in (-2.0 * math.pi, 0.0, 2.0 * math.pi):
                a2, b2 = a + shift, b + shift
                if a2 <= hi and b2 >= lo and (a2 < lo or b2 > hi):
                    lo, hi = min(lo, a2), max(hi, b2)
                    grown = True
    return lo, hi
