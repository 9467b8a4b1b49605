"""The ``fit-latents`` job: a sweep data set + a trained decoder -> latents shards + manifest.

One latent per non-empty sweep (``kind = "sweep"``), or with ``stacked`` one per vehicle from all
its sweeps stacked (``kind = "stacked"``, DeepSDF+MS; each return keeps its own sensor origin).
Sweeps are streamed vehicle by vehicle, fitted in batches of ``batch`` latents
(:func:`~mvdeepsdf.fitting.optimize.fit_latents`), and written per vehicle, in sweep-folder order,
by :class:`data_manifests.ShardWriter` (atomic shards; a vehicle never spans two shards).

Everything a latent depends on is in the job config: the sweep set's config hash, the decoder id,
the protocol, the sample config, the seed and the starting latents' hash; batch size and device
are not (results agree to float rounding). The manifest is rewritten atomically after every shard;
re-running an interrupted job keeps the complete, checksummed shards and fits the rest. Every
check that can fail (decoder, starting latents and their size, the sweep folder, NaN points) runs
before anything is written. An empty sweep is recorded in the manifest's ``failures`` and skipped.
"""

from __future__ import annotations

import hashlib
import logging
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from data_manifests import (
    MANIFEST_NAME,
    Manifest,
    ManifestError,
    ShardInfo,
    ShardWriter,
    config_hash,
    latents_kind,
    recover_shards,
)
from mvdeepsdf import __version__
from mvdeepsdf.fitting.optimize import LatentFit, derive_seed, fit_latents
from mvdeepsdf.fitting.protocols import PROTOCOLS, FitProtocol
from mvdeepsdf.fitting.samples import FitSamples, SampleConfig, make_fit_samples
from mvdeepsdf.latent_shards import read_latents
from mvdeepsdf.runs import load_decoder, resolve_device
from mvdeepsdf.sweeps_io import SweepReader, Vehicle

__all__ = ["LatentsError", "FitJobError", "FitJobConfig", "FitSummary", "TrainingLatents", "load_training_latents", "run_fit_job"]

log = logging.getLogger(__name__)

DEFAULT_INIT_FOLDER = "latents"
"""Sub-folder of a decoder run folder searched for training latents when none are given."""


class LatentsError(ValueError):
    """Starting latents that cannot be used with this decoder; the message names the folder."""


class FitJobError(RuntimeError):
    """The job cannot start or continue (e.g. the output folder holds a different job)."""


@dataclass(frozen=True)
class FitJobConfig:
    """Everything ``mvdeepsdf fit-latents`` needs."""

    sweeps: Path
    """Sweep data set folder (``pcgen render`` output)."""
    decoder: Path
    """Decoder run folder (holds ``decoder.pt``)."""
    out: Path
    """Output folder for ``latents-*.parquet`` and ``manifest.json``."""
    protocol: FitProtocol = PROTOCOLS["fast"]
    """Optimisation protocol (``paper`` or ``fast``, or a variant)."""
    samples: SampleConfig = SampleConfig()
    """How fitting samples are built from each cloud."""
    stacked: bool = False
    """One latent per vehicle from all its sweeps stacked, instead of one per sweep."""
    batch: int = 16
    """Latents optimised together in one forward/backward pass."""
    device: str = "auto"
    """``auto``, ``cpu`` or ``cuda[:i]``."""
    seed: int = 0
    """Global seed; each latent's randomness depends on it and its (instance, sweep) only."""
    init_latents: Path | None = None
    """Latents folder of the decoder's training codes (starts of ``mean``/``candidates`` inits);
    None: ``<decoder>/latents`` if it exists, else start at zero."""
    max_rows: int = 4096
    """Roll over to a new shard after this many latents (between vehicles)."""
    overwrite: bool = False
    """Delete the output folder first."""

    def __post_init__(self) -> None:
        if self.batch < 1:
            raise ValueError(f"batch must be >= 1, got {self.batch}")
        if self.max_rows < 1:
            raise ValueError(f"max_rows must be >= 1, got {self.max_rows}")


@dataclass
class FitSummary:
    """What the job did; printed by the CLI."""

    out_dir: Path
    """The output folder."""
    latents: int = 0
    """Latents in the output (including those kept from an earlier run)."""
    instances: int = 0
    """Vehicles with at least one latent."""
    fitted: int = 0
    """Latents fitted by this run."""
    resumed_latents: int = 0
    """Latents kept from complete shards of an earlier, interrupted run."""
    failures: list[dict] = field(default_factory=list)
    """Manifest failure records (empty sweeps)."""
    seconds: float = 0.0
    """Wall time of the whole job."""
    fit_seconds: float = 0.0
    """Wall time spent in the optimiser (this run)."""
    mean_iterations: float = 0.0
    """Mean Adam steps per latent fitted by this run."""
    mean_final_loss: float = 0.0
    """Mean final loss of the latents fitted by this run."""
    init: str = ""
    """Where the starting latents came from."""
    device: str = ""
    """The compute device used."""
    already_complete: bool = False
    """The output folder already held this job, complete; nothing was done."""

    @property
    def latents_per_second(self) -> float:
        return self.fitted / self.fit_seconds if self.fit_seconds > 0 else 0.0


@dataclass(frozen=True)
class TrainingLatents:
    """Codes of the decoder's training shapes, the candidates of a better start."""

    latents: np.ndarray
    """(K, D) float32."""
    source: str
    """The folder they were read from."""
    digest: str
    """sha256 of the latent bytes (part of the job config)."""


def load_training_latents(path: Path, latent_size: int, decoder_id: str) -> TrainingLatents:
    """Read the training codes of a latents folder and check them against the decoder.

    Raises:
        LatentsError: a missing or unreadable folder, no ``ground_truth`` rows, a latent size
            other than the decoder's, or codes fitted against another decoder.
    """
    try:
        table = read_latents(path)
    except (ManifestError, OSError) as exc:
        raise LatentsError(f"{path}: cannot use as initial latents: {exc}") from None
    rows = [i for i, k in enumerate(table.kind) if k == "ground_truth"]
    if not rows:
        raise LatentsError(f"{path}: no ground_truth latents (kinds: {sorted(set(table.kind))})")
    dim = int(table.latents.shape[1])
    if dim != latent_size:
        raise LatentsError(f"{path}: initial latents have size {dim}, but the decoder's latent size is {latent_size}")
    others = sorted({table.decoder_ids[i] for i in rows} - {decoder_id})
    if others:
        raise LatentsError(f"{path}: latents belong to decoder {others[0]}, not to {decoder_id}")
    data = np.ascontiguousarray(table.latents[rows], dtype=np.float32)
    return TrainingLatents(data, str(path), hashlib.sha256(data.tobytes()).hexdigest())


@dataclass
class _Job:
    """One latent to fit."""

    instance_id: str
    sweep_index: int | None
    samples: FitSamples
    seed: int
    fit: LatentFit | None = None


def _jobs(vehicle: Vehicle, config: FitJobConfig) -> tuple[list[_Job], list[dict]]:
    """The latents to fit for one vehicle and the failures to record."""
    failures = [
        {"instance_id": vehicle.instance_id, "source": vehicle.source, "sweep_index": si, "reason": f"sweep {si} has no points; skipped"}
        for si in vehicle.empty
    ]
    if config.stacked:
        if not vehicle.sweeps:
            failures.append({"instance_id": vehicle.instance_id, "source": vehicle.source, "reason": "no sweep has points"})
            return [], failures
        pts = np.concatenate([s.points for s in vehicle.sweeps])
        origins = np.concatenate([np.broadcast_to(s.sensor_origin, s.points.shape) for s in vehicle.sweeps])
        key = (vehicle.instance_id, "stacked")
        samples = make_fit_samples(pts, origins, config.samples, derive_seed(config.seed, *key, "samples"))
        return [_Job(vehicle.instance_id, None, samples, derive_seed(config.seed, *key, "optim"))], failures
    jobs = []
    for s in vehicle.sweeps:
        key = (s.instance_id, s.sweep_index)
        samples = make_fit_samples(s.points, s.sensor_origin, config.samples, derive_seed(config.seed, *key, "samples"))
        jobs.append(_Job(s.instance_id, s.sweep_index, samples, derive_seed(config.seed, *key, "optim")))
    return jobs, failures


def run_fit_job(config: FitJobConfig, on_progress: Callable[[int, int], None] | None = None) -> FitSummary:
    """Fit latents for a sweep folder (see the module docstring); resumes an interrupted run.

    ``on_progress(done, total)`` is called after every latent. Returns a :class:`FitSummary`.

    Raises:
        RunError: no usable decoder in ``config.decoder``.
        SweepDataError: a missing or incomplete sweep folder, NaN points (naming the sweep).
        LatentsError: unusable starting latents (e.g. of another latent size).
        FitJobError: the output folder holds a different job.
    """
    t0 = time.perf_counter()
    device = resolve_device(config.device)
    decoder, decoder_id = load_decoder(config.decoder, device)
    dim = decoder.config.latent_size
    protocol = config.protocol

    train: TrainingLatents | None = None
    if protocol.init != "normal":
        path = config.init_latents
        if path is None and (config.decoder / DEFAULT_INIT_FOLDER / MANIFEST_NAME).is_file():
            path = config.decoder / DEFAULT_INIT_FOLDER
        if path is not None:
            train = load_training_latents(Path(path), dim, decoder_id)
        else:
            log.warning("no training latents (pass --init-latents); %s init starts at zero", protocol.init)
    elif config.init_latents is not None:
        train = load_training_latents(Path(config.init_latents), dim, decoder_id)  # checked, unused

    reader = SweepReader(config.sweeps)
    scan = reader.scan()  # NaN points and duplicates fail here, before anything is written
    kind = latents_kind(dim)
    latent_kind = "stacked" if config.stacked else "sweep"
    job_config = {
        "sweeps_config_hash": reader.config_hash,
        "decoder_id": decoder_id,
        "latent_size": dim,
        "kind": latent_kind,
        "protocol": protocol.to_dict(),
        "samples": config.samples.to_dict(),
        "seed": int(config.seed),
        "init_latents": None if train is None else {"rows": int(len(train.latents)), "sha256": train.digest},
        "max_rows": int(config.max_rows),
    }
    chash = config_hash(job_config)
    out = Path(config.out)
    manifest_path = out / MANIFEST_NAME
    if config.overwrite and out.exists():
        shutil.rmtree(out)

    summary = FitSummary(out_dir=out, device=str(device))
    summary.init = train.source if train is not None else ("normal" if protocol.init == "normal" else "zeros")
    kept: list[ShardInfo] = []
    sources: list[dict] = []
    failures: list[dict] = []
    if manifest_path.exists():
        old = Manifest.load(manifest_path)
        if old.config_hash != chash:
            raise FitJobError(
                f"{manifest_path} was written by a different job (config hash {old.config_hash[:12]} != {chash[:12]}); "
                "use another --out or pass --overwrite"
            )
        if old.is_complete:
            summary.already_complete = True
            _fill(summary, old)
            summary.seconds = time.perf_counter() - t0
            return summary
        kept = recover_shards(out, old)
        done_ids = {k for s in kept for k in s.keys}
        sources = [s for s in old.sources if s["instance_id"] in done_ids]
        failures = [f for f in old.failures if f["instance_id"] in done_ids]
        summary.resumed_latents = sum(s.rows for s in kept)
        log.info("resuming %s: %d complete shards, %d latents kept", out, len(kept), summary.resumed_latents)
    elif out.exists() and any(out.glob("*.parquet")):
        raise FitJobError(f"{out} holds shards but no {MANIFEST_NAME}; use another --out or --overwrite")
    out.mkdir(parents=True, exist_ok=True)

    manifest = Manifest.for_kind(
        kind, created_by=f"mvdeepsdf {__version__}", config=job_config, config_hash=chash,
        sources=sources, shards=list(kept), failures=failures,
    )
    pending_sources: list[dict] = []

    def commit(info: ShardInfo) -> None:
        keys = set(info.keys)
        manifest.shards.append(info)
        manifest.sources.extend(s for s in pending_sources if s["instance_id"] in keys)
        pending_sources[:] = [s for s in pending_sources if s["instance_id"] not in keys]
        manifest.write(manifest_path)

    manifest.write(manifest_path)
    done_ids = {k for s in kept for k in s.keys}
    counts = scan.sweeps_per_instance
    total = sum(counts.values()) if not config.stacked else sum(1 for c in counts.values() if c)
    done = summary.resumed_latents
    fitted_losses: list[float] = []
    fitted_iters: list[int] = []

    queue: list[_Job] = []
    open_vehicles: list[tuple[Vehicle, list[_Job]]] = []  # in stream order, awaiting their fits

    def report(_: int, __: object) -> None:
        nonlocal done
        done += 1
        if on_progress is not None:
            on_progress(done, total)

    def fit_batch(jobs: list[_Job]) -> None:
        t = time.perf_counter()
        fits = fit_latents(
            decoder, [j.samples for j in jobs], [j.seed for j in jobs], protocol,
            train_latents=None if train is None else train.latents, device=device, on_done=report,
        )
        summary.fit_seconds += time.perf_counter() - t
        for j, f in zip(jobs, fits):
            j.fit = f
            fitted_losses.append(f.final_loss)
            fitted_iters.append(f.iterations)

    def flush_vehicles(writer: ShardWriter) -> None:
        while open_vehicles and all(j.fit is not None for j in open_vehicles[0][1]):
            vehicle, jobs = open_vehicles.pop(0)
            if not jobs:
                continue
            rows = []
            for j in jobs:
                f = j.fit
                rows.append({
                    "instance_id": j.instance_id, "sweep_index": j.sweep_index, "kind": latent_kind,
                    "latent": f.latent.tolist(), "final_loss": f.final_loss, "iterations": f.iterations,
                    "decoder_id": decoder_id, "protocol": protocol.name,
                })
            pending_sources.append({
                "instance_id": vehicle.instance_id, "source": vehicle.source, "split": vehicle.split, "latents": len(rows),
            })
            writer.write(rows)

    with ShardWriter(out, kind, start_index=len(kept), max_rows=config.max_rows, on_close=commit) as writer:
        for vehicle in reader.vehicles(skip=done_ids):
            jobs, fails = _jobs(vehicle, config)
            for f in fails:
                log.warning("%s: %s", f["instance_id"], f["reason"])
            manifest.failures.extend(fails)
            open_vehicles.append((vehicle, jobs))
            queue.extend(jobs)
            while len(queue) >= config.batch:
                fit_batch(queue[: config.batch])
                del queue[: config.batch]
            flush_vehicles(writer)
        if queue:
            fit_batch(queue)
            queue.clear()
        flush_vehicles(writer)

    summary.fitted = len(fitted_losses)
    manifest.status = "complete"
    manifest.totals = {
        "instances": len(manifest.sources),
        "latents": sum(s.rows for s in manifest.shards),
        "failures": len(manifest.failures),
        "seconds": round(time.perf_counter() - t0, 3),
        "fit_seconds": round(summary.fit_seconds, 3),
        "fitted": summary.fitted,
        "mean_iterations": round(float(np.mean(fitted_iters)), 3) if fitted_iters else 0.0,
    }
    manifest.write(manifest_path)
    _fill(summary, manifest)
    summary.mean_iterations = float(np.mean(fitted_iters)) if fitted_iters else 0.0
    summary.mean_final_loss = float(np.mean(fitted_losses)) if fitted_losses else 0.0
    summary.seconds = time.perf_counter() - t0
    return summary


def _fill(summary: FitSummary, manifest: Manifest) -> None:
    summary.latents = sum(s.rows for s in manifest.shards)
    summary.instances = len(manifest.sources)
    summary.failures = list(manifest.failures)

