"""The executors: Ray gives the local executor's bytes (render, fit-latents), retries then records a
failing task, resumes; without Ray, ``--executor ray`` says how to install it (exit code 2).

One local Ray runtime (2 CPUs, loopback only) is started for the module; the tests that need it are
skipped with a message when Ray is not installed.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import os
import re
import sys
import uuid
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from conftest import Killed, kill_after, shard_digests
from data_manifests import ExecutorConfig, ExecutorError, Manifest, check_executor, validate_dataset
from pcgen.cli import app as pcgen_app
from pcgen.job import _render_instance, _render_job, render_dataset, run_instance_job
from pcgen.lidar import load_preset
from pcgen.meshes import resolve_meshes
from pcgen.poses import PoseConfig
from pcgen.render import RenderConfig

HAVE_RAY = importlib.util.find_spec("ray") is not None
runner = CliRunner()


@pytest.fixture(scope="module")
def ray_runtime():
    """A local Ray runtime with 2 CPUs for the whole module (start-up is the main cost)."""
    if not HAVE_RAY:
        pytest.skip("Ray is not installed: pip install 'mvdeepsdf-toolkit[ray]' to run the Ray executor tests")
    import ray

    here = str(Path(__file__).resolve().parent)  # workers import this module's task functions
    ray.init(
        num_cpus=2, include_dashboard=False, _node_ip_address="127.0.0.1", log_to_driver=False,
        runtime_env={"env_vars": {"PYTHONPATH": os.pathsep.join([here, os.environ.get("PYTHONPATH", "")])}},
    )
    yield ray
    ray.shutdown()


def _config() -> RenderConfig:
    return RenderConfig(lidar=load_preset("waymo"), poses=PoseConfig(sweeps=2))


def _rows(out: Path):
    return [pq.read_table(out / s.path).to_pylist() for s in Manifest.load(out).shards]


# -- render -------------------------------------------------------------------------------------


@pytest.mark.slow
def test_render_on_ray_gives_the_local_bytes_and_resumes(ray_runtime, tmp_path):
    items = resolve_meshes("procedural:3")
    local = render_dataset(items, _config(), tmp_path / "local", max_rows=2)
    assert local.instances == 3 and len(shard_digests(tmp_path / "local")) == 3

    with pytest.raises(Killed):  # interrupted: two complete shards, no third
        render_dataset(items, _config(), tmp_path / "ray", executor=ExecutorConfig("ray"), max_rows=2, on_progress=kill_after(2))
    assert Manifest.load(tmp_path / "ray").status == "in_progress"
    # the rest through the CLI (same config: the executor is not part of it)
    r = runner.invoke(
        pcgen_app,
        ["render", "--meshes", "procedural:3", "--sweeps", "2", "--max-rows", "2", "--out", str(tmp_path / "ray"), "--executor", "ray"],
    )
    assert r.exit_code == 0, r.output
    assert re.search(r"resumed from earlier run\W+2\b", r.output), r.output
    assert shard_digests(tmp_path / "ray") == shard_digests(tmp_path / "local"), "Ray shards differ from the local executor's bytes"
    assert _rows(tmp_path / "ray") == _rows(tmp_path / "local")
    assert validate_dataset(tmp_path / "ray").ok


def test_extract_on_ray_gives_the_local_bytes(ray_runtime, tmp_path):
    from extract_scenes import write_tracks

    write_tracks(tmp_path / "log")
    args = ["extract", str(tmp_path / "log"), "--format", "tracks", "--min-frames", "1"]
    r = runner.invoke(pcgen_app, [*args, "--out", str(tmp_path / "local")])
    assert r.exit_code == 0, r.output
    r = runner.invoke(pcgen_app, [*args, "--out", str(tmp_path / "ray"), "--executor", "ray"])
    assert r.exit_code == 0, r.output
    assert shard_digests(tmp_path / "ray") == shard_digests(tmp_path / "local")
    gt = sorted(p.name for p in (tmp_path / "local" / "ground_truth").iterdir())
    assert gt and gt == sorted(p.name for p in (tmp_path / "ray" / "ground_truth").iterdir())
    for name in gt:
        assert (tmp_path / "ray" / "ground_truth" / name).read_bytes() == (tmp_path / "local" / "ground_truth" / name).read_bytes()
    assert validate_dataset(tmp_path / "ray").ok


# -- a task that fails --------------------------------------------------------------------------


def _flaky_render(item, payload, split):
    """Render, but raise for one instance; every attempt leaves a file behind (counted by the test)."""
    config, attempts_dir, bad = payload
    if item.instance_id == bad:
        Path(attempts_dir, f"{item.instance_id}.{uuid.uuid4().hex}").touch()
        raise RuntimeError(f"boom on {item.instance_id}")
    return _render_instance(item, config, split)


def _flaky_job(attempts: Path, bad: str):
    job = _render_job(_config())
    return dataclasses.replace(job, process=_flaky_render, payload=(_config(), str(attempts), bad))


def test_a_failing_task_is_retried_then_recorded_and_the_others_written(ray_runtime, tmp_path):
    items = resolve_meshes("procedural:3")
    bad = items[1].instance_id
    runs = {}
    for name, executor in [("local", ExecutorConfig()), ("ray", ExecutorConfig("ray", max_retries=2))]:
        attempts = tmp_path / f"attempts-{name}"
        attempts.mkdir()
        summary = run_instance_job(items, _flaky_job(attempts, bad), tmp_path / name, executor=executor, max_rows=2)
        runs[name] = (summary, len(list(attempts.iterdir())))
    (local, local_attempts), (ray_s, ray_attempts) = runs["local"], runs["ray"]
    assert local_attempts == 1 and ray_attempts == 3, f"attempts: local {local_attempts}, ray {ray_attempts} (want 1 and 1 + 2 retries)"
    assert ray_s.instances == 2 and [f["instance_id"] for f in ray_s.failures] == [bad]
    assert ray_s.failures == local.failures and ray_s.failures[0]["reason"] == f"RuntimeError: boom on {bad}"
    assert shard_digests(tmp_path / "ray") == shard_digests(tmp_path / "local")
    m = Manifest.load(tmp_path / "ray")
    assert m.status == "complete" and bad not in m.shard_keys() and len(m.shard_keys()) == 2
    report = validate_dataset(tmp_path / "ray")
    assert report.ok, report.render_text()


# -- tasks that write their own shards ------------------------------------------------------------


@pytest.mark.slow
def test_tasks_writing_their_own_shards_give_the_same_bytes_everywhere(ray_runtime, tmp_path):
    items = resolve_meshes("procedural:5")
    ids = sorted(it.instance_id for it in items)  # jobs group instances in id order
    bad = ids[3]
    flat = lambda out: [row for shard in _rows(out) for row in shard]  # noqa: E731
    default = render_dataset(items, _config(), tmp_path / "default")
    runs = {}
    for name, executor in [("local", ExecutorConfig()), ("local-2", ExecutorConfig(workers=2)), ("ray", ExecutorConfig("ray"))]:
        runs[name] = render_dataset(items, _config(), tmp_path / name, executor=executor, shard_instances=2)
    m = Manifest.load(tmp_path / "ray")
    assert [s.path for s in m.shards] == ["sweeps-00000.parquet", "sweeps-00001.parquet", "sweeps-00002.parquet"]
    assert [len(s.keys) for s in m.shards] == [2, 2, 1] and m.config["shard_instances"] == 2
    assert shard_digests(tmp_path / "local") == shard_digests(tmp_path / "local-2") == shard_digests(tmp_path / "ray")
    assert flat(tmp_path / "ray") == flat(tmp_path / "default")  # the same rows, grouped by 2 vehicles
    assert runs["ray"].sweeps == default.sweeps and runs["ray"].points == default.points
    assert validate_dataset(tmp_path / "ray").ok
    assert "shard_instances" not in Manifest.load(tmp_path / "default").config

    # Interrupted after the first group, resumed on Ray: the same bytes.
    def die_after_first_group(done, total, iid):
        raise Killed

    with pytest.raises(Killed):
        render_dataset(items, _config(), tmp_path / "cut", shard_instances=2, on_progress=die_after_first_group)
    assert len(Manifest.load(tmp_path / "cut").shards) == 1
    resumed = render_dataset(items, _config(), tmp_path / "cut", executor=ExecutorConfig("ray"), shard_instances=2)
    assert resumed.resumed_instances == 2 and shard_digests(tmp_path / "cut") == shard_digests(tmp_path / "local")

    # A group whose task keeps raising: retried, then every instance of it recorded; the other groups written.
    attempts = tmp_path / "attempts"
    attempts.mkdir()
    job = _flaky_job(attempts, bad)
    s = run_instance_job(items, job, tmp_path / "flaky", executor=ExecutorConfig("ray", max_retries=1), shard_instances=2)
    assert len(list(attempts.iterdir())) == 2  # one attempt and one retry of the group holding `bad`
    assert [f["instance_id"] for f in s.failures] == [ids[2], bad] and s.instances == 3
    assert all(f["reason"] == f"RuntimeError: boom on {bad}" for f in s.failures)
    assert [s.path for s in Manifest.load(tmp_path / "flaky").shards] == ["sweeps-00000.parquet", "sweeps-00002.parquet"]
    report = validate_dataset(tmp_path / "flaky")
    assert report.ok, report.render_text()


# -- fit-latents --------------------------------------------------------------------------------


@pytest.fixture
def one_torch_thread():
    torch = pytest.importorskip("torch")
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def test_fit_latents_on_ray_equals_local(ray_runtime, one_torch_thread, tmp_path):
    from mvdeepsdf.cli import app as mv_app
    from mvdeepsdf.fitting import PROTOCOLS, FitJobConfig, run_fit_job
    from random_decoder import write_random_decoder

    render_dataset(resolve_meshes("procedural:2"), RenderConfig(lidar=load_preset("waymo"), poses=PoseConfig(sweeps=3)), tmp_path / "sweeps")
    run = write_random_decoder(tmp_path / "decoder")
    protocol = dataclasses.replace(PROTOCOLS["fast"], iterations=30)
    common = dict(sweeps=tmp_path / "sweeps", decoder=run, protocol=protocol, batch=4, device="cpu", max_rows=3)
    local = run_fit_job(FitJobConfig(out=tmp_path / "local", **common))
    remote = run_fit_job(FitJobConfig(out=tmp_path / "ray", executor=ExecutorConfig("ray"), **common))
    assert local.fitted == remote.fitted == 6 and remote.failures == []  # batches of 4 span the two vehicles
    assert remote.device == "ray (cpu)" and local.device == "cpu"
    assert shard_digests(tmp_path / "ray") == shard_digests(tmp_path / "local"), "Ray latents differ from the local executor's"
    assert validate_dataset(tmp_path / "ray").ok
    # The CLI takes the same options (a complete folder of the same job: nothing to do).
    r = runner.invoke(mv_app, ["fit-latents", "--sweeps", str(tmp_path / "sweeps"), "--decoder", str(run), "--out",
                               str(tmp_path / "ray2"), "--executor", "ray", "--device", "cpu", "--batch", "4"])
    assert r.exit_code == 0, r.output
    a = pq.read_table(tmp_path / "ray2" / "latents-00000.parquet").column("latent").to_pylist()
    assert np.isfinite(np.array(a)).all()


def test_an_unreachable_cluster_fails_before_anything_is_written(tmp_path):
    if not HAVE_RAY:
        pytest.skip("Ray is not installed: pip install 'mvdeepsdf-toolkit[ray]'")
    with pytest.raises(ExecutorError, match="cannot reach the Ray cluster at 127.0.0.1:1"):
        check_executor(ExecutorConfig("ray", ray_address="127.0.0.1:1"))  # a closed loopback port
    r = runner.invoke(pcgen_app, ["render", "--meshes", "procedural:1", "--out", str(tmp_path / "r"),
                                  "--executor", "ray", "--ray-address", "127.0.0.1:1"])
    assert r.exit_code == 2 and "cannot reach the Ray cluster" in r.output, r.output
    assert not (tmp_path / "r").exists()


# -- without Ray --------------------------------------------------------------------------------


@pytest.fixture
def no_ray(monkeypatch):
    """Make ``import ray`` fail as it does where Ray is not installed."""
    monkeypatch.setitem(sys.modules, "ray", None)


def test_ray_executor_without_ray_says_how_to_install(no_ray, tmp_path):
    with pytest.raises(ExecutorError, match=r"pip install 'mvdeepsdf-toolkit\[ray\]'"):
        check_executor(ExecutorConfig("ray"))
    check_executor(ExecutorConfig())  # the local executor needs nothing
    r = runner.invoke(pcgen_app, ["render", "--meshes", "procedural:1", "--out", str(tmp_path / "r"), "--executor", "ray"])
    assert r.exit_code == 2 and "pip install 'mvdeepsdf-toolkit[ray]'" in r.output, r.output
    assert not (tmp_path / "r").exists(), "nothing may be written before the executor is known to work"
    r = runner.invoke(pcgen_app, ["render", "--meshes", "procedural:1", "--out", str(tmp_path / "r"), "--executor", "dask"])
    assert r.exit_code == 2 and "unknown executor 'dask'" in r.output, r.output


def test_fit_latents_executor_options_are_checked(no_ray, tmp_path):
    pytest.importorskip("torch")
    from mvdeepsdf.cli import app as mv_app

    base = ["fit-latents", "--sweeps", str(tmp_path / "s"), "--decoder", str(tmp_path / "d"), "--out", str(tmp_path / "o")]
    r = runner.invoke(mv_app, base + ["--executor", "ray"])
    assert r.exit_code == 2 and "pip install 'mvdeepsdf-toolkit[ray]'" in r.output, r.output
    # (--workers 2 without --executor ray fits in two local processes: tests/test_fit_latents.py)
