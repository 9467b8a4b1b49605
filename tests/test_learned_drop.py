"""The learned per-ray drop (pcgen/lidar/learned_drop.py): features against loops, the sensor file, the
renderer's use of it, and ``pcgen fit-sensor`` recovering a known model."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from pcgen.lidar import DropModel, SensorConfigError, lidar_from_dict, load_preset, load_sensor_file
from pcgen.lidar.learned_drop import (FEATURES, LearnedDrop, fit_logistic, inclination_ranks, neighbour_fraction,
                                      neighbour_fraction_reference, ray_features)


def test_neighbour_fraction_matches_the_loop():
    """Random returns on a small grid (azimuth wrapping, top and bottom beams, hidden returns): equal."""
    rng = np.random.default_rng(3)
    beams, columns = 7, 11
    for trial in range(20):
        cells = rng.choice(beams * columns, size=rng.integers(1, beams * columns), replace=False)
        rank, column = cells // columns, cells % columns
        visible = rng.random(len(cells)) < (0.7 if trial else 0.0)  # trial 0: every return hidden
        fast = neighbour_fraction(rank, column, visible, columns)
        slow = neighbour_fraction_reference(rank, column, visible, columns, beams)
        np.testing.assert_array_equal(fast, slow)
    full = np.arange(beams * columns)
    inner = neighbour_fraction(full // columns, full % columns, np.ones(len(full), bool), columns)
    assert inner.reshape(beams, columns)[3].tolist() == [1.0] * columns  # a full grid: every inner beam has 24
    assert inner.reshape(beams, columns)[0, 0] == pytest.approx(14 / 24)  # the top beam: 3 rows of 5 minus itself


def test_ranks_follow_inclination_not_ring_order():
    assert inclination_ranks([2.0, -1.0, 0.5, -3.0]).tolist() == [3, 1, 2, 0]


def test_ray_features_columns():
    f = ray_features(np.array([1, 0]), np.array([5, 6]), 100, [1.0, -1.0], np.array([np.e, 1.0]),
                     np.array([0.5, 1.0]), np.array([0.0, 1.0]), (-1.0, 1.0), np.array([True, True]))
    assert f.shape == (2, len(FEATURES))
    np.testing.assert_allclose(f[:, 0], [1.0, 0.0])          # ln(range_m)
    np.testing.assert_allclose(f[:, 1], [0.5, 1.0])          # cos incidence
    np.testing.assert_allclose(f[:, 2], [-1.0, 1.0])         # the ring's inclination
    np.testing.assert_allclose(f[:, 3], [0.5, 1.0])          # height in the box
    np.testing.assert_allclose(f[:, 4], [1 / 24, 1 / 24])    # each is the other's neighbour


def test_logistic_fit_recovers_weights():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(40000, 5))
    x[:, 2] = 7.0  # a constant feature: weight 0
    truth = LearnedDrop(0.3, 1.0, -2.0, 0.0, 0.5, 0.0)
    y = rng.random(len(x)) < truth.keep_probability(x)
    got = fit_logistic(x, y)
    np.testing.assert_allclose(got.weights, truth.weights, atol=0.06)
    assert got.inclination_deg == 0.0 and got.bias == pytest.approx(truth.bias, abs=0.06)
    with pytest.raises(ValueError):
        fit_logistic(x[:, :4], y)


def _learned_sensor_dict(**learned) -> dict:
    return {"name": "s", "columns": 360, "max_range_m": 50.0, "inclination_range": {"top_deg": 2.0, "bottom_deg": -20.0, "beams": 16},
            "drop": {"base_rate": 0.1, "learned": learned}}


def test_sensor_file_reads_and_checks_the_learned_table():
    ok = dict(bias=1.0, log_range_m=-0.5, cos_incidence=0.0, inclination_deg=0.1, height_fraction=-2.0, neighbour_fraction=3.0)
    lidar = lidar_from_dict(_learned_sensor_dict(**ok), src="x.toml")
    assert lidar.drop.learned == LearnedDrop(**ok) and not lidar.drop.is_off
    with pytest.raises(SensorConfigError, match=r"x.toml.*missing \['neighbour_fraction'\]"):
        lidar_from_dict(_learned_sensor_dict(**{k: v for k, v in ok.items() if k != "neighbour_fraction"}), src="x.toml")
    with pytest.raises(SensorConfigError, match=r"unknown field.*\[drop.learned\]"):
        lidar_from_dict(_learned_sensor_dict(**ok, speed=1.0), src="x.toml")
    with pytest.raises(SensorConfigError, match="drop.learned.bias"):
        lidar_from_dict(_learned_sensor_dict(**{**ok, "bias": "high"}), src="x.toml")
    assert lidar.to_dict()["drop"]["learned"]["height_fraction"] == -2.0


def test_sensors_without_a_learned_drop_keep_their_hashes():
    """The config hashes that existing output folders were written under (before the learned drop existed)."""
    assert "learned" not in load_preset("waymo").to_dict()["drop"]
    assert {n: load_preset(n).config_hash() for n in ("waymo", "kitti", "kitti_fitted", "vdc")} == GOLDEN_HASHES


GOLDEN_HASHES = {"waymo": "b1235dba9e84f87f", "kitti": "6d27bf357056db33", "kitti_fitted": "91e31b5fc2e688d7", "vdc": "878585e92c7619bd"}


def _box_caster():
    import trimesh

    from pcgen.raycast import make_caster

    box = trimesh.creation.box(extents=(2.0, 0.8, 0.6))
    return make_caster(np.asarray(box.vertices, np.float64), np.asarray(box.faces, np.int64), "open3d"), np.stack(
        [box.vertices.min(0), box.vertices.max(0)])


def test_a_constant_learned_drop_is_the_base_rate():
    """Bias 0 and no weights keep with probability 1/2 exactly: the same returns as base_rate 0.5 (same draws)."""
    from pcgen.scan import scan_sweep

    caster, bounds = _box_caster()
    base = dataclasses.replace(load_preset("kitti"), range_noise_m=0.01)
    parametric = dataclasses.replace(base, drop=DropModel(base_rate=0.5))
    learned = dataclasses.replace(base, drop=DropModel(learned=LearnedDrop()))
    origin = np.array([-4.0, 1.0, 0.4])
    a = scan_sweep(caster, parametric, origin, 10.0, 2.0, np.random.default_rng(5), bounds)
    b = scan_sweep(caster, learned, origin, 10.0, 2.0, np.random.default_rng(5), bounds)
    assert 0 < len(a) and np.array_equal(a.points, b.points) and np.array_equal(a.column, b.column)
    with pytest.raises(ValueError, match="bounding box"):
        scan_sweep(caster, learned, origin, 10.0, 2.0, np.random.default_rng(5), None)


def test_learned_drop_uses_the_features():
    """A model that drops the upper half of the box: the kept returns lie low, culled and full sweeps agree."""
    from pcgen.scan import scan_sweeps

    caster, bounds = _box_caster()
    low = LearnedDrop(bias=40.0, height_fraction=-80.0)  # keep ~1 below half height, ~0 above
    lidar = dataclasses.replace(load_preset("kitti"), range_noise_m=0.0, drop=DropModel(learned=low))
    origin = np.array([-4.0, 1.0, 0.5])
    culled = scan_sweeps(caster, lidar, [origin], [3.0], 2.0, [np.random.default_rng(1)], bounds)[0]
    full = scan_sweeps(caster, lidar, [origin], [3.0], 2.0, [np.random.default_rng(1)], None, box=bounds)[0]
    plain = scan_sweeps(caster, dataclasses.replace(lidar, drop=DropModel()), [origin], [3.0], 2.0, [None], bounds)[0]
    assert np.array_equal(culled.points, full.points)
    height = (culled.points[:, 2] - bounds[0, 2]) / (bounds[1, 2] - bounds[0, 2])
    assert len(culled) > 50 and height.max() <= 0.56  # keep probability 0.02 at 0.55
    assert (((plain.points[:, 2] - bounds[0, 2]) / 0.6) > 0.55).sum() > 50  # there were returns up there


def test_learned_drop_on_a_sweep_hidden_entirely():
    """A sweep whose every return something hides (pose replay behind a wall): no returns, all counted hidden.

    The neighbour feature then has no visible beam to look up; it used to index an empty array and fail the vehicle.
    """
    from pcgen.scan import scan_sweeps

    caster, bounds = _box_caster()
    lidar = dataclasses.replace(load_preset("kitti"), drop=DropModel(learned=LearnedDrop(bias=40.0)))  # keeps all
    origin = np.array([-4.0, 1.0, 0.5])
    open_view, walled = scan_sweeps(caster, lidar, [origin, origin], [3.0, 3.0], 2.0,
                                    [np.random.default_rng(1), np.random.default_rng(1)], bounds,
                                    hiders=[None, lambda ring, column, r: np.ones(len(ring), bool)])
    assert len(open_view) > 50
    assert len(walled) == 0 and walled.hidden == len(open_view)


# -- fit-sensor recovers a known learned drop -------------------------------------------------------------
TRUE_MODEL = {"bias": 1.5, "log_range_m": 0.0, "cos_incidence": 0.0, "inclination_deg": 0.0, "height_fraction": -3.0,
              "neighbour_fraction": 0.0}
"""The "real" sensor keeps the bottom of a vehicle (sigmoid(1.5) = 0.82) and drops its roof (sigmoid(-1.5) = 0.18)."""


def _truth_sensor(path: Path) -> Path:
    table = "\n".join(f"{k} = {v}" for k, v in TRUE_MODEL.items())
    path.write_text('name = "truth"\ncolumns = 1000\nmax_range_m = 60.0\nrange_noise_m = 0.01\n'
                    "[inclination_range]\ntop_deg = 2.0\nbottom_deg = -24.8\nbeams = 64\n"
                    f"[drop]\nbase_rate = 0.0\n[drop.learned]\n{table}\n")
    return path


def test_fit_sensor_recovers_a_known_learned_drop(tmp_path):
    """Procedural vehicles rendered with TRUE_MODEL (seed 7) are the "real" sweeps; ``learned_drop="on"`` fits the
    logistic model on the replay (seed 0; the columns kept: a drop this heavy fools their measurement): with the exact
    footprint labels it gives the truth's keep probabilities within 0.08, the held-out counts are within 10 %, and
    the fitted file's replay read by pcgen compare gives the report's numbers."""
    import csv

    from pcgen.fit_sensor import FitSensorConfig, fit_sensor
    from typer.testing import CliRunner

    from pcgen import cli as pcgen_cli

    def run(*args):
        r = CliRunner().invoke(pcgen_cli.app, [str(a) for a in args])
        assert r.exit_code == 0, r.output

    truth, real = _truth_sensor(tmp_path / "truth.toml"), tmp_path / "real"
    run("render", "--meshes", "procedural:4", "--lidar", truth, "--sweeps", "8", "--seed", "7", "--out", real)
    out = tmp_path / "fitted.toml"
    report = fit_sensor(real, "procedural:4", out, FitSensorConfig(lidar=str(truth), passes=1, fit_columns=False, learned_drop="on"))
    info = report["learned_drop"]
    assert info["adopted"] and info["chosen_tolerance"] in (0.5, 1.0) and set(info["label_tolerances"]) == {"0.5", "1"}
    # the exact footprint (0.5: the replay's beams are the real ones) labels each replayed return with the truth's
    # keep/drop: its model gives the truth's keep probabilities on the bottom and the roof of a car
    exact = LearnedDrop(**info["label_tolerances"]["0.5"]["model"])
    typical = np.array([[np.log(10.0), 0.7, -5.0, h, 0.9] for h in (0.1, 0.9)])
    want = LearnedDrop(**TRUE_MODEL).keep_probability(typical)
    np.testing.assert_allclose(exact.keep_probability(typical), want, atol=0.08)
    assert exact.height_fraction == pytest.approx(TRUE_MODEL["height_fraction"], abs=0.6)
    model = report["fitted"]["learned"]  # the footprint with the lower objective (with 16 fit sweeps either may win)
    assert model == info["label_tolerances"][f"{info['chosen_tolerance']:g}"]["model"]
    assert abs(report["after"]["held_out"]["median_count_ratio"] - 1.0) < 0.1
    lidar = load_sensor_file(out)
    assert lidar.drop.learned == LearnedDrop(**model) and lidar.drop.base_rate == 0.0
    run("render", "--poses", real, "--meshes", "procedural:4", "--lidar", out, "--out", tmp_path / "replay")
    run("compare", tmp_path / "replay", real, "--out", tmp_path / "cmp", "--no-figures")
    with open(tmp_path / "cmp" / "sweeps.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["instance_id"] in report["split"]["held_out"]]
    assert len(rows) == report["after"]["held_out"]["sweeps"]
    assert float(np.median([float(r["count_ratio"]) for r in rows])) == pytest.approx(report["after"]["held_out"]["median_count_ratio"], rel=1e-4)
    assert float(np.mean([float(r["dcd"]) for r in rows])) == pytest.approx(report["after"]["held_out"]["dcd_mean"], abs=1e-4)
    json.dumps(report, allow_nan=False)


def test_fit_sensor_learned_drop_option(tmp_path):
    """``--learned-drop`` takes auto, on or off; anything else is a usage error (exit 2) before any work."""
    from typer.testing import CliRunner

    from pcgen import cli as pcgen_cli

    r = CliRunner().invoke(pcgen_cli.app, ["fit-sensor", str(tmp_path), "--meshes", "procedural:1", "--out",
                                           str(tmp_path / "f.toml"), "--learned-drop", "maybe"])
    assert r.exit_code == 2 and "--learned-drop 'maybe'" in r.output and not (tmp_path / "f.toml").exists()
