"""The end-to-end pipeline: every stage on a configuration smaller than ``ci``, stage skipping,
re-running only what a config change touches, a failed stage reported by name, the presets."""

from __future__ import annotations

import csv
import dataclasses
import json
import shutil

import pytest
import torch
from typer.testing import CliRunner

from pipelines.cli import app
from pipelines.presets import PIPELINE_PRESETS, PipelineConfig, pipeline_preset
from pipelines.run import PIPELINE_FILE, PipelineError, run_pipeline
from pipelines.stages import STAGE_NAMES

torch.set_num_threads(1)

METHODS = ["deepsdf_best_single", "deepsdf_stacked", "mean_latent", "mvdeepsdf", "mvdeepsdf_vdc", "mvdeepsdf_max_pool"]

DATASET = """
name = "pipeline_test"
meshes = "procedural:5"
lidar = "waymo"
sweeps_per_instance = 3
seed = 0
[splits]
train = 0.75
test = 0.25
"""


def _config(tmp_path_factory) -> PipelineConfig:
    folder = tmp_path_factory.mktemp("dataset")
    (folder / "pipeline_test.toml").write_text(DATASET)
    # Smaller than ci: 5 vehicles (3 train, 2 test), 3 sweeps, one ablation, coarse everything.
    return pipeline_preset(
        "ci", dataset=str(folder / "pipeline_test.toml"), sdf_samples=20_000, decoder_epochs=40, fit_iterations=30,
        mv_epochs=3, mv_feature_size=32, mv_first_width=16, mv_points=32, ablations=("max_pool",), mesh_resolution=32,
        chamfer_points=2000, figures=1, workers=1, threads=1, device="cpu", study_sweep_counts=(2, 4),
        study_points=(32, 16),
    )


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    config = _config(tmp_path_factory)
    out = tmp_path_factory.mktemp("pipeline") / "run"
    result = run_pipeline(config, out)
    return config, out, result


@pytest.mark.slow
def test_end_to_end_writes_the_report(run):
    config, out, result = run
    assert [s.name for s in result.stages] == list(STAGE_NAMES)
    assert result.ran == STAGE_NAMES
    with open(out / "report" / "results.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["method"] for r in rows] == METHODS
    for r in rows:
        assert float(r["cd_mean"]) > 0 and float(r["cd_median"]) > 0 and r["n"] == "2"
    md = (out / "report" / "results.md").read_text()
    assert "MV-DeepSDF" in md and "| decoder |" in md
    assert list((out / "report" / "figures").glob("*.png"))
    with open(out / "report" / "studies.csv", newline="") as f:
        studies = list(csv.DictReader(f))
    assert [(r["study"], r["setting"]) for r in studies[::3]] == [
        ("sweeps_per_vehicle", "2"), ("sweeps_per_vehicle", "4"), ("points_per_sweep", "32"), ("points_per_sweep", "16")]
    assert all(float(r["cd_mean"]) > 0 and r["n"] == "2" for r in studies)
    assert "### Sweeps per vehicle" in md and "| 32 points | 16 points |" in md
    with open(out / "report" / "results_wild.csv", newline="") as f:
        wild = list(csv.DictReader(f))
    assert [r["method"] for r in wild] == METHODS
    assert all(float(r["acd_mean"]) > 0 and 0 <= float(r["recall"]) <= 100 for r in wild)
    assert "in the wild protocol" in md and "| recall (%) |" in md
    # The 4-sweep render holds 4 sweeps of each test vehicle; its 2-sweep subset the first 2.
    assert json.loads((out / "studies" / "sweeps" / "k2" / "sweeps" / "manifest.json").read_text())["totals"]["sweeps"] == 4
    assert PipelineConfig.from_dict(json.loads((out / PIPELINE_FILE).read_text())) == config
    split = json.loads((out / "split" / "split.json").read_text())
    assert split["counts"] == {"test": 2, "train": 3}
    assert len(list((out / "meshes").glob("*.ply"))) == 2
    for name in STAGE_NAMES:
        stamp = json.loads((out / "stages" / f"{name}.json").read_text())
        assert stamp["status"] == "complete" and len(stamp["config_hash"]) == 64


@pytest.mark.slow
def test_second_run_does_no_work(run, caplog):
    config, out, _ = run
    mtime = (out / "report" / "results.csv").stat().st_mtime_ns
    with caplog.at_level("INFO", logger="pipelines"):
        again = run_pipeline(config, out)
    assert again.ran == ()
    assert [s.status for s in again.stages] == ["skipped"] * len(STAGE_NAMES)
    assert (out / "report" / "results.csv").stat().st_mtime_ns == mtime
    assert "skipped" in caplog.text


@pytest.mark.slow
def test_a_change_reruns_only_the_stages_it_touches(run, tmp_path):
    config, out, _ = run
    copy = tmp_path / "run"
    shutil.copytree(out, copy)
    changed = dataclasses.replace(config, mv_epochs=2)
    result = run_pipeline(changed, copy)
    # (real, a no-op without --real, reads the MV-DeepSDF models, so it runs again too)
    assert result.ran == ("train_mv", "reconstruct", "evaluate", "studies", "real", "report")
    # Outputs that validate are kept; an incomplete one is redone.
    (copy / "report" / "results.md").unlink()
    assert run_pipeline(changed, copy).ran == ("report",)


@pytest.mark.slow
def test_an_interrupted_stage_resumes_in_place(run, tmp_path):
    config, out, _ = run
    copy = tmp_path / "run"
    shutil.copytree(out, copy)
    stamp_path = copy / "stages" / "decoder.json"
    stamp = json.loads(stamp_path.read_text())
    stamp_path.write_text(json.dumps({**stamp, "status": "running"}))  # as if killed after the last checkpoint
    decoder_id = stamp["summary"]["decoder_id"]
    result = run_pipeline(config, copy)
    assert result.ran == ("decoder",)  # resumed from its checkpoint: same decoder, nothing downstream changes
    assert json.loads(stamp_path.read_text())["summary"]["decoder_id"] == decoder_id


@pytest.mark.slow
def test_training_stages_under_torchrun(run, tmp_path):
    """--train-processes 2: the decoder trained by two gloo ranks equals the in-process one; the MV-DeepSDF
    models (one vehicle per batch: a second rank would idle) train side by side in two processes, on the new
    decoder's latents (so within the decoder's tolerance; bit for bit on the same inputs: tests/test_distributed.py)."""
    from mvdeepsdf.decoder.checkpoint import load_decoder
    from mvdeepsdf.setnet.train import load_mv_model

    config, out, _ = run
    copy = tmp_path / "run"
    shutil.copytree(out, copy)
    for stage in ("decoder", "train_mv"):
        (copy / "stages" / f"{stage}.json").unlink()
    shutil.rmtree(copy / "decoder")
    shutil.rmtree(copy / "mv")
    result = run_pipeline(dataclasses.replace(config, train_processes=2), copy, until="train_mv")
    assert result.ran == ("decoder", "train_mv")  # train_processes is in no stage's hash
    assert json.loads((copy / "stages" / "train_mv.json").read_text())["summary"].keys() == set(METHODS[3:])
    pairs = [(load_decoder(out / "decoder")[0], load_decoder(copy / "decoder")[0])]
    pairs += [(load_mv_model(out / "mv" / m), load_mv_model(copy / "mv" / m)) for m in METHODS[3:]]
    # Not bit for bit, nor element by element: two ranks sum gradients in another order than one
    # process, and over 40 Adam epochs a rare near-zero gradient can move one weight by up to a
    # step (~lr); a wrong launch (other data, seed or config) moves whole tensors, far beyond 1e-3.
    # Measured (2 ranks, gloo, x86-64): worst ||two - one|| / ||one|| 1.4e-7, worst element 2.8e-7.
    for one, two in pairs:
        for (name, a), b in zip(one.state_dict().items(), two.state_dict().values()):
            diff = float((b - a).norm())
            bound = 1e-3 * float(a.norm()) + 1e-6 * a.numel() ** 0.5
            assert diff <= bound, f"{name}: ||two ranks - one|| = {diff:.3e} > {bound:.3e} (worst element {float((b - a).abs().max()):.3e})"
    assert (copy / ".torchrun" / "decoder.json").is_file()
    shares = [[job["run"] for job in json.loads((copy / ".torchrun" / f"train_mv.{p}.json").read_text())["jobs"]] for p in (0, 1)]
    assert shares == [[str(copy / "mv" / m) for m in METHODS[3:][p::2]] for p in (0, 1)]


@pytest.mark.slow
def test_real_stage_on_two_kitti_tracks(run, tmp_path):
    """--real on two short tracks of the shared KITTI sequence, added to a finished run: only the real stage and
    the report run; every method is scored in the wild against all of a track's sweeps."""
    from kitti_tracks import write_short_tracks

    config, out, _ = run
    root = write_short_tracks(tmp_path / "kitti" / "training")
    copy = tmp_path / "run"
    shutil.copytree(out, copy)
    real = dataclasses.replace(config, real=str(root), real_sweeps=3)
    result = run_pipeline(real, copy)
    assert result.ran == ("real", "report")
    with open(copy / "report" / "results_real.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["method"] for r in rows] == [METHODS[0], "deepsdf_densest_single", *METHODS[1:]]
    best, densest = rows[0], rows[1]
    assert float(best["acd_mean"]) <= float(densest["acd_mean"])  # the oracle's choice is the best sweep
    for r in rows:
        assert float(r["acd_mean"]) > 0 and float(r["acd_median"]) > 0 and 0 <= float(r["recall_mean"]) <= 100
        assert r["n"] == "2" and r["recall_reading"] == "distance" and r["sweep_rule"] == "spread"
    # The methods read 3 spread sweeps per track; the ground truth holds all of them (8 and 12).
    chosen = json.loads((copy / "real" / "sweeps" / "manifest.json").read_text())
    assert chosen["totals"]["sweeps"] == 6
    assert sorted(len(v) for v in chosen["config"]["keep"].values()) == [3, 3]
    assert json.loads((copy / "real" / "sweeps_all" / "manifest.json").read_text())["totals"]["sweeps"] == 20
    md = (copy / "report" / "results.md").read_text()
    assert "## Real vehicles" in md and "`spread` rule" in md
    assert list((copy / "report" / "figures_real").glob("*.png"))
    assert run_pipeline(real, copy).ran == ()
    # The study: the run's own setting read back, one more variant run on the same tracks.
    r = CliRunner().invoke(app, ["real-study", "--out", str(copy), "--variants", "spread_3,densest_2"])
    assert r.exit_code == 0, r.output
    with open(copy / "real_study" / "study.csv", newline="") as f:
        study = list(csv.DictReader(f))
    assert [(s["variant"], s["method"]) for s in study[:len(rows)]] == [("spread_3", r["method"]) for r in rows]
    assert [s["acd_mean"] for s in study[:len(rows)]] == [r["acd_mean"] for r in rows]
    assert {s["variant"] for s in study[len(rows):]} == {"densest_2"} and len(study) == 2 * len(rows)
    assert "| densest 2 |" in (copy / "real_study" / "study.md").read_text()
    r = CliRunner().invoke(app, ["real-study", "--out", str(copy), "--variants", "random_3"])
    assert r.exit_code == 2 and "variant 'random_3'" in r.output


@pytest.mark.slow
def test_torch_workers_fit_and_mesh_the_same(run, tmp_path):
    """torch_workers = 2 fits the latents, trains the MV-DeepSDF models (side by side) and makes the meshes
    in two processes: the latents shards, model weights and mesh files of one process (threads = 1), and
    the same results."""
    from conftest import shard_digests
    from mvdeepsdf.setnet.train import load_mv_model

    config, out, _ = run
    copy = tmp_path / "run"
    shutil.copytree(out, copy)
    for stage in ("latents", "train_mv", "reconstruct", "evaluate"):
        (copy / "stages" / f"{stage}.json").unlink()
    for folder in ("latents", "mv", "reconstruct"):
        shutil.rmtree(copy / folder)
    result = run_pipeline(dataclasses.replace(config, torch_workers=2), copy, until="evaluate")
    assert result.ran == ("latents", "train_mv", "reconstruct", "evaluate")  # torch_workers is in no stage's hash
    for name in ("sweep", "stacked", "vdc_sweep"):
        assert shard_digests(copy / "latents" / name) == shard_digests(out / "latents" / name), name
    assert (copy / ".torchrun" / "train_mv.1.json").is_file()
    for m in METHODS[3:]:
        one, two = load_mv_model(out / "mv" / m).state_dict(), load_mv_model(copy / "mv" / m).state_dict()
        assert all(torch.equal(one[k], two[k]) for k in one), m
    meshes = sorted(p.relative_to(out) for p in (out / "reconstruct").rglob("*.ply"))
    assert meshes and meshes == sorted(p.relative_to(copy) for p in (copy / "reconstruct").rglob("*.ply"))
    for m in meshes:
        assert (copy / m).read_bytes() == (out / m).read_bytes(), m
    assert (copy / "evaluate" / "results.csv").read_bytes() == (out / "evaluate" / "results.csv").read_bytes()


@pytest.mark.slow
def test_studies_mesh_each_single_sweep_once(run, tmp_path):
    """The fewer-sweep setting of the sweep-count study keeps the single-sweep meshes of the most sweeps'
    setting (its first sweeps, the same codes): none made again, and each the file meshing its own codes writes."""
    from mvdeepsdf.meshing.extract import MeshingConfig
    from mvdeepsdf.meshing.job import MeshJobConfig, mesh_latents

    config, out, _ = run
    k2, k4 = (out / "studies" / "sweeps" / f"k{k}" for k in (2, 4))
    single = lambda k: k / "reconstruct" / "deepsdf_best_single" / "meshes"  # noqa: E731
    records = json.loads((single(k2) / "meshing.json").read_text())["meshes"]
    assert len(records) == 4 and all(r["kept"] for r in records)  # 2 vehicles x 2 sweeps
    assert not any(r["kept"] for r in json.loads((single(k4) / "meshing.json").read_text())["meshes"])
    fresh = mesh_latents(k2 / "latents", out / "decoder", tmp_path / "fresh",
                         MeshJobConfig(meshing=MeshingConfig(resolution=config.mesh_resolution), kinds=("sweep",), device="cpu"))
    assert [r.file for r in fresh] == [r["file"] for r in records] and all(r.file for r in fresh)
    for r in fresh:
        assert (single(k2) / r.file).read_bytes() == (tmp_path / "fresh" / r.file).read_bytes(), r.file


@pytest.mark.slow
def test_until_stops_after_the_stage(run, tmp_path):
    config, out, _ = run
    copy = tmp_path / "run"
    shutil.copytree(out, copy)
    result = run_pipeline(dataclasses.replace(config, mesh_resolution=24), copy, until="reconstruct")
    assert [s.name for s in result.stages] == list(STAGE_NAMES[: STAGE_NAMES.index("reconstruct") + 1])
    assert result.ran == ("reconstruct",)
    with pytest.raises(ValueError, match="unknown stage"):
        run_pipeline(config, copy, until="nope")


@pytest.mark.slow
@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_a_failed_stage_is_named(run, tmp_path):
    config, out, _ = run
    copy = tmp_path / "run"
    shutil.copytree(out, copy)
    (copy / "stages" / "decoder.json").unlink()  # the decoder must be trained again, on a missing GPU
    with pytest.raises(PipelineError, match="stage 'decoder' failed: .*CUDA") as info:
        run_pipeline(dataclasses.replace(config, device="cuda"), copy)
    assert info.value.stage == "decoder"
    assert json.loads((copy / "stages" / "decoder.json").read_text())["status"] == "running"


def test_cli_bad_dataset_and_preset(tmp_path):
    # A bad --dataset is a usage error (exit 2), found before the run folder is made.
    r = CliRunner().invoke(app, ["run", "--preset", "ci", "--out", str(tmp_path / "run"), "--dataset", "no_such_dataset"])
    assert r.exit_code == 2 and "--dataset" in r.output and "no_such_dataset" in r.output
    assert not (tmp_path / "run").exists()
    r = CliRunner().invoke(app, ["run", "--preset", "nope", "--out", str(tmp_path / "run")])
    assert r.exit_code == 2 and "unknown pipeline preset" in r.output


def _field_docs() -> dict[str, str]:
    """PipelineConfig field -> the docstring under it."""
    import ast
    import inspect

    import pipelines.presets

    tree = ast.parse(inspect.getsource(pipelines.presets.PipelineConfig))
    body = tree.body[0].body
    return {a.target.id: b.value.value for a, b in zip(body, body[1:])
            if isinstance(a, ast.AnnAssign) and isinstance(b, ast.Expr) and isinstance(b.value, ast.Constant)}


def test_presets_resolve_and_keep_to_their_docs():
    """Every name a preset holds resolves; the ``paper`` preset has the values the field docs give
    for the paper; the vehicle counts in the presets' comments are their datasets'."""
    import inspect
    import re

    import pipelines.presets
    from data_manifests import load_dataset_definition
    from mvdeepsdf.fitting import PROTOCOLS
    from mvdeepsdf.decoder.train import TRAIN_PRESETS

    assert set(PIPELINE_PRESETS) == {"ci", "cpu", "apollo", "paper"}
    for name, preset in PIPELINE_PRESETS.items():
        assert preset.name == name
        assert PipelineConfig.from_dict(preset.to_dict()) == preset
        definition = load_dataset_definition(preset.dataset)
        assert definition.name == ("apollo_cars" if name == "apollo" else f"procedural_{name}")
        assert preset.decoder_preset in TRAIN_PRESETS and preset.fit_protocol in PROTOCOLS
        # The sweeps are rendered with the dataset's seed, the rest with the preset's: for the procedural
        # presets the two are equal, so the seed rule (pipelines.context) changes none of their outputs.
        # (apollo_cars' seed 2 chooses its split; the apollo preset's training seed is 0.)
        assert definition.seed == preset.seed or name == "apollo"
    paper = PIPELINE_PRESETS["paper"]
    stated = {f: m.group(1) for f, doc in _field_docs().items() if (m := re.search(r"\(the paper: ([^)]+)\)", doc))}
    assert len(stated) >= 8, stated
    for field, text in stated.items():
        value = getattr(paper, field)
        want = [float(v.replace(",", "")) for v in text.split(" / ")]
        got = [float(v) for v in (value if isinstance(value, tuple) else (value,))]
        assert got == want, f"paper preset {field} = {value!r}, its docstring says the paper's is {text}"
    source = inspect.getsource(pipelines.presets)
    for name in ("ci", "cpu"):
        comment = re.search(rf"((?:    #.*\n)+)    \"{name}\": PipelineConfig\(", source).group(1)
        vehicles = int(re.search(r"(\d+) vehicles", comment).group(1))
        meshes = load_dataset_definition(PIPELINE_PRESETS[name].dataset).meshes
        assert meshes == f"procedural:{vehicles}", f"{name}: the comment says {vehicles} vehicles, the dataset has {meshes}"


def test_cpu_ranks_and_workers_on_a_gpu(monkeypatch, tmp_path):
    """The cpu preset's 2 training ranks and 2 torch workers are CPU settings: on a machine with one GPU
    the run trains on that GPU alone and fits and meshes in this process."""
    import mvdeepsdf.runtime.runs as runs
    from pipelines.context import RunContext, open_workers, torch_workers, training_processes

    from pipelines.stages import _mv_side_by_side

    cpu = RunContext(pipeline_preset("cpu", device="cpu"), tmp_path)
    assert (training_processes(cpu), torch_workers(cpu), _mv_side_by_side(cpu)) == (2, 2, 2)
    assert _mv_side_by_side(RunContext(pipeline_preset("apollo", device="cpu"), tmp_path)) == 2  # its torch_workers
    assert _mv_side_by_side(RunContext(pipeline_preset("ci", device="cpu"), tmp_path)) == 1
    monkeypatch.setattr(runs, "resolve_device", lambda device="auto": torch.device("cuda"))
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    gpu = RunContext(pipeline_preset("cpu"), tmp_path)
    assert (training_processes(gpu), torch_workers(gpu), open_workers(gpu.config), _mv_side_by_side(gpu)) == (1, 1, None, 1)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 4)
    assert training_processes(gpu) == 2


def test_pipeline_preset_overrides():
    assert pipeline_preset("ci", mv_epochs=2).mv_epochs == 2
    assert pipeline_preset("ci", mv_epochs=2) == dataclasses.replace(PIPELINE_PRESETS["ci"], mv_epochs=2)
    with pytest.raises(ValueError, match=r"unknown pipeline config field\(s\) \['mv_epoch'\]; known: .*'mv_epochs'"):
        pipeline_preset("ci", mv_epoch=2)
    with pytest.raises(ValueError, match="unknown pipeline preset 'gpu'; presets: ci, cpu, apollo, paper"):
        pipeline_preset("gpu")
    with pytest.raises(ValueError, match="ablations"):
        pipeline_preset("ci", ablations=("full",))
    with pytest.raises(ValueError, match="unknown pipeline config field"):
        PipelineConfig.from_dict({"name": "x", "nope": 1})
    for bad, match in (({"real_sweep_rule": "random"}, "real_sweep_rule 'random'"), ({"real_format": "nuscenes"}, "real_format"),
                       ({"real_sweeps": -1}, "real_sweeps"), ({"real_categories": "Car"}, "real_categories"),
                       ({"sdf_sign_check": 1.5}, "sdf_sign_check")):
        with pytest.raises(ValueError, match=match):
            pipeline_preset("ci", **bad)
    assert PipelineConfig.from_dict(pipeline_preset("ci", real="/data/kitti", real_categories=("Car",)).to_dict()).real_categories == ("Car",)


def test_demo_and_run_render_a_dataset_alike(tmp_path):
    """The seed rule: ``pipelines demo`` and ``pipelines run`` render a dataset with its definition's
    seed (here 1), whatever the preset's (here 11), to the same shard bytes."""
    from pcgen.job import render_dataset
    from pcgen.meshes.sources import resolve_meshes
    from pipelines.context import RunContext, render_config, render_configs
    from pipelines.demo import run_demo

    toml = tmp_path / "tiny.toml"
    toml.write_text(DATASET.replace("procedural:5", "procedural:3").replace("sweeps_per_instance = 3", "sweeps_per_instance = 2")
                    .replace("seed = 0", "seed = 1"))
    config = pipeline_preset("ci", dataset=str(toml), seed=11, vdc=False, workers=1)
    definition = RunContext(config, tmp_path / "run").definition
    assert render_configs(RunContext(config, tmp_path / "run"))["waymo"] == render_config(definition)
    assert render_config(definition).seed == 1
    assert run_demo(tmp_path / "demo", str(toml), workers=1) == 0
    run_pipeline(config, tmp_path / "run", until="render")
    demo = sorted((tmp_path / "demo" / "sweeps").glob("*.parquet"))
    run = sorted((tmp_path / "run" / "sweeps" / "waymo").glob("*.parquet"))
    assert demo and [p.name for p in demo] == [p.name for p in run]
    for a, b in zip(demo, run):
        assert a.read_bytes() == b.read_bytes(), f"{a.name}: demo and run rendered different bytes"
    # ... and the seed matters: the preset's seed would have rendered other sweeps.
    other = dataclasses.replace(render_config(definition), seed=11)
    splits = json.loads((tmp_path / "run" / "split" / "split.json").read_text())["splits"]
    render_dataset(resolve_meshes(definition.meshes), other, tmp_path / "other", workers=1, splits=splits)
    assert (tmp_path / "other" / demo[0].name).read_bytes() != demo[0].read_bytes()
