"""``pcgen compare SIM REAL`` (pcgen/compare.py): counts, DCD, one-sided distances, rings, reports, exit codes."""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

import extract_scenes as scenes
from kitti_tracks import REAL_TRACKS, write_short_tracks
from pcgen import cli as pcgen_cli
from pcgen.compare import (
    ALPHA_PER_M, SweepCloud, compare_sweeps, dcd, dcd_reference, elevation_deg, estimate_rings, figure_keys, read_sweeps,
)
from pcgen.lidar import resolve_lidar

KITTI = np.asarray(resolve_lidar("kitti").inclinations_deg)


def _pcgen(*args, code: int = 0) -> str:
    r = CliRunner().invoke(pcgen_cli.app, [str(a) for a in args])
    assert r.exit_code == code, r.output
    return r.output


@pytest.fixture(scope="module")
def rendered(tmp_path_factory) -> Path:
    """Two procedural vehicles, 3 KITTI sweeps each, noise and drop on (true rings in the rows)."""
    out = tmp_path_factory.mktemp("rendered") / "r"
    _pcgen("render", "--meshes", "procedural:2", "--lidar", "kitti", "--sweeps", "3", "--out", out)
    return out


# -- DCD ---------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("n, m, alpha", [(1, 1, 10.0), (40, 60, 10.0), (75, 30, 3.0), (50, 50, 100.0)])
def test_dcd_equals_the_reference(n, m, alpha):
    """The vectorised DCD (KD-tree, bincount) equals the brute-force formula on random sets, including sets
    of different sizes where several points share one nearest neighbour (n_hat > 1)."""
    rng = np.random.default_rng(n * 1000 + m)
    a, b = rng.normal(size=(n, 3)) * 0.3, rng.normal(size=(m, 3)) * 0.3 + 0.05
    assert dcd(a, b, alpha) == pytest.approx(dcd_reference(a.tolist(), b.tolist(), alpha), abs=1e-12)
    assert dcd(b, a, alpha) == pytest.approx(dcd(a, b, alpha), abs=1e-12)  # symmetric
    assert 0.0 <= dcd(a, b, alpha) < 1.0


def test_dcd_limits():
    rng = np.random.default_rng(0)
    a = rng.uniform(-1, 1, size=(200, 3))
    assert dcd(a, a) == 0.0 == dcd_reference(a, a)
    shifted = a + [0.05, 0.0, 0.0]
    assert 0.1 < dcd(a, shifted) < 1.0  # 5 cm at alpha 10/m: about 1 - exp(-0.5) where neighbours stay paired
    assert dcd(a, a + [100.0, 0, 0]) == pytest.approx(1.0, abs=1e-12)
    # density: the same surface sampled twice as densely is farther than the same density (n_hat = 2)
    twice = np.concatenate([a, a + 1e-4])
    assert dcd(a, twice) > 0.2
    assert dcd(np.zeros((0, 3)), a) == 1.0 and dcd(np.zeros((0, 3)), np.zeros((0, 3))) == 0.0


# -- rings -------------------------------------------------------------------------------------------------
def test_ring_estimation_recovers_rendered_rings(rendered):
    """Rendered KITTI rows hold their true ring; set to -1 and estimated from the elevation (with the
    per-sweep offset search), the rings agree, also after a known elevation offset of 0.1 deg."""
    sweeps, _ = read_sweeps(rendered)
    total = agree = agree_shifted = 0
    for key, c in sweeps.items():
        elev = elevation_deg(c.points, c.origin)
        est, off = estimate_rings(elev, KITTI)
        assert abs(off) < 0.02, (key, off)
        total += len(est)
        agree += int(np.sum(est == c.ring))
        est2, off2 = estimate_rings(elev + 0.1, KITTI)
        if len(elev) >= 20:
            assert off2 == pytest.approx(0.1, abs=0.02), (key, off2)
        agree_shifted += int(np.sum(est2 == c.ring))
    assert total > 1000 and agree / total > 0.995 and agree_shifted / total > 0.99, (total, agree, agree_shifted)
    # through compare: the real side's rings are -1, the per-ring counts still match the true ones
    real = {k: dataclasses.replace(c, ring=np.full(len(c.ring), -1), is_real=True) for k, c in sweeps.items()}
    rows, summary, _ = compare_sweeps(sweeps, real, KITTI)
    sim_ring, real_ring = np.asarray(summary["per_ring"]["sim"]), np.asarray(summary["per_ring"]["real"])
    assert summary["rings"]["real"]["estimated_sweeps"] == len(sweeps) and summary["rings"]["sim"]["estimated_sweeps"] == 0
    assert np.abs(sim_ring - real_ring).sum() / sim_ring.sum() < 0.01
    assert summary["ring_estimate_agreement"] > 0.995


def test_shifted_copy_has_positive_dcd(rendered):
    sweeps, _ = read_sweeps(rendered)
    moved = {k: dataclasses.replace(c, points=c.points + [0.05, 0.0, 0.0]) for k, c in sweeps.items()}
    rows, summary, _ = compare_sweeps(moved, sweeps, KITTI)
    assert summary["median_count_ratio"] == 1.0 and summary["median_abs_log_count_ratio"] == 0.0
    assert all(r["dcd"] > 0.05 for r in rows)
    assert 0.0 < summary["nn_sim_to_real_m_mean"] <= 0.05 + 1e-9 and 0.0 < summary["nn_real_to_sim_m_mean"] <= 0.05 + 1e-9


def test_figure_keys_are_deterministic():
    rows = [{"instance_id": f"v{k % 3}", "sweep_index": k, "points_real": (k * 37) % 11} for k in range(20)]
    keys = figure_keys(rows, 4)
    assert keys == figure_keys(list(reversed(rows)), 4) and len(keys) == 4
    assert max(rows, key=lambda r: (r["points_real"], r["instance_id"], r["sweep_index"]))["sweep_index"] == keys[-1][1]
    assert figure_keys(rows, 0) == [] and len(figure_keys(rows[:2], 4)) == 2


# -- the command -------------------------------------------------------------------------------------------
def test_compare_a_folder_with_itself(rendered, tmp_path):
    """Ratio 1, DCD 0, both one-sided distances 0, equal per-ring counts; every file written; exit 0."""
    out = tmp_path / "cmp"
    _pcgen("compare", rendered, rendered, "--out", out, "--figure-sweeps", "2")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["sweeps"] == 6 and summary["unmatched"] == {"count": 0, "sim_only": [], "real_only": []}
    assert summary["median_count_ratio"] == 1.0 and summary["median_abs_log_count_ratio"] == 0.0
    assert summary["dcd_mean"] == 0.0 and summary["nn_sim_to_real_m_mean"] == 0.0 == summary["nn_real_to_sim_m_mean"]
    assert summary["per_ring"]["sim"] == summary["per_ring"]["real"] and sum(summary["per_ring"]["sim"]) == summary["points_sim"]
    assert summary["alpha_per_m"] == ALPHA_PER_M
    for name in ("range_m", "elevation_deg", "incidence_deg"):
        h = summary["histograms"][name]
        assert h["sim"] == h["real"] and len(h["sim"]) == len(h["edges"]) - 1 and sum(h["sim"]) == summary["points_sim"]
    with open(out / "sweeps.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 6 and {"instance_id", "sweep_index", "points_sim", "points_real", "dcd", "count_ratio",
                               "nn_sim_to_real_m", "nn_real_to_sim_m"} <= set(rows[0])
    assert all(float(r["dcd"]) == 0.0 and float(r["count_ratio"]) == 1.0 for r in rows)
    assert sorted(p.name for p in (out / "figures").iterdir()) == sorted(Path(f).name for f in summary["figures"])
    assert len(summary["figures"]) == 3 and (out / "figures" / "histograms.png").read_bytes()[:4] == b"\x89PNG"
    assert "# pcgen compare" in (out / "report.md").read_text()


def test_unmatched_sweeps_are_named_and_exit_1(tmp_path):
    sim, real = tmp_path / "sim", tmp_path / "real"
    _pcgen("render", "--meshes", "procedural:1", "--lidar", "kitti", "--sweeps", "3", "--out", sim)
    _pcgen("render", "--meshes", "procedural:1", "--lidar", "kitti", "--sweeps", "2", "--out", real)
    _pcgen("compare", sim, real, "--out", tmp_path / "cmp", "--no-figures", code=1)
    summary = json.loads((tmp_path / "cmp" / "summary.json").read_text())
    assert summary["sweeps"] == 2 and summary["unmatched"] == {"count": 1, "sim_only": ["sedan-0000/2"], "real_only": []}
    assert not (tmp_path / "cmp" / "figures").exists()


def test_no_shared_sweeps_is_exit_2(rendered, tmp_path):
    base = tmp_path / "log"
    scenes.write_kitti_tracking(base / "training", frames=3)
    _pcgen("extract", base, "--format", "kitti-tracking", "--out", tmp_path / "real")
    r = CliRunner().invoke(pcgen_cli.app, ["compare", str(rendered), str(tmp_path / "real"), "--out", str(tmp_path / "cmp")])
    assert r.exit_code == 2, r.output
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: no shared sweeps"), r.output
    r = CliRunner().invoke(pcgen_cli.app, ["compare", str(rendered), str(tmp_path / "nope"), "--out", str(tmp_path / "cmp2")])
    assert r.exit_code == 2 and "error:" in r.output


def test_compare_on_two_real_kitti_tracks(tmp_path):
    """extract -> replay (one procedural mesh) -> compare on tracks 4 and 5 of the shared KITTI sequence."""
    root = write_short_tracks(tmp_path / "kitti" / "training")
    real, sim, out = tmp_path / "real", tmp_path / "sim", tmp_path / "cmp"
    _pcgen("extract", root.parent, "--format", "kitti-tracking", "--out", real)
    _pcgen("render", "--poses", real, "--meshes", "procedural:1", "--lidar", "kitti", "--out", sim)
    _pcgen("compare", sim, real, "--out", out, "--figure-sweeps", "1")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["sweeps"] == 20 and summary["unmatched"]["count"] == 0
    assert sorted(summary["per_instance"]) == [f"kitti-tracking_0000_t{t:04d}" for t in sorted(REAL_TRACKS)]
    assert summary["rings"]["real"]["estimated_sweeps"] == 20 and summary["rings"]["sim"]["estimated_sweeps"] == 0
    assert sum(summary["per_ring"]["real"]) == summary["points_real"] > 0
    assert sum(summary["histograms"]["incidence_deg"]["real"]) == 0 < sum(summary["histograms"]["incidence_deg"]["sim"])
    assert summary["median_count_ratio"] > 1.0 and 0.0 < summary["dcd_mean"] < 1.0
    assert 0.0 < summary["nn_real_to_sim_m_mean"] < 1.0
