"""The CUDA check: every stage's GPU path run once, timed, and checked against the CPU.

One short, self-contained run (its data are made in code, in a temporary folder) of the four
stages that take ``--device cuda``, each through the project's own functions:

1. **decoder** -- ``mvdeepsdf.decoder.train.train_decoder`` with the size's training preset
   (``paper``: 8 x 512, D = 256, 64 shapes x 16384 samples per step, dropout 0.2) for
   ``train_steps`` optimiser steps on the device (every shape in one batch, so one epoch is one
   step): samples/s, the median over the steps after the warm-up ones. Agreement: the same
   architecture without dropout (its masks come from each device's own RNG), the same seed and
   data, ``cmp_steps`` steps of ``cmp_shapes`` x ``cmp_samples`` on the CPU and on the device; the
   largest relative difference of the per-step losses must stay below 1e-3.
2. **fitting** -- ``mvdeepsdf.fitting.fit_problems`` (what the ``fit-latents`` job calls per
   batch: fitting samples of each sweep, then ``fit_latents``) on ``fit_latents`` latents of
   rendered sweeps, the default (``fast``) protocol run for all its iterations (no plateau stop, a
   fixed cost; ``fit_iterations`` in the tiny size): latents/s. Agreement: ``fit_cmp_iterations``
   iterations of ``fit_cmp_latents`` latents on the CPU and the device: the same starts (candidate
   labels), the largest |dz| <= 1e-3 and the final losses within 1e-3 relative. The CPU's latents/s
   is extrapolated to the full protocol from its runs of ``fit_cmp_iterations`` and 1 iterations
   (the fixed cost per latent plus the iterations' cost).
3. **meshing** -- ``mvdeepsdf.meshing.extract.extract_mesh`` (coarse-to-fine) of one training
   latent (the first with a surface) of a reference decoder at each resolution on the device:
   seconds. Agreement at ``mesh_cmp_resolution`` against the CPU mesh: vertex counts within 1 %,
   the Chamfer distance of the two vertex sets <= 1e-5, and the decoder's SDF on
   ``sdf_cmp_points`` random points within 1e-4.
4. **setnet** -- ``mvdeepsdf.setnet.train.train_mv`` (the paper's network: PCN 1024, D = 256, 256
   FPS points per sweep, one vehicle per step) for ``mv_epochs`` epochs over ``vehicles`` rendered
   vehicles with random per-sweep and target latents: vehicles/s (median epoch after the first).
   Agreement: ``mv_cmp_epochs`` epochs at lr 1e-4 on the CPU and the device, epoch losses within
   1e-3 relative.

The reference decoder of parts 2 and 3 is trained on the device first (``train_decoder``,
``ref_epochs`` steps over the procedural cars' SDF samples, lr 1e-3 / 2e-3) and read back with
``load_decoder`` on both devices, as the fit and meshing jobs read theirs.

Tolerances: the comparison runs switch TF32 off (``torch.backends.cuda.matmul.allow_tf32`` and
``torch.backends.cudnn.allow_tf32`` False; cuDNN's default lets convolutions use TF32), so only
float32 rounding and summation order differ (about 1e-6 relative per step, growing slowly over a
few Adam steps); 1e-3 leaves room for that and catches any real error (a wrong device, a missed
copy, a broken kernel), which gives differences of order 1. The throughput runs keep torch's
defaults, as the jobs do.

Each part is wrapped: an exception is recorded as FAIL with the last line of its traceback and
the other parts still run. It prints one table, writes it as JSON to ``--out`` (default
``$OUT/bench_cuda.json`` when ``$OUT`` is set, else ``bench_cuda.json``) and exits 1 when any part
fails.

Run on a GPU machine: ``python benchmarks/bench_cuda.py --device cuda --size paper --out
$OUT/bench_cuda.json`` (planned to take well under 4 minutes on one H100, well under a minute of
it CPU work on a 16-core host). Smoke test anywhere: ``python benchmarks/bench_cuda.py --device cpu
--size tiny`` (the "device" is then the CPU too and every difference is 0). Without ``--device``
it checks ``cuda`` and, on a machine without one (``make bench`` on a CPU VM), says so and exits 0.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import logging
import os
import platform
import shutil
import statistics
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from mvdeepsdf.data.latents import write_latents
from mvdeepsdf.data.sweeps import SweepReader
from mvdeepsdf.decoder.checkpoint import load_decoder
from mvdeepsdf.decoder.network import DECODER_PRESETS
from mvdeepsdf.decoder.sdf_samples import SdfSamples, load_sdf_samples
from mvdeepsdf.decoder.train import TRAIN_PRESETS, train_decoder
from mvdeepsdf.evaluation.metrics import chamfer_distance
from mvdeepsdf.fitting import DEFAULT_PROTOCOL, PROTOCOLS, LatentProblem, SampleConfig, derive_seed, fit_problems
from mvdeepsdf.fitting.job import load_training_latents
from mvdeepsdf.meshing.extract import decoder_sdf, extract_mesh
from mvdeepsdf.runtime.runs import resolve_device
from mvdeepsdf.setnet.network import MVNetConfig
from mvdeepsdf.setnet.train import TrainMVConfig, load_mv_model, train_mv

log = logging.getLogger("bench_cuda")

LOSS_RTOL = 1e-3
"""Largest relative difference of a training loss (decoder, set network) between the devices."""
LATENT_ATOL = 1e-3
"""Largest |dz| of a fitted latent between the devices."""
FIT_LOSS_RTOL = 1e-3
"""Largest relative difference of a fitted latent's final loss."""
VERTS_RTOL = 0.01
"""Largest relative difference of the vertex counts of the two meshes."""
MESH_CD_TOL = 1e-5
"""Largest Chamfer distance between the two meshes' vertex sets (squared canonical units)."""
SDF_ATOL = 1e-4
"""Largest |d sdf| of the decoder on random points."""


@dataclass(frozen=True)
class Size:
    """Every count of one run."""

    decoder: str
    """Decoder and training preset (``mvdeepsdf.decoder.train.TRAIN_PRESETS``)."""
    meshes: int
    """Procedural cars with SDF samples (``pcgen.sdf``)."""
    sdf_samples: int
    """SDF samples stored per car."""
    vehicles: int
    """Procedural cars rendered into sweeps (``pcgen.render``, Waymo)."""
    sweeps: int
    """Sweeps per rendered car."""
    train_shapes: int
    """Decoder throughput run: shapes (codes; the cars repeated) = shapes per step."""
    train_samples: int
    """Decoder throughput run: samples per shape per step."""
    train_steps: int
    """Decoder throughput run: optimiser steps."""
    warm_steps: int
    """Steps left out of the throughput median (CUDA start-up, allocator)."""
    cmp_shapes: int
    cmp_samples: int
    cmp_steps: int
    """Decoder comparison run (CPU and device): shapes, samples per shape, steps."""
    ref_samples: int
    ref_epochs: int
    """Reference decoder of parts 2 and 3: samples per shape per step, steps (all cars per step)."""
    fit_latents: int
    """Fitting throughput: latents in the batch."""
    fit_iterations: int | None
    """Fitting throughput: iterations (None: the default protocol's, 200)."""
    fit_cmp_latents: int
    fit_cmp_iterations: int
    """Fitting comparison: latents, iterations."""
    mesh_resolutions: tuple[int, ...]
    """Meshing: grid resolutions timed on the device."""
    mesh_cmp_resolution: int
    """Meshing: the resolution also run on the CPU."""
    sdf_cmp_points: int
    """Meshing: random points the decoder's SDF is compared at."""
    mv_net: MVNetConfig
    mv_points: int
    mv_epochs: int
    mv_cmp_epochs: int
    """Set network: architecture, FPS points per sweep, throughput epochs, comparison epochs."""
    workers: int = 0
    """Processes of the data jobs (0: half the cores, at most 8)."""
    threads: int | None = None
    """torch CPU threads (None: torch's default, every core)."""


SIZES: dict[str, Size] = {
    # The paper's sizes on the device; small CPU comparisons. Device work, H100 estimates:
    # decoder 50 x 11.5 TFLOP (64 x 16384 samples x 11 MFLOP with backward) ~ 15-25 s in fp32;
    # reference decoder 300 x 0.36 TFLOP ~ 5 s; fitting 64 latents x 200 x 1024 samples x 7.4
    # MFLOP ~ 100 TFLOP ~ 3-5 s; meshing and the set network a few seconds. CPU comparisons:
    # about 0.5 TFLOP each (decoder, fitting), 1-2 TFLOP (meshing at 128), 0.2 TFLOP (set net).
    "paper": Size(
        decoder="paper", meshes=8, sdf_samples=50_000, vehicles=16, sweeps=6,
        train_shapes=64, train_samples=16384, train_steps=50, warm_steps=5,
        cmp_shapes=8, cmp_samples=2048, cmp_steps=3,
        ref_samples=4096, ref_epochs=300,
        fit_latents=64, fit_iterations=None, fit_cmp_latents=4, fit_cmp_iterations=5,
        mesh_resolutions=(128, 256), mesh_cmp_resolution=128, sdf_cmp_points=65536,
        mv_net=MVNetConfig(), mv_points=256, mv_epochs=5, mv_cmp_epochs=2,
    ),
    # Seconds on a 2-core CPU: the same code paths, tiny networks.
    "tiny": Size(
        decoder="tiny", meshes=2, sdf_samples=10_000, vehicles=4, sweeps=3,
        train_shapes=8, train_samples=1024, train_steps=6, warm_steps=2,
        cmp_shapes=4, cmp_samples=512, cmp_steps=3,
        ref_samples=1024, ref_epochs=100,
        fit_latents=8, fit_iterations=50, fit_cmp_latents=4, fit_cmp_iterations=5,
        mesh_resolutions=(48, 64), mesh_cmp_resolution=48, sdf_cmp_points=16384,
        mv_net=MVNetConfig(latent_size=16, feature_size=64, first_width=32), mv_points=64, mv_epochs=3, mv_cmp_epochs=2,
        workers=1, threads=1,
    ),
}


# -- helpers ----------------------------------------------------------------------------------------
def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


@contextlib.contextmanager
def strict_fp32() -> Iterator[None]:
    """TF32 off for matmuls and cuDNN convolutions (restored on exit): float32 on both devices."""
    old = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    try:
        yield
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = old


def _rel(a: float, b: float) -> float:
    return abs(a - b) / max(abs(a), abs(b), 1e-12)


def _max_rel(a: list[float], b: list[float]) -> float:
    if len(a) != len(b):
        return float("inf")
    return max((_rel(x, y) for x, y in zip(a, b)), default=0.0)


def _median(values: list[float], skip: int) -> float:
    kept = values[skip:] if len(values) > skip else values[-1:]
    return float(statistics.median(kept))


def _max_abs_state_diff(a: torch.nn.Module, b: torch.nn.Module) -> float:
    sb = b.state_dict()
    return max(float((v.detach().cpu() - sb[k].detach().cpu()).abs().max()) for k, v in a.state_dict().items())


def tiled(data: SdfSamples, shapes: int) -> SdfSamples:
    """``shapes`` shapes cycling through the loaded ones (one code each; ids made unique)."""
    picks = [j % data.num_shapes for j in range(shapes)]
    parts = [data.shape_samples(j) for j in picks]
    counts = np.array([len(p) for p in parts], dtype=np.int64)
    ids = tuple(f"{data.instance_ids[j]}-{k}" for k, j in enumerate(picks))
    sources = tuple({**dict(data.sources[j]), "instance_id": ids[k]} for k, j in enumerate(picks)) if data.sources else ()
    return SdfSamples(
        sdf_dir=data.sdf_dir, instance_ids=ids, samples=np.ascontiguousarray(np.concatenate(parts)),
        offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
        num_positive=data.num_positive[picks].astype(np.int64), sources=sources,
        fingerprint=f"{data.fingerprint}-tiled-{shapes}",
    )


@dataclass
class Row:
    """One part's line of the table (and of the JSON)."""

    part: str
    device: str
    unit: str = ""
    throughput: float | None = None
    cpu_throughput: float | None = None
    ratio: float | None = None
    agreement: str = ""
    status: str = "FAIL"
    error: str = ""
    seconds: float = 0.0
    details: dict[str, Any] = field(default_factory=dict)


class Bench:
    """The data, the reference decoder and the four parts of one run."""

    def __init__(self, size: Size, device: str, work: Path) -> None:
        self.size = size
        self.device_name = device
        self.work = work
        self._ref: tuple[Path, str, np.ndarray, float] | None = None
        self._ref_error: Exception | None = None

    # -- data ---------------------------------------------------------------------------------------
    def setup(self) -> dict[str, Any]:
        from pcgen.job import render_dataset
        from pcgen.lidar.sensors import load_preset
        from pcgen.meshes.sources import resolve_meshes
        from pcgen.poses import PoseConfig
        from pcgen.render import RenderConfig
        from pcgen.sdf.job import sdf_dataset
        from pcgen.sdf.samples import SdfConfig
        from pcgen.sdf.sampling import SamplingConfig

        s = self.size
        workers = s.workers or max(1, min(8, (os.cpu_count() or 2) // 2))
        t = time.perf_counter()
        self.sdf_dir = self.work / "sdf"
        sdf_dataset(resolve_meshes(f"procedural:{s.meshes}"),
                    SdfConfig(sampling=SamplingConfig(num_samples=s.sdf_samples), sign="parity", distance="open3d"),
                    self.sdf_dir, workers=min(workers, s.meshes))
        self.sdf_data = load_sdf_samples(self.sdf_dir)
        sdf_s = time.perf_counter() - t
        t = time.perf_counter()
        self.sweeps_dir = self.work / "sweeps"
        render_dataset(resolve_meshes(f"procedural:{s.vehicles}"),
                       RenderConfig(lidar=load_preset("waymo"), poses=PoseConfig(sweeps=s.sweeps)),
                       self.sweeps_dir, workers=min(workers, s.vehicles))
        self.vehicles = [v for v in SweepReader(self.sweeps_dir).vehicles() if v.sweeps]
        self.sweeps = [sw for v in self.vehicles for sw in v.sweeps if len(sw.points) >= 16]
        if not self.sweeps:
            raise RuntimeError(f"{self.sweeps_dir}: no rendered sweep has 16 points or more")
        # Random per-sweep and target latents for the set network (its loss only needs numbers).
        rng = np.random.default_rng(0)
        d = s.mv_net.latent_size
        keys = [(sw.instance_id, sw.sweep_index) for v in self.vehicles for sw in v.sweeps]
        ids = [v.instance_id for v in self.vehicles]
        targets = rng.normal(0.0, 0.1, (len(ids), d)).astype(np.float32)
        by_id = dict(zip(ids, targets))
        sweep_lat = np.stack([by_id[iid] + rng.normal(0.0, 0.05, d).astype(np.float32) for iid, _ in keys])
        self.mv_sweep_latents = self.work / "mv_sweep_latents"
        self.mv_targets = self.work / "mv_targets"
        write_latents(self.mv_sweep_latents, [k[0] for k in keys], sweep_lat, decoder_id="bench", protocol="bench",
                      kind="sweep", sweep_index=[k[1] for k in keys], created_by="benchmarks/bench_cuda.py")
        write_latents(self.mv_targets, ids, targets, decoder_id="bench", protocol="bench", kind="ground_truth",
                      created_by="benchmarks/bench_cuda.py")
        return {"sdf_seconds": sdf_s, "render_seconds": time.perf_counter() - t, "sdf_shapes": self.sdf_data.num_shapes,
                "vehicles": len(self.vehicles), "sweeps": len(self.sweeps),
                "points_per_sweep_mean": float(np.mean([len(sw.points) for sw in self.sweeps]))}

    def problems(self, n: int) -> list[LatentProblem]:
        """``n`` latent problems, cycling through the rendered sweeps (each pass with its own seeds)."""
        out = []
        for k in range(n):
            sw = self.sweeps[k % len(self.sweeps)]
            rep = k // len(self.sweeps)
            out.append(LatentProblem(
                instance_id=sw.instance_id, sweep_index=sw.sweep_index, points=sw.points, origins=sw.sensor_origin,
                sample_seed=derive_seed(0, sw.instance_id, sw.sweep_index, rep, "samples"),
                optim_seed=derive_seed(0, sw.instance_id, sw.sweep_index, rep, "optim"),
            ))
        return out

    # -- the reference decoder of parts 2 and 3 ------------------------------------------------------
    def reference(self) -> tuple[Path, str, np.ndarray, float]:
        """(run folder, decoder id, training latents (K, D), seconds): trained once, on the device."""
        if self._ref_error is not None:
            raise RuntimeError(f"the reference decoder failed: {_last_line(self._ref_error)}")
        if self._ref is None:
            try:
                s = self.size
                cfg = replace(TRAIN_PRESETS[s.decoder], epochs=s.ref_epochs, samples_per_shape=s.ref_samples,
                              shapes_per_batch=self.sdf_data.num_shapes, lr_decoder=1e-3, lr_codes=2e-3, lr_decay_every=0,
                              device=self.device_name, tensorboard=False, checkpoint_every=0)
                run = self.work / "reference"
                t = time.perf_counter()
                res = train_decoder(self.sdf_dir, run, cfg, data=self.sdf_data)
                seconds = time.perf_counter() - t
                log.info("reference decoder: %d steps in %.1f s, final loss %.4f", s.ref_epochs, seconds, res.final_loss)
                decoder, decoder_id = load_decoder(run, "cpu")
                train = load_training_latents(run / "latents", decoder.config.latent_size, decoder_id).latents
                self._ref = (run, decoder_id, train, seconds)
            except Exception as exc:
                self._ref_error = exc
                raise
        return self._ref

    # -- 1. decoder training --------------------------------------------------------------------------
    def part_decoder(self, row: Row) -> None:
        s = self.size
        resolve_device(self.device_name)  # a missing device fails here, before any work
        row.unit = "samples/s"
        base = replace(TRAIN_PRESETS[s.decoder], device=self.device_name, tensorboard=False, checkpoint_every=0)
        # Throughput: every shape in one batch, so each epoch is one optimiser step.
        cfg = replace(base, epochs=s.train_steps, samples_per_shape=s.train_samples, shapes_per_batch=s.train_shapes)
        stats: list[Any] = []
        t = time.perf_counter()
        train_decoder(self.sdf_dir, self.work / "decoder-speed", cfg, data=tiled(self.sdf_data, s.train_shapes),
                      on_epoch=stats.append)
        row.throughput = _median([st.samples_per_s for st in stats], s.warm_steps)
        row.details.update(speed_run_seconds=time.perf_counter() - t, steps=s.train_steps,
                           samples_per_step=s.train_shapes * s.train_samples, dropout=cfg.decoder.dropout,
                           step_seconds_median=_median([st.seconds for st in stats], s.warm_steps),
                           losses=[st.loss for st in stats])
        # Agreement: no dropout (its masks come from each device's own generator), same seed and data.
        cmp_cfg = replace(base, decoder=replace(DECODER_PRESETS[s.decoder], dropout=0.0), epochs=s.cmp_steps,
                          samples_per_shape=s.cmp_samples, shapes_per_batch=s.cmp_shapes)
        data = tiled(self.sdf_data, s.cmp_shapes)
        runs: dict[str, list[Any]] = {}
        for name, device in (("cpu", "cpu"), ("device", self.device_name)):
            runs[name] = []
            with strict_fp32():
                train_decoder(self.sdf_dir, self.work / f"decoder-cmp-{name}", replace(cmp_cfg, device=device), data=data,
                              on_epoch=runs[name].append)
        cpu_loss, dev_loss = [st.loss for st in runs["cpu"]], [st.loss for st in runs["device"]]
        rel = _max_rel(cpu_loss, dev_loss)
        dec_cpu, _ = load_decoder(self.work / "decoder-cmp-cpu", "cpu")
        dec_dev, _ = load_decoder(self.work / "decoder-cmp-device", "cpu")
        row.cpu_throughput = _median([st.samples_per_s for st in runs["cpu"]], 1)
        row.details.update(cmp_losses_cpu=cpu_loss, cmp_losses_device=dev_loss, cmp_max_rel_loss=rel,
                           cmp_max_abs_weight_diff=_max_abs_state_diff(dec_cpu, dec_dev),
                           cmp_samples_per_step=s.cmp_shapes * s.cmp_samples,
                           cmp_device_samples_per_s=_median([st.samples_per_s for st in runs["device"]], 1))
        row.agreement = f"loss rel {rel:.1e} over {s.cmp_steps} steps (tol {LOSS_RTOL:g})"
        row.status = "PASS" if rel <= LOSS_RTOL else "FAIL"

    # -- 2. batched latent fitting --------------------------------------------------------------------
    def part_fitting(self, row: Row) -> None:
        s, dev = self.size, resolve_device(self.device_name)
        row.unit = "latents/s"
        run, _, train, ref_s = self.reference()
        row.details["reference_decoder_seconds"] = ref_s
        dec_dev, _ = load_decoder(run, dev)
        dec_cpu, _ = load_decoder(run, "cpu")
        proto = replace(PROTOCOLS[DEFAULT_PROTOCOL], patience=0)  # every iteration: a fixed cost
        if s.fit_iterations:
            proto = replace(proto, iterations=s.fit_iterations)
        samples = SampleConfig()
        problems = self.problems(s.fit_latents)
        fit_problems(dec_dev, problems[:2], samples, replace(proto, iterations=2), train_latents=train, device=dev)  # warm-up
        _sync(dev)
        t = time.perf_counter()
        fits = fit_problems(dec_dev, problems, samples, proto, train_latents=train, device=dev)
        _sync(dev)
        secs = time.perf_counter() - t
        row.throughput = len(fits) / secs
        row.details.update(protocol=proto.to_dict(), latents=len(fits), seconds=secs,
                           latent_iterations_per_s=len(fits) * proto.iterations / secs,
                           mean_final_loss=float(np.mean([f.final_loss for f in fits])))
        # Agreement: a few iterations of a few latents on both devices.
        k = max(2, s.fit_cmp_iterations)
        few = problems[: s.fit_cmp_latents]
        with strict_fp32():
            t = time.perf_counter()
            on_cpu = fit_problems(dec_cpu, few, samples, replace(proto, iterations=k), train_latents=train, device="cpu")
            cpu_k = time.perf_counter() - t
            on_dev = fit_problems(dec_dev, few, samples, replace(proto, iterations=k), train_latents=train, device=dev)
            # The CPU's latents/s at the full protocol, extrapolated from k and 1 iterations: the fixed
            # cost per latent (samples, candidate starts, final loss) plus iterations x the cost of one.
            t = time.perf_counter()
            fit_problems(dec_cpu, few, samples, replace(proto, iterations=1), train_latents=train, device="cpu")
            cpu_1 = time.perf_counter() - t
        per_it = max(cpu_k - cpu_1, 0.0) / (k - 1) or cpu_k / k  # seconds per iteration of the batch
        fixed = max(cpu_1 - per_it, 0.0)
        row.cpu_throughput = len(few) / (fixed + proto.iterations * per_it)
        dz = max(float(np.abs(a.latent - b.latent).max()) for a, b in zip(on_cpu, on_dev))
        loss_rel = max(_rel(a.final_loss, b.final_loss) for a, b in zip(on_cpu, on_dev))
        same_init = [a.init for a in on_cpu] == [b.init for b in on_dev]
        row.details.update(cmp_latents=len(few), cmp_iterations=k, cmp_cpu_seconds=cpu_k, cmp_cpu_seconds_1_iteration=cpu_1,
                           cmp_max_abs_latent_diff=dz, cmp_max_rel_final_loss=loss_rel,
                           cmp_inits_cpu=[a.init for a in on_cpu], cmp_inits_device=[b.init for b in on_dev],
                           cpu_throughput_note=(f"extrapolated to {proto.iterations} iterations of {len(few)} latents from runs "
                                                f"of {k} and 1 iterations"))
        row.agreement = (f"max|dz| {dz:.1e} (tol {LATENT_ATOL:g}), loss rel {loss_rel:.1e}"
                         + ("" if same_init else ", starts differ"))
        row.status = "PASS" if dz <= LATENT_ATOL and loss_rel <= FIT_LOSS_RTOL and same_init else "FAIL"

    # -- 3. meshing -----------------------------------------------------------------------------------
    def part_meshing(self, row: Row) -> None:
        s, dev = self.size, resolve_device(self.device_name)
        res_c = s.mesh_cmp_resolution
        row.unit = f"meshes/s @{res_c}"
        run, _, train, _ = self.reference()
        dec_dev, _ = load_decoder(run, dev)
        dec_cpu, _ = load_decoder(run, "cpu")
        # The first training latent with a surface on the coarsest grid (a short-trained decoder may lack one).
        z, pick = None, None
        for j, cand in enumerate(train):
            if not extract_mesh(decoder_sdf(dec_dev, cand), resolution=min(s.mesh_resolutions)).is_empty:  # also the warm-up
                z, pick = cand, j
                break
        if z is None:
            raise RuntimeError(f"no training latent of the reference decoder has a surface at {min(s.mesh_resolutions)}^3")
        fn_dev = decoder_sdf(dec_dev, z)
        timings: dict[str, Any] = {}
        for res in s.mesh_resolutions:
            r = extract_mesh(fn_dev, resolution=res)
            if r.is_empty:
                raise RuntimeError(f"no surface at {res}^3 on {dev}: {r.message}")
            timings[str(res)] = {"seconds": r.seconds, "vertices": len(r.vertices), "faces": len(r.faces),
                                 "evaluations": r.evaluations, "grow_rounds": r.grow_rounds}
        with strict_fp32():
            m_dev = extract_mesh(fn_dev, resolution=res_c)
            m_cpu = extract_mesh(decoder_sdf(dec_cpu, z), resolution=res_c)
            pts = torch.rand(s.sdf_cmp_points, 3, generator=torch.Generator().manual_seed(0)) * 2.1 - 1.05
            dsdf = float((fn_dev(pts) - decoder_sdf(dec_cpu, z)(pts)).abs().max())
        if m_cpu.is_empty or m_dev.is_empty:
            raise RuntimeError(f"no surface at {res_c}^3 (cpu empty: {m_cpu.is_empty}, device empty: {m_dev.is_empty})")
        nv_rel = abs(len(m_cpu.vertices) - len(m_dev.vertices)) / len(m_cpu.vertices)
        cd = 0.0 if np.array_equal(m_cpu.vertices, m_dev.vertices) else chamfer_distance(m_cpu.vertices, m_dev.vertices)
        row.throughput = 1.0 / m_dev.seconds
        row.cpu_throughput = 1.0 / m_cpu.seconds
        row.details.update(device=timings, cpu={"resolution": res_c, "seconds": m_cpu.seconds, "vertices": len(m_cpu.vertices),
                                                "evaluations": m_cpu.evaluations},
                           cmp_device_vertices=len(m_dev.vertices), cmp_vertex_count_rel=nv_rel, cmp_vertex_chamfer=cd,
                           cmp_max_abs_sdf=dsdf, latent=f"training latent {pick} of the reference decoder")
        row.agreement = f"verts {len(m_dev.vertices)}/{len(m_cpu.vertices)}, CD {cd:.1e}, max|dsdf| {dsdf:.1e}"
        row.status = "PASS" if nv_rel <= VERTS_RTOL and cd <= MESH_CD_TOL and dsdf <= SDF_ATOL else "FAIL"

    # -- 4. MV-DeepSDF training -----------------------------------------------------------------------
    def part_setnet(self, row: Row) -> None:
        s = self.size
        resolve_device(self.device_name)
        row.unit = "vehicles/s"
        cfg = TrainMVConfig(net=s.mv_net, epochs=s.mv_epochs, lr=1e-5, batch_vehicles=1, points_per_sweep=s.mv_points,
                            train_split=None, val_fraction=0.0, seed=0, tensorboard=False)
        args = (self.sweeps_dir, self.mv_sweep_latents, self.mv_targets)
        t = time.perf_counter()
        hist = train_mv(*args, self.work / "mv-speed", cfg, device=self.device_name)
        row.throughput = _median([e.vehicles / e.seconds for e in hist], 1)
        row.details.update(speed_run_seconds=time.perf_counter() - t, epochs=len(hist), vehicles=hist[0].vehicles,
                           sweeps_per_vehicle=s.sweeps, net=s.mv_net.to_dict(), losses=[e.train_loss for e in hist])
        cmp_cfg = replace(cfg, epochs=s.mv_cmp_epochs, lr=1e-4)
        runs = {}
        for name, device in (("cpu", "cpu"), ("device", self.device_name)):
            with strict_fp32():
                runs[name] = train_mv(*args, self.work / f"mv-cmp-{name}", cmp_cfg, device=device)
        cpu_loss, dev_loss = [e.train_loss for e in runs["cpu"]], [e.train_loss for e in runs["device"]]
        rel = _max_rel(cpu_loss, dev_loss)
        wdiff = _max_abs_state_diff(load_mv_model(self.work / "mv-cmp-cpu"), load_mv_model(self.work / "mv-cmp-device"))
        row.cpu_throughput = _median([e.vehicles / e.seconds for e in runs["cpu"]], 0)
        row.details.update(cmp_losses_cpu=cpu_loss, cmp_losses_device=dev_loss, cmp_max_rel_loss=rel,
                           cmp_max_abs_weight_diff=wdiff, cmp_lr=cmp_cfg.lr)
        row.agreement = f"loss rel {rel:.1e} over {s.mv_cmp_epochs} epochs (tol {LOSS_RTOL:g})"
        row.status = "PASS" if rel <= LOSS_RTOL else "FAIL"


PARTS = ("decoder", "fitting", "meshing", "setnet")


def _last_line(exc: BaseException) -> str:
    lines = [ln for ln in traceback.format_exception_only(type(exc), exc)[-1].strip().splitlines() if ln.strip()]
    return lines[-1] if lines else type(exc).__name__


def _run_part(name: str, device: str, fn: Callable[[Row], None]) -> Row:
    row = Row(part=name, device=device)
    t = time.perf_counter()
    try:
        fn(row)
    except Exception as exc:  # recorded; the other parts still run
        row.status, row.error = "FAIL", _last_line(exc)
        row.details["traceback"] = traceback.format_exc()
        log.error("%s failed: %s", name, row.error)
    row.seconds = time.perf_counter() - t
    if row.ratio is None and row.throughput and row.cpu_throughput:
        row.ratio = row.throughput / row.cpu_throughput
    log.info("%s: %s in %.1f s", name, row.status, row.seconds)
    return row


def _fmt(v: float | None) -> str:
    if v is None:
        return "-"
    return f"{v:,.0f}" if abs(v) >= 100 else f"{v:.3g}"


def table(rows: list[Row]) -> str:
    head = ("part", "device", "throughput", "CPU throughput", "ratio", "agreement", "status")
    body = []
    for r in rows:
        unit = f" {r.unit}" if r.unit else ""
        body.append((r.part, r.device, _fmt(r.throughput) + (unit if r.throughput is not None else ""),
                     _fmt(r.cpu_throughput) + (unit if r.cpu_throughput is not None else ""),
                     "-" if r.ratio is None else f"{r.ratio:.2f}x", r.agreement or r.error, r.status))
    widths = [max(len(h), *(len(b[i]) for b in body)) for i, h in enumerate(head)]
    line = lambda cells: "| " + " | ".join(c.ljust(w) for c, w in zip(cells, widths)) + " |"  # noqa: E731
    return "\n".join([line(head), "|" + "|".join("-" * (w + 2) for w in widths) + "|", *(line(b) for b in body)])


def _environment(device: str) -> dict[str, Any]:
    env = {"python": platform.python_version(), "torch": torch.__version__, "machine": platform.machine(),
           "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads(),
           "cuda_available": torch.cuda.is_available(), "cuda": torch.version.cuda,
           "tf32_defaults": {"matmul": torch.backends.cuda.matmul.allow_tf32, "cudnn": torch.backends.cudnn.allow_tf32}}
    if torch.cuda.is_available() and device.startswith("cuda"):
        idx = torch.device(device).index or 0
        env["gpu"] = torch.cuda.get_device_name(idx)
        env["gpu_memory_gib"] = round(torch.cuda.get_device_properties(idx).total_memory / 2**30, 1)
    return env


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default=None,
                    help="device under test: cuda, cuda:I or cpu (default cuda; without one the run is skipped, exit 0, "
                         "while an explicit --device cuda without one fails)")
    ap.add_argument("--size", choices=sorted(SIZES), default="paper", help="paper (a GPU run) or tiny (a CPU smoke run)")
    default_out = Path(os.environ["OUT"]) / "bench_cuda.json" if os.environ.get("OUT") else Path("bench_cuda.json")
    ap.add_argument("--out", type=Path, default=default_out, help=f"JSON report (default {default_out})")
    ap.add_argument("--workdir", type=Path, default=None, help="keep the data and runs here (default: a temporary folder, removed)")
    ap.add_argument("--parts", default=",".join(PARTS), help=f"comma-separated subset of {','.join(PARTS)}")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(name)s: %(message)s", stream=sys.stderr)
    log.setLevel(logging.INFO)
    parts = [p for p in args.parts.split(",") if p]
    unknown = sorted(set(parts) - set(PARTS))
    if unknown:
        ap.error(f"unknown parts {unknown}; choose from {PARTS}")

    if args.device is None:
        if not torch.cuda.is_available():  # e.g. `make bench` on a CPU machine: nothing to check here
            print("bench_cuda: no CUDA device here, the CUDA check is skipped (--device cuda makes that an error; "
                  "--device cpu --size tiny is the CPU smoke run)")
            return 0
        args.device = "cuda"
    t0 = time.perf_counter()
    if SIZES[args.size].threads:
        torch.set_num_threads(SIZES[args.size].threads)
    work = args.workdir or Path(tempfile.mkdtemp(prefix="bench_cuda_"))
    work.mkdir(parents=True, exist_ok=True)
    bench = Bench(SIZES[args.size], args.device, work)
    report: dict[str, Any] = {"script": "benchmarks/bench_cuda.py", "size": args.size, "device": args.device,
                              "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                              "environment": _environment(args.device), "size_config": _size_dict(bench.size),
                              "tolerances": {"loss_rtol": LOSS_RTOL, "latent_atol": LATENT_ATOL, "fit_loss_rtol": FIT_LOSS_RTOL,
                                             "verts_rtol": VERTS_RTOL, "mesh_cd_tol": MESH_CD_TOL, "sdf_atol": SDF_ATOL}}
    rows: list[Row] = []
    try:
        try:
            resolve_device(args.device)  # no such device: every part fails with that, without making data
            t = time.perf_counter()
            report["setup"] = bench.setup()
            report["setup"]["seconds"] = time.perf_counter() - t
            log.info("data made in %.1f s (%s)", report["setup"]["seconds"], work)
            for name in parts:
                rows.append(_run_part(name, args.device, getattr(bench, f"part_{name}")))
        except Exception as exc:  # no device, or the data could not be made: every part fails with that reason
            report["setup_error"] = traceback.format_exc()
            rows = [Row(part=p, device=args.device, error=f"setup: {_last_line(exc)}") for p in parts]
            log.error("setup failed: %s", _last_line(exc))
    finally:
        if args.workdir is None:
            shutil.rmtree(work, ignore_errors=True)
    report["parts"] = [dataclasses.asdict(r) for r in rows]
    report["passed"] = bool(rows) and all(r.status == "PASS" for r in rows)
    report["seconds"] = time.perf_counter() - t0
    print(table(rows))
    print(f"\n{args.size} size on {args.device} against cpu: {'PASS' if report['passed'] else 'FAIL'} "
          f"in {report['seconds']:.1f} s (data {report.get('setup', {}).get('seconds', float('nan')):.1f} s)")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2, default=str) + "\n")
    print(f"report: {args.out}")
    return 0 if report["passed"] else 1


def _size_dict(size: Size) -> dict[str, Any]:
    d = {f.name: getattr(size, f.name) for f in dataclasses.fields(size)}
    d["mv_net"] = size.mv_net.to_dict()
    return d


if __name__ == "__main__":
    sys.exit(main())
