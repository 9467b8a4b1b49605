"""pcgen preview on extracted (real) folders: sweeps coloured by frame over the stacked ground truth.

One test set runs on a synthetic KITTI tracking scene made in code (``extract_scenes``), one on two
short tracks of the real KITTI tracking sequence in ``../shared/data/kitti-tracking`` (skipped with a
message when that folder is absent; its files are KITTI's, CC BY-NC-SA 3.0, and stay out of the
repository).
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

import extract_scenes as scenes
from kitti_tracks import write_short_tracks
from data_manifests import Manifest
from pcgen.cli import app
from pcgen.extract import ExtractConfig, extract_dataset, plan_extraction
from pcgen.preview import render_real_preview

runner = CliRunner()

PNG_WIDTH = 1200
"""Pixels: the preview is 12 inches wide at 100 dpi."""


def png_size(path: Path) -> tuple[int, int]:
    """(width, height) from a PNG's IHDR chunk."""
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n", f"{path} is not a PNG"
    return struct.unpack(">II", head[16:24])


def preview(out: Path, png: Path, *extra: str):
    return runner.invoke(app, ["preview", str(out), "--png", str(png), *extra])


def assert_preview_png(png: Path) -> None:
    width, height = png_size(png)
    assert width == PNG_WIDTH and 600 <= height <= 1400, f"{png}: {width} x {height} pixels"


# -- synthetic "real" folder ------------------------------------------------------------------------
@pytest.fixture(scope="module")
def synthetic_out(tmp_path_factory):
    scene = scenes.write_kitti_tracking(tmp_path_factory.mktemp("kitti") / "training", frames=3)
    config = ExtractConfig(format="kitti-tracking")
    out = tmp_path_factory.mktemp("extracted") / "out"
    extract_dataset(plan_extraction(scene.root, config), config, out)
    return out


def test_preview_of_every_synthetic_vehicle(synthetic_out, tmp_path):
    ids = [s["instance_id"] for s in Manifest.load(synthetic_out).sources]
    assert len(ids) == 2, ids
    for instance_id in ids:
        png = tmp_path / f"{instance_id}.png"
        r = preview(synthetic_out, png, "--instance", instance_id)
        assert r.exit_code == 0, r.output
        assert_preview_png(png)
    r = preview(synthetic_out, tmp_path / "first.png")  # default: the first instance
    assert r.exit_code == 0, r.output
    assert_preview_png(tmp_path / "first.png")


def test_unknown_instance_is_one_line(synthetic_out, tmp_path):
    r = preview(synthetic_out, tmp_path / "p.png", "--instance", "kitti-tracking_0000_t0099")
    assert r.exit_code == 2
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "unknown instance" in lines[0], r.output
    assert not (tmp_path / "p.png").exists()


def test_damaged_ground_truth_is_refused(synthetic_out, tmp_path):
    import shutil

    out = tmp_path / "copy"
    shutil.copytree(synthetic_out, out)
    source = Manifest.load(out).sources[0]
    np.save(out / source["ground_truth"], np.zeros((5, 3), np.float32))
    r = preview(out, tmp_path / "p.png", "--instance", source["instance_id"])
    assert r.exit_code == 2 and "sha256" in r.output and len(r.output.strip().splitlines()) == 1, r.output


def test_render_real_preview_without_ground_truth_or_frame_numbers(tmp_path):
    rng = np.random.default_rng(1)
    sweeps = [rng.uniform(-1, 1, (50, 3)).astype(np.float32) * [1, 0.4, 0.35] for _ in range(3)]
    png = render_real_preview(sweeps, ["a", "b", "c"], None, np.array([1.0, 0.4, 0.35]), tmp_path / "p.png", "t")
    assert_preview_png(png)


# -- two short tracks of the real KITTI tracking sequence -------------------------------------------
@pytest.fixture(scope="module")
def real_out(tmp_path_factory):
    root = write_short_tracks(tmp_path_factory.mktemp("kitti_tracking") / "training")
    config = ExtractConfig(format="kitti-tracking")
    out = tmp_path_factory.mktemp("real_extracted") / "out"
    extract_dataset(plan_extraction(root, config), config, out)
    return out


def test_preview_of_real_kitti_tracks(real_out, tmp_path):
    sources = Manifest.load(real_out).sources
    assert sorted(s["track_id"] for s in sources) == ["4", "5"], [s["instance_id"] for s in sources]
    for source in sources:
        png = tmp_path / f"{source['instance_id']}.png"
        r = preview(real_out, png, "--instance", source["instance_id"])
        assert r.exit_code == 0, r.output
        assert_preview_png(png)
    r = preview(real_out, tmp_path / "p.png", "--instance", "nope")
    assert r.exit_code == 2 and len(r.output.strip().splitlines()) == 1 and "unknown instance" in r.output, r.output
