"""The rerun sink: a recording reads back through rerun's own reader, and never changes a run."""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pytest
from common import short_scenario

from tracker.core import runner, scenario

rerun_sink = pytest.importorskip("tracker.sinks.rerun_sink")
from rerun.chunk import RrdReader  # noqa: E402

SIGNALS = ("signals/range/true", "signals/range/measured", "signals/nees_robot/value",
           "signals/nees_robot/lower_95", "signals/nees_robot/upper_95",
           "signals/nis/value", "signals/nis/upper_95", "signals/wheel_speed/left_radps")


_short = functools.partial(short_scenario, duration_s=3.0)


@pytest.fixture(scope="module")
def result() -> runner.RunResult:
    return runner.run(_short())


def _read(path: Path) -> tuple[list[str], list[str], dict]:
    """(index names, entity paths, {entity: [chunks]}) of the file's first recording."""
    reader = RrdReader(path)
    schema = reader.store().schema()
    chunks: dict[str, list] = {}
    for ch in reader.stream():
        chunks.setdefault(ch.entity_path, []).append(ch)
    return [c.name for c in schema.index_columns()], schema.entity_paths(), chunks


def _column(chunks: list, name: str) -> np.ndarray:
    """A temporal component as one flat float array, ordered by step."""
    steps, values = [], []
    for ch in chunks:
        if ch.is_static:
            continue
        rb = ch.to_record_batch()
        steps.append(np.asarray(rb.column("step").to_pylist()))
        values.append(np.asarray([v[0] for v in rb.column(name).to_pylist()]))
    steps, values = np.concatenate(steps), np.concatenate(values)
    order = np.argsort(steps, kind="stable")
    return steps[order], values[order]


def test_recording_reads_back_with_entities_and_timelines(result, tmp_path):
    path = rerun_sink.write_run_recording(result, tmp_path / "run.rrd")
    assert path.exists() and not (tmp_path / "run.rrd.tmp").exists()
    indexes, entities, chunks = _read(path)
    assert sorted(indexes) == ["sim_time", "step"]
    expected = [f"/ideal/world/{e}" for e in rerun_sink.WORLD_ENTITIES]
    expected += [f"/ideal/{s}" for s in SIGNALS] + ["/ideal/scenario", "/ideal/metrics"]
    missing = sorted(set(expected) - set(entities))
    assert not missing, f"missing entities: {missing}"
    # physics-only signals are absent from an ideal run
    assert not any("/slip/" in e or "/torque/" in e for e in entities)
    # the logged range is the table's, bit for bit, on both timelines
    steps, rng = _column(chunks["/ideal/signals/range/true"], "Scalars:scalars")
    n = result.table["t_s"].size
    np.testing.assert_array_equal(steps, np.arange(n))
    np.testing.assert_array_equal(rng, result.table["range_m"])
    # measurements only where the sensor fired
    steps, _ = _column(chunks["/ideal/signals/range/measured"], "Scalars:scalars")
    np.testing.assert_array_equal(steps, np.flatnonzero(np.isfinite(result.table["meas_range_m"])))
    # a default layout is saved with the data
    assert RrdReader(path).blueprints()


def test_compare_logs_each_world_under_its_own_root(result, tmp_path):
    other = runner.run(_short(seed=2))
    path = rerun_sink.write_recording({"ideal": result, "physics": other}, tmp_path / "c.rrd")
    reader = RrdReader(path)
    assert len(reader.recordings()) == 1
    entities = reader.store().schema().entity_paths()
    for root in ("ideal", "physics"):
        assert f"/{root}/world/robot" in entities
        assert f"/{root}/signals/nees_robot/value" in entities


def test_nees_bounds_bracket_the_mean():
    lo, hi = rerun_sink.nees_bounds(3)
    assert lo < 3.0 < hi
    assert lo == pytest.approx(0.2158, abs=1e-4) and hi == pytest.approx(9.3484, abs=1e-4)


@pytest.mark.parametrize("root", ["", "a/b", " x"])
def test_bad_root_is_refused(result, tmp_path, root):
    with pytest.raises(ValueError, match="simple entity name"):
        rerun_sink.write_recording({root: result}, tmp_path / "x.rrd")
    assert not list(tmp_path.iterdir())


def test_recording_never_changes_the_run(tmp_path):
    plain = runner.run(_short())
    recorded = runner.run(_short())
    before = {k: v.copy() for k, v in recorded.table.items()}
    rerun_sink.write_run_recording(recorded, tmp_path / "run.rrd")
    assert recorded.table.keys() == plain.table.keys()
    for k in plain.table:
        np.testing.assert_array_equal(recorded.table[k], plain.table[k], err_msg=k)
        np.testing.assert_array_equal(recorded.table[k], before[k], err_msg=k)


def test_patches_are_world_geometry_of_the_physics_world_only(tmp_path):
    pytest.importorskip("tracker.worlds.physics")
    sc = scenario.from_dict({"duration_s": 0.5, "physics": {"floor_friction": 1.0, "patches": [
        {"x_min_m": 0.5, "x_max_m": 4.0, "y_min_m": -2.0, "y_max_m": 2.0, "friction": 0.05},
        {"x_min_m": 500.0, "x_max_m": 501.0, "y_min_m": 0.0, "y_max_m": 1.0, "friction": 2.0}]}})
    results = {"ideal": runner.run(sc, "ideal"), "physics": runner.run(sc, "physics")}
    path = rerun_sink.write_recording(results, tmp_path / "both.rrd")
    _indexes, entities, chunks = _read(path)
    assert "/ideal/world/floor" in entities and "/physics/world/floor" in entities
    assert not any(e.startswith("/ideal/world/patches") for e in entities)
    assert "/physics/world/patches/0" in entities
    assert "/physics/world/patches/1" not in entities  # 500 m away from the run
    (patch,) = [c for c in chunks["/physics/world/patches/0"] if c.is_static]
    rb = patch.to_record_batch()
    (color,) = rb.column("Boxes3D:colors").to_pylist()[0]
    assert color == 0x8CCCFFFF  # ice, as the video draws it (RGBA packed)
    (half,) = rb.column("Boxes3D:half_sizes").to_pylist()[0]
    assert half[0] == pytest.approx(1.75)  # x from 0.5 to 4 m, inside the floor's reach


def test_physics_run_adds_slip_and_torque(tmp_path):
    pytest.importorskip("tracker.worlds.physics")
    physics = runner.run(_short(duration_s=1.0), "physics")
    path = rerun_sink.write_run_recording(physics, tmp_path / "p.rrd")
    indexes, entities, chunks = _read(path)
    assert sorted(indexes) == ["sim_time", "step"]
    for leaf in ("slip/left", "slip/right", "torque/left_Nm", "torque/right_Nm",
                 "skid/left_mps", "skid/right_mps", "skid/sideslip_rad"):
        assert f"/physics/signals/{leaf}" in entities
    assert "/physics/world/floor" in entities
    steps, beta = _column(chunks["/physics/signals/skid/sideslip_rad"], "Scalars:scalars")
    np.testing.assert_array_equal(beta, physics.table["sideslip_rad"][steps])
    steps, torque = _column(chunks["/physics/signals/torque/left_Nm"], "Scalars:scalars")
    np.testing.assert_array_equal(torque, physics.table["torque_left_Nm"][steps])


def test_obstacles_collisions_and_hidden_spans_are_recorded(tmp_path):
    sc = scenario.from_dict({
        "duration_s": 6.0, "robot": {"speed_mps": 1.0},
        "target": {"x_m": 8.0, "y_m": 0.0, "theta_rad": 0.0, "speed_mps": 0.2},
        "obstacles": [{"shape": "circle", "x_m": 3.0, "y_m": 0.0, "radius_m": 0.5},
                      {"shape": "box", "x_m": 3.0, "y_m": 4.0, "half_length_m": 1.0,
                       "half_width_m": 0.2, "theta_rad": 0.4}]})
    res = runner.run(sc)
    assert res.metrics["outcome"] == "collided"  # the plain law drives into the pillar
    _indexes, entities, chunks = _read(rerun_sink.write_run_recording(res, tmp_path / "o.rrd"))
    for e in ("world/obstacles/circles", "world/obstacles/boxes", "world/collisions/robot",
              "signals/obstacles/target_hidden", "signals/obstacles/robot_clearance_m"):
        assert f"/ideal/{e}" in entities, e
    (cyl,) = [c for c in chunks["/ideal/world/obstacles/circles"] if c.is_static]
    assert cyl.to_record_batch().column("Cylinders3D:radii").to_pylist()[0] == [0.5]
    _steps, hidden = _column(chunks["/ideal/signals/obstacles/target_hidden"], "Scalars:scalars")
    assert hidden.max() == 1.0  # the pillar hides the target on the way in
