"""Poses drawn from real sweeps (pcgen/pose_pool.py, ``pcgen render --poses-like DIR``)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from pcgen import cli as pcgen_cli
from pcgen.lidar import load_preset
from pcgen.pose_pool import PosePool, PosePoolError, read_pose_pool, sample_pool_poses
from pcgen.render import RenderConfig


def _pcgen(*args, code: int = 0) -> str:
    r = CliRunner().invoke(pcgen_cli.app, [str(a) for a in args])
    assert r.exit_code == code, r.output
    return r.output


def _rows(folder: Path) -> list[dict]:
    files = sorted(folder.glob("*.parquet"))
    return [r for f in files for r in pq.read_table(f, columns=["instance_id", "sweep_index", "azimuth_deg", "range", "height",
                                                                  "metres_per_unit", "num_points"]).to_pylist()]


def _metric(row: dict) -> tuple[float, float, float]:
    return row["azimuth_deg"], row["range"] * row["metres_per_unit"], row["height"] * row["metres_per_unit"]


POOL = PosePool(tracks=(((170.0, 10.0, 1.7), (172.0, 8.0, 1.7), (175.0, 6.0, 1.8), (178.0, 4.0, 1.8)),
                        ((10.0, 20.0, 1.6),)), source="test")


def test_sampled_poses_come_from_one_track_at_its_metric_offsets():
    for iid in (f"car{k}" for k in range(12)):
        poses = sample_pool_poses(POOL, 3, 5, iid, ground_z=-0.4, metres_per_unit=2.0)
        assert len(poses) == 3
        again = sample_pool_poses(POOL, 3, 5, iid, ground_z=-0.4, metres_per_unit=2.0)  # deterministic
        assert all(np.array_equal(p.origin, q.origin) and p.azimuth_deg == q.azimuth_deg for p, q in zip(poses, again))
        metric = [(p.azimuth_deg, p.range * 2.0, p.height * 2.0) for p in poses]
        track = next(t for t in POOL.tracks if metric[0] in t)
        assert all(m in track for m in metric)  # one track
        if len(track) >= 3:  # without replacement, in the track's order
            assert len(set(metric)) == 3 and [track.index(m) for m in metric] == sorted(track.index(m) for m in metric)
        for p in poses:  # the origin is the pose: azimuth, horizontal distance, height above the ground plane
            assert np.hypot(p.origin[0], p.origin[1]) == pytest.approx(p.range)
            assert np.degrees(np.arctan2(p.origin[1], p.origin[0])) == pytest.approx(p.azimuth_deg)
            assert p.origin[2] == pytest.approx(-0.4 + p.height)
    drawn = {sample_pool_poses(POOL, 3, 5, f"car{k}", 0.0, 1.0)[0].azimuth_deg for k in range(40)}
    assert 10.0 in drawn and drawn & {170.0, 172.0}  # both tracks are drawn
    short = next(sample_pool_poses(POOL, 3, s, "x", 0.0, 1.0) for s in range(100)
                 if sample_pool_poses(POOL, 3, s, "x", 0.0, 1.0)[0].azimuth_deg == 10.0)
    assert [p.range for p in short] == [20.0] * 3  # a track shorter than the sweeps: drawn with replacement


def test_an_empty_pool_is_refused():
    with pytest.raises(PosePoolError, match="no poses"):
        PosePool(tracks=())
    with pytest.raises(PosePoolError, match="no poses"):
        PosePool(tracks=((),))


def test_render_poses_like_a_folder(tmp_path):
    """Render cars, then render others with --poses-like that folder: every sweep's metric pose is one of the
    folder's, each vehicle's from one track; without a pool the config (and its hash) has no pose_pool."""
    like = tmp_path / "like"
    _pcgen("render", "--meshes", "procedural:3", "--sweeps", "4", "--seed", "3", "--out", like)
    pool = read_pose_pool(str(like))
    rows = _rows(like)
    assert len(pool.tracks) == 3 and pool.poses == 12
    for track, iid in zip(pool.tracks, sorted({r["instance_id"] for r in rows})):
        mine = sorted((r for r in rows if r["instance_id"] == iid), key=lambda r: r["sweep_index"])
        assert track == tuple(pytest.approx(_metric(r), rel=1e-6) for r in mine)

    out = tmp_path / "out"
    text = _pcgen("render", "--meshes", "procedural:5", "--sweeps", "3", "--lidar", "kitti", "--poses-like", like, "--out", out)
    assert "poses like" in text and "(3 tracks, 12 poses)" in text
    config = json.loads((out / "manifest.json").read_text())["config"]["render"]
    assert config["pose_pool"]["poses"] == 12 and config["pose_pool"]["tracks"] == [[list(p) for p in t] for t in pool.tracks]
    rendered = _rows(out)
    assert len(rendered) == 15 and all(r["num_points"] > 0 for r in rendered)
    for iid in {r["instance_id"] for r in rendered}:
        metric = [_metric(r) for r in rendered if r["instance_id"] == iid]
        track = [t for t in pool.tracks if all(any(np.allclose(m, p, rtol=1e-5, atol=1e-4) for p in t) for m in metric)]
        assert track, f"{iid}: its poses {metric} are not all from one track of the pool"
    assert "pose_pool" not in RenderConfig(lidar=load_preset("kitti")).to_dict()
    assert "rows.pose_range" in _pcgen("validate", out)  # the pool's ranges and heights, on any side: exit 0


def test_poses_like_errors(tmp_path):
    like = tmp_path / "like"
    _pcgen("render", "--meshes", "procedural:1", "--sweeps", "2", "--out", like)
    assert "--poses-like does not apply with --poses" in _pcgen("render", "--meshes", "procedural:1", "--poses", like,
                                                                "--poses-like", like, "--out", tmp_path / "a", code=2)
    assert "--range-min does not apply with --poses-like" in _pcgen("render", "--meshes", "procedural:1", "--poses-like", like,
                                                                    "--range-min", "4", "--out", tmp_path / "b", code=2)
    assert "--poses-like:" in _pcgen("render", "--meshes", "procedural:1", "--poses-like", tmp_path / "nope",
                                     "--out", tmp_path / "c", code=2)
    assert not (tmp_path / "c").exists()


def test_poses_like_two_real_kitti_tracks(tmp_path):
    """The viewpoints of two real KITTI tracks (seen from behind and the side) on procedural cars."""
    from kitti_tracks import write_short_tracks

    root = write_short_tracks(tmp_path / "kitti" / "training")
    real = tmp_path / "real"
    _pcgen("extract", root.parent, "--format", "kitti-tracking", "--out", real)
    pool = read_pose_pool(str(real))
    assert len(pool.tracks) == 2 and pool.poses == sum(1 for _ in _rows(real))
    out = tmp_path / "out"
    _pcgen("render", "--meshes", "procedural:4", "--lidar", "kitti", "--poses-like", real, "--out", out)
    real_az = {round(r["azimuth_deg"], 3) for r in _rows(real)}
    rendered = _rows(out)
    assert len(rendered) == 24 and {round(r["azimuth_deg"], 3) for r in rendered} <= real_az
    _pcgen("validate", out)
