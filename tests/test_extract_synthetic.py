"""pcgen extract on synthetic scenes with known answers: procedural vehicles on a ground plane, scanned
by pcgen's KITTI sensor model, written as a KITTI tracking sequence (tilted calibration) and in the
generic tracks format (.bin, .npy, .pcd, .ply frames and world poses), then extracted back.

Every extracted point must lie on the normalised mesh, be exactly one of the vehicle's returns
above the ground cut, be visible from the extracted sensor origin; ground returns must be gone.
"""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import Killed, kill_after, surface_distance
from scipy.spatial import cKDTree
from typer.testing import CliRunner

import extract_scenes as scenes
from data_manifests import Manifest, validate_dataset
from pcgen.cli import app
from pcgen.extract import ExtractConfig, extract_dataset, plan_extraction
from pcgen.job import JobError
from pcgen.occlusion import read_occluders
from pcgen.raycast import make_caster

runner = CliRunner()

MATCH_TOL = 1e-6
"""Canonical units: an extracted point vs the vehicle return it comes from (measured: 9e-8)."""
SURFACE_TOL = 1e-5
"""Canonical units (20 um): distance of an extracted point to the normalised mesh (measured: 9e-7; the
scans are float32 at about 15 m)."""
VISIBILITY_TOL = 1e-4
"""Canonical units: first hit from the sensor origin toward a point vs the point's distance (measured:
3e-5; open3d casts in float32)."""


@pytest.fixture(scope="module")
def kitti_scene(tmp_path_factory):
    return scenes.write_kitti_tracking(tmp_path_factory.mktemp("kitti") / "training")


@pytest.fixture(scope="module")
def kitti_out(kitti_scene, tmp_path_factory):
    config = ExtractConfig(format="kitti-tracking")
    out = tmp_path_factory.mktemp("kitti_out") / "out"
    summary = extract_dataset(plan_extraction(kitti_scene.root.parent, config), config, out)  # ROOT, not ROOT/training
    return out, summary


@pytest.fixture(scope="module")
def tracks_scene(tmp_path_factory):
    return scenes.write_tracks(tmp_path_factory.mktemp("tracks") / "root")


def rows_by_instance(out):
    rows = [r for p in sorted(out.glob("sweeps-*.parquet")) for r in pq.read_table(p).to_pylist()]
    grouped = {}
    for r in rows:
        grouped.setdefault(r["instance_id"], []).append(r)
    return grouped


def shard_bytes(out):
    files = (sorted(out.glob("sweeps-*.parquet")) + sorted((out / "ground_truth").glob("*.npy"))
             + sorted((out / "occluders").glob("*.npz")))
    return {p.relative_to(out).as_posix(): p.read_bytes() for p in files}


def check_sweep(row, vehicle, expected_box_m, expected_intensity, expected_origin_box_m, ground_height_m=0.1):
    """One extracted sweep against the scene: expected_box_m (K, 3) the vehicle's returns in its box frame (metres)."""
    mpu = vehicle.metres_per_unit
    l, w, h = vehicle.size_m
    pts = np.asarray(row["points"], dtype=np.float64)
    origin = np.asarray(row["sensor_origin"], dtype=np.float64)
    assert row["num_points"] == len(pts) > 100
    assert row["metres_per_unit"] == pytest.approx(l / 2, rel=1e-6) and l / 2 == pytest.approx(mpu, rel=1e-6)

    # The vehicle's returns above the ground cut, nothing else (ground returns are not vehicle returns).
    keep = expected_box_m[:, 2] >= -h / 2 + ground_height_m
    expected = expected_box_m[keep] / mpu
    assert len(pts) == len(expected), f"{len(pts)} points extracted, {len(expected)} vehicle returns above the cut"
    dist, idx = cKDTree(expected).query(pts)
    assert dist.max() < MATCH_TOL, f"worst point {dist.max():.2e} from its return (point {int(dist.argmax())})"
    assert len(set(idx.tolist())) == len(pts)
    if expected_intensity is not None:
        got = np.asarray(row["intensity"], dtype=np.float32)
        assert np.abs(got - expected_intensity[keep][idx]).max() < 1e-6
    assert pts[:, 2].min() >= (-h / 2 + ground_height_m) / mpu - 1e-6

    # On the normalised mesh.
    on_mesh = surface_distance(vehicle.vertices, vehicle.faces, pts)
    assert on_mesh.max() < SURFACE_TOL, f"worst point {on_mesh.max():.2e} off the mesh"

    # Sensor origin and the pose fields derived from it.
    np.testing.assert_allclose(origin, expected_origin_box_m / mpu, atol=1e-6)  # measured: 3e-7
    assert row["azimuth_deg"] == pytest.approx(np.degrees(np.arctan2(origin[1], origin[0])), abs=1e-3)
    assert row["range"] == pytest.approx(np.hypot(origin[0], origin[1]), rel=1e-5)
    assert row["height"] == pytest.approx(origin[2] + h / l, abs=1e-5)
    ranges = np.linalg.norm(pts - origin, axis=1)
    np.testing.assert_allclose(row["return_range"], ranges, rtol=1e-5)
    # Every point is the first surface seen from the origin: the sensor origin is right.
    caster = make_caster(vehicle.vertices, vehicle.faces)
    hits = caster.cast(np.repeat(origin[None], len(pts), axis=0), (pts - origin) / ranges[:, None])
    err = np.abs(hits.t - ranges)
    assert np.median(err) < VISIBILITY_TOL / 4 and err.max() < VISIBILITY_TOL, f"worst visibility error {err.max():.2e}"


def test_kitti_tracking_round_trip(kitti_scene, kitti_out):
    out, summary = kitti_out
    assert summary.instances == 2 and summary.sweeps == 8 and not summary.failures
    report = validate_dataset(out)
    assert report.ok, report.render_text()
    manifest = Manifest.load(out)
    assert "range" not in manifest.expectations and "one_side" not in manifest.expectations
    grouped = rows_by_instance(out)
    assert sorted(grouped) == ["kitti-tracking_0000_t0000", "kitti-tracking_0000_t0001"]  # the pedestrian is not a vehicle
    rect_velo = kitti_scene.rect_velo
    for tid, vehicle in kitti_scene.vehicles.items():
        rows = grouped[f"kitti-tracking_0000_t{tid:04d}"]
        assert [r["sweep_index"] for r in rows] == [0, 1, 2, 3]
        assert [r["frame_id"] for r in rows] == ["000000", "000001", "000002", "000003"]
        assert {r["track_id"] for r in rows} == {str(tid)} and all(r["is_real"] for r in rows)
        assert {r["lidar"] for r in rows} == {"kitti"} and {r["split"] for r in rows} == {"test"}
        for k, row in enumerate(rows):
            box = kitti_scene.boxes[(tid, k)]
            scan = kitti_scene.scans[k]
            rect = scan.vehicle_points.astype(np.float64) @ rect_velo[:3, :3].T + rect_velo[:3, 3]
            local = scenes.rect_to_box(box, rect)
            mine = (np.abs(local) <= np.array([box.l, box.w, box.h]) / 2 + 0.05).all(axis=1)  # this vehicle's returns
            origin_box = scenes.rect_to_box(box, rect_velo[:3, 3][None])[0]  # the LiDAR at (0, 0, 0)
            check_sweep(row, vehicle, local[mine], scan.vehicle_intensity[mine], origin_box)
    source = next(s for s in manifest.sources if s["instance_id"].endswith("t0000"))
    assert source["ground_points_removed"] > 100 and source["dropped_frames"] == []
    assert source["calib"] == "calib/0000.txt" and source["sequence"] == "0000"
    assert source["labels"][0] == "label_02/0000.txt line 1"
    truth = np.load(out / source["ground_truth"])
    stacked = np.concatenate([np.asarray(r["points"]) for r in grouped["kitti-tracking_0000_t0000"]])
    assert truth.shape[1] == 3 and 0.9 * len(stacked) < len(truth) <= len(stacked)
    assert source["ground_truth_points"] == len(truth)


def test_tracks_format_round_trip(tracks_scene, tmp_path):
    config = ExtractConfig(format="tracks", min_frames=4)
    plan = plan_extraction(tracks_scene.root, config)
    assert [it.instance_id for it in plan.items] == ["tracks_car-7"]
    summary = extract_dataset(plan, config, tmp_path / "out")
    assert summary.instances == 1 and summary.sweeps == 4 and not summary.failures
    report = validate_dataset(tmp_path / "out")
    assert report.ok, report.render_text()
    rows = rows_by_instance(tmp_path / "out")["tracks_car-7"]
    assert [r["frame_id"] for r in rows] == ["0000", "0001", "0002", "0003"]
    assert {r["track_id"] for r in rows} == {"car-7"} and {r["lidar"] for r in rows} == {"unknown"}
    vehicle = tracks_scene.vehicle
    for row in rows:
        centre, yaw = tracks_scene.boxes[row["frame_id"]]
        scan = tracks_scene.scans[row["frame_id"]]
        local = (scan.vehicle_points.astype(np.float64) - centre) @ scenes.rz(yaw)
        origin_box = (-centre) @ scenes.rz(yaw)
        check_sweep(row, vehicle, local, scan.vehicle_intensity, origin_box)
        # The LiDAR is 1.73 m above the ground plane.
        assert row["height"] * vehicle.metres_per_unit == pytest.approx(scenes.SENSOR_HEIGHT_M, abs=1e-4)
    source = Manifest.load(tmp_path / "out").sources[0]
    assert source["poses"] == "poses.csv" and source["boxes"] == "boxes.csv" and source["category"] == "car"
    world = np.load(tmp_path / "out" / source["world_poses"])
    for k, frame in enumerate(source["frames"]):
        centre, yaw = tracks_scene.boxes[frame]
        sensor_from_box = np.eye(4)
        sensor_from_box[:3, :3], sensor_from_box[:3, 3] = scenes.rz(yaw), centre
        np.testing.assert_allclose(world[k], tracks_scene.world_from_sensor[frame] @ sensor_from_box, atol=1e-12)


def test_same_bytes_for_one_and_two_workers(kitti_scene, kitti_out, tmp_path):
    out, _ = kitti_out
    config = ExtractConfig(format="kitti-tracking")
    plan = plan_extraction(kitti_scene.root, config)
    extract_dataset(plan, config, tmp_path / "w2", workers=2)
    assert shard_bytes(tmp_path / "w2") == shard_bytes(out)
    # The manifests differ only in their timing.
    a, b = Manifest.load(out), Manifest.load(tmp_path / "w2")
    assert a.config_hash == b.config_hash and a.sources == b.sources and a.shards == b.shards


def test_interrupted_run_resumes_to_the_same_bytes(kitti_scene, tmp_path):
    config = ExtractConfig(format="kitti-tracking")
    plan = plan_extraction(kitti_scene.root, config)
    extract_dataset(plan, config, tmp_path / "full", max_rows=1)

    with pytest.raises(Killed):
        extract_dataset(plan, config, tmp_path / "cut", max_rows=1, on_progress=kill_after(1))
    cut = Manifest.load(tmp_path / "cut")
    assert cut.status == "in_progress" and len(cut.shards) == 1
    assert not validate_dataset(tmp_path / "cut").ok
    summary = extract_dataset(plan, config, tmp_path / "cut", max_rows=1)
    assert summary.resumed_instances == 1 and summary.instances == 2
    assert shard_bytes(tmp_path / "cut") == shard_bytes(tmp_path / "full")
    assert validate_dataset(tmp_path / "cut").ok
    assert extract_dataset(plan, config, tmp_path / "cut", max_rows=1).already_complete
    with pytest.raises(JobError, match="different job"):
        other = ExtractConfig(format="kitti-tracking", margin_m=0.2)
        extract_dataset(plan_extraction(kitti_scene.root, other), other, tmp_path / "cut", max_rows=1)


def test_cli_extract_and_validate(kitti_scene, tmp_path):
    out = tmp_path / "cli"
    r = runner.invoke(app, ["extract", str(kitti_scene.root), "--format", "kitti-tracking", "--out", str(out),
                            "--min-frames", "4", "--categories", "car"])
    assert r.exit_code == 0, r.output
    assert "vehicles" in r.output and "sweeps" in r.output and "ground points removed" in r.output
    grouped = rows_by_instance(out)
    assert list(grouped) == ["kitti-tracking_0000_t0000"]  # only the Car: categories match case-insensitively
    r = runner.invoke(app, ["validate", str(out), "--json"])
    assert r.exit_code == 0 and json.loads(r.output)["ok"] is True
    r = runner.invoke(app, ["extract", str(kitti_scene.root), "--format", "kitti-tracking", "--out", str(out),
                            "--min-frames", "4", "--categories", "car"])
    assert r.exit_code == 0 and "already complete" in " ".join(r.output.split())  # rich wraps long lines


@pytest.fixture(scope="module")
def occluded(tmp_path_factory):
    """The occluded KITTI tracking scene (a post in front of track 0) and its extraction."""
    scene = scenes.write_occluded_kitti_tracking(tmp_path_factory.mktemp("occluded") / "training")
    config = ExtractConfig(format="kitti-tracking")
    out = tmp_path_factory.mktemp("occluded_out") / "out"
    extract_dataset(plan_extraction(scene.kitti.root, config), config, out)
    return scene, out


def test_occluders_hold_what_hides_the_vehicle_and_not_the_vehicle(occluded):
    """occluders/<instance_id>.npz (listed with its sha256) holds, per sweep, scan points in the canonical
    frame: every scan point that hides the vehicle (the ray through it goes on to hit the vehicle) is
    there, the post's among them for track 0 and none for track 1 (the post is not in its window), and
    none is the vehicle's own (inside its grown box)."""
    scene, out = occluded
    manifest = Manifest.load(out)
    assert validate_dataset(out).ok
    post_v, post_f = scene.post
    post_lo, post_hi = post_v.min(axis=0) - 1e-4, post_v.max(axis=0) + 1e-4
    for source in manifest.sources:
        tid = int(source["track_id"])
        vehicle = scene.kitti.vehicles[tid]
        assert source["occluders"] == f"occluders/{source['instance_id']}.npz"
        occ = read_occluders((out / source["occluders"]).read_bytes(), source["occluders"], source["occluders_sha256"])
        assert source["occluder_points"] == len(occ.points) > 0
        mpu = source["metres_per_unit"]
        size = np.asarray(source["size_m"])
        on_post = 0
        for k in range(len(source["frames"])):
            to_sensor = scene.to_sensor[(tid, k)]
            box = occ.of_sweep(k).astype(np.float64) * mpu  # box frame, metres
            assert not (np.abs(box) <= size / 2 + 0.1 - 1e-4).all(axis=1).any(), "a point of the vehicle's grown box"
            sensor = to_sensor(box)
            scan = scene.kitti.scans[k].points.astype(np.float64)
            dist, idx = cKDTree(scan).query(sensor)
            assert dist.max() < 1e-4, "an occluder that is no scan point"
            post = ((sensor >= post_lo) & (sensor <= post_hi)).all(axis=1)
            on_post += int(post.sum())
            # the scan points whose ray would go on to hit the vehicle (more than 5 cm behind them)
            r = np.linalg.norm(scan, axis=1)
            hits = make_caster(to_sensor(scenes.box_metres(vehicle)), vehicle.faces).cast(np.zeros_like(scan), scan / r[:, None])
            hiding = np.flatnonzero(np.isfinite(hits.t) & (hits.t > r + 0.05))
            assert set(hiding.tolist()) <= set(idx.tolist()), f"track {tid} sweep {k}: a point hiding it is missing"
            if tid == 0:
                assert len(hiding) > 100
        assert (on_post > 300) if tid == 0 else (on_post == 0), (tid, on_post)
