"""The resumable, sharded job engine: items -> Parquet shards of one kind plus ``manifest.json``.

Two layers, both used by every batch job of the project (``pcgen render``, ``pcgen sdf``,
``pcgen extract``, ``mvdeepsdf fit-latents``):

- :func:`job_folder` / :class:`JobFolder`, the manifest life cycle of one output folder: the
  writer lock (:mod:`data_manifests.lock`) held from before the folder is read until the job is
  done; ``--overwrite``; a manifest of another job (another config hash) refused; a complete folder
  of the same job checked (:func:`~data_manifests.rerun.damaged_shards`) and either left alone or
  redone from its first damaged shard; an interrupted one resumed from its complete, checksummed
  shards (:func:`~data_manifests.manifest.recover_shards`); stray shards without a manifest
  refused; the manifest rewritten atomically (status ``in_progress``) after every shard and marked
  ``complete`` with its totals at the end. A job with its own loop (fit-latents: batches of
  latents, one writer) uses this layer alone.
- :func:`run_instance_job`, a whole job over items with an ``instance_id`` and a ``source``
  (:class:`Item`), given an :class:`InstanceJob` that says how one item becomes one group of rows:

  - Items are processed in instance-id order by an executor (:mod:`data_manifests.executor`:
    this process, ``workers`` local processes, or Ray tasks on a cluster) and written by this
    process in that same order, so shard content and layout depend neither on the number of
    workers nor on the executor; a run may be resumed with another executor.
  - An item that fails with one of the job's ``instance_errors`` is recorded in the manifest with
    its reason and skipped. Under Ray, an unexpected error is retried first.
  - ``out_dir`` may be an ``s3://`` prefix (:mod:`data_manifests.storage`): every shard and
    manifest is one complete object, with the same resume guarantees.
  - A job may return side files of an item (e.g. ``ground_truth/<id>.npy``) with its rows: this
    process writes each atomically through the same storage, before the shard listing the item is
    committed, so tasks never need to see the output folder.
  - With ``shard_instances=K`` (:class:`JobOptions`) the tasks write their own shards instead:
    each task takes K consecutive items (in instance-id order), processes them, writes their side
    files and their one shard (``<kind>-<c>.parquet`` for the c-th group of K) straight to the
    output, and returns only the shard's record; this process assembles the manifest from them, in
    group order. The layout depends on K alone, so every executor and worker count still gives the
    same bytes, and the rows never pass through this process. Every worker must then reach the
    output (an ``s3://`` prefix, or a folder they all mount). A group whose task fails after its
    retries is recorded as failures of its items.

A job whose outputs are files, one per item, named by the item, rather than shards (``mvdeepsdf
mesh``) keeps a record instead of a manifest: :class:`FileRecords` holds its life cycle (the
records of an earlier run, each kept while its ``input_hash`` matches and its file still has the
recorded sha256; a partial record rewritten while the job runs; the final report written last).

Imports only the data layer (no torch, no pcgen): the jobs' processing functions are passed in.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import pyarrow as pa

from .executor import ExecutorConfig, check_executor, open_executor
from .lock import hold_folder_lock
from .manifest import MANIFEST_NAME, STATUS_COMPLETE, Manifest, config_hash, recover_shards
from .rerun import damaged_shards
from .schemas import ShardKind
from .shards import DEFAULT_ROW_GROUP_SIZE, ShardInfo, ShardWriter
from .storage import Location, Storage, open_storage, write_json_atomic

__all__ = [
    "JobError",
    "InstanceError",
    "Item",
    "ProcessFn",
    "InstanceJob",
    "JobOptions",
    "JobSummary",
    "summary_total",
    "JobFolder",
    "job_folder",
    "run_instance_job",
    "sum_int_column",
    "FileRecords",
]

log = logging.getLogger(__name__)


class JobError(RuntimeError):
    """The job cannot start (e.g. the output folder holds a different job)."""


class InstanceError(ValueError):
    """One instance cannot be processed: recorded in the manifest's ``failures`` with this message
    (which names the file and line at fault) and skipped, without a traceback; the job goes on."""


class Item(Protocol):
    """What the engine needs of one item of work (a mesh, a track...); the rest is the job's business.

    Items must be picklable (tasks get them as arguments)."""

    @property
    def instance_id(self) -> str:
        """Key of the item: its rows carry it, the manifest lists it, the order of the job follows it."""

    @property
    def source(self) -> str:
        """Where the item comes from (a file, a URL); named in failure records."""


ProcessFn = Callable[[Any, Any, str], tuple[pa.Table, dict] | tuple[pa.Table, dict, dict[str, bytes]]]
"""``process(item, payload, split) -> (rows of the instance, source record[, side files])``; raises on failure.

The optional side files map a member name relative to the output (``"folder/name.npy"``) to its
complete bytes; :func:`run_instance_job` writes them atomically through the output's storage
before the shard holding the instance (and the manifest listing it) is committed.

Must be a module-level function (worker processes are spawned and receive it by reference)."""


@dataclass(frozen=True)
class InstanceJob:
    """What a per-instance batch job does; :func:`run_instance_job` does the rest."""

    kind: ShardKind
    """Shard kind of every row group written (its schema, name prefix and version)."""
    section: str
    """Key of ``config`` in the manifest's job config, e.g. ``"render"`` or ``"sdf"``."""
    config: dict
    """JSON-ready resolved config of one instance's processing (hashed with the rest of the job)."""
    process: ProcessFn
    """Turns one instance into its rows and source record (module-level, picklable)."""
    payload: Any
    """Passed to ``process`` as is (picklable; usually the frozen config dataclass)."""
    created_by: str = ""
    """Tool and version written into the manifest, e.g. ``"pcgen 0.1.0"``; its first word and
    ``section`` name the holder of the folder's writer lock (``"pcgen render"``)."""
    instance_errors: tuple[type[BaseException], ...] = (InstanceError,)
    """Exceptions of ``process`` that mean the instance cannot be used (recorded, not retried)."""
    expectations: Callable[[list[dict]], dict] = lambda sources: {}
    """Manifest ``expectations`` from the final source records (what validation checks rows against)."""
    totals: Callable[[Path | str, Manifest], dict] = lambda out, manifest: {}
    """Counters of the finished data set beyond ``instances``/``failures``/``seconds`` (e.g. ``points``);
    ``out`` is the output folder (a Path, or the ``s3://`` URL): read shards with :func:`sum_int_column`
    or :func:`data_manifests.storage.open_storage`."""
    row_group_size: int | None = DEFAULT_ROW_GROUP_SIZE
    """Parquet row-group size in rows."""
    summary: type[JobSummary] | None = None
    """The summary class returned (a :class:`JobSummary` subclass naming the job's totals); None: JobSummary."""

    @property
    def owner(self) -> str:
        """Who holds the writer lock while the job runs."""
        program = self.created_by.partition(" ")[0]
        return f"{program} {self.section}" if program else self.section


@dataclass(frozen=True)
class JobOptions:
    """How a job runs and where its shards roll over (the same for every job on the engine)."""

    workers: int = 1
    """Local worker processes (when no ``executor`` is given)."""
    executor: ExecutorConfig | None = None
    """Where instances are processed (default: ``workers`` local processes); give the worker count in it."""
    splits: Mapping[str, str] | None = None
    """Split name of each instance id (default ``"all"``)."""
    max_rows: int = 1200
    """Roll over to a new shard after this many rows (only between instances)."""
    max_bytes: int = 128 * 2**20
    """Roll over to a new shard after this many Arrow bytes (only between instances)."""
    shard_instances: int | None = None
    """Tasks that write their own shards, of this many consecutive instances each (module docstring)."""
    overwrite: bool = False
    """Delete the output folder's contents first."""
    on_progress: Callable[[int, int, str], None] | None = None
    """``on_progress(done, total, instance_id)`` after each instance (each group with ``shard_instances``)."""


@dataclass
class JobSummary:
    """What a job did (all of it, including instances kept from an earlier, interrupted run)."""

    out_dir: Path | str
    """The output folder (the ``s3://`` URL for object storage)."""
    instances: int = 0
    """Instances written."""
    failures: list[dict] = field(default_factory=list)
    """``{"instance_id", "source", "reason"}`` of every instance that failed."""
    seconds: float = 0.0
    """Wall time of this call."""
    resumed_instances: int = 0
    """Instances found complete in shards of an earlier run and not processed again."""
    already_complete: bool = False
    """The folder already held the complete output of the same job, checked intact; nothing was done."""
    repaired: list[str] = field(default_factory=list)
    """The folder held the complete output of the same job, damaged since: what was wrong (the damaged
    shards and those after them were made again)."""
    totals: dict = field(default_factory=dict)
    """The manifest's ``totals``."""
    shards: int = 0
    """Shards in the output."""

    @property
    def done(self) -> int:
        """Instances written (the exit-code rule's done count)."""
        return self.instances

    @property
    def failed(self) -> int:
        """Instances recorded as failures (the exit-code rule's failed count)."""
        return len(self.failures)

    def fill(self, manifest: Manifest) -> None:
        """Take the counts of a finished (or already complete) ``manifest``."""
        self.instances = int(manifest.totals.get("instances", 0))
        self.failures = list(manifest.failures)
        self.totals = dict(manifest.totals)
        self.shards = len(manifest.shards)


def summary_total(key: str, cast: Callable[[Any], Any] = int, doc: str = "") -> property:
    """A read-only property of a :class:`JobSummary` subclass: ``cast(totals[key])`` (``cast(0)`` when absent)."""
    return property(lambda self: cast(self.totals.get(key, 0)), doc=doc)


# -- the manifest life cycle of one output folder --------------------------------------------------
@dataclass
class JobFolder:
    """An output folder held by one job (:func:`job_folder`): what an earlier run left, the manifest being written."""

    store: Storage
    """The output's storage."""
    manifest: Manifest
    """The manifest: of the earlier, intact run when ``already_complete``; else the one being written."""
    kept: list[ShardInfo] = field(default_factory=list)
    """Complete shards of an earlier run, kept (also at the head of ``manifest.shards``)."""
    already_complete: bool = False
    """The folder holds the complete output of this job, checked intact: nothing to do."""
    repaired: list[str] = field(default_factory=list)
    """The folder held this job complete but damaged: the problems (redone from the first damaged shard)."""
    resumed: bool = False
    """The folder held a manifest of this job (interrupted, or complete but damaged): ``kept`` is what stays."""
    pending: list[dict] = field(default_factory=list)
    """Source records of instances written to the open shard, listed when it closes."""

    @property
    def location(self) -> Path | str:
        return self.store.location

    @property
    def kept_ids(self) -> set[str]:
        """Instance ids of the kept shards."""
        return {k for s in self.kept for k in s.keys}

    def write(self) -> None:
        """Write the manifest (atomically)."""
        self.manifest.write(self.store.member(MANIFEST_NAME))

    def add_source(self, source: dict) -> None:
        """The source record of an instance just written to the open shard (listed when it closes)."""
        self.pending.append(source)

    def commit(self, info: ShardInfo) -> None:
        """A shard closed (the :class:`~data_manifests.shards.ShardWriter` ``on_close``): list it and its sources."""
        keys = set(info.keys)
        self.manifest.shards.append(info)
        self.manifest.sources.extend(s for s in self.pending if s["instance_id"] in keys)
        self.pending[:] = [s for s in self.pending if s["instance_id"] not in keys]
        self.write()

    def record(self, shards: list[ShardInfo], sources: list[dict], failures: list[dict]) -> None:
        """Shards written elsewhere (by tasks), their sources and failures, in one manifest write."""
        self.manifest.shards.extend(shards)
        self.manifest.sources.extend(sources)
        self.manifest.failures.extend(failures)
        self.write()

    def complete(self, totals: dict, expectations: dict | None = None) -> None:
        """Mark the manifest complete with its ``totals`` (and ``expectations``) and write it."""
        if expectations is not None:
            self.manifest.expectations = expectations
        self.manifest.status = STATUS_COMPLETE
        self.manifest.totals = totals
        self.write()


@contextlib.contextmanager
def job_folder(
    out_dir: Location,
    kind: ShardKind,
    job_config: dict,
    *,
    owner: str,
    created_by: str,
    overwrite: bool = False,
    error: type[Exception] = JobError,
    side_files: bool = True,
    retry_failures: bool = False,
    list_strays: bool = True,
    redo: str = "redoing shard {shard} and the {after} after it",
) -> Iterator[JobFolder]:
    """Hold ``out_dir`` for a job of ``job_config`` (module docstring) and say what an earlier run left.

    The writer lock is taken (as ``owner``) before anything in the folder is read and held until the
    ``with`` block ends. With ``overwrite`` the folder's contents go first. A manifest of another
    config hash raises ``error``; so do shards without a manifest. A complete manifest of the same
    job whose shards (and, with ``side_files``, the side files its sources list) are intact gives
    ``already_complete``; a damaged one is cut before its first damaged shard (``redo`` is the log
    line, with ``{shard}`` and ``{after}``) and resumed like an interrupted one. Failures of an
    earlier run are kept (their instances are not tried again), or with ``retry_failures`` only
    those of instances in kept shards. The new manifest is not written yet: call
    :meth:`JobFolder.write` once the job can start (e.g. its executor is up).
    """
    store = open_storage(out_dir)
    out = store.location
    manifest_path = store.member(MANIFEST_NAME)
    with hold_folder_lock(store, owner) as lock:  # before anything in the folder is read
        if overwrite and store.exists():
            lock.clear_folder()  # everything but the lock
        store.make()
        chash = config_hash(job_config)
        kept: list[ShardInfo] = []
        sources: list[dict] = []
        failures: list[dict] = []
        repaired: list[str] = []
        resumed = store.is_file(MANIFEST_NAME)
        if resumed:
            old = Manifest.load(manifest_path)
            if old.config_hash != chash:
                raise error(
                    f"{manifest_path} was written by a different job (config hash {old.config_hash[:12]} "
                    f"!= {chash[:12]}); use another --out or pass --overwrite"
                )
            if old.is_complete:
                damage = damaged_shards(store, old, side_files=side_files)  # a complete folder may have been damaged since
                if damage.ok:
                    yield JobFolder(store, old, kept=list(old.shards), already_complete=True)
                    return
                for problem in damage.problems:
                    log.warning("%s is complete but damaged: %s", out, problem)
                log.warning("%s: " + redo.format(shard=old.shards[damage.first].path,
                                                 after=len(old.shards) - damage.first - 1), out)
                repaired = list(damage.problems)
                old = dataclasses.replace(old, shards=old.shards[: damage.first])
            elif side_files:  # recover_shards checks the shards; a kept shard's instances need their side files too
                damage = damaged_shards(store, old, shard_files=False)
                for problem in damage.problems:
                    log.warning("resuming %s: %s", out, problem)
                if damage.first is not None:
                    old = dataclasses.replace(old, shards=old.shards[: damage.first])
            kept = recover_shards(store, old)
            done = {k for s in kept for k in s.keys}
            sources = [s for s in old.sources if s["instance_id"] in done]
            failures = [f for f in old.failures if f["instance_id"] in done] if retry_failures else list(old.failures)
        else:
            # Nothing else may be in the way: stray shards from an unknown job would be mistaken.
            strays = store.list("*.parquet")
            if strays:
                listing = f" ({strays[:3]}...)" if list_strays else ""
                raise error(f"{out} holds shards but no {MANIFEST_NAME}{listing}; use another --out or --overwrite")
        manifest = Manifest.for_kind(
            kind, created_by=created_by, config=job_config, config_hash=chash,
            sources=sources, shards=list(kept), failures=failures,
        )
        yield JobFolder(store, manifest, kept=kept, repaired=repaired, resumed=resumed)


# -- the instance job ------------------------------------------------------------------------------
def _run_one(
    shared: tuple[ProcessFn, Any, tuple[type[BaseException], ...]], task: tuple[Item, str]
) -> tuple[str, pa.Table | None, dict | None, dict | None, dict[str, bytes]]:
    """One instance as an executor task: (instance id, table or None, source record, failure or None,
    side files).

    One of the job's ``instance_errors`` (the instance cannot be used; trying again will not help)
    comes back as a failure record; any other exception propagates to the executor, which retries
    it under Ray and reports it as a :class:`~data_manifests.executor.TaskFailure`.
    """
    process, payload, errors = shared
    item, split = task
    try:
        result = process(item, payload, split)
    except errors as exc:
        return item.instance_id, None, None, {"instance_id": item.instance_id, "source": item.source, "reason": str(exc)}, {}
    table, source, *rest = result
    return item.instance_id, table, source, None, (rest[0] if rest else {})


def _run_group(
    shared: tuple[ProcessFn, Any, tuple[type[BaseException], ...], ShardKind, int | None, Location],
    task: tuple[int, list[tuple[Item, str]]],
) -> tuple[list[ShardInfo], list[dict], list[dict]]:
    """One group of instances as an executor task that writes its own shard (``shard_instances``).

    Processes every instance as :func:`_run_one` does, writes the side files and then the group's
    shard (index ``c``, all its rows) through the output's storage, and returns (the shard's record
    (none when no instance gave rows), the source records, the failure records).
    """
    process, payload, errors, kind, row_group_size, out = shared
    index, tasks = task
    store = open_storage(out)
    sources: list[dict] = []
    failures: list[dict] = []
    infos: list[ShardInfo] = []
    with ShardWriter(store, kind, start_index=index, max_rows=2**62, max_bytes=2**62, row_group_size=row_group_size,
                     on_close=infos.append) as writer:
        for item_split in tasks:
            _, table, source, failure, files = _run_one((process, payload, errors), item_split)
            if failure is not None:
                failures.append(failure)
                continue
            for name, data in files.items():
                store.write_atomic(name, data)  # a local folder is made as needed
            sources.append(source)
            writer.write(table)
    return infos, sources, failures


def run_instance_job(
    items: list[Item],
    job: InstanceJob,
    out_dir: Location,
    options: JobOptions | None = None,
    *,
    job_extra: dict | None = None,
    **option_fields: Any,
) -> JobSummary:
    """Process ``items`` into shards of ``job.kind`` under ``out_dir``; resumes an interrupted run.

    ``out_dir`` is a folder or an ``s3://`` prefix. ``options`` (or its fields as keywords, which
    replace those of ``options``) say how the job runs (:class:`JobOptions`). ``items`` are any
    picklable objects with ``instance_id`` and ``source`` attributes (:class:`Item`).
    ``job_extra`` is merged into the hashed job config. Returns ``job.summary`` (a
    :class:`JobSummary`). Raises :class:`JobError` when the job cannot start.
    """
    options = dataclasses.replace(options or JobOptions(), **option_fields)
    shard_instances = options.shard_instances
    if shard_instances is not None and shard_instances < 1:
        raise ValueError(f"shard_instances must be >= 1, got {shard_instances}")
    start = time.perf_counter()
    executor = options.executor
    if executor is None:
        executor = ExecutorConfig(workers=options.workers)
    elif options.workers != 1:
        raise ValueError("give the worker count in the executor (ExecutorConfig.workers), not in workers")
    check_executor(executor)
    items = sorted(items, key=lambda it: it.instance_id)
    ids = [it.instance_id for it in items]
    if len(set(ids)) != len(ids):
        dupes = sorted({i for i in ids if ids.count(i) > 1})
        raise JobError(f"duplicate instance ids: {dupes[:5]}")
    splits = dict(options.splits or {})
    job_config = {
        job.section: job.config,
        "instances": ids,
        "sources": [it.source for it in items],
        "splits": {i: splits.get(i, "all") for i in ids},
        "max_rows": options.max_rows,
        "max_bytes": options.max_bytes,
        **({"shard_instances": shard_instances} if shard_instances else {}),  # absent: the hashes of before
        **(job_extra or {}),
    }
    summary = (job.summary or JobSummary)(out_dir=open_storage(out_dir).location)
    with job_folder(out_dir, job.kind, job_config, owner=job.owner, created_by=job.created_by,
                    overwrite=options.overwrite) as folder:
        if folder.already_complete:
            summary.already_complete = True
            summary.fill(folder.manifest)
            summary.seconds = time.perf_counter() - start
            return summary
        summary.repaired = folder.repaired
        kept_ids = folder.kept_ids
        summary.resumed_instances = len(kept_ids)
        if folder.resumed:
            log.info("resuming %s: %d complete shards, %d instances kept", folder.location, len(folder.kept), len(kept_ids))
        skip = kept_ids | {f["instance_id"] for f in folder.manifest.failures}
        todo = [it for it in items if it.instance_id not in skip]
        if shard_instances:
            _run_groups(items, skip, job, folder, executor, shard_instances, splits, options.on_progress)
        else:
            _run_items(items, todo, job, folder, executor, options, splits)
        folder.complete(
            {
                "instances": len(folder.manifest.sources),
                **job.totals(folder.location, folder.manifest),
                "failures": len(folder.manifest.failures),
                "seconds": round(time.perf_counter() - start, 3),
            },
            expectations=job.expectations(list(folder.manifest.sources)),
        )
        summary.fill(folder.manifest)
        summary.seconds = time.perf_counter() - start
        return summary


def _run_items(
    items: list[Item], todo: list[Item], job: InstanceJob, folder: JobFolder, executor: ExecutorConfig,
    options: JobOptions, splits: dict[str, str],
) -> None:
    """The loop of one task per instance: rows come back here and one writer rolls shards over."""
    store, manifest = folder.store, folder.manifest
    tasks = [(it, splits.get(it.instance_id, "all")) for it in todo]
    done_count = len(items) - len(todo)
    with contextlib.ExitStack() as stack:
        pool = stack.enter_context(open_executor(executor))  # a cluster that cannot be reached fails here
        folder.write()
        writer = stack.enter_context(ShardWriter(
            store,
            job.kind,
            start_index=len(folder.kept),
            max_rows=options.max_rows,
            max_bytes=options.max_bytes,
            on_close=folder.commit,
            row_group_size=job.row_group_size,
        ))
        for outcome in pool.imap(_run_one, tasks, shared=(job.process, job.payload, job.instance_errors)):
            files: dict[str, bytes] = {}
            if outcome.ok:
                iid, table, source, failure, files = outcome.value
            else:
                item, table, source = outcome.arg[0], None, None
                iid, task_failure = item.instance_id, outcome.failure
                log.error("processing %s failed (%d attempt(s)):\n%s", iid, task_failure.attempts, task_failure.traceback)
                failure = {"instance_id": iid, "source": item.source, "reason": task_failure.reason}
            if failure is not None:
                log.warning("skipping %s: %s", iid, failure["reason"])
                manifest.failures.append(failure)
            else:
                for name, data in files.items():  # before writer.write, which may commit the shard
                    store.write_atomic(name, data)  # a local folder is made as needed
                folder.add_source(source)
                writer.write(table)
            done_count += 1
            if options.on_progress is not None:
                options.on_progress(done_count, len(items), iid)


def _run_groups(
    items: list[Item], skip: set[str], job: InstanceJob, folder: JobFolder, executor: ExecutorConfig, size: int,
    splits: dict[str, str], on_progress: Callable[[int, int, str], None] | None,
) -> None:
    """The ``shard_instances`` loop: groups of ``size`` instances, each a task writing its own shard.

    A group is recorded (its shard, sources and failures) in one manifest write, so a resumed job
    finds every group complete or absent; ``skip`` (instances of kept shards and recorded failures)
    leaves out the groups already done. A group's instances in ``skip`` are not processed again.
    """
    groups = [items[i : i + size] for i in range(0, len(items), size)]
    tasks = [
        (c, [(it, splits.get(it.instance_id, "all")) for it in group if it.instance_id not in skip])
        for c, group in enumerate(groups)
    ]
    tasks = [t for t in tasks if t[1]]
    done_count = len(items) - sum(len(t[1]) for t in tasks)
    with open_executor(executor) as pool:
        folder.write()
        shared = (job.process, job.payload, job.instance_errors, job.kind, job.row_group_size, folder.store.location)
        for outcome in pool.imap(_run_group, tasks, shared=shared):
            _, group = outcome.arg
            if outcome.ok:
                infos, sources, failures = outcome.value
            else:
                log.error("a group of %d instances failed (%d attempt(s)):\n%s", len(group), outcome.failure.attempts,
                          outcome.failure.traceback)
                infos, sources = [], []
                failures = [{"instance_id": it.instance_id, "source": it.source, "reason": outcome.failure.reason}
                            for it, _ in group]
            for f in failures:
                log.warning("skipping %s: %s", f["instance_id"], f["reason"])
            folder.record(infos, sources, failures)
            done_count += len(group)
            if on_progress is not None:
                on_progress(done_count, len(items), group[-1][0].instance_id)


def sum_int_column(out: Location, manifest: Manifest, column: str) -> int:
    """Sum of an integer column over every shard listed in ``manifest`` (read one column at a time).

    ``out`` is the output folder or ``s3://`` prefix the shards lie in."""
    from .arrow_arrays import integer_sum

    store = open_storage(out)
    total = 0
    for s in manifest.shards:
        # ParquetFile.read, not pq.read_table (which loads pyarrow.dataset), and integer_sum, not to_numpy (pandas)
        total += integer_sum(store.parquet_file(s.path).read(columns=[column]).column(column))
    return total


# -- jobs whose outputs are files ------------------------------------------------------------------
@dataclass
class FileRecords:
    """The record of a job that writes one file per item (not shards), and what an earlier run left.

    Each record is a dict with ``input_hash`` (of everything its file depends on), ``file`` (the
    member name, or None when the item gave no file) and ``sha256`` (of the file as written; empty
    in records of older versions). ``report`` is written last, when the job is done; ``partial``
    lists the records done so far while it runs (and is removed once ``report`` is written).
    """

    store: Storage
    """The output folder."""
    report: str
    """Member name of the final record (e.g. ``meshing.json``)."""
    partial: str
    """Member name of the record of a run still going (e.g. ``meshing.partial.json``)."""
    key: str
    """Key of the list of records in both files (e.g. ``"meshes"``)."""
    verb: str
    """What the job does to an item, for the log (``"meshing"``: "meshing it again")."""

    def earlier(self, parse: Callable[[dict], Any] = dict) -> list[Any]:
        """The records (with an ``input_hash``) of an earlier run, each through ``parse``: ``report``, else
        ``partial``; [] when unreadable (or ``parse`` raises a ``TypeError``)."""
        for name in (self.report, self.partial):
            if not self.store.is_file(name):
                continue
            try:
                data = json.loads(self.store.read_text(name))
                return [parse(r) for r in data[self.key] if r.get("input_hash")]
            except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
                log.warning("%s: unreadable record of an earlier job (%s); %s every row again", self.store.member(name),
                            exc, self.verb)
                return []
        return []

    def intact(self, record: dict) -> bool:
        """Whether an earlier record's file is there with the bytes it recorded (any bytes for old records)."""
        name = record["file"]
        if not self.store.is_file(name):
            log.warning("%s: listed in an earlier record but missing; %s it again", self.store.member(name), self.verb)
            return False
        if record.get("sha256") and self.store.sha256(name) != record["sha256"]:
            log.warning("%s: damaged (its sha256 does not match the earlier record); %s it again",
                        self.store.member(name), self.verb)
            return False
        return True

    def save_partial(self, created_by: str, records: list[dict]) -> None:
        """Rewrite the partial record (atomically) with ``records``."""
        write_json_atomic(self.store.member(self.partial), {"created_by": created_by, "status": "in_progress", self.key: records})

    def finish(self, report: dict) -> None:
        """Write the final record (atomically), then remove the partial one."""
        write_json_atomic(self.store.member(self.report), report)
        self.store.remove(self.partial)
