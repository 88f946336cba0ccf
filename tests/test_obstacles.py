"""Obstacle geometry against hand-worked cases: footprint-shape distance, occlusion, cones.

The footprint of the default robot (wheel radius 0.05 m, wheelbase 0.3 m): chassis box
half-sizes 0.15 x 0.12 m about the axle, wheel discs of radius 0.05 m at (0, +/-0.15),
caster discs of 0.02 m at (+/-0.12, 0). Its bounding radius is 0.15 + 0.05 = 0.2 m.
"""

import math

import numpy as np
import pytest

from tracker.models import obstacles as ob
from tracker.models.obstacles import Disc, Rect

FP = ob.footprint(0.05, 0.3)


def test_footprint_from_the_model():
    box, left, right, front, back = FP.parts
    assert box == Rect(0.0, 0.0, 0.15, 0.12, 0.0)
    assert (left, right) == (Disc(0.0, 0.15, 0.05), Disc(0.0, -0.15, 0.05))
    assert (front, back) == (Disc(0.12, 0.0, 0.02), Disc(-0.12, 0.0, 0.02))
    assert FP.bounding_radius_m == pytest.approx(0.2)
    # A narrow robot: the chassis keeps 0.0225 m clear of the wheel centre plane.
    narrow = ob.footprint(0.05, 0.2)
    assert narrow.parts[0].half_width_m == pytest.approx(0.1 - 0.0125 - 0.01)


def test_footprint_matches_the_compiled_mujoco_model():
    mujoco = pytest.importorskip("mujoco")
    from tracker.core import scenario
    from tracker.worlds import physics

    sc = scenario.from_dict({"robot": {"wheel_radius_m": 0.06, "wheelbase_m": 0.26}})
    model = physics.compile_model(sc)
    fp = ob.footprint(0.06, 0.26)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)

    def geom(name):
        i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "robot_" + name)
        return model.geom_size[i], data.geom_xpos[i] - data.xpos[model.geom_bodyid[i]]

    chassis_pos = data.xpos[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "robot_chassis")]
    size, _ = geom("chassis_box")
    assert (fp.parts[0].half_length_m, fp.parts[0].half_width_m) == pytest.approx(size[:2])
    for part, name in ((fp.parts[1], "left_tyre_contact"), (fp.parts[2], "right_tyre_contact"),
                       (fp.parts[3], "front_caster"), (fp.parts[4], "back_caster")):
        i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "robot_" + name)
        assert part.radius_m == pytest.approx(model.geom_size[i, 0])
        rel = data.geom_xpos[i] - chassis_pos  # robot starts at the origin, heading 0
        assert (part.x_m, part.y_m) == pytest.approx(rel[:2], abs=1e-12)


@pytest.mark.parametrize(("shape", "pose", "want"), [
    # face of the chassis: 1 - 0.3 - 0.15
    (Disc(1.0, 0.0, 0.3), (0.0, 0.0, 0.0), 0.55),
    # the wheel disc sticks out sideways: 1 - 0.3 - (0.15 + 0.05)
    (Disc(0.0, 1.0, 0.3), (0.0, 0.0, 0.0), 0.5),
    # turned a quarter: the wheel now faces +x
    (Disc(1.0, 0.0, 0.3), (0.0, 0.0, math.pi / 2), 0.5),
    # a corner of the chassis (0.15, 0.12) is nearest: hypot(0.85, 0.88) - 0.1
    (Disc(1.0, 1.0, 0.1), (0.0, 0.0, 0.0), math.hypot(0.85, 0.88) - 0.1),
    # overlapping by 0.1 m
    (Disc(0.35, 0.0, 0.3), (0.0, 0.0, 0.0), -0.1),
    # box ahead: 2 - 0.5 - 0.15
    (Rect(2.0, 0.0, 0.5, 0.2, 0.0), (0.0, 0.0, 0.0), 1.35),
    # the same after shifting and turning both by the same rigid motion
    (Rect(1.0, 3.0, 0.5, 0.2, math.pi / 2), (1.0, 1.0, math.pi / 2), 1.35),
    # a box turned 45 deg, corner pointing at the chassis face: 1 - sqrt(2) 0.2 - 0.15
    (Rect(1.0, 0.0, 0.2, 0.2, math.pi / 4), (0.0, 0.0, 0.0), 1.0 - math.sqrt(2) * 0.2 - 0.15),
    # a box beside: its near face at y = 0.5, the wheel top at y = 0.2
    (Rect(0.0, 1.0, 2.0, 0.5, 0.0), (0.0, 0.0, 0.0), 0.3),
    # overlapping boxes: a wall the chassis face pokes 0.05 m into (the wheels are clear)
    (Rect(0.3, 0.0, 0.2, 1.0, 0.0), (0.0, 0.0, 0.0), -0.05),
])
def test_footprint_distance_hand_worked(shape, pose, want):
    got = ob.footprint_distance(FP, *pose, shape)
    assert float(got) == pytest.approx(want, abs=1e-12)


def test_footprint_distance_vectorised_and_crossed_boxes():
    # A long thin bar across a long thin box, no corner of either inside the other: the
    # corner tests alone would say "apart"; the separating axes give the depth, the
    # shorter way out: along x by 0.5 + 0.02 (along y it would be 1 + 0.05).
    bar = Rect(0.0, 0.0, 0.02, 1.0, 0.0)
    assert float(ob.footprint_distance(ob.Footprint((Rect(0, 0, 0.5, 0.05),), 0.5), 0, 0, 0,
                                       bar)) == pytest.approx(-0.52)
    xs = np.array([0.0, 0.5, 1.0])
    d = ob.footprint_distance(FP, xs, np.zeros(3), np.zeros(3), Disc(2.0, 0.0, 0.5))
    np.testing.assert_allclose(d, [1.35, 0.85, 0.35], atol=1e-12)
    assert ob.clearance(FP, 0.0, 0.0, 0.0, ()) == np.inf
    both = ob.clearance(FP, 0.0, 0.0, 0.0, (Disc(2.0, 0.0, 0.5), Disc(0.0, -1.0, 0.3)))
    assert float(both) == pytest.approx(0.5)


@pytest.mark.parametrize(("shape", "seg", "want"), [
    (Disc(5.0, 0.0, 1.0), (0, 0, 10, 0), True),       # straight through
    (Disc(5.0, 1.0, 1.0), (0, 0, 10, 0), True),       # grazing: distance 1 = radius
    (Disc(5.0, 1.01, 1.0), (0, 0, 10, 0), False),     # just clear
    (Disc(12.0, 0.0, 1.0), (0, 0, 10, 0), False),     # beyond the target
    (Disc(-2.0, 0.0, 1.0), (0, 0, 10, 0), False),     # behind the sensor
    (Rect(5.0, 0.0, 0.1, 3.0, 0.0), (0, 0, 10, 0), True),    # a wall across
    (Rect(5.0, 0.0, 0.1, 3.0, 0.0), (0, 4, 10, 4), False),   # passes the wall's end
    (Rect(5.0, 0.0, 0.1, 3.0, 0.0), (0, 4, 10, -4), True),   # diagonal through its middle
    # a wall turned 45 deg, its end corner at (5 + 3 sin 45, -3 cos 45 + ...) missed:
    (Rect(5.0, 0.0, 0.1, 3.0, math.pi / 4), (0, 3.0, 10, 3.0), False),
    (Rect(5.0, 0.0, 0.1, 3.0, math.pi / 4), (0, 1.0, 10, 1.0), True),
    (Rect(5.0, 0.0, 1.0, 1.0, 0.0), (4.5, 0.5, 5.5, -0.5), True),  # wholly inside
    (Rect(5.0, 0.0, 1.0, 1.0, 0.0), (0, 1.5, 10, 1.5), False),   # parallel outside
])
def test_segment_occlusion_hand_worked(shape, seg, want):
    assert bool(ob.segment_blocked(shape, *seg)) is want
    assert ob.segment_hits(shape, *map(float, seg)) is want  # the sensor's scalar form


def test_scalar_and_vectorised_forms_agree():
    rng = np.random.default_rng(5)
    shapes = (Disc(0.3, -0.2, 0.7), Rect(-0.4, 0.5, 0.9, 0.3, 0.7))
    pts = rng.uniform(-2, 2, (200, 4))
    for shape in shapes:
        hits = ob.segment_blocked(shape, *pts.T)
        assert [ob.segment_hits(shape, *p) for p in pts.tolist()] == hits.tolist()
        assert 20 < hits.sum() < 190  # both outcomes occur
        d = ob.signed_distance(shape, pts[:, 0], pts[:, 1])
        np.testing.assert_allclose([ob.point_distance(shape, x, y) for x, y in pts[:, :2]], d,
                                   rtol=0, atol=1e-12)


def test_occlusion_vectorised():
    shapes = (Disc(5.0, 0.0, 1.0), Rect(0.0, 5.0, 3.0, 0.1, 0.0))
    bx = np.array([10.0, 0.0, 10.0])
    by = np.array([0.0, 10.0, 10.0])
    np.testing.assert_array_equal(ob.line_of_sight_blocked(shapes, 0.0, 0.0, bx, by),
                                  [True, True, False])


def test_collision_cone_of_a_disc():
    # Disc radius 1 at (10, 0), grown by 1: half-angle asin(2/10).
    cone = ob.collision_cone(Disc(10.0, 0.0, 1.0), 1.0, 0.0, 0.0)
    half = math.asin(0.2)
    assert (cone.lo_rad, cone.hi_rad) == pytest.approx((-half, half))
    assert cone.distance_m == pytest.approx(8.0)
    assert cone.contains(0.1) and not cone.contains(half + 1e-6)
    # Inside the grown disc: the half-plane towards it.
    inside = ob.collision_cone(Disc(0.0, 1.0, 1.0), 0.5, 0.0, -0.2)
    assert (inside.lo_rad, inside.hi_rad) == pytest.approx((0.0, math.pi))


def test_collision_cone_of_a_box():
    # A square of half-size 1 at (10, 0), no growth: corners at (9, +/-1) and (11, +/-1);
    # the extreme directions are to (9, 1) and (9, -1): atan(1/9).
    cone = ob.collision_cone(Rect(10.0, 0.0, 1.0, 1.0, 0.0), 0.0, 0.0, 0.0)
    assert (cone.lo_rad, cone.hi_rad) == pytest.approx((-math.atan(1 / 9), math.atan(1 / 9)))
    # Grown by g, the edge is the tangent to the corner disc: atan(1/9) + asin(g / hypot(9, 1)).
    g = 0.5
    cone = ob.collision_cone(Rect(10.0, 0.0, 1.0, 1.0, 0.0), g, 0.0, 0.0)
    assert cone.hi_rad == pytest.approx(math.atan(1 / 9) + math.asin(g / math.hypot(9, 1)))
    assert cone.distance_m == pytest.approx(8.5)
    # Seen from behind the +/-pi cut: unwrapped around the direction to it.
    back = ob.collision_cone(Rect(-10.0, 0.0, 1.0, 1.0, 0.0), 0.0, 0.0, 0.0)
    assert back.hi_rad - back.lo_rad == pytest.approx(2 * math.atan(1 / 9))
    assert back.contains(math.pi) and back.contains(-math.pi + 0.05)


def test_blocked_interval_merges_overlapping_cones():
    a = ob.Cone(-0.2, 0.2, 5.0)
    b = ob.Cone(0.15, 0.6, 5.0)
    c = ob.Cone(1.0, 1.2, 5.0)
    assert ob.blocked_interval(0.0, [a, b, c]) == pytest.approx((-0.2, 0.6))
    assert ob.blocked_interval(0.8, [a, b, c]) is None
    assert ob.blocked_interval(0.1, [a]) == pytest.approx((-0.3, 0.1))
