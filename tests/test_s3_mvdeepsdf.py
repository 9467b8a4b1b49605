"""mvdeepsdf on object storage: fit-latents, mesh, reconstruct and evaluate with ``s3://`` inputs and outputs.

Against the moto server of the ``s3`` fixture (tests/conftest.py; skipped without moto). Every S3
result is compared with the same job on local folders. The inputs are tiny and need no training: a
sphere-initialised ``tiny`` decoder (:func:`test_meshing.sphere_init`) with ground-truth codes in
``decoder/latents``, two analytic shapes with two sweeps each, random per-sweep and stacked latents,
an untrained MV-DeepSDF model and icosphere ground-truth meshes; the S3 copies are byte copies.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from typer.testing import CliRunner

torch = pytest.importorskip("torch")

import mvdeepsdf.meshing.job as mesh_job  # noqa: E402
from conftest import Killed, kill_after, shard_digests, upload  # noqa: E402
from data_manifests import Manifest, open_storage  # noqa: E402
from data_manifests.storage import read_bytes  # noqa: E402
from mvdeepsdf.cli import app  # noqa: E402
from mvdeepsdf.meshing.job import PARTIAL_NAME, REPORT_NAME, MeshJobConfig, mesh_latents, read_latent_rows  # noqa: E402
from mvdeepsdf.meshing.extract import MeshingConfig  # noqa: E402
from mvdeepsdf.evaluation.reconstruction import read_reconstruction  # noqa: E402
from test_fit_latents import write_sweep_folder  # noqa: E402
from test_meshing import sphere_init  # noqa: E402
from test_reconstruct_evaluate import NAMES, _csv  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_torch_thread")
runner = CliRunner()
SHAPES2 = NAMES[:2]
MESH_ARGS = ["mesh", "--resolution", "24", "--device", "cpu"]


@pytest.fixture(scope="module")
def inputs(s3, tmp_path_factory):
    """(local root, its S3 copy): decoder/ (+ latents/), sweeps/, lat/, stacked/, mv/, gt/."""
    import trimesh

    from mvdeepsdf.decoder.network import DeepSDFDecoder, decoder_preset
    from mvdeepsdf.data.latents import write_latents
    from mvdeepsdf.meshing.extract import write_mesh
    from mvdeepsdf.setnet.network import MVDeepSDF, MVNetConfig
    from mvdeepsdf.decoder.checkpoint import save_decoder
    from mvdeepsdf.runtime.runs import save_torch
    from mvdeepsdf.setnet.train import MODEL_FILE

    root = tmp_path_factory.mktemp("mv-inputs")
    decoder_id = save_decoder(root / "decoder", sphere_init(DeepSDFDecoder(decoder_preset("tiny"))), epoch=0)
    rng = np.random.default_rng(0)
    write_latents(root / "decoder" / "latents", SHAPES2, 0.1 * rng.standard_normal((2, 16)), decoder_id=decoder_id, protocol="test")
    write_sweep_folder(root / "sweeps", SHAPES2, sweeps=2, points=60)
    ids = [n for n in SHAPES2 for _ in range(2)]
    write_latents(root / "lat", ids, 0.1 * rng.standard_normal((4, 16)), decoder_id=decoder_id, protocol="test",
                  kind="sweep", sweep_index=[0, 1, 0, 1])
    write_latents(root / "stacked", SHAPES2, 0.1 * rng.standard_normal((2, 16)), decoder_id=decoder_id, protocol="test", kind="stacked")
    torch.manual_seed(0)
    net = MVNetConfig(latent_size=16, feature_size=32, first_width=16)
    save_torch(root / "mv", MODEL_FILE, {"net": net.to_dict(), "state_dict": MVDeepSDF(net).state_dict(), "epochs": 0})
    (root / "mv" / "config.json").write_text(json.dumps({"points_per_sweep": 32}))
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.6)
    for name in SHAPES2:
        write_mesh(root / "gt" / f"{name}.ply", sphere.vertices, sphere.faces)
    url = f"{s3}/mv-inputs"
    upload(root, url)
    return root, url


def _records(report: bytes) -> list[dict]:
    """The per-mesh records of a meshing.json without their timings."""
    return [{k: v for k, v in r.items() if k != "seconds"} for r in json.loads(report)["meshes"]]


def test_fit_latents_with_the_decoder_on_s3(s3, inputs, tmp_path):
    from mvdeepsdf.fitting import PROTOCOLS, FitJobConfig, run_fit_job

    local, url = inputs
    common = dict(sweeps=local / "sweeps", protocol=dataclasses.replace(PROTOCOLS["fast"], iterations=20), device="cpu")
    here = run_fit_job(FitJobConfig(decoder=local / "decoder", out=tmp_path / "here", **common))
    there = run_fit_job(FitJobConfig(decoder=f"{url}/decoder", out=f"{s3}/fit/out", **common))
    explicit = run_fit_job(FitJobConfig(decoder=f"{url}/decoder", init_latents=f"{url}/decoder/latents", out=tmp_path / "explicit", **common))
    assert here.fitted == there.fitted == explicit.fitted == 4
    # The default start is DECODER/latents, found on S3 too.
    assert here.init == str(local / "decoder" / "latents") and there.init == explicit.init == f"{url}/decoder/latents"
    assert shard_digests(tmp_path / "here") == shard_digests(f"{s3}/fit/out") == shard_digests(tmp_path / "explicit")

    r = runner.invoke(app, ["fit-latents", "--sweeps", str(local / "sweeps"), "--decoder", f"{s3}/nope",
                            "--out", str(tmp_path / "x"), "--device", "cpu"])
    assert r.exit_code == 2 and f"{s3}/nope/decoder.pt" in r.output, r.output


def test_mesh_on_s3_matches_local_and_resumes(s3, inputs, tmp_path, monkeypatch):
    local, url = inputs
    out = f"{s3}/mesh/out"
    r = runner.invoke(app, MESH_ARGS + ["--latents", f"{url}/lat", "--decoder", f"{url}/decoder", "--out", out])
    assert r.exit_code == 0 and "wrote 4 meshes" in r.output, r.output
    here = tmp_path / "meshes"
    r = runner.invoke(app, MESH_ARGS + ["--latents", str(local / "lat"), "--decoder", str(local / "decoder"), "--out", str(here)])
    assert r.exit_code == 0, r.output
    store = open_storage(out)
    names = sorted(p.name for p in here.iterdir())
    assert store.list() == names and len(names) == 5  # four meshes and meshing.json, no partial record left
    for name in names:
        if name != REPORT_NAME:
            assert store.read_bytes(name) == (here / name).read_bytes(), name
    assert _records(store.read_bytes(REPORT_NAME)) == _records((here / REPORT_NAME).read_bytes())
    shard = Manifest.load(local / "lat").shards[0].path  # one shard file as the input
    assert [r.instance_id for r in read_latent_rows(f"{url}/lat/{shard}")] == [r.instance_id for r in read_latent_rows(local / "lat")]

    # A second run makes nothing again.
    real = mesh_job.extract_mesh
    calls = []
    monkeypatch.setattr(mesh_job, "extract_mesh", lambda *a, **k: calls.append(1) or real(*a, **k))
    r = runner.invoke(app, MESH_ARGS + ["--latents", f"{url}/lat", "--decoder", f"{url}/decoder", "--out", out])
    assert r.exit_code == 0 and "wrote 0 meshes" in r.output and "kept 4" in r.output, r.output
    assert not calls and all(rec["kept"] for rec in _records(store.read_bytes(REPORT_NAME)))

    # An interrupted run resumes from its partial record: only the missing meshes are made.
    cut = f"{s3}/mesh/cut"
    job = MeshJobConfig(meshing=MeshingConfig(resolution=24), device="cpu")
    with pytest.raises(Killed):
        mesh_latents(f"{url}/lat", f"{url}/decoder", cut, job, progress=kill_after(2))
    cut_store = open_storage(cut)
    assert not cut_store.is_file(REPORT_NAME) and cut_store.is_file(PARTIAL_NAME)
    calls.clear()
    records = mesh_latents(f"{url}/lat", f"{url}/decoder", cut, job)
    assert len(calls) == 2 and [r.kept for r in records] == [True, True, False, False]
    assert cut_store.list() == names and not cut_store.is_file(PARTIAL_NAME)
    for name in names:
        if name != REPORT_NAME:
            assert cut_store.read_bytes(name) == (here / name).read_bytes(), name

    r = runner.invoke(app, MESH_ARGS + ["--latents", f"{url}/lat", "--decoder", f"{s3}/nope", "--out", out])
    assert r.exit_code == 2 and f"{s3}/nope/decoder.pt" in r.output, r.output
    r = runner.invoke(app, MESH_ARGS + ["--latents", f"{s3}/nope", "--decoder", f"{url}/decoder", "--out", out])
    assert r.exit_code == 2 and f"{s3}/nope: no such latents" in r.output, r.output


def _reconstruct_args(root: str, out: str) -> list[str]:
    return ["reconstruct", "--sweeps", f"{root}/sweeps", "--decoder", f"{root}/decoder", "--out", out,
            "--model", f"{root}/mv", "--model", f"vdc={root}/mv", "--latents", f"{root}/lat",
            "--stacked-latents", f"{root}/stacked", "--resolution", "24", "--device", "cpu"]


def _evaluate_args(root: str, rec: str, out: str) -> list[str]:
    return ["evaluate", "--run", rec, "--methods", f"single={rec}/deepsdf_best_single/meshes", "--gt-meshes", f"{root}/gt",
            "--sweeps", f"{root}/sweeps", "--out", out, "--points", "2000", "--figures", "1"]


def test_reconstruct_and_evaluate_on_s3_match_local(s3, inputs, tmp_path):
    local, url = inputs
    rec, ev = f"{s3}/recon/rec", f"{s3}/recon/eval"
    r = runner.invoke(app, _reconstruct_args(url, rec))
    assert r.exit_code == 0 and "reconstructed 2 vehicles" in r.output, r.output
    r = runner.invoke(app, _evaluate_args(url, rec, ev))
    assert r.exit_code == 0 and "| MV-DeepSDF |" in r.output, r.output
    here_rec, here_ev = tmp_path / "rec", tmp_path / "eval"
    assert runner.invoke(app, _reconstruct_args(str(local), str(here_rec))).exit_code == 0
    r = runner.invoke(app, _evaluate_args(str(local), str(here_rec), str(here_ev)))
    assert r.exit_code == 0, r.output

    methods = ["mvdeepsdf", "vdc", "mean_latent", "deepsdf_best_single", "deepsdf_stacked"]
    assert read_reconstruction(rec) == [(m, f"{rec}/{m}/meshes") for m in methods]
    for name in ("results.csv", "per_vehicle.csv", "results.md"):
        assert read_bytes(f"{ev}/{name}") == (here_ev / name).read_bytes(), name
    assert [row["method"] for row in _csv(here_ev / "results.csv")] == methods + ["single"]
    figures = open_storage(f"{ev}/figures")
    assert figures.list() == sorted(p.name for p in (here_ev / "figures").iterdir()) and len(figures.list()) == 2
    assert "overview.png" in figures.list()
    for name in figures.list():  # the same inputs give the same figure bytes
        assert figures.read_bytes(name) == (here_ev / "figures" / name).read_bytes(), name
    assert figures.read_bytes(figures.list()[0])[:8] == b"\x89PNG\r\n\x1a\n"
    store, here_store = open_storage(rec), open_storage(here_rec)
    assert [n for n in store.list_tree() if not n.endswith(".json")] == [n for n in here_store.list_tree() if not n.endswith(".json")]
    for name in store.list_tree():
        if name.endswith(".ply"):
            assert store.read_bytes(name) == here_store.read_bytes(name), name

    # A second reconstruction into the same prefix keeps every mesh.
    r = runner.invoke(app, _reconstruct_args(url, rec))
    assert r.exit_code == 0, r.output
    assert all(rec_["kept"] for rec_ in _records(store.read_bytes("mvdeepsdf/meshes/meshing.json")))

    r = runner.invoke(app, ["evaluate", "--run", f"{s3}/recon/nope", "--out", ev])
    assert r.exit_code == 2 and f"{s3}/recon/nope/reconstruct.json: not a finished reconstruction" in r.output, r.output
    r = runner.invoke(app, _reconstruct_args(url, f"{s3}/recon/bad")[:-4] + ["--model", f"{s3}/nope", "--device", "cpu"])
    assert r.exit_code == 2 and f"{s3}/nope/model.pt" in r.output, r.output


def test_reconstruct_fits_the_sweep_latents_into_s3(s3, inputs):
    local, url = inputs
    rec = f"{s3}/recon/fitted"
    r = runner.invoke(app, ["reconstruct", "--sweeps", f"{url}/sweeps", "--decoder", f"{url}/decoder", "--out", rec,
                            "--baseline", "mean_latent", "--resolution", "16", "--device", "cpu"])
    assert r.exit_code == 0 and "fit: 4 / 4" in r.output, r.output
    assert Manifest.load(f"{rec}/sweep_latents").is_complete
    assert [n for n, _ in read_reconstruction(rec)] == ["mean_latent"]
