"""Training under torchrun: two gloo processes match one process; rank 0 writes; resume under torchrun.

One ``torchrun --standalone --nproc_per_node=2`` launch (tests/distributed_worker.py) trains both
stages on tiny data; the test trains the same configs in this process and compares. Two ranks
split every global batch, so their weights equal one process's up to the order of float sums:
``atol = rtol = 1e-5`` on every parameter after 6 (decoder) and 6 (MV-DeepSDF) Adam steps; the
measured worst difference is printed by the assertion when it fails. Resuming under two ranks is
compared bit for bit with an uninterrupted two-rank run, and a two-rank checkpoint resumed in one
process with the same tolerance.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from distributed_worker import decoder_config, mv_config
from mvdeepsdf.runtime import distributed
from mvdeepsdf.decoder.checkpoint import load_decoder
from mvdeepsdf.decoder.sdf_samples import load_sdf_samples, owned_shapes
from mvdeepsdf.setnet.dataset import SweepSetDataset
from mvdeepsdf.decoder.train import CHECKPOINT_FILE, train_decoder
from mvdeepsdf.setnet.train import load_mv_model, train_mv
from sdf_fixtures import write_sdf_dataset
from test_set_data import D, sets  # noqa: F401  (module fixture)

WORKER = Path(__file__).with_name("distributed_worker.py")
ATOL = RTOL = 1e-5
"""One rank vs two: all_reduce sums the halves' gradients in another order than one process's sum
(measured worst parameter difference: 2.2e-7 decoder, 1.5e-8 MV-DeepSDF). Two-rank runs compared with two-rank
runs (resume tests) add the same two halves in the same order (a + b == b + a), so bit for bit."""


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def sdf_dir(tmp_path_factory):
    return write_sdf_dataset(tmp_path_factory.mktemp("sdf") / "sdf", samples=2000)


@pytest.fixture(scope="module")
def two_ranks(sdf_dir, sets, tmp_path_factory):  # noqa: F811
    """OUT of the two-rank runs (see tests/distributed_worker.py)."""
    assert D == 8, "distributed_worker.LATENT must match test_set_data.D"
    out = tmp_path_factory.mktemp("ddp")
    spec = out / "spec.json"
    spec.write_text(json.dumps({"sdf": str(sdf_dir), "sets": str(sets), "out": str(out)}))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", str(WORKER), str(spec)]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env, cwd=WORKER.parent)
    assert r.returncode == 0, f"torchrun failed ({r.returncode}) after {time.perf_counter() - t0:.1f} s:\n{r.stderr[-6000:]}"
    return out


def _close(a: torch.Tensor, b: torch.Tensor, what: str) -> float:
    diff = (a - b).abs()
    worst = float(diff.max()) if diff.numel() else 0.0
    assert torch.allclose(a, b, atol=ATOL, rtol=RTOL), (
        f"{what}: worst |difference| {worst:.3e} at index {np.unravel_index(int(diff.argmax()), diff.shape)}"
    )
    return worst


def _close_adam(a: dict, b: dict) -> None:
    """Adam's moments agree: the averaged gradients match, not only the (nearly scale-free) steps."""
    for name in ("exp_avg", "exp_avg_sq"):
        for i, state in a["state"].items():
            _close(b["state"][i][name], state[name], f"Adam {name} of parameter {i}")


def _losses(path: Path, column: str) -> list[float]:
    with open(path, newline="") as f:
        return [float(r[column]) for r in csv.DictReader(f)]


@pytest.mark.slow
def test_two_rank_decoder_steps_match_one_process(two_ranks, sdf_dir, tmp_path):
    train_decoder(sdf_dir, tmp_path / "one", decoder_config())
    a = torch.load(tmp_path / "one" / CHECKPOINT_FILE, weights_only=True)
    b = torch.load(two_ranks / "dec" / CHECKPOINT_FILE, weights_only=True)
    worst = max(_close(b["decoder"][k], v, f"decoder {k}") for k, v in a["decoder"].items())
    worst = max(worst, _close(b["codes"], a["codes"], "codes"))
    _close(b["shape_loss"], a["shape_loss"], "per-shape loss")
    _close_adam(a["optimizer"], b["optimizer"])
    np.testing.assert_allclose(_losses(two_ranks / "dec" / "metrics.csv", "loss"),
                               _losses(tmp_path / "one" / "metrics.csv", "loss"), rtol=1e-6)
    assert load_decoder(two_ranks / "dec")[0].config == load_decoder(tmp_path / "one")[0].config
    print(f"decoder: worst parameter difference two ranks vs one: {worst:.2e}")


@pytest.mark.slow
def test_two_rank_checkpoint_resumes_in_one_process(two_ranks, sdf_dir, tmp_path):
    """The world size may change between a run and its resumption (no dropout: the same result)."""
    shutil.copytree(two_ranks / "dec_cut", tmp_path / "cut")
    assert torch.load(tmp_path / "cut" / CHECKPOINT_FILE, weights_only=True)["epoch"] == 2
    train_decoder(sdf_dir, tmp_path / "cut", decoder_config(), resume=True)
    train_decoder(sdf_dir, tmp_path / "one", decoder_config())
    a, b = (torch.load(tmp_path / r / CHECKPOINT_FILE, weights_only=True) for r in ("one", "cut"))
    for k, v in a["decoder"].items():
        _close(b["decoder"][k], v, f"decoder {k}")
    _close(b["codes"], a["codes"], "codes")


@pytest.mark.slow
def test_two_rank_mv_steps_match_one_process(two_ranks, sets, tmp_path):  # noqa: F811
    train_mv(sets / "sweeps", sets / "sweep_latents", sets / "targets", tmp_path / "one", mv_config())
    a, b = load_mv_model(tmp_path / "one"), load_mv_model(two_ranks / "mv")
    worst = max(_close(b.state_dict()[k], v, f"MV-DeepSDF {k}") for k, v in a.state_dict().items())
    _close_adam(*(torch.load(r / "checkpoint.pt", weights_only=True)["optimizer"] for r in (tmp_path / "one", two_ranks / "mv")))
    assert _losses(two_ranks / "mv" / "metrics.csv", "vehicles") == [3] * 3
    for column in ("train_loss", "val_loss"):
        assert all(np.isfinite(_losses(two_ranks / "mv" / "metrics.csv", column))), f"{column}: validation vehicles expected"
        np.testing.assert_allclose(_losses(two_ranks / "mv" / "metrics.csv", column),
                                   _losses(tmp_path / "one" / "metrics.csv", column), rtol=1e-6, err_msg=column)
    print(f"MV-DeepSDF: worst parameter difference two ranks vs one: {worst:.2e}")


def test_only_rank_zero_writes(two_ranks):
    ranks = [json.loads((two_ranks / f"writes-rank{r}.json").read_text()) for r in range(2)]
    assert ranks[1] == [], f"rank 1 wrote {ranks[1]}"
    wrote = set(ranks[0])
    for run in ("dec", "dec_drop", "dec_drop_cut"):
        for name in ("checkpoint.pt", "config.json", "metrics.csv", "decoder.pt", "latents/manifest.json"):
            assert f"{run}/{name}" in wrote, f"rank 0 did not write {run}/{name}"
    for run in ("mv", "mv_cut"):
        for name in ("checkpoint.pt", "config.json", "metrics.csv", "model.pt"):
            assert f"{run}/{name}" in wrote, f"rank 0 did not write {run}/{name}"


def test_resume_under_two_ranks_equals_uninterrupted(two_ranks):
    # Bit for bit is sound here: both runs have two gloo ranks on this machine, so every reduction
    # adds the same operands in the same order; only one rank vs two needs a tolerance.
    full, cut = load_decoder(two_ranks / "dec_drop"), load_decoder(two_ranks / "dec_drop_cut")
    assert cut[1] == full[1], "decoder ids (hashes of every weight) differ: resume is not bitwise equal"
    a, b = (torch.load(two_ranks / r / CHECKPOINT_FILE, weights_only=True) for r in ("dec_drop", "dec_drop_cut"))
    assert torch.equal(a["codes"], b["codes"])
    assert len(a["rank_rng"]) == 2 and not torch.equal(a["rank_rng"][0]["torch"], a["rank_rng"][1]["torch"])
    assert _losses(two_ranks / "dec_drop_cut" / "metrics.csv", "loss") == _losses(two_ranks / "dec_drop" / "metrics.csv", "loss")
    m_full, m_cut = load_mv_model(two_ranks / "mv"), load_mv_model(two_ranks / "mv_cut")
    for k, v in m_full.state_dict().items():
        assert torch.equal(m_cut.state_dict()[k], v), k


# -- pieces that need no second process ----------------------------------------------------------
SPLIT_VIEW_WORKER = """
import os, sys
from mvdeepsdf.runtime import distributed
from mvdeepsdf.runtime.runs import RunError
from mvdeepsdf.decoder.train import TrainDecoderConfig, train_decoder
import json
spec = json.loads(open(sys.argv[1]).read())
run = spec["runs"][int(os.environ["RANK"])]  # as if each machine had its own local run folder
try:
    train_decoder(spec["sdf"], run, TrainDecoderConfig.from_dict(spec["config"]), resume=True)
except RunError as exc:
    print(f"RunError: {exc}", file=sys.stderr)
    raise SystemExit(3)
finally:
    distributed.cleanup()
"""


def test_ranks_that_see_different_run_folders_stop_with_a_clear_error(sdf_dir, tmp_path):
    cfg = decoder_config()
    train_decoder(sdf_dir, tmp_path / "rank0", dataclasses.replace(cfg, epochs=1))  # a checkpoint only rank 0 sees
    (tmp_path / "rank1").mkdir()
    spec = tmp_path / "spec.json"
    spec.write_text(json.dumps({"sdf": str(sdf_dir), "runs": [str(tmp_path / "rank0"), str(tmp_path / "rank1")],
                                "config": cfg.to_dict()}))
    script = tmp_path / "worker.py"
    script.write_text(SPLIT_VIEW_WORKER)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", str(script), str(spec)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"},
                       cwd=WORKER.parent)
    assert r.returncode != 0
    assert "the ranks disagree on what" in r.stderr and "shared file system" in r.stderr, r.stderr[-3000:]
    assert not (tmp_path / "rank1" / CHECKPOINT_FILE).exists()


def test_single_process_needs_no_group(monkeypatch):
    for name in ("RANK", "WORLD_SIZE", "LOCAL_RANK"):
        monkeypatch.delenv(name, raising=False)
    info = distributed.setup("cpu")
    assert (info.rank, info.world_size, info.enabled, info.is_main) == (0, 1, False, True)
    assert not torch.distributed.is_initialized() and distributed.is_main()
    t = torch.ones(3)
    assert distributed.all_reduce_sum_(t) is t and t.tolist() == [1, 1, 1]
    assert distributed.all_gather_objects("x") == ["x"] and distributed.broadcast_object(5) == 5
    module = torch.nn.Linear(2, 2)
    assert distributed.wrap_ddp(module, info) is module
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "2")
    with pytest.raises(ValueError, match="inconsistent torchrun environment"):
        distributed.env_ranks()


def test_split_evenly_and_rank_seeds():
    for n in range(0, 9):
        for world in (1, 2, 3, 4):
            parts = [distributed.split_evenly(n, world, r) for r in range(world)]
            assert sum((list(range(n))[p] for p in parts), []) == list(range(n))
            sizes = [p.stop - p.start for p in parts]
            assert max(sizes) - min(sizes) <= 1
    assert distributed.rank_seed(7, 0) == 7
    assert len({distributed.rank_seed(7, r) for r in range(4)} | {distributed.rank_seed(7, 1, salt=3)}) == 5


def test_sampling_a_part_equals_that_part_of_the_whole(sdf_dir):
    data = load_sdf_samples(sdf_dir)
    shapes = np.array([2, 0, 1])
    full_rng, part_rng = np.random.default_rng(5), np.random.default_rng(5)
    xyz, sdf = data.sample(shapes, 64, full_rng)
    pxyz, psdf = data.sample(shapes, 64, part_rng, rows=slice(1, 3))
    np.testing.assert_array_equal(pxyz, xyz[1:3])
    np.testing.assert_array_equal(psdf, sdf[1:3])
    assert full_rng.random() == part_rng.random(), "the generator must advance as for the whole batch"


@pytest.mark.parametrize("row_group_size", [128, 1])  # 1: one group per mesh (pcgen sdf), so ranks skip the others'
def test_sdf_ranks_hold_disjoint_parts_of_the_data(row_group_size, tmp_path):
    sdf_dir = write_sdf_dataset(tmp_path / "sdf", samples=2000, row_group_size=row_group_size)
    full = load_sdf_samples(sdf_dir)
    parts = [load_sdf_samples(sdf_dir, rank=r, world_size=2) for r in range(2)]
    assert [p.held.tolist() for p in parts] == [[True, False, True], [False, True, False]]
    assert sum(p.nbytes for p in parts) == full.nbytes and max(p.nbytes for p in parts) < full.nbytes
    for p in parts:
        assert p.instance_ids == full.instance_ids and p.fingerprint == full.fingerprint and p.sources == full.sources
        for j in np.flatnonzero(p.held):
            np.testing.assert_array_equal(p.shape_samples(j), full.shape_samples(j))
            assert p.num_positive[j] == full.num_positive[j]
    batch, rng = np.array([2, 1, 0]), np.random.default_rng(5)
    mine = owned_shapes(batch, 1, 2)
    xyz, _ = parts[1].sample(batch, 16, np.random.default_rng(5), rows=mine)
    np.testing.assert_array_equal(xyz, full.sample(batch, 16, rng)[0][mine])
    with pytest.raises(ValueError, match="not held"):
        parts[1].sample(batch, 16, np.random.default_rng(5))
    with pytest.raises(ValueError, match="rank 2"):
        load_sdf_samples(sdf_dir, rank=2, world_size=2)


def test_set_dataset_ranks_read_disjoint_shards(sets):  # noqa: F811
    parts = [SweepSetDataset(sets / "sweeps", sets / "sweep_latents", None, points_per_sweep=8, rank=r, world_size=2)
             for r in range(2)]
    ids = [[it.instance_id for it in ds] for ds in parts]
    assert not set(ids[0]) & set(ids[1]) and sorted(ids[0] + ids[1]) == [f"car{i}" for i in range(6)]
    with pytest.raises(ValueError, match="rank 2"):
        SweepSetDataset(sets / "sweeps", sets / "sweep_latents", None, rank=2, world_size=2)


def test_side_by_side_training_equals_one_process_bit_for_bit(sets, tmp_path):  # noqa: F811
    """The pipeline's MV-DeepSDF models with one vehicle per batch train in plain processes at once
    (pipelines.torchrun.train_side_by_side): each run folder is what training that model alone here writes."""
    from pipelines.torchrun import train_side_by_side

    configs = [dataclasses.replace(mv_config(), batch_vehicles=1, seed=seed) for seed in (0, 1, 2)]
    jobs = [{"job": "mv", "sweeps": str(sets / "sweeps"), "latents": str(sets / "sweep_latents"),
             "targets": str(sets / "targets"), "run": str(tmp_path / f"side{i}"), "config": c.to_dict(), "device": "cpu",
             "resume": True} for i, c in enumerate(configs)]
    results = train_side_by_side("train_mv", jobs, 2, tmp_path / "launch", threads=1)
    assert json.loads((tmp_path / "launch" / "train_mv.1.json").read_text())["jobs"] == [jobs[1]]  # 0, 2 | 1
    assert len({r["train_loss"] for r in results}) == 3  # the seeds' data orders differ: the order check below bites
    for i, config in enumerate(configs):
        history = train_mv(sets / "sweeps", sets / "sweep_latents", sets / "targets", tmp_path / f"one{i}", config)
        assert results[i] == {"train_loss": history[-1].train_loss, "vehicles": history[-1].vehicles}, f"result {i}"
        a, b = load_mv_model(tmp_path / f"one{i}").state_dict(), load_mv_model(tmp_path / f"side{i}").state_dict()
        assert all(torch.equal(a[k], b[k]) for k in a), f"model {i}"
        for column in ("train_loss", "val_loss", "lr", "vehicles"):  # all but the seconds
            assert _losses(tmp_path / f"one{i}" / "metrics.csv", column) == _losses(tmp_path / f"side{i}" / "metrics.csv", column)

    broken = [dict(jobs[0], run=str(tmp_path / "again")), dict(jobs[1], sweeps=str(tmp_path / "missing"))]
    with pytest.raises(RuntimeError, match=r"1 of 2 training processes failed.*train_mv\.1\.json"):
        train_side_by_side("train_mv", broken, 2, tmp_path / "launch", threads=1)
    assert (tmp_path / "again" / "model.pt").is_file()  # the other process finished its model
