"""``mvdeepsdf reconstruct`` and ``mvdeepsdf evaluate``: metric wiring, best-single, tables, end to end,
and in the wild: a labelled LiDAR log -> ``pcgen extract`` -> reconstruct -> ``evaluate --protocol wild``.

Metric checks use analytic answers: a sphere of radius r shifted by d along x is at distance
about ``d |cos theta|`` from the original, so each direction's mean squared NN distance is
``d^2 / 3`` and the Chamfer distance ``2 d^2 / 3``. The end-to-end tests use a tiny decoder
trained for a few epochs on the analytic shapes of ``sdf_fixtures`` and a tiny MV-DeepSDF model.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from typer.testing import CliRunner

from extract_scenes import write_kitti_tracking
from mvdeepsdf.cli import app
from mvdeepsdf.evaluation.scoring import EvalConfig, EvaluateError, best_single, evaluate, list_meshes, score_mesh
from mvdeepsdf.data.latents import read_latents
from mvdeepsdf.meshing.extract import extract_mesh_dense, write_mesh
from mvdeepsdf.evaluation.metrics import asymmetric_chamfer_reference, chamfer_mesh, sample_surface, statistical_outlier_removal
from mvdeepsdf.evaluation.reconstruction import ReconstructConfig, ReconstructError, model_specs, parse_named, read_reconstruction, reconstruct
from mvdeepsdf.data.sweeps import SweepReader
from pcgen.cli import app as pcgen_app
from sdf_fixtures import SHAPES, write_sdf_dataset
from test_fit_latents import write_sweep_folder

NAMES = list(SHAPES)
R = 0.6


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _sphere(shift: float = 0.0) -> trimesh.Trimesh:
    m = trimesh.creation.icosphere(subdivisions=5, radius=R)
    m.apply_translation([shift, 0.0, 0.0])
    return m


def _write(path: Path, mesh: trimesh.Trimesh) -> Path:
    return write_mesh(path, mesh.vertices, mesh.faces)


def _csv(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


# -- metric wiring ----------------------------------------------------------------------------------
def test_chamfer_of_a_mesh_with_itself_and_a_shifted_copy():
    gt = sample_surface(_sphere().vertices, _sphere().faces, 30000, seed=0)
    same = sample_surface(_sphere().vertices, _sphere().faces, 30000, seed=1)
    self_cd, rec = score_mesh(gt, same, "synthetic")
    # Only the sampling gap: for N uniform points on area A, E[nn^2] = A / (pi N) per direction.
    gap = 2 * _sphere().area / (np.pi * 30000)
    assert rec is None and self_cd == pytest.approx(gap, rel=0.1), (self_cd, gap)
    d = 0.05
    shifted = sample_surface(_sphere(d).vertices, _sphere(d).faces, 30000, seed=1)
    cd, _ = score_mesh(gt, shifted, "synthetic")
    expected = 2 * d * d / 3
    assert abs(cd - expected) < 0.05 * expected + self_cd, (cd, expected)
    # The same as the metrics module's mesh-level function with the same seeds.
    assert cd == pytest.approx(chamfer_mesh(_sphere(), _sphere(d), n=30000, seed=0), rel=1e-12)


def test_best_single_picks_the_minimum():
    assert best_single([(0, 3.0, None), (1, 1.0, None), (2, 2.0, None)]) == (1, 1.0, None)
    assert best_single([(0, 1.0, 0.5), (1, 1.0, 0.9)])[0] == 0  # ties: the first
    with pytest.raises(ValueError):
        best_single([])


@pytest.fixture(scope="module")
def sphere_methods(tmp_path_factory):
    """gt/<id>.ply and three method folders: exact, shifted by 0.05, per-sweep shifts 0.1 / 0.02 / 0.05."""
    root = tmp_path_factory.mktemp("spheres")
    ids = ["a", "b"]
    for i in ids:
        _write(root / "gt" / f"{i}.ply", _sphere())
        _write(root / "exact" / f"{i}.ply", _sphere())
        _write(root / "shifted" / f"{i}.ply", _sphere(0.05))
        for k, d in enumerate((0.1, 0.02, 0.05)):
            _write(root / "single" / f"{i}_sweep{k}.ply", _sphere(d))
    return root


def test_synthetic_tables_and_best_single(sphere_methods, tmp_path):
    root = sphere_methods
    methods = [("mvdeepsdf", root / "exact"), ("mean_latent", root / "shifted"), ("deepsdf_best_single", root / "single")]
    res = evaluate(methods, tmp_path, EvalConfig(figures=1), gt_meshes=root / "gt")
    rows = _csv(tmp_path / "results.csv")
    assert [r["method"] for r in rows] == ["mvdeepsdf", "mean_latent", "deepsdf_best_single"]
    assert {"method", "cd_mean", "cd_median", "n"} <= set(rows[0])
    assert all(int(r["n"]) == 2 and int(r["missing"]) == 0 for r in rows)
    cd = {r["method"]: float(r["cd_mean"]) for r in rows}
    assert cd["mvdeepsdf"] < 0.15  # x 1e3: the sampling gap only
    gap = 1e3 * 2 * _sphere().area / (np.pi * 30000)  # the sampling gap adds to the shift's 2 d^2 / 3
    assert cd["mvdeepsdf"] == pytest.approx(gap, rel=0.1)
    assert cd["mean_latent"] == pytest.approx(1e3 * 2 * 0.05**2 / 3 + gap, rel=0.05)
    assert cd["deepsdf_best_single"] == pytest.approx(1e3 * 2 * 0.02**2 / 3 + gap, rel=0.05)  # sweep 1 wins
    picked = {(v.method, v.instance_id): v for v in res.vehicles}
    assert picked[("deepsdf_best_single", "a")].sweep_index == 1 and picked[("deepsdf_best_single", "a")].candidates == 3
    assert list_meshes("x", root / "single").per_sweep and not list_meshes("x", root / "exact").per_sweep
    per = _csv(tmp_path / "per_vehicle.csv")
    assert len(per) == 6 and {"method", "instance_id", "cd", "sweep_index"} <= set(per[0])
    md = (tmp_path / "results.md").read_text()
    assert "| method | CD mean | CD median | n |" in md
    for title in ("MV-DeepSDF", "Mean of the sweep latents", "DeepSDF (best single sweep)"):
        assert f"| {title} |" in md
    assert sorted(p.name for p in (tmp_path / "figures").iterdir()) == ["a.png", "overview.png"]
    assert (tmp_path / "figures" / "a.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_unit_sphere_units_divide_by_the_squared_scale(sphere_methods, tmp_path):
    root = sphere_methods
    methods = {"shifted": root / "shifted"}
    plain = evaluate(methods, tmp_path / "a", EvalConfig(figures=0, points=3000), gt_meshes=root / "gt")
    unit = evaluate(methods, tmp_path / "b", EvalConfig(figures=0, points=3000, unit_sphere=True), gt_meshes=root / "gt")
    scale = 1.03 * np.linalg.norm(_sphere().vertices, axis=1).max()  # the sphere's farthest vertex: R
    assert unit.methods[0].mean == pytest.approx(plain.methods[0].mean / scale**2, rel=1e-6)
    assert _csv(tmp_path / "b" / "results.csv")[0]["units"] == "unit_sphere"
    assert "unit-sphere" in (tmp_path / "b" / "results.md").read_text()


def test_methods_are_compared_on_common_vehicles(sphere_methods, tmp_path):
    root = sphere_methods
    _write(tmp_path / "partial" / "a.ply", _sphere())
    res = evaluate({"exact": root / "exact", "partial": tmp_path / "partial"}, tmp_path / "o",
                   EvalConfig(figures=0, points=2000), gt_meshes=root / "gt")
    assert res.instances == ["a"]
    assert {m.method: (m.n, m.missing) for m in res.methods} == {"exact": (1, 0), "partial": (1, 1)}
    # A meshing record without a file (no surface on the grid) leaves that vehicle out.
    _write(tmp_path / "rec" / "a.ply", _sphere())
    (tmp_path / "rec" / "meshing.json").write_text(json.dumps({"meshes": [
        {"instance_id": "a", "sweep_index": None, "file": "a.ply"},
        {"instance_id": "b", "sweep_index": None, "file": None, "message": "no surface"}]}))
    assert list(list_meshes("rec", tmp_path / "rec").meshes) == ["a"]
    with pytest.raises(EvaluateError, match="gt-meshes"):
        evaluate({"exact": root / "exact"}, tmp_path / "o")
    with pytest.raises(EvaluateError, match="no meshes"):
        (tmp_path / "void").mkdir()
        evaluate({"void": tmp_path / "void"}, tmp_path / "o", gt_meshes=root / "gt")
    with pytest.raises(EvaluateError, match="unknown protocol"):
        EvalConfig(protocol="kitti")


def test_wild_protocol_acd_and_recall(tmp_path):
    name = "sphere-0.6"
    sweeps = write_sweep_folder(tmp_path / "sweeps", [name], sweeps=3, points=300)
    _write(tmp_path / "exact" / f"{name}.ply", _sphere())
    _write(tmp_path / "far" / f"{name}.ply", _sphere(0.4))
    cfg = EvalConfig(protocol="wild", points=5000, figures=1)
    res = evaluate({"exact": tmp_path / "exact", "far": tmp_path / "far"}, tmp_path / "o", cfg, sweeps=sweeps)
    from mvdeepsdf.data.sweeps import SweepReader

    x = statistical_outlier_removal(np.concatenate([s.points for s in SweepReader(sweeps).sweeps()]).astype(np.float64))
    y = sample_surface(_sphere(0.4).vertices, _sphere(0.4).faces, 5000, seed=1)
    far = [v for v in res.vehicles if v.method == "far"][0]
    assert far.value == pytest.approx(asymmetric_chamfer_reference(x, y), rel=1e-6)  # mesh file rounding
    d = np.sqrt(((x[:, None] - y[None]) ** 2).sum(-1)).min(1) ** 2
    assert far.recall == pytest.approx(float((d <= 0.1).mean()))
    by_distance = evaluate({"far": tmp_path / "far"}, tmp_path / "od", EvalConfig(protocol="wild", points=5000, figures=0,
                           recall_squared=False, recall_threshold=0.3), sweeps=sweeps)
    assert by_distance.vehicles[0].recall == pytest.approx(float((np.sqrt(d) <= 0.3).mean()))
    assert "within distance 0.3" in (tmp_path / "od" / "results.md").read_text()
    exact = [v for v in res.vehicles if v.method == "exact"][0]
    assert exact.value < 1.5 * _sphere().area / (np.pi * 5000) and exact.recall == 1.0  # the sampling gap only
    rows = _csv(tmp_path / "o" / "results.csv")
    assert {"method", "acd_mean", "acd_median", "recall", "n"} <= set(rows[0])
    assert float(rows[0]["recall"]) == 100.0
    assert "| method | ACD mean | ACD median | recall (%) | n |" in (tmp_path / "o" / "results.md").read_text()
    with pytest.raises(EvaluateError, match="sweeps"):
        evaluate({"exact": tmp_path / "exact"}, tmp_path / "o", cfg)


# -- end to end --------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    """A tiny decoder, sweeps of the three analytic shapes, a tiny MV-DeepSDF run, ground-truth meshes."""
    from mvdeepsdf.fitting import FitJobConfig, run_fit_job
    from mvdeepsdf.setnet.network import MVNetConfig
    from mvdeepsdf.decoder.train import train_decoder, train_preset
    from mvdeepsdf.setnet.train import TrainMVConfig, train_mv

    root = tmp_path_factory.mktemp("stack")
    write_sdf_dataset(root / "sdf", samples=8000, seed=0)
    cfg = train_preset("tiny", epochs=120, samples_per_shape=1024, tensorboard=False, device="cpu", checkpoint_every=0)
    train_decoder(root / "sdf", root / "decoder", cfg)
    sweeps = write_sweep_folder(root / "sweeps", NAMES, sweeps=2, points=120)
    run_fit_job(FitJobConfig(sweeps=sweeps, decoder=root / "decoder", out=root / "lat", device="cpu"))
    run_fit_job(FitJobConfig(sweeps=sweeps, decoder=root / "decoder", out=root / "stacked", device="cpu", stacked=True))
    mv = TrainMVConfig(net=MVNetConfig(latent_size=16, feature_size=32, first_width=16), epochs=2, lr=1e-3,
                       points_per_sweep=32, train_split=None, val_fraction=0.0, tensorboard=False)
    train_mv(sweeps, root / "lat", root / "decoder" / "latents", root / "mv", mv, device="cpu")
    for name, shape in SHAPES.items():
        m = extract_mesh_dense(lambda p, s=shape: torch.from_numpy(s.sdf(p.numpy().astype(np.float64))), resolution=40)
        write_mesh(root / "gt" / f"{name}.ply", m.vertices, m.faces)
    return root


def test_reconstruct_fits_latents_on_the_way(stack, tmp_path):
    out = tmp_path / "rec"
    config = ReconstructConfig(sweeps=stack / "sweeps", decoder=stack / "decoder", out=out,
                               models=model_specs([str(stack / "mv")]), stacked_latents=stack / "stacked",
                               resolution=32, device="cpu")
    result = reconstruct(config)
    assert result.instances == NAMES and result.fitted_latents == 6
    assert [m.name for m in result.methods] == ["mvdeepsdf", "mean_latent", "deepsdf_best_single", "deepsdf_stacked"]
    pred = read_latents(out / "mvdeepsdf" / "latents")
    assert list(pred.instance_ids) == NAMES and set(pred.kind) == {"predicted"} and pred.latents.shape == (3, 16)
    assert (pred.sweep_index == -1).all()
    # The prediction is the model's output on the FPS sets (checked against a direct call).
    from mvdeepsdf.setnet.dataset import SweepSetDataset, collate_sets
    from mvdeepsdf.setnet.train import load_mv_model

    batch = collate_sets(list(SweepSetDataset(stack / "sweeps", out / "sweep_latents", None, points_per_sweep=32)))
    with torch.no_grad():
        direct = load_mv_model(stack / "mv")(batch.points, batch.latents, batch.lengths).numpy()
    np.testing.assert_allclose(pred.latents, direct, atol=1e-6)
    sweep = read_latents(out / "sweep_latents")
    mean = read_latents(out / "mean_latent" / "latents")
    np.testing.assert_allclose(mean.latents[0], sweep.latents[:2].mean(axis=0), atol=1e-6)
    files = sorted(p.name for p in (out / "deepsdf_best_single" / "meshes").glob("*.ply"))
    assert files == sorted(f"{n}_sweep{k}.ply" for n in NAMES for k in range(2))
    assert sorted(p.name for p in (out / "mvdeepsdf" / "meshes").glob("*.ply")) == sorted(f"{n}.ply" for n in NAMES)
    assert [n for n, _ in read_reconstruction(out)] == [m.name for m in result.methods]

    res = evaluate(read_reconstruction(out), tmp_path / "eval", EvalConfig(points=3000, figures=1),
                   gt_meshes=stack / "gt", sweeps=stack / "sweeps")
    assert [m.method for m in res.methods] == [m.name for m in result.methods]
    assert all(m.n >= 1 and np.isfinite(m.mean) for m in res.methods)
    assert len([p for p in (tmp_path / "eval" / "figures").glob("*.png") if p.name != "overview.png"]) == 1
    assert (tmp_path / "eval" / "figures" / "overview.png").is_file()


def test_cli_round_trip(stack, tmp_path):
    out = tmp_path / "rec"
    args = ["reconstruct", "--sweeps", str(stack / "sweeps"), "--decoder", str(stack / "decoder"), "--out", str(out),
            "--model", str(stack / "mv"), "--model", f"vdc={stack / 'mv'}", "--latents", str(stack / "lat"),
            "--baseline", "mean_latent", "--resolution", "24", "--device", "cpu", "--instance", NAMES[0], "--instance", NAMES[1]]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 0, r.output
    assert "reconstructed 2 vehicles" in r.output
    assert not (out / "sweep_latents").exists()  # given, not fitted
    assert [n for n, _ in read_reconstruction(out)] == ["mvdeepsdf", "vdc", "mean_latent"]

    ev = tmp_path / "eval"
    r = CliRunner().invoke(app, ["evaluate", "--run", str(out), "--methods", f"stacked_only={out / 'vdc' / 'meshes'}",
                                 "--gt-meshes", str(stack / "gt"), "--out", str(ev), "--points", "2000", "--figures", "0"])
    assert r.exit_code == 0, r.output
    assert "| MV-DeepSDF |" in r.output and "| vdc |" in r.output
    assert [row["method"] for row in _csv(ev / "results.csv")] == ["mvdeepsdf", "vdc", "mean_latent", "stacked_only"]
    assert not (ev / "figures").exists()

    r = CliRunner().invoke(app, ["evaluate", "--run", str(out), "--sweeps", str(stack / "sweeps"), "--protocol", "wild",
                                 "--out", str(tmp_path / "wild"), "--points", "2000", "--figures", "1"])
    assert r.exit_code == 0, r.output
    assert "recall" in _csv(tmp_path / "wild" / "results.csv")[0]

    # Errors: one clear line, exit 2.
    bad = args[:6] + [str(tmp_path / "bad")] + ["--model", str(tmp_path / "nope"), "--latents", str(stack / "lat")]
    r = CliRunner().invoke(app, bad)
    assert r.exit_code == 2 and "model.pt" in r.output
    bad = args[:6] + [str(tmp_path / "bad")] + ["--model", str(stack / "mv"), "--latents", str(stack / "stacked")]
    r = CliRunner().invoke(app, bad)
    assert r.exit_code == 2 and "kind" in r.output
    r = CliRunner().invoke(app, ["evaluate", "--out", str(ev)])
    assert r.exit_code == 2 and "nothing to evaluate" in r.output


def test_config_errors():
    assert parse_named("vdc=runs/mv", "x") == ("vdc", Path("runs/mv"))
    assert parse_named("runs/mv", "mvdeepsdf") == ("mvdeepsdf", Path("runs/mv"))
    assert [s.name for s in model_specs(["runs/a", "runs/mv_vdc", "abl=runs/c"])] == ["mvdeepsdf", "mv_vdc", "abl"]
    with pytest.raises(ReconstructError, match="twice"):
        ReconstructConfig(sweeps=Path("s"), decoder=Path("d"), out=Path("o"), models=model_specs(["a=x", "a=y"]))
    with pytest.raises(ReconstructError, match="baseline"):
        ReconstructConfig(sweeps=Path("s"), decoder=Path("d"), out=Path("o"), models=model_specs(["mean_latent=x"]))
    with pytest.raises(ReconstructError, match="unknown baseline"):
        ReconstructConfig(sweeps=Path("s"), decoder=Path("d"), out=Path("o"), baselines=("c_deepsdf",))


# -- in the wild: a synthetic KITTI tracking log (two procedural vehicles over a ground plane) --------
@pytest.fixture(scope="module")
def extracted(tmp_path_factory):
    root = tmp_path_factory.mktemp("wild")
    write_kitti_tracking(root / "kitti", frames=3)
    out = root / "extracted"
    r = CliRunner().invoke(pcgen_app, ["extract", str(root / "kitti"), "--format", "kitti-tracking", "--out", str(out)])
    assert r.exit_code == 0, r.output
    return out


def test_extracted_log_is_reconstructed_and_scored_in_the_wild(stack, extracted, tmp_path):
    vehicles = list(SweepReader(extracted).vehicles())
    assert [len(v.sweeps) for v in vehicles] == [3, 3]
    stacked = tmp_path / "stacked"
    r = CliRunner().invoke(app, ["fit-latents", "--sweeps", str(extracted), "--decoder", str(stack / "decoder"),
                                           "--out", str(stacked), "--stacked", "--device", "cpu"])
    assert r.exit_code == 0, r.output
    rec = tmp_path / "rec"
    r = CliRunner().invoke(app, ["reconstruct", "--sweeps", str(extracted), "--decoder", str(stack / "decoder"),
                                           "--model", str(stack / "mv"), "--stacked-latents", str(stacked),
                                           "--out", str(rec), "--resolution", "24", "--device", "cpu"])
    assert r.exit_code == 0, r.output
    methods = [n for n, _ in read_reconstruction(rec)]
    assert methods == ["mvdeepsdf", "mean_latent", "deepsdf_best_single", "deepsdf_stacked"]
    ev = tmp_path / "eval"
    r = CliRunner().invoke(app, ["evaluate", "--run", str(rec), "--sweeps", str(extracted), "--protocol", "wild",
                                           "--out", str(ev), "--points", "3000", "--figures", "1"])
    assert r.exit_code == 0, r.output
    rows = _csv(ev / "results.csv")
    assert [row["method"] for row in rows] == methods
    for row in rows:
        assert row["n"] == "2" and np.isfinite(float(row["acd_mean"])) and 0.0 <= float(row["recall"]) <= 100.0
    # The wild ground truth is the extracted sweeps stacked and cleaned, which is what extract wrote beside them.
    for v in vehicles:
        saved = np.load(extracted / "ground_truth" / f"{v.instance_id}.npy")
        mine = statistical_outlier_removal(np.concatenate([s.points for s in v.sweeps]).astype(np.float64))
        np.testing.assert_allclose(np.sort(saved, axis=0), np.sort(mine, axis=0).astype(np.float32), atol=1e-6)
    assert len([p for p in (ev / "figures").glob("*.png") if p.name != "overview.png"]) == 1
    assert (ev / "figures" / "overview.png").is_file()
