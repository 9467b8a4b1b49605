"""Sweep and latent subsets (the inputs of the sweep-count and points-per-sweep studies)."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from data_manifests import validate_dataset
from mvdeepsdf.ops.fps import farthest_point_indices_reference
from mvdeepsdf.data.latents import read_latents, write_latents
from mvdeepsdf.data.subsets import POINT_COLUMNS, choose_sweeps, subset_latents, subset_sweeps, sweep_counts
from mvdeepsdf.data.sweeps import SweepDataError, SweepReader
from sdf_fixtures import SHAPES
from test_fit_latents import write_sweep_folder

A, B = list(SHAPES)[:2]


def _rows(folder):
    return pa.concat_tables([pq.read_table(p) for p in sorted(folder.glob("*.parquet"))]).to_pylist()


def test_first_sweeps_and_fps_points_keep_every_column_aligned(tmp_path):
    src = write_sweep_folder(tmp_path / "src", [A, B], sweeps=4, points=150)
    s = subset_sweeps(src, tmp_path / "sub", max_sweeps=3, points=40)
    assert (s.vehicles, s.sweeps, s.points) == (2, 6, 6 * 40)
    assert s.keys == {(i, k) for i in (A, B) for k in range(3)}
    before = {(r["instance_id"], r["sweep_index"]): r for r in _rows(src)}
    for row in _rows(tmp_path / "sub"):
        orig = before[(row["instance_id"], row["sweep_index"])]
        assert row["sweep_index"] < 3 and row["num_points"] == 40
        keep = np.sort(farthest_point_indices_reference(np.asarray(orig["points"], np.float32), 40))
        for name in POINT_COLUMNS:
            assert row[name] == [orig[name][i] for i in keep], name
        assert {k: v for k, v in row.items() if k not in (*POINT_COLUMNS, "num_points")} == \
               {k: v for k, v in orig.items() if k not in (*POINT_COLUMNS, "num_points")}
    report = validate_dataset(tmp_path / "sub")
    assert report.ok, report.issues
    assert len(list(SweepReader(tmp_path / "sub").vehicles())) == 2


def test_short_sweeps_are_kept_whole_and_split_filters(tmp_path):
    src = write_sweep_folder(tmp_path / "src", [A], sweeps=2, points=30)
    s = subset_sweeps(src, tmp_path / "sub", points=64)
    assert s.points == 60 and _rows(tmp_path / "sub") == _rows(src)
    with pytest.raises(SweepDataError, match="no sweeps left"):
        subset_sweeps(src, tmp_path / "none", split="train")
    with pytest.raises(SweepDataError, match="no such folder"):
        subset_sweeps(tmp_path / "missing", tmp_path / "x")
    with pytest.raises(ValueError):
        subset_sweeps(src, tmp_path / "x", points=0)


def test_choose_sweeps_spread_and_densest():
    counts = {"a": [(i, n) for i, n in enumerate([5, 50, 7, 40, 9, 60, 3, 20, 11, 30])], "short": [(2, 9), (0, 4)]}
    # spread: round(linspace(0, 9, 4)) = 0, 3, 6, 9 (first and last included); a short track keeps all, in order.
    assert choose_sweeps(counts, 4) == {"a": [0, 3, 6, 9], "short": [0, 2]}
    # densest: the 4 with the most points (60, 50, 40, 30), returned in track order.
    assert choose_sweeps(counts, 4, "densest") == {"a": [1, 3, 5, 9], "short": [0, 2]}
    assert choose_sweeps({"t": [(0, 5), (1, 5), (2, 5)]}, 2, "densest") == {"t": [0, 1]}  # ties: lower index
    assert choose_sweeps(counts, 1)["a"] == [0]
    assert choose_sweeps(counts, 10) == choose_sweeps(counts, 20) == {"a": list(range(10)), "short": [0, 2]}
    with pytest.raises(ValueError, match="unknown sweep rule"):
        choose_sweeps(counts, 4, "random")
    with pytest.raises(ValueError, match=">= 1"):
        choose_sweeps(counts, 0)


def test_keep_writes_the_chosen_sweeps_with_their_indices(tmp_path):
    src = write_sweep_folder(tmp_path / "src", [A, B], sweeps=5, points=30)
    counts = sweep_counts(src)
    assert {iid: sorted(i for i, _ in v) for iid, v in counts.items()} == {A: list(range(5)), B: list(range(5))}
    assert sorted((iid, i, n) for iid, v in counts.items() for i, n in v) == \
           sorted((r["instance_id"], r["sweep_index"], r["num_points"]) for r in _rows(src))
    chosen = choose_sweeps(counts, 3)
    assert chosen == {A: [0, 2, 4], B: [0, 2, 4]}
    s = subset_sweeps(src, tmp_path / "sub", keep={A: chosen[A], B: [1]})
    assert s.keys == {(A, 0), (A, 1), (A, 2), (B, 0)}  # renumbered in order: the data contract's 0..k-1
    before = {(r["instance_id"], r["sweep_index"]): r for r in _rows(src)}
    source_index = {(A, 0): 0, (A, 1): 2, (A, 2): 4, (B, 0): 1}
    for row in _rows(tmp_path / "sub"):
        orig = before[(row["instance_id"], source_index[(row["instance_id"], row["sweep_index"])])]
        assert row == {**orig, "sweep_index": row["sweep_index"]}
    report = validate_dataset(tmp_path / "sub")
    assert report.ok, report.issues
    assert [len(v.sweeps) for v in SweepReader(tmp_path / "sub").vehicles()] == [3, 1]
    assert subset_sweeps(src, tmp_path / "one", keep={A: [3]}).keys == {(A, 0)}


def test_latent_subset_keeps_only_the_kept_sweeps(tmp_path):
    ids = ["a", "a", "a", "b", "b"]
    sweeps = [0, 1, 2, 0, 1]
    z = np.arange(10, dtype=np.float32).reshape(5, 2)
    write_latents(tmp_path / "lat", ids, z, decoder_id="d", protocol="fast", kind="sweep", sweep_index=sweeps)
    n = subset_latents(tmp_path / "lat", tmp_path / "sub", {("a", 0), ("a", 2), ("b", 1), ("c", 0)})
    t = read_latents(tmp_path / "sub")
    assert n == 3 and t.instance_ids == ("a", "a", "b") and t.sweep_index.tolist() == [0, 2, 1]
    np.testing.assert_array_equal(t.latents, z[[0, 2, 4]])
    with pytest.raises(SweepDataError, match="none of its codes"):
        subset_latents(tmp_path / "lat", tmp_path / "none", {("z", 0)})
