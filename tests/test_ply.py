"""The numpy PLY reader (pcgen/meshes/ply.py) gives trimesh's vertices and faces, or steps aside.

trimesh is the reference: every file is read by both and the arrays compared bit for bit (values
and dtypes). Files the fast reader does not support must come back as None, so that
``read_mesh_file`` falls back to trimesh and gives what it gave before.
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from pcgen.meshes.ply import read_ply
from pcgen.meshes.sources import _read_with_trimesh, read_mesh_file


def _car(seed: int = 0) -> trimesh.Trimesh:
    """A box body with a bump and noisy vertices: float64 values that float32 PLY rounds."""
    body = trimesh.creation.box(extents=(4.5, 1.8, 1.5))
    bump = trimesh.creation.icosphere(subdivisions=2, radius=0.3)
    bump.apply_translation([2.3, 0.0, 0.2])
    mesh = trimesh.util.concatenate([body, bump])
    mesh.vertices += np.random.default_rng(seed).normal(scale=1e-3, size=mesh.vertices.shape)
    return mesh


def _assert_same(path, data=None):
    fast = read_ply(path.read_bytes() if data is None else data)
    assert fast is not None, f"{path.name}: the fast reader stepped aside"
    ref_v, ref_f = _read_with_trimesh(path)
    v, f = fast
    assert v.dtype == ref_v.dtype == np.float64 and f.dtype == ref_f.dtype == np.int64
    assert v.shape == ref_v.shape and f.shape == ref_f.shape
    assert v.tobytes() == ref_v.tobytes() and f.tobytes() == ref_f.tobytes(), path.name
    rv, rf = read_mesh_file(path)
    assert rv.tobytes() == ref_v.tobytes() and rf.tobytes() == ref_f.tobytes()


@pytest.mark.parametrize("encoding", ["binary", "ascii"])
def test_plain_ply_as_trimesh_reads_it(tmp_path, encoding):
    for seed in range(3):
        path = tmp_path / f"car{seed}_{encoding}.ply"
        path.write_bytes(_car(seed).export(file_type="ply", encoding=encoding))
        _assert_same(path)


@pytest.mark.parametrize("encoding", ["binary", "ascii"])
def test_extra_vertex_and_face_properties(tmp_path, encoding):
    mesh = _car(1)
    rng = np.random.default_rng(0)
    mesh.visual.vertex_colors = rng.integers(0, 255, (len(mesh.vertices), 4), dtype=np.uint8)
    path = tmp_path / f"coloured_{encoding}.ply"
    path.write_bytes(mesh.export(file_type="ply", encoding=encoding, vertex_normal=True))
    assert b"property float nx" in path.read_bytes()[:1000] and b"property uchar red" in path.read_bytes()[:1000]
    _assert_same(path)
    mesh = _car(2)
    mesh.visual.face_colors = rng.integers(0, 255, (len(mesh.faces), 4), dtype=np.uint8)
    path = tmp_path / f"face_coloured_{encoding}.ply"
    path.write_bytes(mesh.export(file_type="ply", encoding=encoding))
    _assert_same(path)


def _handwritten(fmt: str, vertex_props: str, face_prop: str, vertex_data: bytes, face_data: bytes, nv: int, nf: int) -> bytes:
    header = (f"ply\nformat {fmt} 1.0\ncomment hand written\nelement vertex {nv}\n{vertex_props}"
              f"element face {nf}\n{face_prop}end_header\n")
    return header.encode() + vertex_data + face_data


def test_big_endian_double_and_unsigned_indices(tmp_path):
    mesh = _car(3)
    v = mesh.vertices.astype(">f8")
    f = mesh.faces
    face_rows = np.zeros(len(f), dtype=[("n", ">u1"), ("i", ">u4", (3,))])
    face_rows["n"], face_rows["i"] = 3, f
    data = _handwritten("binary_big_endian", "property double x\nproperty double y\nproperty double z\n",
                        "property list uchar uint vertex_indices\n", v.tobytes(), face_rows.tobytes(), len(v), len(f))
    path = tmp_path / "big.ply"
    path.write_bytes(data)
    _assert_same(path)
    assert np.array_equal(read_ply(data)[0], mesh.vertices)  # doubles: no rounding


def test_faces_before_vertices_and_crlf_header(tmp_path):
    mesh = _car(4)
    v = mesh.vertices.astype("<f4")
    rows = np.zeros(len(mesh.faces), dtype=[("n", "<u1"), ("i", "<i4", (3,))])
    rows["n"], rows["i"] = 3, mesh.faces
    header = (f"ply\r\nformat binary_little_endian 1.0\r\nelement face {len(rows)}\r\n"
              f"property list uchar int vertex_index\r\nelement vertex {len(v)}\r\nproperty float x\r\n"
              f"property float y\r\nproperty float z\r\nend_header\r\n")
    path = tmp_path / "faces_first.ply"
    path.write_bytes(header.encode() + rows.tobytes() + v.tobytes())
    _assert_same(path)


def _ascii_ply(rows_v: list[str], rows_f: list[str], extra: str = "") -> bytes:
    header = (f"ply\nformat ascii 1.0\nelement vertex {len(rows_v)}\nproperty float x\nproperty float y\n"
              f"property float z\n{extra}element face {len(rows_f)}\nproperty list uchar int vertex_indices\nend_header\n")
    return (header + "\n".join(rows_v + rows_f) + "\n").encode()


TRI_V = ["0 0 0", "1 0 0", "0 1 0", "0 0 1"]
TRI_F = ["3 0 1 2", "3 0 1 3"]


@pytest.mark.parametrize("name, data", [
    ("quads", _ascii_ply(TRI_V, ["4 0 1 2 3"])),  # polygons: trimesh triangulates
    ("mixed polygons", _ascii_ply(TRI_V, ["3 0 1 2", "4 0 1 2 3"])),
    ("row split over lines", _ascii_ply(TRI_V, TRI_F).replace(b"end_header\n0 0 0\n", b"end_header\n0 0\n0\n")),
    ("blank line between rows", _ascii_ply(TRI_V[:2] + [""] + TRI_V[2:], TRI_F)),
    ("texture coordinates", _ascii_ply([r + " 0.5 0.5" for r in TRI_V], TRI_F, "property float u\nproperty float v\n")),
    ("not a number", _ascii_ply(TRI_V[:3] + ["0 0 x"], TRI_F)),
    ("no faces", _ascii_ply(TRI_V, [])),
    ("empty", b""),
    ("not a ply", b"solid x\nendsolid x\n"),
    ("truncated binary", _car(5).export(file_type="ply")[:-7]),
    ("edges", _ascii_ply(TRI_V, TRI_F).replace(b"end_header", b"element edge 0\nproperty int vertex1\nend_header")),
])
def test_unsupported_files_step_aside(name, data):
    assert read_ply(data) is None, name


def test_fallback_gives_trimesh_result_and_errors(tmp_path):
    quads = tmp_path / "quads.ply"
    quads.write_bytes(_ascii_ply(TRI_V, ["4 0 1 2 3"]))
    v, f = read_mesh_file(quads)  # read by trimesh (triangulated)
    ref_v, ref_f = _read_with_trimesh(quads)
    assert np.array_equal(v, ref_v) and np.array_equal(f, ref_f) and f.shape == (2, 3)
    bad = tmp_path / "bad.ply"
    bad.write_bytes(_ascii_ply(["0 0 0", "nan 1 0", "0 1 0"], ["3 0 1 2"]))
    from pcgen.meshes import MeshError

    with pytest.raises(MeshError, match="bad.ply: 1 of 3 vertices are not finite"):
        read_mesh_file(bad)  # the fast reader reads it; the same check names the file
