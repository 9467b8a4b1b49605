"""The report figures (mvdeepsdf.evaluation.figures): the vehicle grid and the overview page."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from mvdeepsdf.evaluation.figures import (
    MethodCloud,
    OverviewCell,
    main_method,
    overview_figure,
    overview_layout,
    subsample,
    vehicle_figure,
    vehicle_layout,
)


def _png_size(png: bytes) -> tuple[int, int]:
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", png[16:24])


def _box(n: int, seed: int, shift: float = 0.0) -> np.ndarray:
    """(n, 3) points on a car-sized box's surface (canonical frame: x length 2, y width 0.8, z height 0.6)."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(-1, 1, (n, 3))
    axis = rng.integers(0, 3, n)
    p[np.arange(n), axis] = np.sign(p[np.arange(n), axis])
    return p * np.array([1.0, 0.4, 0.3]) + shift


def _methods(n: int) -> list[MethodCloud]:
    return [MethodCloud(f"method {i}", _box(600, i, 0.01 * i), 1.0 + i, recall=None if i % 2 else 95.0,
                        sweep_index=i if i == 1 else None) for i in range(n)]


def _sweeps() -> list[np.ndarray]:
    gt = _box(900, 99)
    return [gt[gt[:, 1] < 0][:200] + 0.01 * k for k in range(3)]


def test_vehicle_grid_rows_size_and_determinism():
    gt = _box(1000, 7)
    one = vehicle_figure("car_a", gt, _methods(1), _sweeps(), max_points=300)
    three = vehicle_figure("car_a", gt, _methods(3), _sweeps(), max_points=300)
    no_sweeps = vehicle_figure("car_a", gt, _methods(3), None, max_points=300)
    w1, h1 = _png_size(one)
    w3, h3 = _png_size(three)
    assert (w1, h1) == (vehicle_layout(3).width_px, vehicle_layout(3).height_px)  # sweeps, 1 method, ground truth
    assert (w3, h3) == (vehicle_layout(5).width_px, vehicle_layout(5).height_px)
    assert _png_size(no_sweeps) == (vehicle_layout(4).width_px, vehicle_layout(4).height_px)
    assert w1 == w3 >= 600 and h3 > h1
    assert h3 - h1 == vehicle_layout(5).height_px - vehicle_layout(3).height_px == 2 * 220  # one row per method
    assert vehicle_layout(5).cols == 2 and vehicle_layout(5).rows == 5
    assert vehicle_figure("car_a", gt, _methods(3), _sweeps(), max_points=300) == three  # same bytes
    assert vehicle_figure("car_a", gt, _methods(3), _sweeps(), max_points=301) != three
    w8, h8 = vehicle_layout(8).width_px, vehicle_layout(8).height_px
    assert 600 <= w8 <= 800 and 1600 <= h8 <= 2000


def test_vehicle_grid_wild_labels_and_empty_sweep():
    gt = _box(500, 3)
    methods = [MethodCloud("MV-DeepSDF", _box(400, 4), 2.5, recall=88.0)]
    png = vehicle_figure("kitti/0001", gt, methods, [np.zeros((0, 3)), _box(50, 5)], protocol="wild", max_points=200)
    assert _png_size(png) == (vehicle_layout(3).width_px, vehicle_layout(3).height_px)


def _cells(n: int) -> list[OverviewCell]:
    return [OverviewCell(f"car_{i}", _box(300, i, 0.02), _box(300, 100 + i), 1.0 + 0.1 * i) for i in range(n)]


def test_overview_one_cell_per_vehicle():
    for n, rows, cols in ((1, 1, 1), (3, 1, 3), (4, 1, 4), (5, 2, 4), (9, 3, 4)):
        layout = overview_layout(n)
        assert (layout.rows, layout.cols) == (rows, cols) and layout.rows * layout.cols >= n > (layout.rows - 1) * layout.cols
    png = overview_figure(_cells(9), "MV-DeepSDF")
    layout = overview_layout(9)
    assert _png_size(png) == (layout.width_px, layout.height_px) and layout.width_px >= 600
    assert overview_figure(_cells(9), "MV-DeepSDF") == png
    assert _png_size(overview_figure(_cells(5), "MV-DeepSDF"))[1] < _png_size(png)[1]
    tall = overview_layout(2000)  # stays drawable: under 2^16 pixels
    assert tall.height_px < 65536 and tall.rows == 500
    with pytest.raises(ValueError):
        overview_layout(0)


def test_main_method_and_subsample():
    assert main_method(["mean_latent", "mvdeepsdf", "deepsdf_best_single"]) == "mvdeepsdf"
    assert main_method(["mean_latent", "deepsdf_best_single"]) == "deepsdf_best_single"
    with pytest.raises(ValueError):
        main_method([])
    p = _box(1000, 1)
    assert subsample(p, 2000) is p or np.array_equal(subsample(p, 2000), p)
    a, b = subsample(p, 100), subsample(p, 100)
    assert a.shape == (100, 3) and np.array_equal(a, b)


def test_evaluate_writes_overview_of_every_vehicle(tmp_path):
    """evaluate(): grids for the first `figures` vehicles, overview.png for all; mvdeepsdf is the main method."""
    import trimesh

    from mvdeepsdf.evaluation import figures as figs
    from mvdeepsdf.evaluation.scoring import EvalConfig, evaluate

    def box(path, scale):
        path.parent.mkdir(parents=True, exist_ok=True)
        trimesh.creation.box(extents=(2.0 * scale, 0.8, 0.6)).export(path)

    ids = ["a", "b", "c"]
    for i in ids:
        box(tmp_path / "gt" / f"{i}.ply", 1.0)
        box(tmp_path / "mv" / f"{i}.ply", 0.98)
        box(tmp_path / "other" / f"{i}.ply", 0.9)
    seen = []
    real = figs.overview_figure

    def spy(cells, title, **kw):
        seen.append((title, [c.instance_id for c in cells], max(len(c.points) for c in cells)))
        return real(cells, title, **kw)

    figs.overview_figure = spy
    try:
        cfg = EvalConfig(points=500, figures=1, figure_points=200)
        res = evaluate([("mvdeepsdf", tmp_path / "mv"), ("other", tmp_path / "other")], tmp_path / "ev", cfg,
                       gt_meshes=tmp_path / "gt")
        evaluate([("mvdeepsdf", tmp_path / "mv"), ("other", tmp_path / "other")], tmp_path / "ev2", cfg, gt_meshes=tmp_path / "gt")
        evaluate([("x", tmp_path / "mv"), ("other", tmp_path / "other")], tmp_path / "ev3", cfg, gt_meshes=tmp_path / "gt")
        evaluate([("mvdeepsdf", tmp_path / "mv")], tmp_path / "ev4", EvalConfig(points=500, figures=0), gt_meshes=tmp_path / "gt")
    finally:
        figs.overview_figure = real
    assert seen == [("MV-DeepSDF", ids, 200), ("MV-DeepSDF", ids, 200), ("other", ids, 200)]
    figures = tmp_path / "ev" / "figures"
    assert sorted(p.name for p in figures.iterdir()) == ["a.png", "overview.png"]
    assert res.files["overview"] == figures / "overview.png"
    assert _png_size((figures / "overview.png").read_bytes()) == (overview_layout(3).width_px, overview_layout(3).height_px)
    assert _png_size((figures / "a.png").read_bytes())[1] == vehicle_layout(3).height_px  # 2 methods + gt, no sweeps
    for name in ("a.png", "overview.png"):  # the same inputs give the same bytes
        assert (figures / name).read_bytes() == (tmp_path / "ev2" / "figures" / name).read_bytes()
    assert not (tmp_path / "ev4" / "figures").exists()
