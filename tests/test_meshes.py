"""Mesh sources, loading errors and normalisation to the canonical frame."""

import numpy as np
import pytest
import trimesh

from pcgen.meshes import CANONICAL_AXES, SHAPENET_AXES, AxisConvention, MeshError, load_mesh, normalize_mesh, resolve_meshes
from pcgen.meshes.normalize import axis_rotation


def _car_box(length=4.5, width=1.8, height=1.5):
    """A box with a bump on its front face (+x) so the heading is recoverable."""
    body = trimesh.creation.box(extents=(length, width, height))
    bump = trimesh.creation.box(extents=(0.2, 0.4, 0.4))
    bump.apply_translation([length / 2 + 0.1, 0, 0])
    return trimesh.util.concatenate([body, bump])


def test_axis_rotation_is_proper():
    for fwd in ("+x", "-x", "+y", "-y", "+z", "-z"):
        for up in ("+x", "-x", "+y", "-y", "+z", "-z"):
            if fwd[1] == up[1]:
                with pytest.raises(ValueError):
                    AxisConvention(fwd, up)
                continue
            r = axis_rotation(AxisConvention(fwd, up))
            assert np.allclose(r @ r.T, np.eye(3)) and np.isclose(np.linalg.det(r), 1.0)


def test_shapenet_axes_are_converted(tmp_path):
    car = _car_box()
    # Canonical (x fwd, y left, z up) -> ShapeNet (front along -z, up +y): x_s = -y, y_s = z, z_s = -x.
    v = car.vertices
    shapenet = np.stack([-v[:, 1], v[:, 2], -v[:, 0]], axis=1) * 0.2  # ShapeNet scale differs
    model = tmp_path / "02958343" / "abc123" / "models"
    model.mkdir(parents=True)
    trimesh.Trimesh(shapenet, car.faces, process=False).export(model / "model_normalized.obj")
    for root in (tmp_path / "02958343", tmp_path):
        items = resolve_meshes(str(root))
        assert [it.instance_id for it in items] == ["abc123"]
        assert items[0].axes == SHAPENET_AXES
        mesh = load_mesh(items[0]).mesh
        lo, hi = mesh.bounds
        assert np.allclose(hi[0], 1.0) and np.allclose(lo[0], -1.0)
        assert np.allclose(0.5 * (lo + hi), 0.0, atol=1e-9)
        # The bump (front) is at +x, the car is wider than tall: y extent > z extent.
        front = mesh.vertices[mesh.vertices[:, 0] > 0.99]
        assert len(front) and np.abs(front[:, 1]).max() < 0.1
        assert (hi[1] - lo[1]) > (hi[2] - lo[2])
        assert mesh.metres_per_unit == pytest.approx(2.25)


def test_normalisation_bounds_and_metres(tmp_path):
    v = np.random.default_rng(0).normal(size=(100, 3)) * [3, 1, 0.5] + 7
    out = normalize_mesh(v, np.array([[0, 1, 2]]), CANONICAL_AXES, real_length_m=5.0)
    assert np.isclose(np.abs(out.vertices).max(), 1.0)
    assert np.allclose(out.bounds.mean(axis=0), 0.0)
    assert out.metres_per_unit == 2.5 and out.ground_z == out.vertices[:, 2].min()


def test_units_take_the_scale_from_the_file(tmp_path):
    """--units: metres_per_unit from the mesh's own extent (a 430 cm car: 2.15 m per unit), not
    --real-length; procedural vehicles keep their generated length; an unknown unit is refused."""
    _car_box(length=430.0, width=180.0, height=150.0).export(tmp_path / "car.ply")
    (item,) = resolve_meshes(str(tmp_path / "car.ply"), real_length_m=9.0, units="cm")
    mesh = load_mesh(item).mesh
    assert np.isclose(mesh.metres_per_unit, 0.5 * 4.302), mesh.metres_per_unit  # 430 cm plus the 0.2 cm front bump
    (default,) = resolve_meshes(str(tmp_path / "car.ply"), real_length_m=9.0)
    assert load_mesh(default).mesh.metres_per_unit == 4.5
    (proc,) = resolve_meshes("procedural:1", units="m")
    assert proc.metres_per_source_unit is None
    with pytest.raises(MeshError, match="--units 'inch'"):
        resolve_meshes(str(tmp_path / "car.ply"), units="inch")


def test_several_sources_with_their_own_conventions(tmp_path):
    """``a;b`` joins sources; ``?forward=..&up=..&units=..`` applies to its source only; repeated
    ids and unknown options are refused."""
    (tmp_path / "cm").mkdir()
    car = _car_box(length=430.0, width=180.0, height=150.0)
    car.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))  # +z up becomes -y up
    car.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [0, 1, 0]))  # +x forward becomes +z forward
    car.export(tmp_path / "cm" / "real.ply")
    items = resolve_meshes(f"procedural:2;{tmp_path / 'cm'}?forward=+z&up=-y&units=cm", real_length_m=9.0)
    assert [it.instance_id for it in items] == ["hatchback-0001", "real", "sedan-0000"]
    real = load_mesh(items[1]).mesh
    assert np.isclose(real.metres_per_unit, 0.5 * 4.302), real.metres_per_unit
    ext = real.bounds[1] - real.bounds[0]
    assert np.allclose(ext, [2.0, 180 / 215.1, 150 / 215.1]), ext
    assert real.vertices[:, 0].argmax() in np.flatnonzero(np.abs(real.vertices[:, 1]) < 0.1)  # the bump leads at +x
    with pytest.raises(MeshError, match="several sources"):
        resolve_meshes("procedural:2;procedural:3")
    with pytest.raises(MeshError, match="bad option 'scale=2'"):
        resolve_meshes(f"{tmp_path / 'cm'}?scale=2")
    with pytest.raises(MeshError, match="empty source"):
        resolve_meshes("procedural:2;")


@pytest.mark.parametrize("suffix", [".obj", ".ply", ".stl", ".off", ".glb"])
def test_mesh_file_formats_and_folders(tmp_path, suffix):
    car = _car_box()
    (tmp_path / "sub").mkdir()
    car.export(tmp_path / "sub" / f"car{suffix}")
    items = resolve_meshes(str(tmp_path))
    assert [it.instance_id for it in items] == ["sub__car"]
    mesh = load_mesh(items[0]).mesh
    assert np.isclose(mesh.bounds[1][0], 1.0)
    single = resolve_meshes(str(tmp_path / "sub" / f"car{suffix}"))
    assert single[0].instance_id == "car"


def test_bad_meshes_get_clear_errors(tmp_path):
    (tmp_path / "nan.obj").write_text("v 0 0 nan\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    (tmp_path / "nofaces.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    (tmp_path / "empty.ply").write_bytes(b"")
    (tmp_path / "garbage.stl").write_bytes(b"\x00\x01 this is not a mesh")
    expected = {"nan": "not finite", "nofaces": "no", "empty": "", "garbage": ""}
    for item in resolve_meshes(str(tmp_path)):
        with pytest.raises(MeshError) as info:
            load_mesh(item)
        assert item.source in str(info.value)
        assert expected[item.instance_id] in str(info.value)


def test_bad_sources(tmp_path):
    with pytest.raises(MeshError, match="no such file or folder"):
        resolve_meshes(str(tmp_path / "missing"))
    with pytest.raises(MeshError, match="no mesh files"):
        resolve_meshes(str(tmp_path))
    with pytest.raises(MeshError, match="procedural:N"):
        resolve_meshes("procedural:abc")
    (tmp_path / "x.txt").write_text("hi")
    with pytest.raises(MeshError, match="unsupported mesh type"):
        resolve_meshes(str(tmp_path / "x.txt"))


def test_mesh_source_variables(tmp_path, monkeypatch):
    """``$NAME`` / ``${NAME}`` in --meshes are environment variables; an unset one is named."""
    import trimesh

    from pcgen.meshes.sources import MeshError, resolve_meshes

    (tmp_path / "cars").mkdir()
    trimesh.creation.box((4.0, 2.0, 1.5)).export(tmp_path / "cars" / "box.ply")
    monkeypatch.setenv("MY_DATA", str(tmp_path))
    for spec in ("$MY_DATA/cars?units=m", "${MY_DATA}/cars?units=m"):
        (item,) = resolve_meshes(spec)
        assert item.instance_id == "box" and item.metres_per_source_unit == 1.0
    monkeypatch.delenv("MY_DATA")
    with pytest.raises(MeshError, match="MY_DATA is not set"):
        resolve_meshes("$MY_DATA/cars")


def test_face_areas_match_the_reference():
    """The per-axis face areas and longest edges equal np.cross / einsum on rows (to 1e-12: the sums may be
    ordered differently), degenerate faces included."""
    from pcgen.meshes.checks import face_areas, face_areas_reference

    rng = np.random.default_rng(4)
    v = rng.normal(size=(500, 3))
    f = rng.integers(0, 500, size=(2000, 3))
    f[:10, 1] = f[:10, 0]  # repeated vertices: zero area
    for got, want in zip(face_areas(v, f), face_areas_reference(v, f)):
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-15)
    assert (face_areas(v, f)[0][:10] == 0).all()
