"""``pcgen fit-sensor REAL --meshes SOURCE`` (pcgen/fit_sensor.py): the drop and noise fit, its TOML and report."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from pcgen import cli as pcgen_cli
from pcgen.fit_sensor import GRIDS, FitError, ring_roughness_m, split_instances
from pcgen.lidar import load_sensor_file

TRUTH = {"base_rate": 0.2, "grazing_start_deg": 60.0, "grazing_rate": 0.8, "far_rate": 0.6, "range_noise_m": 0.03}
"""The drop and noise the "real" sweeps are rendered with (all on the search grids)."""
START = {"base_rate": 0.03, "grazing_start_deg": 70.0, "grazing_rate": 0.6, "far_rate": 0.3, "range_noise_m": 0.02}
"""The kitti preset's values: where the fit starts."""
TOLERANCE = {"base_rate": 0.07, "grazing_start_deg": 15.0, "grazing_rate": 0.3, "far_rate": 0.25, "range_noise_m": 0.01}
"""How close the fit must come from 16 fit sweeps (measured: base 0.14, grazing 0.8 from 50 deg, far 0.5,
noise 0.03): the counts fix the total keep rate well, the split between base, grazing and far drop
less so (they trade against each other), the noise is read off the ring roughness."""


def _pcgen(*args, code: int = 0) -> str:
    r = CliRunner().invoke(pcgen_cli.app, [str(a) for a in args])
    assert r.exit_code == code, r.output
    return r.output


def _sensor(path: Path, values: dict, name: str) -> Path:
    """A 64-beam sensor over the KITTI field of view, 1000 columns, 40 m range (so far drop shows at car distances)."""
    path.write_text(
        f'name = "{name}"\ncolumns = 1000\nmax_range_m = 40.0\nrange_noise_m = {values["range_noise_m"]}\n'
        "[inclination_range]\ntop_deg = 2.0\nbottom_deg = -24.8\nbeams = 64\n"
        f"[drop]\nbase_rate = {values['base_rate']}\ngrazing_start_deg = {values['grazing_start_deg']}\n"
        f"grazing_rate = {values['grazing_rate']}\nfar_rate = {values['far_rate']}\n")
    return path


def test_split_is_by_hash_and_deterministic():
    ids = [f"v{k}" for k in range(7)]
    fit, held = split_instances(ids, 0.5)
    assert len(fit) == 4 and len(held) == 3 and sorted(fit + held) == ids
    assert split_instances(list(reversed(ids)), 0.5) == (fit, held)
    assert split_instances(["a"], 0.5) == (["a"], [])
    assert split_instances(ids, 1.0) == (ids, [])


def test_split_by_named_vehicles_swaps_the_folds():
    ids = [f"v{k}" for k in range(7)]
    fit, held = split_instances(ids, 0.5)
    assert split_instances(ids, 0.5, tuple(held)) == (held, fit)  # the other fold: fit on the held-out ones
    with pytest.raises(FitError, match=r"--fit-vehicles: no vehicle nope in the folder; its vehicles: v0, v1"):
        split_instances(ids, 0.5, ("v1", "nope"))


def test_ring_roughness_reads_the_range_noise():
    """Returns of a flat wall one column apart: the median |second difference| is about 1.65 sigma."""
    rng = np.random.default_rng(0)
    az = np.radians(np.arange(-20.0, 20.0, 0.2))
    ring = np.repeat(np.arange(4), len(az))
    az = np.tile(az, 4)
    r = 10.0 / np.cos(az) + rng.normal(0.0, 0.02, len(az))  # the wall x = 10
    pts = np.stack([r * np.cos(az), r * np.sin(az), 0.1 * ring], axis=1)
    value = ring_roughness_m([(pts, np.array([0.0, 0.0, 0.0]), ring)], 0.2)
    assert value == pytest.approx(0.02 * np.sqrt(6) * 0.6745, rel=0.1)


def test_fit_sensor_recovers_known_drop_rates(tmp_path):
    """Procedural vehicles rendered with known drop and noise (seed 7) are the "real" sweeps; the fit
    starts from the kitti preset's rates, replays with its own streams (seed 0) and comes back within
    TOLERANCE; the TOML it writes loads as a sensor; the report has before and after on both sets."""
    truth, start = _sensor(tmp_path / "truth.toml", TRUTH, "truth"), _sensor(tmp_path / "start.toml", START, "start")
    assert all(TRUTH[k] in GRIDS[k] for k in TRUTH)
    real, out = tmp_path / "real", tmp_path / "fitted.toml"
    _pcgen("render", "--meshes", "procedural:4", "--lidar", truth, "--sweeps", "8", "--seed", "7", "--out", real)
    text = _pcgen("fit-sensor", real, "--meshes", "procedural:4", "--lidar", start, "--out", out)
    assert "held out" in text
    report = json.loads(out.with_suffix(".json").read_text())
    fitted = report["fitted"]
    assert report["learned_drop"]["mode"] == "auto" and report["learned_drop"]["adopted"] is False  # the truth is parametric
    assert fitted["learned"] is None and report["parametric"] == report["after"]
    for name, want in TRUTH.items():
        assert abs(fitted[name] - want) <= TOLERANCE[name], (name, fitted[name], want, report["passes"])
    assert fitted["columns"] == 1000 and report["columns"]["measured_step_deg"] == pytest.approx(0.36, abs=0.01)
    assert len(report["split"]["fit"]) == 2 and len(report["split"]["held_out"]) == 2
    for group in ("fit", "held_out"):
        before, after = report["before"][group], report["after"][group]
        assert after["median_abs_log_count_ratio"] < before["median_abs_log_count_ratio"], group
        assert after["median_abs_log_count_ratio"] < 0.1 and abs(after["median_count_ratio"] - 1.0) < 0.1, (group, after)
        assert abs(after["roughness_sim_m"] / after["roughness_real_m"] - 1.0) < 0.1, (group, after)
    lidar = load_sensor_file(out)
    assert lidar.name == "fitted" and lidar.columns == 1000 and lidar.beams == 64 and lidar.max_range_m == 40.0
    assert (lidar.drop.base_rate, lidar.drop.grazing_start_deg, lidar.drop.grazing_rate, lidar.drop.far_rate, lidar.range_noise_m) == tuple(
        fitted[k] for k in ("base_rate", "grazing_start_deg", "grazing_rate", "far_rate", "range_noise_m"))
    assert out.read_text().count("#") > 10  # commented field by field
    # the fitted file is an ordinary --lidar, and the report's numbers are those of its replay, as pcgen compare reads it
    _pcgen("render", "--poses", real, "--meshes", "procedural:4", "--lidar", out, "--out", tmp_path / "replay")
    _pcgen("compare", tmp_path / "replay", real, "--out", tmp_path / "cmp", "--no-figures")
    with open(tmp_path / "cmp" / "sweeps.csv") as f:
        rows = [r for r in csv.DictReader(f) if r["instance_id"] in report["split"]["held_out"]]
    assert len(rows) == report["after"]["held_out"]["sweeps"] == 16
    assert float(np.median([float(r["count_ratio"]) for r in rows])) == pytest.approx(report["after"]["held_out"]["median_count_ratio"], rel=1e-4)
    assert float(np.mean([float(r["dcd"]) for r in rows])) == pytest.approx(report["after"]["held_out"]["dcd_mean"], abs=1e-4)


def test_fit_sensor_errors(tmp_path):
    r = CliRunner().invoke(pcgen_cli.app, ["fit-sensor", str(tmp_path / "nope"), "--meshes", "procedural:1", "--out", str(tmp_path / "f.toml")])
    assert r.exit_code == 2 and "error:" in r.output
    assert not (tmp_path / "f.toml").exists()


def test_fit_sensor_on_two_real_kitti_tracks(tmp_path):
    """The command on tracks 4 and 5 of the shared KITTI sequence (one procedural mesh): one vehicle fitted,
    one held out, the HDL-64E's 0.18 deg azimuth step measured (2000 columns), the counts brought closer."""
    from kitti_tracks import write_short_tracks

    root = write_short_tracks(tmp_path / "kitti" / "training")
    real, out = tmp_path / "real", tmp_path / "kitti_fitted.toml"
    _pcgen("extract", root.parent, "--format", "kitti-tracking", "--out", real)
    _pcgen("fit-sensor", real, "--meshes", "procedural:1", "--lidar", "kitti", "--out", out, "--passes", "1")
    report = json.loads(out.with_suffix(".json").read_text())
    assert len(report["split"]["fit"]) == 1 and len(report["split"]["held_out"]) == 1 and not report["failures"]
    assert report["columns"]["measured_step_deg"] == pytest.approx(0.18, abs=0.01) and report["fitted"]["columns"] == 2000
    assert report["after"]["fit"]["median_abs_log_count_ratio"] < report["before"]["fit"]["median_abs_log_count_ratio"]
    assert load_sensor_file(out).columns == 2000
    # the other fold: fit on the held-out vehicle, hold out the fitted one
    swapped = tmp_path / "swapped.toml"
    _pcgen("fit-sensor", real, "--meshes", "procedural:1", "--lidar", "kitti", "--out", swapped, "--passes", "1",
           "--learned-drop", "off", "--fit-vehicles", report["split"]["held_out"][0])
    split = json.loads(swapped.with_suffix(".json").read_text())["split"]
    assert (split["fit"], split["held_out"]) == (report["split"]["held_out"], report["split"]["fit"])
    assert "--fit-vehicles" in split["rule"]
    _pcgen("fit-sensor", real, "--meshes", "procedural:1", "--out", tmp_path / "bad.toml", "--fit-vehicles", "nope", code=2)
    assert not (tmp_path / "bad.toml").exists()


def test_fit_sensor_with_occlusion_is_the_occluded_replay(tmp_path):
    """On a real-like folder with occluders (the synthetic KITTI log with a post in front of track 0) the fit
    removes the occluded returns as pcgen render --poses does: the report's numbers, per group, are those
    pcgen compare reads off the replay with the fitted sensor; with --occlusion off they differ."""
    import extract_scenes as scenes

    scenes.write_occluded_kitti_tracking(tmp_path / "log" / "training")
    real, out = tmp_path / "real", tmp_path / "fitted.toml"
    _pcgen("extract", tmp_path / "log", "--format", "kitti-tracking", "--out", real)
    _pcgen("fit-sensor", real, "--meshes", "procedural:1", "--lidar", "kitti", "--out", out, "--passes", "1")
    report = json.loads(out.with_suffix(".json").read_text())
    assert report["occlusion"]["active"] and report["occlusion"]["mode"] == "auto" and not report["failures"]
    _pcgen("render", "--poses", real, "--meshes", "procedural:1", "--lidar", out, "--out", tmp_path / "replay")
    _pcgen("compare", tmp_path / "replay", real, "--out", tmp_path / "cmp", "--no-figures")
    with open(tmp_path / "cmp" / "sweeps.csv") as f:
        rows = list(csv.DictReader(f))
    for group in ("fit", "held_out"):
        mine = [r for r in rows if r["instance_id"] in report["split"][group]]
        after = report["after"][group]
        assert len(mine) == after["sweeps"] == 3
        assert float(np.median([float(r["count_ratio"]) for r in mine])) == pytest.approx(after["median_count_ratio"], rel=1e-4)
        assert float(np.mean([float(r["dcd"]) for r in mine])) == pytest.approx(after["dcd_mean"], abs=1e-4)
    _pcgen("fit-sensor", real, "--meshes", "procedural:1", "--lidar", "kitti", "--out", tmp_path / "plain.toml", "--passes", "1",
           "--occlusion", "off")
    plain = json.loads((tmp_path / "plain.json").read_text())
    assert plain["occlusion"]["active"] is False
    occluded = next(g for g in ("fit", "held_out") if "kitti-tracking_0000_t0000" in report["split"][g])
    assert plain["before"][occluded]["median_count_ratio"] > report["before"][occluded]["median_count_ratio"]
