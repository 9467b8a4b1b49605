"""The ``fit-latents`` job: a sweep data set + a trained decoder -> latents shards + manifest.

One latent per non-empty sweep (``kind = "sweep"``), or with ``stacked`` one per vehicle from all
its sweeps stacked (``kind = "stacked"``, DeepSDF+MS; each return keeps its own sensor origin).
Sweeps are streamed vehicle by vehicle, fitted in batches of ``batch`` latents
(:func:`~mvdeepsdf.fitting.optimize.fit_latents`), and written per vehicle, in sweep-folder order,
by :class:`data_manifests.ShardWriter` (atomic shards; a vehicle never spans two shards).

The manifest life cycle (writer lock, resume, config-hash refusal, re-run check, ``complete``) is the
job engine's (:func:`data_manifests.jobs.job_folder`); this module keeps its own loop: batches of
latents fitted in order and one writer.

Everything a latent depends on is in the job config: the sweep set's config hash, the decoder id,
the protocol, the sample config, the seed and the starting latents' hash; batch size, device and
executor are not (results agree to float rounding). The manifest is rewritten atomically after
every shard; re-running an interrupted job keeps the complete, checksummed shards and fits the
rest; a re-run over a complete folder checks every shard's size and sha256 and fits the latents of
the first damaged shard and of the later ones again (nothing when all are intact). The job holds the
output folder's writer lock (:mod:`data_manifests.lock`) while it runs. Every check that can fail (decoder, starting latents and their size, the sweep folder, NaN
points) runs before anything is written. An empty sweep is recorded in the manifest's
``failures`` and skipped.

Executors (:mod:`data_manifests.executor`): ``local`` fits in this process (one worker, the
default); ``local`` with ``workers`` > 1 sends every batch (the same batches) to that many spawned
processes on the CPU, and ``ray`` to Ray tasks (:mod:`mvdeepsdf.fitting.tasks`): each task builds its
samples and fits on one CPU thread, while this process writes the shards in order, so the output is
the in-process output (the same bits with ``--threads 1`` in this process). Worker processes keep
a busy 2-core machine's cores working where two torch threads in one process stall on each other
(latents are independent: no step waits for another batch); the job then holds every sweep of the
job in memory at once (the local pool takes its tasks up front). A batch whose task fails on every
attempt is recorded in ``failures`` (one record per latent) and the others are written.
The sweep folder, the decoder run folder, the starting latents and the output may be ``s3://``
prefixes (:mod:`data_manifests.storage`); Ray tasks get the decoder's weights from this process
(:class:`~mvdeepsdf.fitting.tasks.FitContext`), so they never read the run folder themselves.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from data_manifests import MANIFEST_NAME, DatasetError, Manifest, ShardWriter, latents_kind
from data_manifests.executor import ExecutorConfig, check_executor, open_executor
from data_manifests.jobs import job_folder
from data_manifests.storage import Location, open_storage
from mvdeepsdf import __version__
from mvdeepsdf.data.latents import read_latents
from mvdeepsdf.data.sweeps import SweepReader, Vehicle
from mvdeepsdf.decoder.checkpoint import load_decoder
from mvdeepsdf.fitting.optimize import LatentFit, derive_seed
from mvdeepsdf.fitting.protocols import DEFAULT_PROTOCOL, PROTOCOLS, FitProtocol
from mvdeepsdf.fitting.samples import SampleConfig
from mvdeepsdf.fitting.tasks import FitContext, LatentProblem, fit_batch_task, fit_problems
from mvdeepsdf.runtime.runs import resolve_device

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

    sweeps: Location
    """Sweep data set folder (``pcgen render`` output), or an ``s3://`` prefix."""
    decoder: Location
    """Decoder run folder (holds ``decoder.pt``), or an ``s3://`` prefix."""
    out: Location
    """Output folder for ``latents-*.parquet`` and ``manifest.json``, or an ``s3://`` prefix."""
    protocol: FitProtocol = PROTOCOLS[DEFAULT_PROTOCOL]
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
    init_latents: Location | None = None
    """Latents folder (or ``s3://`` prefix) of the decoder's training codes (starts of
    ``mean``/``candidates`` inits); None: ``<decoder>/latents`` if it exists, else start at zero."""
    max_rows: int = 4096
    """Roll over to a new shard after this many latents (between vehicles)."""
    splits: tuple[str, ...] = ()
    """Fit only the vehicles whose ``split`` is one of these (empty: every vehicle)."""
    overwrite: bool = False
    """Delete the output folder first."""
    executor: ExecutorConfig = ExecutorConfig()
    """Where batches are fitted: ``local`` (this process, ``device``; with ``workers`` > 1 that many spawned
    processes on the CPU, one torch thread each) or ``ray`` (CPU tasks)."""

    def __post_init__(self) -> None:
        if self.batch < 1:
            raise ValueError(f"batch must be >= 1, got {self.batch}")
        if self.max_rows < 1:
            raise ValueError(f"max_rows must be >= 1, got {self.max_rows}")
        if isinstance(self.splits, str):
            raise ValueError(f"splits must be a tuple of split names, not the string {self.splits!r}")


@dataclass
class FitSummary:
    """What the job did; printed by the CLI."""

    out_dir: Path | str
    """The output folder (the ``s3://`` URL for object storage)."""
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
    """The output folder already held this job, complete and checked intact; nothing was done."""
    repaired: list[str] = field(default_factory=list)
    """The output folder held this job complete, damaged since: what was wrong (the latents of the
    damaged shard and of those after it were fitted again)."""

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


def load_training_latents(path: Location, latent_size: int, decoder_id: str) -> TrainingLatents:
    """Read the training codes of a latents folder (or ``s3://`` prefix) and check them against the decoder.

    Raises:
        LatentsError: a missing or unreadable folder, no ``ground_truth`` rows, a latent size
            other than the decoder's, or codes fitted against another decoder.
    """
    try:
        table = read_latents(path)
    except (DatasetError, OSError) as exc:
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
    """One latent to fit, and what became of it."""

    problem: LatentProblem
    source: str = ""
    """The vehicle's mesh source (provenance of a failure record)."""
    fit: LatentFit | None = None
    failure: str | None = None
    """Why fitting it failed (Ray: after every attempt), or None."""

    @property
    def settled(self) -> bool:
        return self.fit is not None or self.failure is not None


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
        problem = LatentProblem(
            vehicle.instance_id, None, pts, origins, derive_seed(config.seed, *key, "samples"), derive_seed(config.seed, *key, "optim")
        )
        return [_Job(problem, vehicle.source)], failures
    jobs = []
    for s in vehicle.sweeps:
        key = (s.instance_id, s.sweep_index)
        problem = LatentProblem(
            s.instance_id, s.sweep_index, s.points, s.sensor_origin,
            derive_seed(config.seed, *key, "samples"), derive_seed(config.seed, *key, "optim"),
        )
        jobs.append(_Job(problem, vehicle.source))
    return jobs, failures


def run_fit_job(config: FitJobConfig, on_progress: Callable[[int, int], None] | None = None, executor: Any = None) -> FitSummary:
    """Fit latents for a sweep folder (see the module docstring); resumes an interrupted run.

    ``on_progress(done, total)`` is called after every latent. ``executor``: an open executor to fit the
    batches in instead of ``config.executor``'s own (e.g. local worker processes that several jobs share,
    so they are spawned once; its tasks fit on the CPU). Returns a :class:`FitSummary`.

    Raises:
        RunError: no usable decoder in ``config.decoder``.
        SweepDataError: a missing or incomplete sweep folder, NaN points (naming the sweep).
        LatentsError: unusable starting latents (e.g. of another latent size).
        FitJobError: the output folder holds a different job.
    """
    t0 = time.perf_counter()
    check_executor(config.executor)
    device = resolve_device(config.device)
    decoder, decoder_id = load_decoder(config.decoder, device)
    dim = decoder.config.latent_size
    protocol = config.protocol

    train: TrainingLatents | None = None
    init = None if config.init_latents is None else open_storage(config.init_latents).location
    if protocol.init != "normal":
        run = open_storage(config.decoder)
        if init is None and run.is_file(f"{DEFAULT_INIT_FOLDER}/{MANIFEST_NAME}"):
            init = run.member(DEFAULT_INIT_FOLDER)
        if init is not None:
            train = load_training_latents(init, dim, decoder_id)
        else:
            log.warning("no training latents (pass --init-latents); %s init starts at zero", protocol.init)
    elif init is not None:
        train = load_training_latents(init, dim, decoder_id)  # checked, unused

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
    if config.splits:  # only when set, so the hashes of jobs over every vehicle are those of before
        job_config["splits"] = sorted(set(config.splits))
    run_on = config.executor if executor is None else executor.config
    remote = executor is not None or run_on.kind != "local" or run_on.workers > 1  # batches fitted as tasks elsewhere
    if remote and run_on.kind == "local" and device.type != "cpu":
        raise ValueError(f"local worker processes fit on the CPU, not on {device}: use one worker (workers=1) with --device {device}")
    with job_folder(config.out, kind, job_config, owner="mvdeepsdf fit-latents",
                    created_by=f"mvdeepsdf {__version__}", overwrite=config.overwrite, error=FitJobError,
                    side_files=False, retry_failures=True, list_strays=False,
                    redo="fitting the latents of shard {shard} and the {after} after it again") as folder:
        summary = FitSummary(out_dir=folder.location, device=_executor_label(run_on) if remote else str(device))
        summary.init = train.source if train is not None else ("normal" if protocol.init == "normal" else "zeros")
        if folder.already_complete:
            summary.already_complete = True
            _fill(summary, folder.manifest)
            summary.seconds = time.perf_counter() - t0
            return summary
        summary.repaired = folder.repaired
        kept = folder.kept
        summary.resumed_latents = sum(s.rows for s in kept)
        if folder.resumed:
            log.info("resuming %s: %d complete shards, %d latents kept", folder.location, len(kept), summary.resumed_latents)
        manifest = folder.manifest

        skip = folder.kept_ids
        if config.splits:
            skip |= {iid for iid, split in scan.split_of.items() if split not in config.splits}
        counts = {iid: c for iid, c in scan.sweeps_per_instance.items() if not config.splits or scan.split_of[iid] in config.splits}
        total = sum(counts.values()) if not config.stacked else sum(1 for c in counts.values() if c)
        done = summary.resumed_latents
        fitted_losses: list[float] = []
        fitted_iters: list[int] = []
        train_latents = None if train is None else train.latents
        open_vehicles: list[tuple[Vehicle, list[_Job]]] = []  # in stream order, awaiting their fits

        def report(_: int = 0, __: object = None) -> None:
            nonlocal done
            done += 1
            if on_progress is not None:
                on_progress(done, total)

        def batches():
            """Batches of ``config.batch`` consecutive latents in stream order (the last may be smaller)."""
            queue: list[_Job] = []
            for vehicle in reader.vehicles(skip=skip):
                jobs, fails = _jobs(vehicle, config)
                for f in fails:
                    log.warning("%s: %s", f["instance_id"], f["reason"])
                manifest.failures.extend(fails)
                open_vehicles.append((vehicle, jobs))
                queue.extend(jobs)
                while len(queue) >= config.batch:
                    yield queue[: config.batch]
                    del queue[: config.batch]
            if queue:
                yield list(queue)

        def settle(jobs: list[_Job], fits: list[LatentFit] | None, failure: str | None = None) -> None:
            for j, f in zip(jobs, fits or [None] * len(jobs)):
                j.fit, j.failure = f, failure
                if f is not None:
                    fitted_losses.append(f.final_loss)
                    fitted_iters.append(f.iterations)
                else:
                    manifest.failures.append({"instance_id": j.problem.instance_id, "source": j.source,
                                              "sweep_index": j.problem.sweep_index, "reason": failure})

        def flush_vehicles(writer: ShardWriter) -> None:
            while open_vehicles and all(j.settled for j in open_vehicles[0][1]):
                vehicle, jobs = open_vehicles.pop(0)
                rows = []
                for j in jobs:
                    if j.fit is None:
                        continue
                    f = j.fit
                    rows.append({
                        "instance_id": j.problem.instance_id, "sweep_index": j.problem.sweep_index, "kind": latent_kind,
                        "latent": f.latent.tolist(), "final_loss": f.final_loss, "iterations": f.iterations,
                        "decoder_id": decoder_id, "protocol": protocol.name,
                    })
                if not rows:
                    continue
                folder.add_source({
                    "instance_id": vehicle.instance_id, "source": vehicle.source, "split": vehicle.split, "latents": len(rows),
                })
                writer.write(rows)

        with contextlib.ExitStack() as stack:
            pool = None if not remote else executor if executor is not None else stack.enter_context(open_executor(config.executor))
            folder.write()
            writer = stack.enter_context(ShardWriter(folder.store, kind, start_index=len(kept),
                                                     max_rows=config.max_rows, on_close=folder.commit))
            if pool is None:  # this process, on config.device, progress after every latent
                for jobs in batches():
                    t = time.perf_counter()
                    fits = fit_problems(decoder, [j.problem for j in jobs], config.samples, protocol,
                                        train_latents=train_latents, device=device, on_done=report)
                    summary.fit_seconds += time.perf_counter() - t
                    settle(jobs, fits)
                    flush_vehicles(writer)
            else:  # worker processes or Ray tasks, the same batches; progress after every batch
                t = time.perf_counter()
                context = FitContext.of(decoder, decoder_id, protocol, config.samples, train_latents)
                for outcome in pool.imap(_fit_task, batches(), shared=context):
                    jobs = outcome.arg  # the driver's own job objects (the task got a copy)
                    if outcome.ok:
                        settle(jobs, outcome.value)
                    else:
                        log.error("a batch of %d latents failed (%d attempt(s)):\n%s", len(jobs),
                                  outcome.failure.attempts, outcome.failure.traceback)
                        settle(jobs, None, outcome.failure.reason)
                    for _ in jobs:
                        report()
                    flush_vehicles(writer)
                summary.fit_seconds = time.perf_counter() - t
            flush_vehicles(writer)

        summary.fitted = len(fitted_losses)
        folder.complete({
            "instances": len(manifest.sources),
            "latents": sum(s.rows for s in manifest.shards),
            "failures": len(manifest.failures),
            "seconds": round(time.perf_counter() - t0, 3),
            "fit_seconds": round(summary.fit_seconds, 3),
            "fitted": summary.fitted,
            "mean_iterations": round(float(np.mean(fitted_iters)), 3) if fitted_iters else 0.0,
        })
        _fill(summary, manifest)
        summary.mean_iterations = float(np.mean(fitted_iters)) if fitted_iters else 0.0
        summary.mean_final_loss = float(np.mean(fitted_losses)) if fitted_losses else 0.0
        summary.seconds = time.perf_counter() - t0
        return summary


def _executor_label(executor: ExecutorConfig) -> str:
    """``ray (cpu)``, or ``local, N processes (cpu)``: where the tasks of a job ran (:attr:`FitSummary.device`)."""
    return "ray (cpu)" if executor.kind == "ray" else f"local, {executor.workers} processes (cpu)"


def _fit_task(context: FitContext, jobs: list[_Job]) -> list[LatentFit]:
    """Executor task: fit the problems of one batch (:func:`~mvdeepsdf.fitting.tasks.fit_batch_task`)."""
    return fit_batch_task(context, [j.problem for j in jobs])


def _fill(summary: FitSummary, manifest: Manifest) -> None:
    summary.latents = sum(s.rows for s in manifest.shards)
    summary.instances = len(manifest.sources)
    summary.failures = list(manifest.failures)

