"""Latent fitting (the paper's equation 1): samples, normals, batched Adam, protocols, the job, the CLI.

A tiny decoder is trained once per module on three analytic shapes (``sdf_fixtures``) with
``mvdeepsdf.decoder.train``; sweep folders are written in code with ``ShardWriter(SWEEPS)`` from
points on those shapes' surfaces that a sensor can see.
"""

from __future__ import annotations

import dataclasses
import hashlib
import re
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from typer.testing import CliRunner

from data_manifests import SWEEPS, Manifest, ShardWriter, latents_kind
from mvdeepsdf.cli import app
from mvdeepsdf.decoder.network import DeepSDFDecoder, decoder_preset
from mvdeepsdf.fitting import (
    FREE_SPACE,
    OFFSET,
    SURFACE,
    FitJobConfig,
    FitSamples,
    LatentsError,
    SampleConfig,
    estimate_normals,
    estimate_normals_reference,
    fit_latent_reference,
    fit_latents,
    fit_protocol,
    make_fit_samples,
    run_fit_job,
)
from mvdeepsdf.data.latents import read_latents
from mvdeepsdf.decoder.checkpoint import load_decoder, save_decoder
from mvdeepsdf.runtime.runs import RunError
from mvdeepsdf.data.sweeps import SweepDataError, SweepReader
from sdf_fixtures import SHAPES, sample_sdf, write_sdf_dataset

# -- fixtures ---------------------------------------------------------------------------------------


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    """A tiny decoder trained on the sphere, box and capsule (RUN/decoder.pt and RUN/latents)."""
    from mvdeepsdf.decoder.train import train_decoder, train_preset

    root = tmp_path_factory.mktemp("tiny")
    write_sdf_dataset(root / "sdf", samples=20000, seed=0)
    cfg = train_preset("tiny", epochs=250, samples_per_shape=2048, tensorboard=False, device="cpu", checkpoint_every=0)
    train_decoder(root / "sdf", root / "run", cfg)
    return root / "run"


@pytest.fixture(scope="module")
def tiny(tiny_run):
    """(decoder, decoder id, {shape name: ground-truth latent (D,)}, training latents (K, D))."""
    decoder, decoder_id = load_decoder(tiny_run)
    table = read_latents(tiny_run / "latents")
    return decoder, decoder_id, dict(zip(table.instance_ids, table.latents)), table.latents


def _normals(shape, p: np.ndarray) -> np.ndarray:
    """Outward unit normals of an analytic shape by central differences of its SDF."""
    h = 1e-5
    g = np.stack([(shape.sdf(p + h * e) - shape.sdf(p - h * e)) / (2 * h) for e in np.eye(3)], axis=1)
    return g / np.linalg.norm(g, axis=1, keepdims=True)


def _visible(shape, origin: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """(<= n, 3) surface points of ``shape`` that face ``origin`` (a crude partial sweep)."""
    p = shape.surface(rng, 4 * n)
    facing = np.einsum("ij,ij->i", _normals(shape, p), origin - p) > 0.2 * np.linalg.norm(origin - p, axis=1)
    return p[facing][:n]


def _origin(azimuth_deg: float, r: float = 4.0, z: float = 0.8) -> np.ndarray:
    a = np.deg2rad(azimuth_deg)
    return np.array([r * np.cos(a), r * np.sin(a), z])


def write_sweep_folder(
    out: Path, shape_names, *, sweeps: int = 2, points: int = 150, empty=(), nan=None, seed: int = 0, max_rows: int = 2,
    split_of: dict[str, str] | None = None,
) -> Path:
    """A complete ``sweeps`` folder: every column filled validly, points seen from each sensor.

    ``empty`` lists ``(instance, sweep)`` to write without points; ``nan`` one to poison;
    ``split_of`` the split of some shapes (default ``test``).
    """
    split_of = split_of or {}
    rng = np.random.default_rng(seed)
    manifest = Manifest.for_kind(SWEEPS, created_by="tests.test_fit_latents", config={"seed": seed, "shapes": list(shape_names)})
    with ShardWriter(out, SWEEPS, max_rows=max_rows, on_close=manifest.shards.append) as writer:
        for name in shape_names:
            rows = []
            for k in range(sweeps):
                az, r, h = 20.0 + 70.0 * k, 4.0 + k, 0.9
                origin = _origin(az, r, h)
                pts = np.zeros((0, 3)) if (name, k) in empty else _visible(SHAPES[name], origin, points, rng)
                pts = pts.astype(np.float32)
                if nan == (name, k):
                    pts[3, 1] = np.nan
                m = len(pts)
                rows.append({
                    "instance_id": name, "sweep_index": k, "lidar": "waymo", "lidar_config_hash": "0" * 64,
                    "azimuth_deg": az, "range": r, "height": h, "sensor_origin": origin.astype(np.float32).tolist(),
                    "azimuth_phase_deg": 0.0, "num_points": m, "points": pts.tolist(),
                    "ring": [0] * m, "column": list(range(m)),
                    "return_range": np.linalg.norm(pts - origin, axis=1).astype(np.float32).tolist(),
                    "incidence_deg": [10.0] * m, "intensity": [0.5] * m, "split": split_of.get(name, "test"),
                    "source": f"analytic:{name}",
                    "mesh_sha256": hashlib.sha256(name.encode()).hexdigest(), "metres_per_unit": 2.25, "seed": seed,
                    "is_real": False, "frame_id": None, "track_id": None,
                })
            writer.write(rows)
            manifest.sources.append({"instance_id": name, "source": f"analytic:{name}", "split": split_of.get(name, "test")})
    manifest.status = "complete"
    manifest.write(out)
    return out


def _sdf_error(decoder, latent, check) -> float:
    """Mean clamped |f(z, x) - sdf(x)| over DeepSDF-style samples ``check = (xyz (N, 3), sdf (N,))``."""
    xyz, sdf = check
    with torch.no_grad():
        f = decoder(torch.as_tensor(latent, dtype=torch.float32)[None].expand(len(xyz), -1), torch.as_tensor(xyz))
    return float((f.clamp(-0.1, 0.1) - torch.as_tensor(sdf).clamp(-0.1, 0.1)).abs().mean())


SPHERE, BOX, CAPSULE = "sphere-0.6", "box-0.8x0.4x0.3", "capsule-0.5-0.3"

# -- samples and normals ----------------------------------------------------------------------------


def _sphere_sweep(n=400, seed=0):
    rng = np.random.default_rng(seed)
    origin = _origin(30.0)
    return _visible(SHAPES[SPHERE], origin, n, rng), origin


def test_surface_samples_are_the_cloud_with_sdf_zero():
    pts, origin = _sphere_sweep()
    s = make_fit_samples(pts, origin, SampleConfig(), seed=1)
    surf = s.kind == SURFACE
    assert surf.sum() == len(pts)
    np.testing.assert_array_equal(s.xyz[surf], pts.astype(np.float32))
    assert np.all(s.sdf[surf] == 0)
    cfg = SampleConfig()
    assert len(s) == len(pts) * (1 + 2 * len(cfg.offsets) + cfg.free_space_per_point)


def test_offsets_have_the_right_sign_and_size_on_a_sphere():
    pts, origin = _sphere_sweep()
    s = make_fit_samples(pts, origin, SampleConfig(offsets=(0.01, 0.03, 0.05)), seed=1)
    off = s.kind == OFFSET
    true = np.linalg.norm(s.xyz[off].astype(np.float64), axis=1) - 0.6
    target = s.sdf[off]
    assert np.all(np.sign(true) == np.sign(target)), "an offset sample lies on the wrong side"
    worst = np.abs(true - target).max()
    assert worst < 0.003, f"offset SDF off by up to {worst:.4f}"


def test_free_space_samples_lie_between_sensor_and_hit():
    pts, origin = _sphere_sweep()
    cfg = SampleConfig(free_space_per_point=3, free_space_min=0.02, free_space_max=0.4)
    s = make_fit_samples(pts, origin, cfg, seed=2)
    free = s.xyz[s.kind == FREE_SPACE].astype(np.float64).reshape(len(pts), 3, 3)  # (N, m, 3)
    hit = pts[:, None, :].astype(np.float64)
    to_hit = np.linalg.norm(hit - free, axis=2)
    to_sensor = np.linalg.norm(origin - free, axis=2)
    seg = np.linalg.norm(hit - origin, axis=2)
    assert np.abs(to_hit + to_sensor - seg).max() < 1e-5, "free-space sample off its segment"
    assert to_hit.min() >= 0.02 - 1e-5 and to_hit.max() <= 0.4 + 1e-5
    assert np.all(np.linalg.norm(free, axis=2) > 0.6), "a free-space sample is inside the sphere"


def test_samples_are_deterministic_in_the_seed():
    pts, origin = _sphere_sweep()
    a, b = make_fit_samples(pts, origin, seed=5), make_fit_samples(pts, origin, seed=5)
    c = make_fit_samples(pts, origin, seed=6)
    np.testing.assert_array_equal(a.xyz, b.xyz)
    assert not np.array_equal(a.xyz, c.xyz)


def test_normals_point_toward_the_sensor_and_match_the_sphere():
    pts, origin = _sphere_sweep()
    n = estimate_normals(pts, origin, knn=16)
    assert np.all(np.einsum("ij,ij->i", n, origin - pts) > 0)
    cos = np.einsum("ij,ij->i", n, pts / np.linalg.norm(pts, axis=1, keepdims=True))
    assert cos.min() > 0.97, f"worst normal is {np.degrees(np.arccos(cos.min())):.1f} deg off"


def test_fast_normals_match_the_reference():
    rng = np.random.default_rng(3)
    xy = rng.uniform(-1, 1, (300, 2))
    pts = np.c_[xy, 0.2 * np.sin(2 * xy[:, 0]) + 0.01 * rng.normal(size=300)]  # a bumpy, noisy sheet
    origins = np.c_[rng.uniform(-1, 1, (300, 2)), np.full(300, 3.0)]  # one sensor per point
    fast = estimate_normals(pts, origins, knn=12)
    slow = estimate_normals_reference(pts, origins, knn=12)
    worst = np.abs(fast - slow).max()
    assert worst < 1e-6, f"fast and reference normals differ by up to {worst:.2e} (point {np.abs(fast - slow).max(1).argmax()})"
    tiny = estimate_normals(pts[:2], origins[:2])  # < 3 points: direction to the sensor
    np.testing.assert_allclose(tiny, estimate_normals_reference(pts[:2], origins[:2]))


def test_sample_errors():
    with pytest.raises(ValueError, match="empty"):
        make_fit_samples(np.zeros((0, 3)), np.zeros(3))
    bad = np.ones((5, 3))
    bad[2, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        make_fit_samples(bad, np.zeros(3))


# -- optimisation -----------------------------------------------------------------------------------


def _pools(n_per_shape=1, points=150, seed=0):
    rng = np.random.default_rng(seed)
    pools = []
    for i, name in enumerate([SPHERE, BOX, CAPSULE]):
        for k in range(n_per_shape):
            origin = _origin(30.0 + 60 * k)
            pools.append(make_fit_samples(_visible(SHAPES[name], origin, points, rng), origin, seed=10 * i + k))
    return pools


def _flat_pool(decoder, start: np.ndarray, n: int = 64) -> FitSamples:
    """Free-space samples where the decoder at ``start`` is positive: zero loss and zero gradient.

    With no latent prior a latent fitted to this pool never moves and its loss is exactly 0 at
    every iteration, so plateau control stops it after a fixed number of steps on any CPU.
    """
    rng = np.random.default_rng(5)
    xyz = rng.normal(size=(8 * n, 3))
    xyz = (1.1 * xyz / np.linalg.norm(xyz, axis=1, keepdims=True)).astype(np.float32)  # outside every shape
    with torch.no_grad():
        f = decoder(torch.as_tensor(np.tile(start, (len(xyz), 1)), dtype=torch.float32), torch.as_tensor(xyz)).numpy()
    keep = xyz[f > 0.02][:n]
    assert len(keep) == n, f"only {len(keep)} of {len(xyz)} far points are outside the tiny decoder's surface"
    return FitSamples(xyz=keep, sdf=np.zeros(n, np.float32), kind=np.full(n, FREE_SPACE, np.int8), num_points=n)


def test_batched_equals_one_at_a_time(tiny):
    """Batched fitting gives every latent what fitting it alone gives, while batch mates stop at other times.

    Early stopping is exercised by construction, not by one machine's rounding: latent 0 has
    a flat pool (loss exactly 0, it stops after the fixed plateau delay), the others start
    from the mean training code and descend (each stops on its own plateau, or at the cap).
    """
    decoder, _, _, train = tiny
    pools = _pools(n_per_shape=2)
    pools.insert(0, _flat_pool(decoder, np.asarray(train, np.float32).mean(axis=0)))
    seeds = [100 + i for i in range(len(pools))]
    fast = dataclasses.replace(
        fit_protocol("fast"), iterations=60, samples_per_iteration=256, patience=6, min_iterations=8,
        plateau_decays=0, init="mean", init_std=0.0, prior_weight=0.0,
    )
    paperish = dataclasses.replace(fit_protocol("paper"), iterations=30, lr_milestones=(15,), samples_per_iteration=256)
    results = {}
    for protocol in (fast, paperish):
        batched = results[protocol.name] = fit_latents(decoder, pools, seeds, protocol, train_latents=train)
        for i, (pool, seed) in enumerate(zip(pools, seeds)):
            ref = fit_latent_reference(decoder, pool, seed, protocol, train_latents=train)
            worst = np.abs(batched[i].latent - ref.latent).max()
            assert worst < 1e-5, f"{protocol.name} latent {i}: batched and one-at-a-time differ by {worst:.2e}"
            assert batched[i].iterations == ref.iterations and batched[i].init == ref.init
            assert abs(batched[i].final_loss - ref.final_loss) < 1e-6
    flat, *others = results["fast"]
    assert flat.final_loss == 0.0 and np.array_equal(flat.latent, np.asarray(train, np.float32).mean(axis=0))
    assert flat.stopped_early and flat.iterations == fast.min_iterations  # patience reached before min_iterations
    stops = [f.iterations for f in others]
    assert min(stops) > flat.iterations, f"the descending latents should outlast the flat one: {stops}"
    alone = fit_latents(decoder, pools[3:4], seeds[3:4], fast, train_latents=train)[0]  # other batch mates
    assert np.abs(alone.latent - results["fast"][3].latent).max() < 1e-5


def test_stopped_latents_leave_the_batch(tiny):
    decoder, _, _, train = tiny
    pools = _pools(n_per_shape=2)
    protocol = dataclasses.replace(fit_protocol("fast"), iterations=80, samples_per_iteration=128, patience=5, min_iterations=5)
    rows: list[int] = []
    handle = decoder.register_forward_hook(lambda m, args, out: rows.append(len(args[1])) if torch.is_grad_enabled() else None)
    try:
        fits = fit_latents(decoder, pools, list(range(len(pools))), protocol, train_latents=train)
    finally:
        handle.remove()
    # Every backward pass only carries the latents still running: S times the active count.
    expected = [128 * sum(1 for f in fits if f.iterations > it) for it in range(max(f.iterations for f in fits))]
    assert rows == expected
    assert sum(rows) == sum(f.grad_samples for f in fits)


def test_decoder_is_frozen_and_restored(tiny):
    decoder, _, _, _ = tiny
    decoder.train()
    flags = [p.requires_grad for p in decoder.parameters()]
    fit_latents(decoder, _pools()[:1], [0], dataclasses.replace(fit_protocol("paper"), iterations=3, samples_per_iteration=64))
    assert decoder.training and [p.requires_grad for p in decoder.parameters()] == flags
    assert all(p.grad is None for p in decoder.parameters())
    decoder.eval()


def test_fitting_the_full_surface_recovers_the_training_shape(tiny):
    decoder, _, gt, train = tiny
    rng = np.random.default_rng(7)
    # From the mean of the training codes (not from the answer), only the shape's surface points.
    protocol = dataclasses.replace(fit_protocol("fast"), init="mean")
    names = [SPHERE, BOX, CAPSULE]
    pools, checks = [], []
    for i, name in enumerate(names):
        pts = SHAPES[name].surface(rng, 600)
        pools.append(make_fit_samples(pts, pts * 4.0, seed=i))  # sensors all around, outside
        checks.append(sample_sdf(SHAPES[name], 4000, rng))
    fits = fit_latents(decoder, pools, [1, 2, 3], protocol, train_latents=train)
    for name, fit, check in zip(names, fits, checks):
        err = _sdf_error(decoder, fit.latent, check)
        err_gt = _sdf_error(decoder, gt[name], check)
        err_other = min(_sdf_error(decoder, gt[o], check) for o in names if o != name)
        assert err < 1.5 * err_gt + 0.002, f"{name}: SDF error {err:.4f} vs ground-truth latent {err_gt:.4f}"
        assert err < 0.5 * err_other, f"{name}: fitted code ({err:.4f}) is not nearer than another shape's ({err_other:.4f})"


def test_fast_protocol_reaches_the_paper_loss(tiny):
    decoder, _, _, train = tiny
    pool = _pools(n_per_shape=1, points=300, seed=4)[1:2]  # one partial sweep of the box
    paper = fit_latents(decoder, pool, [0], fit_protocol("paper"))[0]
    fast = fit_latents(decoder, pool, [0], fit_protocol("fast"), train_latents=train)[0]
    assert fast.final_loss <= 1.05 * paper.final_loss, f"fast loss {fast.final_loss:.5f} vs paper {paper.final_loss:.5f}"
    cost = lambda f: 2 * f.grad_samples + f.eval_samples  # forward+backward counts twice
    assert cost(fast) * 20 <= cost(paper), f"fast costs {cost(fast)} sample passes, paper {cost(paper)}"


def test_fit_errors(tiny):
    decoder, _, _, train = tiny
    pools = _pools()[:1]
    with pytest.raises(ValueError, match="latent size"):
        fit_latents(decoder, pools, [0], fit_protocol("fast"), train_latents=train[:, :5])
    with pytest.raises(ValueError, match="seeds"):
        fit_latents(decoder, pools, [0, 1], fit_protocol("fast"))
    with pytest.raises(ValueError, match="unknown fitting protocol"):
        fit_protocol("slow")


# -- reading sweeps ---------------------------------------------------------------------------------


def test_sweep_reader_streams_records(tmp_path):
    folder = write_sweep_folder(tmp_path / "sw", [SPHERE, BOX], sweeps=3, empty={(BOX, 1)})
    reader = SweepReader(folder)
    scan = reader.scan()
    assert scan.instances == [SPHERE, BOX] and scan.sweeps == 5 and scan.empty == [(BOX, 1)]
    sweeps = list(reader.sweeps())
    assert [(s.instance_id, s.sweep_index) for s in sweeps] == [(SPHERE, 0), (SPHERE, 1), (SPHERE, 2), (BOX, 0), (BOX, 2)]
    assert reader.empty == [(BOX, 1)]
    s = sweeps[0]
    assert s.points.dtype == np.float32 and s.points.shape[1] == 3 and s.sensor_origin.shape == (3,)
    np.testing.assert_allclose(s.sensor_origin, _origin(20.0, 4.0, 0.9), atol=1e-6)


def test_sweep_reader_errors(tmp_path):
    with pytest.raises(SweepDataError, match="no such folder"):
        SweepReader(tmp_path / "missing")
    (tmp_path / "bare").mkdir()
    with pytest.raises(SweepDataError, match="manifest.json"):
        SweepReader(tmp_path / "bare")
    folder = write_sweep_folder(tmp_path / "sw", [SPHERE], sweeps=1)
    m = Manifest.load(folder)
    m.status = "in_progress"
    m.write(folder)
    with pytest.raises(SweepDataError, match="incomplete"):
        SweepReader(folder)
    folder = write_sweep_folder(tmp_path / "nan", [SPHERE, BOX], sweeps=2, nan=(BOX, 1))
    with pytest.raises(SweepDataError, match=r"instance 'box-0.8x0.4x0.3' sweep 1: 1 of \d+ points are NaN"):
        SweepReader(folder).scan()


# -- the job and the CLI ----------------------------------------------------------------------------


def _rows(out: Path) -> list[dict]:
    m = Manifest.load(out)
    return [r for s in m.shards for r in pq.read_table(out / s.path).to_pylist()]


def test_cli_round_trip_resume_and_stacked(tmp_path, tiny_run, tiny):
    _, decoder_id, _, _ = tiny
    sweeps = write_sweep_folder(tmp_path / "sweeps", [SPHERE, BOX, CAPSULE], sweeps=2, empty={(CAPSULE, 0)})
    out = tmp_path / "latents"
    args = ["fit-latents", "--sweeps", str(sweeps), "--decoder", str(tiny_run), "--out", str(out),
            "--device", "cpu", "--batch", "3", "--max-rows", "2"]
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 1, r.output  # the empty sweep failed and is recorded; the others are done
    assert "latents / s" in r.output and "skipped" in r.output
    m = Manifest.load(out)
    assert m.is_complete and m.kind == "latents" and len(m.shards) == 3
    assert m.failures == [{"instance_id": CAPSULE, "source": f"analytic:{CAPSULE}", "sweep_index": 0,
                           "reason": "sweep 0 has no points; skipped"}]
    assert m.config["decoder_id"] == decoder_id and m.config["init_latents"]["rows"] == 3
    schema = pq.read_schema(out / m.shards[0].path)
    assert schema.equals(latents_kind(16).schema, check_metadata=False)
    rows = _rows(out)
    assert [(r["instance_id"], r["sweep_index"]) for r in rows] == [(SPHERE, 0), (SPHERE, 1), (BOX, 0), (BOX, 1), (CAPSULE, 1)]
    assert {r["kind"] for r in rows} == {"sweep"} and {r["protocol"] for r in rows} == {"fast"}
    assert {r["decoder_id"] for r in rows} == {decoder_id}
    assert all(r["iterations"] > 0 and r["final_loss"] > 0 for r in rows)

    r = CliRunner().invoke(app, args)  # same job again: nothing to do (the failure is still recorded)
    assert r.exit_code == 1 and "already complete" in r.output

    # Interrupt: lose the last shard, mark the job unfinished; a re-run redoes only that part.
    first = (out / m.shards[0].path).read_bytes()
    (out / m.shards[-1].path).unlink()
    m.status = "in_progress"
    m.write(out)
    r = CliRunner().invoke(app, args)
    assert r.exit_code == 1, r.output
    assert re.search(r"resumed from earlier run\W+4\b", r.output), r.output
    assert (out / m.shards[0].path).read_bytes() == first
    again = _rows(out)
    assert [r["instance_id"] for r in again] == [r["instance_id"] for r in rows]
    np.testing.assert_allclose([r["latent"] for r in again], [r["latent"] for r in rows], atol=1e-6)
    assert len(Manifest.load(out).failures) == 1

    out_s = tmp_path / "stacked"
    r = CliRunner().invoke(app, ["fit-latents", "--sweeps", str(sweeps), "--decoder", str(tiny_run), "--out", str(out_s),
                                 "--device", "cpu", "--stacked"])
    assert r.exit_code == 1, r.output  # every vehicle has its latent, but the empty sweep is a recorded failure
    rows = _rows(out_s)
    assert [(r["instance_id"], r["sweep_index"], r["kind"]) for r in rows] == [
        (SPHERE, None, "stacked"), (BOX, None, "stacked"), (CAPSULE, None, "stacked")]

    r = CliRunner().invoke(app, args + ["--protocol", "paper"])
    assert r.exit_code == 2 and "different job" in r.output


def test_split_filter_fits_only_those_vehicles(tmp_path, tiny_run):
    sweeps = write_sweep_folder(tmp_path / "sweeps", [SPHERE, BOX, CAPSULE], sweeps=2, split_of={BOX: "train"})
    common = ["fit-latents", "--sweeps", str(sweeps), "--decoder", str(tiny_run), "--device", "cpu", "--stacked"]
    r = CliRunner().invoke(app, common + ["--out", str(tmp_path / "all")])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(app, common + ["--out", str(tmp_path / "test"), "--split", "test"])
    assert r.exit_code == 0, r.output
    every, test = _rows(tmp_path / "all"), _rows(tmp_path / "test")
    assert [r["instance_id"] for r in test] == [SPHERE, CAPSULE]
    # Each latent depends on its vehicle and the seed only: the same bits as in the job over every vehicle.
    assert [r["latent"] for r in test] == [r["latent"] for r in every if r["instance_id"] != BOX]
    m_all, m_test = Manifest.load(tmp_path / "all"), Manifest.load(tmp_path / "test")
    assert "splits" not in m_all.config and m_test.config["splits"] == ["test"]
    assert m_all.config_hash != m_test.config_hash and [s["instance_id"] for s in m_test.sources] == [SPHERE, CAPSULE]


def test_worker_processes_fit_the_latents_of_this_process(tmp_path, tiny_run):
    """Two local worker processes (one torch thread each) write the shards, byte for byte, that this
    process writes on one thread (as this module's tests run), with batches that span vehicles."""
    from conftest import shard_digests
    from data_manifests import ExecutorConfig

    sweeps = write_sweep_folder(tmp_path / "sweeps", [SPHERE, BOX, CAPSULE], sweeps=2, empty={(CAPSULE, 0)})
    common = dict(sweeps=sweeps, decoder=tiny_run, batch=2, device="cpu", max_rows=3,
                  protocol=dataclasses.replace(fit_protocol("fast"), iterations=30))
    here = run_fit_job(FitJobConfig(out=tmp_path / "here", **common))
    two = run_fit_job(FitJobConfig(out=tmp_path / "two", executor=ExecutorConfig(workers=2), **common))
    assert here.fitted == two.fitted == 5 and here.device == "cpu" and two.device == "local, 2 processes (cpu)"
    assert shard_digests(tmp_path / "two") == shard_digests(tmp_path / "here")
    assert Manifest.load(tmp_path / "two").failures == Manifest.load(tmp_path / "here").failures  # the empty sweep
    if torch.cuda.is_available():  # worker processes fit on the CPU only
        with pytest.raises(ValueError, match="local worker processes fit on the CPU"):
            run_fit_job(FitJobConfig(out=tmp_path / "gpu", executor=ExecutorConfig(workers=2), **{**common, "device": "cuda"}))


def test_job_errors_write_nothing(tmp_path, tiny_run):
    sweeps = write_sweep_folder(tmp_path / "nan", [SPHERE, BOX], sweeps=2, nan=(SPHERE, 1))
    out = tmp_path / "out"
    with pytest.raises(SweepDataError, match="instance 'sphere-0.6' sweep 1"):
        run_fit_job(FitJobConfig(sweeps=sweeps, decoder=tiny_run, out=out, device="cpu"))
    assert not out.exists()

    # A decoder with another latent size than the starting latents.
    other = tmp_path / "other"
    save_decoder(other, DeepSDFDecoder(dataclasses.replace(decoder_preset("tiny"), latent_size=8)), epoch=0)
    good = write_sweep_folder(tmp_path / "good", [SPHERE], sweeps=1)
    with pytest.raises(LatentsError, match="size 16, but the decoder's latent size is 8"):
        run_fit_job(FitJobConfig(sweeps=good, decoder=other, out=out, device="cpu", init_latents=tiny_run / "latents"))
    assert not out.exists()
    r = CliRunner().invoke(app, ["fit-latents", "--sweeps", str(good), "--decoder", str(other), "--out", str(out),
                                 "--init-latents", str(tiny_run / "latents"), "--device", "cpu"])
    assert r.exit_code == 2 and "latent size is 8" in r.output
    with pytest.raises(RunError, match="no trained decoder"):
        run_fit_job(FitJobConfig(sweeps=good, decoder=tmp_path / "nowhere", out=out, device="cpu"))
    r = CliRunner().invoke(app, ["fit-latents", "--sweeps", str(tmp_path / "nope"), "--decoder", str(tiny_run),
                                 "--out", str(out), "--device", "cpu"])
    assert r.exit_code == 2 and "no such folder" in r.output
    assert not out.exists()
