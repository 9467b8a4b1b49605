"""The fast paths of rendering a mesh file give what the slower reference paths give (issue 15).

Each fast path replaces a slower computation whose result must not change (the shards' bytes for
the same inputs and seed): per-axis bounds by column, the mesh checks' cheap necessary conditions,
Arrow arrays built from buffers, open3d's compiled core loaded alone. Never timing tests
(``benchmarks/bench_render.py`` times them).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import trimesh

from data_manifests.arrow_arrays import bool_array, fixed_size_list_array, full_array, list_array, numeric_array, string_array
from pcgen.meshes import checks
from pcgen.meshes.bounds import axis_bounds, axis_extents

ROOT = Path(__file__).resolve().parents[1]


def test_axis_bounds_are_numpys_bit_for_bit_signed_zeros_included():
    rng = np.random.default_rng(0)
    for trial in range(300):
        v = rng.normal(size=(int(rng.integers(1, 3000)), 3))
        if trial % 2:  # zeros of both signs at an extreme
            rows = rng.integers(0, len(v), size=int(rng.integers(1, 5)))
            v[:, 0] = np.abs(v[:, 0])
            v[rows, 0] = np.where(rng.random(len(rows)) < 0.5, -0.0, 0.0)
        bounds = axis_bounds(v)
        assert bounds.tobytes() == np.stack([v.min(axis=0), v.max(axis=0)]).tobytes()
        assert np.array_equal(axis_extents(v), v.max(axis=0) - v.min(axis=0))


def test_median_rows_is_numpys_median():
    rng = np.random.default_rng(4)
    for n in (1, 2, 3, 4, 7, 10, 101, 1000, 1001):
        v = rng.normal(size=(n, 3)) * 10.0 ** rng.integers(-3, 4)
        v[rng.integers(0, n, n // 3)] = 0.5  # ties
        assert checks._median_rows(v).tobytes() == np.median(v, axis=0).tobytes()


def test_interval_lower_bound_never_exceeds_the_shortest_interval():
    rng = np.random.default_rng(1)
    for trial in range(300):
        n = int(rng.integers(2, 4000))
        x = rng.normal(size=n) * rng.uniform(0.01, 10)
        if trial % 3 == 0:  # a far, light part
            far = rng.integers(0, n, size=max(1, n // 200))
            x[far] += rng.uniform(10, 1e6)
        if trial % 5 == 0:  # ties
            x = np.round(x, 1)
        w = rng.uniform(0.0, 1.0, n) ** 3
        exact = checks._shortest_interval(x, w, checks.MAIN_AREA_SHARE)
        assert checks._interval_lower_bound(x, w, checks.MAIN_AREA_SHARE) <= exact
        nearby = x * (1 + rng.choice([-4e-16, 0.0, 4e-16], n))  # the bound is taken on values a few ulps off
        assert checks._interval_lower_bound(nearby, w, checks.MAIN_AREA_SHARE) <= exact


def _stray_mesh(rng, strays: int):
    box = trimesh.creation.icosphere(subdivisions=3)
    v = np.asarray(box.vertices) * [2.25, 0.9, 0.75]
    f = np.asarray(box.faces)
    far = rng.normal(size=(strays, 3)) * rng.uniform(1, 1e4)
    v = np.vstack([v, far])
    slivers = np.stack([np.zeros(strays, int), np.ones(strays, int), len(box.vertices) + np.arange(strays)], axis=1)
    return v, np.vstack([f, slivers])


def test_mesh_problem_is_the_same_with_and_without_the_cheap_conditions(monkeypatch):
    """The checks' cheap necessary conditions only skip work: the reasons (or None) are unchanged."""
    rng = np.random.default_rng(2)
    meshes = [_stray_mesh(rng, k) for k in (0, 1, 3, 8, 20, 40)]
    body = trimesh.creation.box(extents=(4.5, 1.8, 1.5))
    tiny = trimesh.creation.box(extents=(0.01, 0.01, 0.01))
    for offset in (0.0, 3.0, 100.0):
        meshes.append((np.vstack([body.vertices, tiny.vertices + [offset, 0, 0]]), np.vstack([body.faces, tiny.faces + 8])))
    from pcgen.meshes.procedural import build_vehicle_mesh, sample_vehicle_params

    for i in range(3):
        car = build_vehicle_mesh(sample_vehicle_params(i, 0))
        meshes.append((np.asarray(car.vertices), np.asarray(car.faces)))
    fast = [checks.mesh_problem(v, f) for v, f in meshes]
    monkeypatch.setattr(checks, "_interval_lower_bound", lambda *a, **k: 0.0)
    monkeypatch.setattr(checks, "_kept_extent_bound", lambda *a, **k: 0.0)
    exact = [checks.mesh_problem(v, f) for v, f in meshes]
    assert fast == exact
    assert any(p is None for p in exact) and any(p and "stray" in p for p in exact) and any(p and "separate" in p for p in exact)


def test_arrow_arrays_equal_pa_array():
    rng = np.random.default_rng(3)
    x = rng.normal(size=17)
    for t in (pa.float32(), pa.float64(), pa.int16(), pa.int32(), pa.int64()):
        values = (x * 100).astype(t.to_pandas_dtype()) if pa.types.is_integer(t) else x
        assert numeric_array(values, t).equals(pa.array(np.asarray(values, dtype=t.to_pandas_dtype()), t))
    assert full_array(2.25, 4, pa.float32()).equals(pa.array([2.25] * 4, pa.float32()))
    assert string_array("sedan-0001", 3).equals(pa.array(["sedan-0001"] * 3, pa.string()))
    assert string_array("", 2).equals(pa.array(["", ""], pa.string())) and len(string_array("x", 0)) == 0
    mask = rng.random(19) < 0.5
    assert bool_array(mask).equals(pa.array(mask.tolist(), pa.bool_()))
    offsets = np.array([0, 2, 2, 5], np.int32)
    assert list_array(offsets, numeric_array(x[:5], pa.float32())).equals(
        pa.ListArray.from_arrays(pa.array(offsets), pa.array(x[:5].astype(np.float32))))
    pts = x[:9].reshape(3, 3)
    assert fixed_size_list_array(pts, 3, pa.float32()).equals(
        pa.FixedSizeListArray.from_arrays(pa.array(pts.reshape(-1).astype(np.float32)), 3))


_FRESH = r"""
import json, sys
import numpy as np
from pcgen.raycast import make_caster
from pcgen.meshes import load_mesh, resolve_meshes
from pcgen.lidar import load_preset
from pcgen.poses import PoseConfig
from pcgen.render import RenderConfig, render_mesh, sweeps_to_table
loaded = load_mesh(resolve_meshes(sys.argv[1])[0])
config = RenderConfig(lidar=load_preset("waymo"), poses=PoseConfig(sweeps=2))
table = sweeps_to_table(loaded, render_mesh(loaded, config), config, "all")
before = sorted(m for m in sys.modules if m.split(".")[0] in ("open3d", "trimesh", "pandas", "scipy", "dash", "plotly")
                or m == "numpy.ma")  # numpy.ma: 11 ms, imported by np.unique and np.median
import open3d  # the whole package still imports after its core was loaded alone
scene = open3d.t.geometry.RaycastingScene()
assert type(scene) is type(make_caster(np.eye(3), np.array([[0, 1, 2]]))._scene)
print(json.dumps({"before": before, "rows": table.num_rows, "visualization": "open3d.visualization" in sys.modules}))
"""


def test_rendering_a_ply_file_loads_no_trimesh_pandas_numpy_ma_or_open3d_visualisation(tmp_path):
    path = tmp_path / "car.ply"
    path.write_bytes(trimesh.creation.box(extents=(4.5, 1.8, 1.5)).subdivide().export(file_type="ply"))
    run = subprocess.run([sys.executable, "-c", _FRESH, str(path)], capture_output=True, text=True, cwd=ROOT)
    assert run.returncode == 0, run.stderr
    result = json.loads(run.stdout.strip().splitlines()[-1])
    assert result["rows"] == 2 and result["visualization"]
    assert {m.split(".")[0] for m in result["before"]} <= {"open3d"}, result["before"]
    assert "open3d.visualization" not in result["before"] and "open3d.pybind" in result["before"]
