"""Mesh extraction: coarse-to-fine equals dense, marching cubes on known shapes, files, the CLI."""

from __future__ import annotations

import json
import logging
import math

import numpy as np
import pyarrow as pa
import pytest
import torch
import trimesh
from typer.testing import CliRunner

from data_manifests import ShardWriter, latents_kind
from mvdeepsdf.cli import app
from mvdeepsdf.decoder.network import DeepSDFDecoder, decoder_preset
from mvdeepsdf.data.latents import write_latents
from mvdeepsdf.meshing.job import MeshJobConfig, MeshJobError, mesh_latents, read_latent_rows, seed_meshes
from mvdeepsdf.meshing.extract import (
    MeshingConfig,
    NoSurfaceError,
    connected_components,
    decoder_sdf,
    extract_mesh,
    extract_mesh_dense,
    grid_coordinates,
    write_mesh,
)
from mvdeepsdf.evaluation.metrics import chamfer_distance
from mvdeepsdf.decoder.checkpoint import save_decoder


# -- analytic SDFs (torch, exact) ------------------------------------------------------------------
def sphere(p: torch.Tensor, r: float = 0.8) -> torch.Tensor:
    return torch.linalg.norm(p, dim=1) - r


def box_sdf(p: torch.Tensor, half=(0.9, 0.4, 0.3)) -> torch.Tensor:
    q = p.abs() - torch.tensor(half)
    return torch.linalg.norm(q.clamp(min=0), dim=1) + q.max(dim=1).values.clamp(max=0)


def thin_plate(p: torch.Tensor) -> torch.Tensor:
    """A plate 0.04 thick: about 1.2 grid steps at N = 64, a third of a coarse cell."""
    return box_sdf(p, (0.7, 0.5, 0.02))


def two_spheres(p: torch.Tensor) -> torch.Tensor:
    a = torch.linalg.norm(p - torch.tensor([0.5, 0.0, 0.0]), dim=1) - 0.3
    b = torch.linalg.norm(p + torch.tensor([0.5, 0.0, 0.0]), dim=1) - 0.2
    return torch.minimum(a, b)


def sphere_init(decoder: DeepSDFDecoder, radius: float = 0.6, seed: int = 0) -> DeepSDFDecoder:
    """Random weights drawn so that f(z, x) is roughly |x| - radius (geometric init, SAL/IGR)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for lin in decoder.layers:
            out_dim, in_dim = lin.weight.shape
            lin.weight = torch.randn(out_dim, in_dim, generator=g) * math.sqrt(2.0 / out_dim)
            lin.bias.zero_()
        width = decoder.out.weight.shape[1]
        decoder.out.weight.copy_(math.sqrt(math.pi / width) + 1e-4 * torch.randn(1, width, generator=g))
        decoder.out.bias.fill_(-radius)
    return decoder.eval()


@pytest.fixture(scope="module")
def tiny_decoder() -> DeepSDFDecoder:
    return sphere_init(DeepSDFDecoder(decoder_preset("tiny")))


def _latent(seed: int, dim: int = 16) -> torch.Tensor:
    return 0.1 * torch.randn(dim, generator=torch.Generator().manual_seed(seed))


def assert_same_mesh(a, b, atol: float = 1e-5) -> None:
    """Same vertices (within atol, in order) and faces, or else a Chamfer distance below 1e-8."""
    assert not a.is_empty and not b.is_empty
    if a.vertices.shape == b.vertices.shape and np.array_equal(a.faces, b.faces):
        worst = np.abs(a.vertices - b.vertices).max(axis=1)
        assert worst.max() <= atol, f"vertex {worst.argmax()} differs by {worst.max():.3g}"
        return
    cd = chamfer_distance(a.vertices, b.vertices)
    assert cd < 1e-8, f"{len(a.vertices)} vs {len(b.vertices)} vertices, Chamfer {cd:.3g}"


# -- coarse to fine == dense -----------------------------------------------------------------------
@pytest.mark.parametrize("name,fn", [("sphere", sphere), ("box", box_sdf), ("thin", thin_plate), ("two", two_spheres)])
def test_coarse_to_fine_equals_dense(name, fn):
    dense = extract_mesh_dense(fn, resolution=64)
    fast = extract_mesh(fn, resolution=64)
    assert dense.evaluations == 64**3 and fast.evaluations < dense.evaluations / 2
    assert np.array_equal(dense.vertices, fast.vertices) and np.array_equal(dense.faces, fast.faces)
    assert fast.grow_rounds == 0


@pytest.mark.parametrize("coarse_factor,halving", [(4, False), (8, True), (3, True), (6, True)])
def test_other_ladders_equal_dense(coarse_factor, halving):
    dense = extract_mesh_dense(two_spheres, resolution=61)  # N - 1 = 60: lattices that run past +bound
    fast = extract_mesh(two_spheres, resolution=61, coarse_factor=coarse_factor, halving=halving)
    assert np.array_equal(dense.vertices, fast.vertices) and np.array_equal(dense.faces, fast.faces)


def test_random_decoder_equals_dense(tiny_decoder):
    fn = decoder_sdf(tiny_decoder, _latent(1))
    dense = extract_mesh_dense(fn, resolution=48)
    fast = extract_mesh(fn, resolution=48)
    assert_same_mesh(dense, fast)
    assert fast.evaluations < dense.evaluations / 2


def test_evaluations_at_256_at_least_10x_fewer():
    fast = extract_mesh(sphere, resolution=256)
    assert fast.evaluations * 10 <= 256**3, f"{fast.evaluations} evaluations, {256**3 / fast.evaluations:.1f}x fewer"
    r = np.linalg.norm(fast.vertices, axis=1)
    assert np.abs(r - 0.8).max() < fast.config.spacing**2


def test_band_grows_where_the_sdf_is_steeper_than_assumed():
    """A rod 10x steeper than an SDF, along a fine grid line the coarse lattice misses."""
    y0 = float(grid_coordinates(64, 1.05)[33])

    def rod(p):
        a, b = torch.tensor([0.0, y0, y0]), torch.tensor([0.95, y0, y0])
        t = ((p - a) @ (b - a) / ((b - a) @ (b - a))).clamp(0, 1)
        d = torch.linalg.norm(p - (a + t[:, None] * (b - a)), dim=1) - 0.02
        return torch.minimum(sphere(p, 0.5), 10.0 * d)

    dense = extract_mesh_dense(rod, resolution=64)
    fast = extract_mesh(rod, resolution=64)
    assert fast.grow_rounds > 0
    assert np.array_equal(dense.vertices, fast.vertices) and np.array_equal(dense.faces, fast.faces)
    with pytest.raises(RuntimeError, match="did not converge"):
        extract_mesh(rod, resolution=64, max_grow_rounds=0)


# -- marching cubes on known shapes ----------------------------------------------------------------
def test_sphere_radius_volume_orientation():
    res = extract_mesh_dense(sphere, resolution=64)
    h = res.config.spacing
    assert res.vertices.dtype == np.float32 and res.faces.dtype == np.int64
    r = np.linalg.norm(res.vertices, axis=1)
    # Linear interpolation along a grid edge of length h misses a sphere by at most ~h^2 / (8 R).
    assert np.abs(r - 0.8).max() < h**2 / (8 * 0.8) * 2, f"worst radius error {np.abs(r - 0.8).max():.3g}"
    mesh = trimesh.Trimesh(res.vertices, res.faces, process=False)
    assert mesh.is_watertight
    assert mesh.volume > 0, "faces must wind counter-clockwise seen from outside"
    assert mesh.volume == pytest.approx(4 / 3 * math.pi * 0.8**3, rel=2e-3)
    assert res.num_components() == 1


def test_level_set_and_bounds():
    res = extract_mesh(sphere, resolution=48, level=0.1, bound=1.0)
    assert np.abs(np.linalg.norm(res.vertices, axis=1) - 0.9).max() < 1e-3
    assert np.abs(res.vertices).max() <= 1.0


def test_box_faces_in_place():
    res = extract_mesh(box_sdf, resolution=64)
    lo, hi = res.vertices.min(axis=0), res.vertices.max(axis=0)
    np.testing.assert_allclose(hi, [0.9, 0.4, 0.3], atol=1e-5)
    np.testing.assert_allclose(lo, [-0.9, -0.4, -0.3], atol=1e-5)


def test_multiple_components():
    res = extract_mesh(two_spheres, resolution=64)
    count, labels = connected_components(res.faces, len(res.vertices))
    assert count == 2 and set(labels.tolist()) == {0, 1}
    centres = [res.vertices[res.faces[labels == c, 0]].mean(axis=0)[0] for c in (0, 1)]
    assert sorted(np.round(centres, 1)) == [-0.5, 0.5]


@pytest.mark.parametrize("offset,side", [(0.5, "positive"), (-5.0, "negative")])
def test_no_surface_is_flagged(offset, side):
    for extract in (extract_mesh, extract_mesh_dense):
        res = extract(lambda p: torch.linalg.norm(p, dim=1) + offset, resolution=24)
        assert res.is_empty and res.vertices.shape == (0, 3) and res.faces.shape == (0, 3)
        assert side in res.message
        with pytest.raises(NoSurfaceError, match=side):
            res.require_surface()
    assert extract_mesh(lambda p: p[:, 0] + 5.0, resolution=24).evaluations < 24**3 / 10


def test_bad_sdf_values_are_errors():
    with pytest.raises(ValueError, match="non-finite"):
        extract_mesh(lambda p: torch.where(p[:, 0] > 0.5, torch.nan, sphere(p)), resolution=16)
    with pytest.raises(ValueError, match="values for"):
        extract_mesh_dense(lambda p: sphere(p)[:-1], resolution=16)
    with pytest.raises(ValueError, match="resolution"):
        MeshingConfig(resolution=1)


def test_numpy_sdf_and_chunking_agree():
    a = extract_mesh(lambda p: np.linalg.norm(p.numpy(), axis=1) - 0.7, resolution=40, chunk_size=1000)
    b = extract_mesh(lambda p: sphere(p, 0.7), resolution=40)
    assert_same_mesh(a, b, atol=1e-6)  # numpy and torch norms differ in the last bit


# -- decoder SDFs ----------------------------------------------------------------------------------
def test_decoder_sdf(tiny_decoder):
    z = _latent(2)
    pts = torch.rand(1000, 3) * 2 - 1
    direct = tiny_decoder(z.expand(1000, -1), pts).detach()
    for chunk in (7, 1000, 4096):
        np.testing.assert_allclose(decoder_sdf(tiny_decoder, z, chunk_size=chunk)(pts).numpy(), direct.numpy(), atol=1e-6)
    tiny_decoder.train()
    decoder_sdf(tiny_decoder, z.numpy())(pts)
    assert tiny_decoder.training, "the decoder's mode is restored"
    tiny_decoder.eval()
    with pytest.raises(ValueError, match="expects 16"):
        decoder_sdf(tiny_decoder, torch.zeros(8))


# -- files -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("fmt", ["ply", "obj"])
def test_write_mesh_round_trip(tmp_path, fmt):
    res = extract_mesh(sphere, resolution=24)
    path = write_mesh(tmp_path / "sub" / f"m.{fmt}", res.vertices, res.faces)
    back = trimesh.load(path, process=False)
    assert len(back.faces) == len(res.faces)
    np.testing.assert_allclose(np.sort(back.vertices, axis=0), np.sort(res.vertices, axis=0), atol=1e-5)
    assert sorted(p.name for p in path.parent.iterdir()) == [f"m.{fmt}"], "no temporary file left"
    with pytest.raises(ValueError, match="unsupported"):
        write_mesh(tmp_path / "m.stl", res.vertices, res.faces)
    with pytest.raises(ValueError, match="empty"):
        write_mesh(tmp_path / "e.ply", np.zeros((0, 3)), np.zeros((0, 3), int))


# -- the mesh job and CLI --------------------------------------------------------------------------
def _latent_shard(path, rows, dim=16, decoder_id="x"):
    """rows: (instance_id, sweep_index or None, kind, seed)."""
    lat = np.stack([_latent(seed, dim).numpy() for *_, seed in rows]).astype(np.float32)
    table = {
        "instance_id": [r[0] for r in rows],
        "sweep_index": pa.array([r[1] for r in rows], pa.int32()),
        "kind": [r[2] for r in rows],
        "latent": pa.FixedSizeListArray.from_arrays(pa.array(lat.ravel(), pa.float32()), dim),
        "final_loss": pa.array([None] * len(rows), pa.float32()),
        "iterations": pa.array([None] * len(rows), pa.int32()),
        "decoder_id": [decoder_id] * len(rows),
        "protocol": ["test"] * len(rows),
    }
    with ShardWriter(path, latents_kind(dim)) as w:
        w.write(table)
    return path / w.shards[0].path


@pytest.fixture
def run_dir(tmp_path, tiny_decoder):
    run = tmp_path / "run"
    return run, save_decoder(run, tiny_decoder, epoch=0)


def test_cli_mesh_round_trip(tmp_path, run_dir, caplog):
    run, decoder_id = run_dir
    rows = [("car-a", None, "predicted", 1), ("car-a", 0, "sweep", 2), ("car-a", 1, "sweep", 3), ("car-b", None, "predicted", 4)]
    shard = _latent_shard(tmp_path / "lat", rows, decoder_id=decoder_id)
    out = tmp_path / "meshes"
    r = CliRunner().invoke(app, ["mesh", "--latents", str(shard), "--decoder", str(run), "--out", str(out), "--resolution", "32", "--device", "cpu"])
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in out.iterdir()) == ["car-a.ply", "car-a_sweep0.ply", "car-a_sweep1.ply", "car-b.ply", "meshing.json"]
    report = json.loads((out / "meshing.json").read_text())
    assert report["decoder_id"] == decoder_id and len(report["meshes"]) == 4
    assert report["config"]["meshing"]["resolution"] == 32
    # The same mesh as meshing the code directly.
    direct = extract_mesh(decoder_sdf(_load(run), _latent(2)), resolution=32)
    back = trimesh.load(out / "car-a_sweep0.ply", process=False)
    assert len(back.faces) == len(direct.faces)

    # --dense, --format obj, --instance, a folder input written by latent_shards.
    folder = tmp_path / "latdir"
    write_latents(folder, ["car-c"], _latent(5).numpy()[None], decoder_id="another-decoder", protocol="test", kind="predicted")
    out2 = tmp_path / "meshes2"
    with caplog.at_level(logging.WARNING):
        r = CliRunner().invoke(
            app, ["mesh", "--latents", str(folder), "--decoder", str(run), "--out", str(out2), "--resolution", "24",
                  "--format", "obj", "--dense", "--instance", "car-c", "--device", "cpu"],
        )
    assert r.exit_code == 0, r.output
    assert (out2 / "car-c.obj").is_file()
    assert json.loads((out2 / "meshing.json").read_text())["meshes"][0]["evaluations"] == 24**3
    assert any("another-decoder" in rec.message for rec in caplog.records), "a decoder id mismatch warns"


def _load(run):
    from mvdeepsdf.decoder.checkpoint import load_decoder

    return load_decoder(run)[0]


def test_cli_mesh_errors(tmp_path, run_dir):
    run, _ = run_dir
    wrong = _latent_shard(tmp_path / "wrong", [("car-a", None, "predicted", 1)], dim=8)
    r = CliRunner().invoke(app, ["mesh", "--latents", str(wrong), "--decoder", str(run), "--out", str(tmp_path / "o"), "--device", "cpu"])
    assert r.exit_code == 2 and "latent_size 16" in r.output
    r = CliRunner().invoke(app, ["mesh", "--latents", str(tmp_path / "nope"), "--decoder", str(run), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "no such latents" in r.output
    r = CliRunner().invoke(app, ["mesh", "--latents", str(wrong), "--decoder", str(tmp_path), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "decoder.pt" in r.output
    r = CliRunner().invoke(app, ["mesh", "--latents", str(wrong), "--decoder", str(run), "--out", str(tmp_path / "o"), "--format", "stl"])
    assert r.exit_code == 2 and "file_format" in r.output


def test_mesh_job_collisions_filters_and_empty(tmp_path, run_dir):
    run, _ = run_dir
    shard = _latent_shard(tmp_path / "lat", [("car-a", None, "predicted", 1), ("car-a", None, "stacked", 2)])
    with pytest.raises(MeshJobError, match="--kind"):
        mesh_latents(shard, run, tmp_path / "o", MeshJobConfig(meshing=MeshingConfig(resolution=16), device="cpu"))
    recs = mesh_latents(shard, run, tmp_path / "o", MeshJobConfig(meshing=MeshingConfig(resolution=16), kinds=("stacked",), device="cpu"))
    assert [r.kind for r in recs] == ["stacked"] and recs[0].file == "car-a.ply"
    with pytest.raises(MeshJobError, match="no row for"):
        mesh_latents(shard, run, tmp_path / "o", MeshJobConfig(instances=("car-z",), device="cpu"))
    # A level outside the decoder's range: no surface, no file, the reason recorded.
    recs = mesh_latents(shard, run, tmp_path / "e", MeshJobConfig(meshing=MeshingConfig(resolution=16, level=5.0), kinds=("stacked",), device="cpu"))
    assert recs[0].file is None and "no surface" in recs[0].message
    assert not (tmp_path / "e" / "car-a.ply").exists()
    rows = read_latent_rows(shard)
    assert rows[0].sweep_index is None and rows[0].latent.shape == (16,)


def test_worker_processes_make_the_meshes_of_this_process(tmp_path, run_dir):
    """workers = 2: two spawned processes of one torch thread make the files this process makes on one."""
    run, decoder_id = run_dir
    shard = _latent_shard(tmp_path / "lat", [("car-a", 0, "sweep", 1), ("car-a", 1, "sweep", 2), ("car-b", None, "predicted", 3)],
                          decoder_id=decoder_id)
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        here = mesh_latents(shard, run, tmp_path / "here", MeshJobConfig(meshing=MeshingConfig(resolution=24), device="cpu"))
    finally:
        torch.set_num_threads(before)
    two = mesh_latents(shard, run, tmp_path / "two", MeshJobConfig(meshing=MeshingConfig(resolution=24), device="cpu", workers=2))
    assert [r.file for r in two] == [r.file for r in here] and all(r.file for r in here)
    assert [(r.evaluations, r.faces) for r in two] == [(r.evaluations, r.faces) for r in here]
    for r in here:
        assert (tmp_path / "two" / r.file).read_bytes() == (tmp_path / "here" / r.file).read_bytes(), r.file
    with pytest.raises(ValueError, match="workers must be >= 1"):
        MeshJobConfig(workers=0)


def test_seeded_meshes_are_kept_and_equal_meshing_again(tmp_path, run_dir, caplog):
    """seed_meshes copies a finished job's meshes into another folder: a job there keeps those of its rows
    (no evaluation spent on them) and meshes the rest, and its files are a fresh job's, byte for byte."""
    run, decoder_id = run_dir
    rows = [("car-a", 0, "sweep", 1), ("car-a", 1, "sweep", 2), ("car-a", 2, "sweep", 3), ("car-b", 0, "sweep", 4)]
    job = MeshJobConfig(meshing=MeshingConfig(resolution=24), device="cpu")
    every = _latent_shard(tmp_path / "every", rows, decoder_id=decoder_id)
    mesh_latents(every, run, tmp_path / "all", job)
    fewer = _latent_shard(tmp_path / "fewer", [rows[0], rows[1], rows[3]], decoder_id=decoder_id)  # the same codes
    fresh = mesh_latents(fewer, run, tmp_path / "fresh", job)
    rows_b = [("car-b", 0, "sweep", 5)]  # another code under a copied file's name: its mesh is made again
    other = _latent_shard(tmp_path / "other", [rows[0], rows[1], *rows_b], decoder_id=decoder_id)
    pick = lambda r: r.instance_id == "car-a" and r.sweep_index < 2 or r.instance_id == "car-b"  # noqa: E731
    assert seed_meshes(tmp_path / "all", tmp_path / "seeded", pick) == 3
    assert seed_meshes(tmp_path / "all", tmp_path / "seeded_other", pick) == 3
    seeded = mesh_latents(fewer, run, tmp_path / "seeded", job)
    assert [r.kept for r in seeded] == [True, True, True] and [r.file for r in seeded] == [r.file for r in fresh]
    for r in fresh:
        assert (tmp_path / "seeded" / r.file).read_bytes() == (tmp_path / "fresh" / r.file).read_bytes()
    report = json.loads((tmp_path / "seeded" / "meshing.json").read_text())
    assert not (tmp_path / "seeded" / "meshing.partial.json").exists() and len(report["meshes"]) == 3
    redone = mesh_latents(other, run, tmp_path / "seeded_other", job)
    assert [r.kept for r in redone] == [True, True, False]
    direct = mesh_latents(_latent_shard(tmp_path / "b5", rows_b, decoder_id=decoder_id), run, tmp_path / "b5m", job)
    assert (tmp_path / "seeded_other" / "car-b_sweep0.ply").read_bytes() == (tmp_path / "b5m" / "car-b_sweep0.ply").read_bytes()
    with pytest.raises(MeshJobError, match="no finished meshing job"):
        seed_meshes(tmp_path / "nowhere", tmp_path / "x", pick)
    (tmp_path / "all" / "car-a_sweep0.ply").write_bytes(b"damaged")
    with pytest.raises(MeshJobError, match="bytes differ from its record"):
        seed_meshes(tmp_path / "all", tmp_path / "y", pick)
    assert direct[0].file == "car-b_sweep0.ply"


# -- closed at the grid's faces: outside the grid counts as outside --------------------------------
_B = 1.05
_CROSSING = {
    # name: (sdf, volume of the solid clipped to [-B, B]^3, area of the clipped solid on the box faces)
    "big_sphere": (lambda p: torch.linalg.norm(p, dim=1) - 1.5, None, None),
    "half_space": (lambda p: p[:, 2] - 0.2, (2 * _B) ** 2 * (0.2 + _B), (2 * _B) ** 2 + 4 * 2 * _B * (0.2 + _B)),
    "cylinder": (lambda p: torch.linalg.norm(p[:, 1:], dim=1) - 0.5, math.pi * 0.25 * 2 * _B, 2 * math.pi * 0.25),
}


@pytest.mark.parametrize("name", sorted(_CROSSING))
def test_surface_reaching_the_grid_is_closed(name):
    fn, volume, cap_area = _CROSSING[name]
    dense = extract_mesh_dense(fn, resolution=32)
    fast = extract_mesh(fn, resolution=32)
    assert np.array_equal(dense.vertices, fast.vertices) and np.array_equal(dense.faces, fast.faces)
    assert fast.evaluations < dense.evaluations and fast.grow_rounds == 0
    mesh = trimesh.Trimesh(dense.vertices, dense.faces, process=False)
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume > 0
    h = dense.config.spacing
    assert np.abs(dense.vertices).max() <= _B + h  # the caps lie within one step outside the box
    if volume is not None:  # the caps add at most one step of thickness over the box faces
        assert volume * (1 - 0.02) < mesh.volume < volume + cap_area * h * 1.02


def test_weak_latents_give_closed_meshes():
    """A decoder whose zero set reaches the grid's faces (as weak latents of an undertrained decoder
    do): every mesh is closed; without the rule every one would be open."""
    decoder = sphere_init(DeepSDFDecoder(decoder_preset("tiny")), radius=1.2)
    for seed in range(3):
        fn = decoder_sdf(decoder, _latent(seed))
        res = extract_mesh(fn, resolution=32)
        assert np.abs(res.vertices).max() > _B, "the surface must reach the grid's faces for this test"
        mesh = trimesh.Trimesh(res.vertices, res.faces, process=False)
        assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    assert_same_mesh(extract_mesh_dense(fn, resolution=32), res)


def test_surface_inside_the_grid_is_marching_cubes_as_is():
    """No padding when the boundary is outside everywhere: the bytes of before (golden results stay)."""
    from skimage.measure import marching_cubes

    res = extract_mesh_dense(sphere, resolution=40)
    axis = grid_coordinates(40, _B)
    pts = torch.from_numpy(np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3))
    volume = sphere(pts).numpy().reshape(40, 40, 40)
    h = res.config.spacing
    verts, faces, _, _ = marching_cubes(volume, level=0.0, spacing=(h, h, h), gradient_direction="descent")
    assert np.array_equal(res.vertices, (verts - _B).astype(np.float32)) and np.array_equal(res.faces, faces)
    assert np.abs(res.vertices).max() < _B
