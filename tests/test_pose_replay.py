"""Pose replay (``pcgen render --poses``, pcgen/replay.py) and ``pcgen meshes match`` (pcgen/meshes/match.py)."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh
from typer.testing import CliRunner

import extract_scenes as scenes
from data_manifests import validate_dataset
from data_manifests.opener import open_dataset
from pcgen import cli as pcgen_cli

APOLLO = Path(os.environ.get("PCGEN_APOLLO_TEST_DATA", Path(__file__).resolve().parents[2] / "shared" / "data" / "cars" / "apollocar3d"))
KEYS = ["instance_id", "sweep_index"]


def _pcgen(*args: str, code: int = 0) -> str:
    r = CliRunner().invoke(pcgen_cli.app, [str(a) for a in args])
    assert r.exit_code == code, r.output
    return r.output


def _rows(folder: Path) -> dict[tuple[str, int], dict]:
    table = open_dataset(folder, "sweeps").read_table()
    return {(r["instance_id"], r["sweep_index"]): r for r in table.to_pylist()}


@pytest.fixture(scope="module")
def rendered(tmp_path_factory) -> Path:
    """Two procedural vehicles, 3 noise-free KITTI sweeps each (known poses, no drop, no noise)."""
    out = tmp_path_factory.mktemp("rendered") / "r"
    _pcgen("render", "--meshes", "procedural:2", "--lidar", "kitti", "--no-noise", "--sweeps", "3", "--out", out)
    return out


@pytest.fixture(scope="module")
def real_like(tmp_path_factory) -> Path:
    """A synthetic KITTI tracking log (a sedan and a van, 4 frames) extracted into real rows."""
    base = tmp_path_factory.mktemp("real_like")
    scenes.write_kitti_tracking(base / "log" / "training", frames=4)
    out = base / "real"
    _pcgen("extract", base / "log", "--format", "kitti-tracking", "--out", out)
    return out


def test_replay_reproduces_a_rendered_sweep_on_its_own_mesh(rendered, tmp_path):
    """Replaying a noise-free render on the same mesh gives its points again, per (instance_id, sweep_index).

    The sensor origin is stored as float32 (about 1e-6 units off the float64 pose the render used), so a
    return moves by about that over cos(incidence): within 1e-5 below 80 degrees of incidence, and within
    1e-4 at grazing incidence; the same beams (ring, column) hit."""
    out = tmp_path / "replay"
    _pcgen("render", "--poses", rendered, "--meshes", "procedural:2", "--lidar", "kitti", "--no-noise", "--out", out)
    want, got = _rows(rendered), _rows(out)
    assert sorted(got) == sorted(want) and len(got) == 6
    for key, w in want.items():
        g = got[key]
        assert g["num_points"] == w["num_points"] > 0, key
        assert g["ring"] == w["ring"] and g["column"] == w["column"], key
        p, q = np.asarray(w["points"]), np.asarray(g["points"])
        err = np.abs(p - q).max(axis=1)
        steep = np.asarray(w["incidence_deg"]) < 80.0
        assert err[steep].max() < 1e-5, (key, err[steep].max())
        assert err.max() < 1e-4, (key, err.max())
        assert g["sensor_origin"] == w["sensor_origin"] and g["azimuth_phase_deg"] == w["azimuth_phase_deg"]
        assert (g["source"], g["mesh_sha256"], g["metres_per_unit"]) == (w["source"], w["mesh_sha256"], w["metres_per_unit"])
        assert g["is_real"] is False and g["frame_id"] is None
    assert validate_dataset(out).ok
    manifest = json.loads((out / "manifest.json").read_text())
    poses = json.loads((rendered / "manifest.json").read_text())
    assert manifest["config"]["poses"]["config_hash"] == poses["config_hash"]
    assert manifest["config"]["mesh_of"] == {"hatchback-0001": "procedural:1:0", "sedan-0000": "procedural:0:0"}


def test_replay_with_noise_uses_the_render_streams(tmp_path):
    """With noise and drop on, replay with the same sensor and seed draws the render's per-sweep streams."""
    first, again = tmp_path / "r", tmp_path / "replay"
    _pcgen("render", "--meshes", "procedural:1", "--lidar", "kitti", "--sweeps", "2", "--seed", "3", "--out", first)
    _pcgen("render", "--poses", first, "--meshes", "procedural:1", "--lidar", "kitti", "--seed", "3", "--out", again)
    want, got = _rows(first), _rows(again)
    for key, w in want.items():
        assert got[key]["num_points"] == w["num_points"], key
        assert np.abs(np.asarray(got[key]["points"]) - np.asarray(w["points"])).max() < 1e-4


def test_replay_of_real_rows_keeps_their_keys(real_like, tmp_path):
    """instance_id, sweep_index, frame_id, track_id, the pose fields and the split stay; the rows are rendered ones."""
    out = tmp_path / "replay"
    _pcgen("render", "--poses", real_like, "--meshes", "procedural:1", "--lidar", "kitti", "--out", out)
    real, sim = _rows(real_like), _rows(out)
    assert sorted(sim) == sorted(real) and len(sim) == 8
    for key, r in real.items():
        s = sim[key]
        assert r["is_real"] is True and s["is_real"] is False
        for name in ("frame_id", "track_id", "sensor_origin", "azimuth_deg", "range", "height", "split", "metres_per_unit"):
            assert s[name] == r[name], (key, name)
        assert s["num_points"] > 0 and s["source"] == "procedural:0:0" and s["lidar"] == "kitti"
        assert np.isfinite(s["azimuth_phase_deg"])
    assert validate_dataset(out).ok
    manifest = json.loads((out / "manifest.json").read_text())
    assert set(manifest["config"]["mesh_of"].values()) == {"procedural:0:0"}  # one mesh for every vehicle
    assert [s["frames"] for s in manifest["sources"]] == [[f"{k:06d}" for k in range(4)]] * 2


def test_a_missing_per_instance_mesh_is_a_recorded_failure(rendered, tmp_path):
    """A folder of <instance_id>.ply with one missing: that vehicle fails (exit 1), the other is written;
    a re-run is complete, and two workers write the same bytes."""
    meshes = tmp_path / "meshes"
    _pcgen("meshes", "export", "procedural:2", "--out", meshes)
    (meshes / "hatchback-0001.ply").unlink()
    out = tmp_path / "replay"
    args = ["render", "--poses", rendered, "--meshes", meshes, "--lidar", "kitti", "--no-noise"]
    text = _pcgen(*args, "--out", out, code=1)
    assert "hatchback-0001" in text
    manifest = json.loads((out / "manifest.json").read_text())
    assert [f["instance_id"] for f in manifest["failures"]] == ["hatchback-0001"]
    assert "no mesh for instance 'hatchback-0001'" in manifest["failures"][0]["reason"]
    assert [s["instance_id"] for s in manifest["sources"]] == ["sedan-0000"]
    assert manifest["sources"][0]["source"] == str(meshes / "sedan-0000.ply")
    assert {k[0] for k in _rows(out)} == {"sedan-0000"}
    assert "already complete" in " ".join(_pcgen(*args, "--out", out, code=1).split())
    two = tmp_path / "two"
    _pcgen(*args, "--out", two, "--workers", "2", code=1)
    assert [s["sha256"] for s in json.loads((two / "manifest.json").read_text())["shards"]] == \
        [s["sha256"] for s in manifest["shards"]]
    (meshes / "sedan-0000.ply").unlink()
    _pcgen(*args, "--out", tmp_path / "none", code=2)  # a folder without meshes: nothing to do


def test_meshes_match_picks_the_best_proportions(real_like, tmp_path):
    """Three boxes: the sedan's proportions, the van's at 1.3 times its size (proportions are what counts,
    since replay scales the mesh to the box), and a cube; each vehicle gets its own, match.json lists it."""
    sources = {s["instance_id"]: s for s in json.loads((real_like / "manifest.json").read_text())["sources"]}
    sedan, van = sorted(sources)  # track 0 (sedan), track 1 (van)
    candidates = tmp_path / "cars"
    candidates.mkdir()
    extents = {"a_sedan": sources[sedan]["size_m"], "b_van": [1.3 * v for v in sources[van]["size_m"]], "c_cube": [2.0, 2.0, 2.0]}
    for name, ext in extents.items():
        trimesh.creation.box(extents=ext).export(candidates / f"{name}.ply")
    out = tmp_path / "matched"
    _pcgen("meshes", "match", real_like, "--meshes", f"{candidates}?units=m", "--out", out)  # files in metres
    report = json.loads((out / "match.json").read_text())
    chosen = {m["instance_id"]: m for m in report["matches"]}
    assert chosen[sedan]["model"] == "a_sedan" and chosen[van]["model"] == "b_van"
    for iid, m in chosen.items():
        assert m["score"] < 1e-8 and m["box_size_m"] == sources[iid]["size_m"]
        assert np.allclose(m["replayed_dimensions_m"], m["box_size_m"], rtol=1e-6)
        assert m["source"] == str(candidates / f"{m['model']}.ply") and m["runner_up"]["score"] > m["score"]
        mesh = trimesh.load(out / f"{iid}.ply", process=False)
        assert np.allclose(np.abs(mesh.vertices).max(axis=0)[0], 1.0)  # normalised: length spans [-1, 1]
    assert np.allclose(chosen[van]["model_dimensions_m"], [1.3 * v for v in sources[van]["size_m"]], rtol=1e-6)
    assert report["tracks"]["config_hash"] == json.loads((real_like / "manifest.json").read_text())["config_hash"]
    assert report["failures"] == [] and report["candidates"] == 3
    # the matched folder is a per-instance mesh folder for replay
    _pcgen("render", "--poses", real_like, "--meshes", out, "--lidar", "kitti", "--out", tmp_path / "replay")


def test_replay_two_kitti_tracks_with_matched_apollo_cars(tmp_path):
    """The shared KITTI tracking data: two tracks, their Apollo matches, replayed with the KITTI sensor."""
    from kitti_tracks import write_short_tracks

    if not (APOLLO / "models.csv").is_file():
        pytest.skip(f"ApolloCar3D meshes not found in {APOLLO} (expected ../shared/data/cars/apollocar3d next to the "
                    "checkout, or set PCGEN_APOLLO_TEST_DATA)")
    root = write_short_tracks(tmp_path / "kitti" / "training")
    real, matched, sim = tmp_path / "real", tmp_path / "matched", tmp_path / "sim"
    _pcgen("extract", root, "--format", "kitti-tracking", "--out", real)
    _pcgen("meshes", "match", real, "--meshes", f"{APOLLO}?forward=+z&up=-y&units=m", "--out", matched)
    report = json.loads((matched / "match.json").read_text())
    assert len(report["matches"]) == 2 and all(m["score"] < 0.05 for m in report["matches"])
    _pcgen("render", "--poses", real, "--meshes", matched, "--lidar", "kitti", "--out", sim)
    want, got = _rows(real), _rows(sim)
    assert sorted(got) == sorted(want) and len(got) == 8 + 12
    for key, r in want.items():
        assert got[key]["frame_id"] == r["frame_id"] and got[key]["num_points"] > 0
    assert validate_dataset(sim).ok
    for m in report["matches"]:
        keys = [k for k in want if k[0] == m["instance_id"]]
        real_n = np.median([want[k]["num_points"] for k in keys])
        sim_n = np.median([got[k]["num_points"] for k in keys])
        print(f"{m['instance_id']}: {m['model']} (score {m['score']:.4f}); median points per sweep real {real_n:.0f}, "
              f"replayed {sim_n:.0f} over {len(keys)} sweeps")


# -- occlusion by the real scene ------------------------------------------------------------------------
@pytest.fixture(scope="module")
def occluded_real(tmp_path_factory):
    """The occluded synthetic KITTI log (a post between the sensor and track 0) and its extraction."""
    base = tmp_path_factory.mktemp("occluded")
    scene = scenes.write_occluded_kitti_tracking(base / "log" / "training")
    out = base / "real"
    _pcgen("extract", base / "log", "--format", "kitti-tracking", "--out", out)
    return scene, out


@pytest.fixture(scope="module")
def occluded_replays(occluded_real, tmp_path_factory):
    """Noise-free replays of the occluded scene on the sedan mesh, occlusion auto and off."""
    _, real = occluded_real
    base = tmp_path_factory.mktemp("occluded_replays")
    for mode in ("auto", "off"):
        _pcgen("render", "--poses", real, "--meshes", "procedural:1", "--lidar", "kitti", "--no-noise",
               "--occlusion", mode, "--out", base / mode)
    return base / "auto", base / "off"


def _behind_post(scene, row) -> np.ndarray:
    """(N,) bool: the returns of a replayed row whose ray from the row's sensor origin passes through the
    post more than 0.3 m before the return (the post put in the row's canonical frame from the scene's
    own placement of the vehicle, not from the extraction)."""
    from pcgen.raycast import make_caster

    tid, k = int(row["track_id"]), int(row["sweep_index"])
    box_from_sensor = np.linalg.inv(scenes.sensor_from_box(scene.to_sensor[(tid, k)]))
    mpu = row["metres_per_unit"]
    post = (scene.post[0] @ box_from_sensor[:3, :3].T + box_from_sensor[:3, 3]) / mpu
    origin = np.asarray(row["sensor_origin"], np.float64)
    d = np.asarray(row["points"], np.float64) - origin
    r = np.linalg.norm(d, axis=1)
    hits = make_caster(post, scene.post[1]).cast(np.repeat(origin[None], len(d), axis=0), d / r[:, None])
    return hits.t < r - 0.3 / mpu


def _beams(row) -> list[tuple[int, int]]:
    return list(zip(row["ring"], row["column"]))


def test_replay_removes_the_returns_behind_a_real_occluder(occluded_real, occluded_replays):
    """With occlusion (auto: the extraction wrote occluders) the returns of track 0 behind the post are
    removed and the rest kept; without (off) they are there. Track 1, in the open, is untouched. The
    footprints are discrete and the scene's calibration tilts the real rings by about 0.4 deg against the
    replay's, so a few beams at the post's outline go either way: measured 19 to 21 of the about 1200
    returns behind the post kept (1.7 %), 0 to 13 of the about 1100 to 1300 others removed (at most 1 %);
    exactly none of either with the tilt at 0."""
    scene, _ = occluded_real
    auto, off = occluded_replays
    with_occ, without = _rows(auto), _rows(off)
    assert sorted(with_occ) == sorted(without) and len(without) == 6
    manifest = json.loads((auto / "manifest.json").read_text())
    occlusion = manifest["config"]["replay"]["occlusion"]
    assert occlusion["mode"] == "auto" and occlusion["active"] and occlusion["margin_m"] == 0.3
    assert json.loads((off / "manifest.json").read_text())["config"]["replay"]["occlusion"]["active"] is False
    removed = {s["instance_id"]: s["occlusion"]["removed_returns"] for s in manifest["sources"]}
    behind_total = 0
    for key, w in without.items():
        g = with_occ[key]
        kept = set(_beams(g))
        assert kept <= set(_beams(w))  # the occluded replay is the plain one minus some returns
        gone = np.array([b not in kept for b in _beams(w)])
        behind = _behind_post(scene, w)
        if w["track_id"] == "1":
            assert not behind.any() and not gone.any() and g["points"] == w["points"]
            continue
        behind_total += int(behind.sum())
        assert behind.sum() > 500, key  # the plain replay has them
        assert (behind & ~gone).sum() <= 0.03 * behind.sum(), (key, int((behind & ~gone).sum()), int(behind.sum()))
        assert (~behind & gone).sum() <= 0.02 * (~behind).sum(), (key, int((~behind & gone).sum()))
        keep = ~gone
        assert np.asarray(g["points"]).tolist() == np.asarray(w["points"])[keep].tolist()  # the same bytes
    assert removed["kitti-tracking_0000_t0001"] == 0
    assert removed["kitti-tracking_0000_t0000"] == sum(without[k]["num_points"] - with_occ[k]["num_points"] for k in without)
    assert behind_total > 1500
    assert validate_dataset(auto).ok


def test_occlusion_reference_agrees_on_the_scene(occluded_real, occluded_replays):
    """The vectorised footprint test and its loop-over-everything reference give the same occluded
    returns on the scene's real occluders (200 returns of one sweep of track 0, every occluder point)."""
    from pcgen.lidar import resolve_lidar
    from pcgen.occlusion import OcclusionConfig, footprint_ranges, footprint_ranges_reference, occluded_mask, read_occluders

    _, real = occluded_real
    _, off = occluded_replays
    row = _rows(off)[("kitti-tracking_0000_t0000", 1)]
    source = next(s for s in json.loads((real / "manifest.json").read_text())["sources"] if s["track_id"] == "0")
    occ = read_occluders((real / source["occluders"]).read_bytes(), source["occluders"]).of_sweep(1)
    pick = np.random.default_rng(0).choice(row["num_points"], 200, replace=False)
    ring, column = np.asarray(row["ring"])[pick], np.asarray(row["column"])[pick]
    rng = np.asarray(row["return_range"], np.float64)[pick]
    args = (resolve_lidar("kitti"), row["azimuth_phase_deg"], np.asarray(row["sensor_origin"], np.float64), ring, column, occ,
            OcclusionConfig())
    fast, slow = footprint_ranges(*args), footprint_ranges_reference(*args)
    mask = occluded_mask(fast, rng, row["metres_per_unit"], OcclusionConfig())
    assert 20 < mask.sum() < 180 and np.array_equal(mask, occluded_mask(slow, rng, row["metres_per_unit"], OcclusionConfig()))
    assert np.array_equal(np.isfinite(fast), np.isfinite(slow)) and np.allclose(fast[np.isfinite(fast)], slow[np.isfinite(slow)])


def test_occlusion_with_noise_keeps_the_streams_and_any_worker_count(occluded_real, tmp_path):
    """With noise and drop, the occluded replay is the plain one minus the occluded returns, bit for bit
    (the draws of every return are made before anything is removed); two workers write the same bytes."""
    _, real = occluded_real
    args = ["render", "--poses", real, "--meshes", "procedural:1", "--lidar", "kitti"]
    _pcgen(*args, "--out", tmp_path / "on")
    _pcgen(*args, "--out", tmp_path / "on2", "--workers", "2")
    _pcgen(*args, "--occlusion", "off", "--out", tmp_path / "off")
    on, off = _rows(tmp_path / "on"), _rows(tmp_path / "off")
    fewer = 0
    for key, w in off.items():
        g = on[key]
        index = {b: i for i, b in enumerate(_beams(w))}
        sel = [index[b] for b in _beams(g)]  # every kept beam is one of the plain replay's
        for name in ("points", "return_range", "intensity", "incidence_deg"):
            assert np.asarray(g[name]).tolist() == np.asarray(w[name])[sel].tolist(), (key, name)
        fewer += w["num_points"] - g["num_points"]
    assert fewer > 1000
    shards = lambda d: [s["sha256"] for s in json.loads((d / "manifest.json").read_text())["shards"]]  # noqa: E731
    assert shards(tmp_path / "on2") == shards(tmp_path / "on")


def test_occlusion_off_gives_the_bytes_of_a_replay_without_occluders(occluded_real, rendered, tmp_path):
    """--occlusion off writes the shards that a poses folder without occluders gives (an extraction from
    before occluders: the listing removed from its manifest; or a rendered folder), where auto does nothing
    and says so in the manifest."""
    _, real = occluded_real
    bare = tmp_path / "bare"
    shutil.copytree(real, bare)
    manifest = json.loads((bare / "manifest.json").read_text())
    for s in manifest["sources"]:
        for k in ("occluders", "occluders_sha256", "occluder_points"):
            s.pop(k)
    (bare / "manifest.json").write_text(json.dumps(manifest, indent=1))
    args = ["--meshes", "procedural:1", "--lidar", "kitti"]
    _pcgen("render", "--poses", real, *args, "--occlusion", "off", "--out", tmp_path / "off")
    text = _pcgen("render", "--poses", bare, *args, "--out", tmp_path / "auto")
    assert "no occluders" in " ".join(text.split())
    config = json.loads((tmp_path / "auto" / "manifest.json").read_text())["config"]["replay"]["occlusion"]
    assert config["mode"] == "auto" and config["active"] is False and "no occluders" in config["note"]
    shards = lambda d: [s["sha256"] for s in json.loads((d / "manifest.json").read_text())["shards"]]  # noqa: E731
    assert shards(tmp_path / "off") == shards(tmp_path / "auto")
    # a rendered folder has no occluders: auto and off are the same replay
    _pcgen("render", "--poses", rendered, "--meshes", "procedural:2", "--lidar", "kitti", "--out", tmp_path / "r_auto")
    _pcgen("render", "--poses", rendered, "--meshes", "procedural:2", "--lidar", "kitti", "--occlusion", "off",
           "--out", tmp_path / "r_off")
    assert shards(tmp_path / "r_auto") == shards(tmp_path / "r_off")


def test_a_damaged_occluders_file_is_a_recorded_failure(occluded_real, tmp_path):
    """An occluders file rewritten after extraction fails its vehicle (exit 1, the file named); off ignores it."""
    _, real = occluded_real
    copy = tmp_path / "real"
    shutil.copytree(real, copy)
    victim = sorted((copy / "occluders").glob("*t0000.npz"))[0]
    victim.write_bytes(victim.read_bytes()[:-10] + b"0123456789")
    _pcgen("render", "--poses", copy, "--meshes", "procedural:1", "--lidar", "kitti", "--out", tmp_path / "sim", code=1)
    failures = json.loads((tmp_path / "sim" / "manifest.json").read_text())["failures"]
    assert [f["instance_id"] for f in failures] == ["kitti-tracking_0000_t0000"]
    assert "occluders/kitti-tracking_0000_t0000.npz: sha256 does not match" in failures[0]["reason"]
    _pcgen("render", "--poses", copy, "--meshes", "procedural:1", "--lidar", "kitti", "--occlusion", "off", "--out", tmp_path / "off")


@pytest.mark.parametrize("option, value", [("--sweeps", "3"), ("--range-min", "2"), ("--range-max", "9"), ("--height-min", "0.1"),
                                           ("--height-max", "0.9"), ("--real-length", "4.0"), ("--units", "m")])
def test_synthetic_pose_options_are_an_error_with_poses(rendered, tmp_path, option, value):
    """An option of the sampled poses (or of the mesh scale) given with --poses: exit 2, naming it and why."""
    r = CliRunner().invoke(pcgen_cli.app, ["render", "--poses", str(rendered), "--meshes", "procedural:2", option, value,
                                           "--out", str(tmp_path / "sim")])
    assert r.exit_code == 2 and f"error: {option} does not apply with --poses" in r.output, r.output
    assert "pose replay" in r.output and not (tmp_path / "sim").exists()


def test_occlusion_option_needs_poses(tmp_path, rendered):
    r = CliRunner().invoke(pcgen_cli.app, ["render", "--meshes", "procedural:1", "--occlusion", "off", "--out", str(tmp_path / "a")])
    assert r.exit_code == 2 and "--occlusion applies only to pose replay" in r.output
    r = CliRunner().invoke(pcgen_cli.app, ["render", "--poses", str(rendered), "--meshes", "procedural:2", "--occlusion", "on",
                                           "--out", str(tmp_path / "b")])
    assert r.exit_code == 2 and "--occlusion 'on': choose auto or off" in r.output
