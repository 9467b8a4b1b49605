"""Meshing latent codes: one mesh file per row of a latents shard (``mvdeepsdf mesh``).

Input: a latents Parquet shard (:func:`data_manifests.schemas.latents_kind`) or a latents folder
(``manifest.json`` + shards, read by :func:`mvdeepsdf.data.latents.read_latents`), and a decoder
run folder (:func:`mvdeepsdf.decoder.checkpoint.load_decoder`). The latent size must match the decoder's (an
error otherwise); a row whose ``decoder_id`` differs from the decoder's is meshed with a warning.
Every input and the output may be a local folder (file) or an ``s3://`` prefix (object)
(:mod:`data_manifests.storage`).

Output, in ``out_dir``: ``<instance_id>.<fmt>`` for a whole-vehicle code (``sweep_index`` null),
``<instance_id>_sweep<k>.<fmt>`` for the code of sweep k, each written atomically, and
``meshing.json`` (written last, atomically): the resolved config, the decoder and its id, the
input, and per mesh its file, evaluations, seconds, vertex / face / component counts, or why it is
empty. A row with no surface on the grid writes no mesh file and is listed with its reason.

Resume: every record carries ``input_hash``, the hash of everything its mesh depends on (decoder
id, meshing settings, dense, format, the row's key and latent; not the device or the decoder
chunk). While the job runs, ``meshing.partial.json`` lists the records done so far (rewritten
atomically after each mesh, or after every 1 % of them in a job of more than 100, and removed once
``meshing.json`` is written; a mesh made but not yet recorded is simply made again). A later job over the same
folder keeps (``kept``) every row whose record from ``meshing.json`` or ``meshing.partial.json``
has the same ``input_hash`` and whose mesh file is still there with the sha256 its record holds,
and meshes the others (a damaged or missing mesh of a complete folder is made again); a record of
a file this job re-makes is dropped before the file is touched, so a record never describes a file
that another job has since rewritten.
The job holds the output folder's writer lock (:mod:`data_manifests.lock`) while it runs.
:func:`seed_meshes` copies meshes and their records from one finished job's folder into another, as
an earlier job's records there: a job into that folder keeps those whose inputs it shares (the
studies mesh the per-sweep codes of their 3- and 6-sweep settings once, in the 9-sweep setting).

Why this is not a sharded job on :func:`data_manifests.jobs.run_instance_job`: its outputs are
mesh files named by their rows, which other tools open one by one, not shards listed in a manifest;
each mesh is kept or made again on its own (by its ``input_hash`` and sha256), where a sharded job
redoes everything from its first damaged shard; and ``meshing.json`` is the documented record the
evaluation reads. It shares the engine's writer lock and its record life cycle for file outputs
(:class:`data_manifests.jobs.FileRecords`: the earlier records, the intact check, the partial
record, the final report).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import PurePosixPath
from typing import Any

import numpy as np

from data_manifests.jobs import FileRecords
from data_manifests.lock import hold_folder_lock
from data_manifests.manifest import config_hash
from data_manifests.schemas import KIND_KEY, LATENT_KINDS
from data_manifests.storage import Location, StorageError, is_file_location, open_storage, read_table

from mvdeepsdf.decoder.checkpoint import load_decoder
from mvdeepsdf.meshing.extract import MESH_FORMATS, MeshingConfig, decoder_sdf, extract_mesh, extract_mesh_dense, write_mesh
from mvdeepsdf.runtime.runs import resolve_device

__all__ = [
    "MeshJobError", "MeshJobConfig", "LatentRow", "MeshRecord", "REPORT_NAME", "PARTIAL_NAME",
    "read_latent_rows", "mesh_file_name", "mesh_latents", "open_mesh_workers", "seed_meshes",
]

log = logging.getLogger(__name__)

REPORT_NAME = "meshing.json"
"""The job's record, written beside the meshes."""
PARTIAL_NAME = "meshing.partial.json"
"""The records of a job still running (or interrupted): what a resumed job may keep."""
_PARTIAL_SAVES = 100
"""About how often a job rewrites its partial record (after every mesh when it makes fewer)."""


class MeshJobError(ValueError):
    """The inputs of a meshing job do not fit together; the message names the file."""


@dataclass(frozen=True)
class MeshJobConfig:
    """A meshing job: how to mesh, what to write, which rows."""

    meshing: MeshingConfig = field(default_factory=MeshingConfig)
    """Grid, level and band settings."""
    file_format: str = "ply"
    """``ply`` (binary) or ``obj``."""
    dense: bool = False
    """Evaluate the whole grid (the slow reference) instead of coarse-to-fine."""
    instances: tuple[str, ...] = ()
    """Mesh only these instance ids (empty: all rows)."""
    kinds: tuple[str, ...] = ()
    """Mesh only rows of these latent kinds (empty: all)."""
    device: str = "auto"
    """``auto``, ``cpu`` or ``cuda[:i]``."""
    decoder_chunk: int = 65536
    """Points per decoder call."""
    workers: int = 1
    """Processes making the meshes on the CPU, one torch thread each (the same meshes as this process with
    one thread); 1: this process. Not part of any mesh's ``input_hash``."""

    def __post_init__(self) -> None:
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")
        if self.file_format not in MESH_FORMATS:
            raise ValueError(f"file_format must be one of {MESH_FORMATS}, got {self.file_format!r}")
        bad = sorted(set(self.kinds) - set(LATENT_KINDS))
        if bad:
            raise ValueError(f"unknown latent kind(s) {bad}; kinds: {LATENT_KINDS}")

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["instances"], d["kinds"] = list(self.instances), list(self.kinds)
        return d


@dataclass(frozen=True, eq=False)
class LatentRow:
    """One latent code to mesh."""

    instance_id: str
    """The vehicle."""
    sweep_index: int | None
    """The sweep the code was fitted to; None for a whole-vehicle code."""
    kind: str
    """One of :data:`~data_manifests.schemas.LATENT_KINDS`."""
    latent: np.ndarray
    """(D,) float32 code."""
    decoder_id: str
    """Id of the decoder the code was fitted against."""


@dataclass(frozen=True)
class MeshRecord:
    """What the job did with one row."""

    instance_id: str
    """The vehicle."""
    sweep_index: int | None
    """The sweep, or None."""
    kind: str
    """Latent kind."""
    file: str | None
    """Mesh file name in the output folder; None when no surface was found."""
    evaluations: int
    """Decoder evaluations used."""
    seconds: float
    """Wall time of the extraction."""
    vertices: int
    """Vertex count (0 when empty)."""
    faces: int
    """Face count (0 when empty)."""
    components: int
    """Connected components of the mesh."""
    message: str = ""
    """Why no mesh was written; empty otherwise."""
    input_hash: str = ""
    """Hash of everything the mesh depends on (module docstring); a resumed job keeps a mesh whose hash matches."""
    kept: bool = False
    """The mesh (or its absence) was kept from an earlier job with the same ``input_hash``, not made again."""
    sha256: str = ""
    """sha256 of the mesh file as written (empty when there is none, or in records of older versions); a
    later job keeps the file only while it still has these bytes."""


def read_latent_rows(path: Location) -> list[LatentRow]:
    """Rows of a latents shard file or of a latents folder (``manifest.json`` + shards); either a
    local path or an ``s3://`` URL.

    Raises:
        MeshJobError: the path is missing, not a latents shard / folder, or unreadable.
    """
    import pyarrow as pa

    from data_manifests.opener import DatasetError

    from mvdeepsdf.data.latents import read_latents

    p = path
    try:
        folder = open_storage(path)
        p = folder.location
        is_file = is_file_location(p)
        is_folder = not is_file and folder.exists()
    except StorageError as exc:
        raise MeshJobError(f"{p}: {exc}") from None
    if is_folder:
        try:
            t = read_latents(p)
        except (DatasetError, StorageError) as exc:
            raise MeshJobError(str(exc)) from None
        return [
            LatentRow(iid, None if s < 0 else int(s), k, z, d)
            for iid, s, k, z, d in zip(t.instance_ids, t.sweep_index, t.kind, t.latents, t.decoder_ids)
        ]
    if not is_file:
        raise MeshJobError(f"{p}: no such latents shard or folder")
    try:
        table = read_table(p)
    except (OSError, pa.ArrowException) as exc:
        raise MeshJobError(f"{p}: not readable Parquet: {exc}") from None
    kind = (table.schema.metadata or {}).get(KIND_KEY)
    if kind != b"latents":
        raise MeshJobError(f"{p}: file metadata says kind {kind!r}, expected b'latents'")
    lat_type = table.schema.field("latent").type if "latent" in table.schema.names else None
    if not (isinstance(lat_type, pa.FixedSizeListType) and pa.types.is_float32(lat_type.value_type)):
        raise MeshJobError(f"{p}: column 'latent' is {lat_type}, expected fixed_size_list<float32, D>")
    dim = lat_type.list_size
    latents = table.column("latent").combine_chunks().flatten().to_numpy().reshape(-1, dim).astype(np.float32)
    cols = {name: table.column(name).to_pylist() for name in ("instance_id", "sweep_index", "kind", "decoder_id")}
    return [
        LatentRow(str(iid), None if s is None else int(s), str(k), latents[i], str(d))
        for i, (iid, s, k, d) in enumerate(zip(cols["instance_id"], cols["sweep_index"], cols["kind"], cols["decoder_id"]))
    ]


def mesh_file_name(row: LatentRow, file_format: str) -> str:
    """``<instance_id>.<fmt>``, or ``<instance_id>_sweep<k>.<fmt>`` for a per-sweep code.

    Instance ids may hold ``/`` (sub-folders); absolute ids and ``..`` parts are refused.
    """
    pure = PurePosixPath(row.instance_id)
    if not row.instance_id or pure.is_absolute() or ".." in pure.parts or "\\" in row.instance_id:
        raise MeshJobError(f"instance id {row.instance_id!r} cannot name a file inside the output folder")
    stem = row.instance_id if row.sweep_index is None else f"{row.instance_id}_sweep{row.sweep_index}"
    return f"{stem}.{file_format}"


def _input_hash(row: LatentRow, decoder_id: str, config: MeshJobConfig) -> str:
    """Hash of everything the mesh of ``row`` depends on (not the device or the decoder chunk)."""
    latent = np.ascontiguousarray(row.latent, dtype=np.float32)
    return config_hash({
        "decoder_id": decoder_id, "meshing": config.meshing.to_dict(), "dense": config.dense,
        "file_format": config.file_format, "instance_id": row.instance_id, "sweep_index": row.sweep_index,
        "kind": row.kind, "latent_size": int(latent.size), "latent_sha256": hashlib.sha256(latent.tobytes()).hexdigest(),
    })


def _made_elsewhere(stack: contextlib.ExitStack, executor: Any, config: MeshJobConfig, decoder: Any, decoder_id: str,
                    rows: list[LatentRow]):
    """The meshes of ``rows``, in order, as executor outcomes from worker processes; None: make them here."""
    if executor is None and config.workers > 1 and len(rows) > 1:
        executor = stack.enter_context(open_mesh_workers(config.workers))
    if executor is None:
        return None
    from mvdeepsdf.decoder.network import decoder_arrays

    context = _MeshContext(decoder.config.to_dict(), decoder_arrays(decoder), decoder_id, config.meshing, config.dense, config.decoder_chunk)
    return iter(executor.imap(_mesh_task, [np.asarray(r.latent, dtype=np.float32) for r in rows], shared=context))


def _earlier_records(records: FileRecords) -> list[MeshRecord]:
    """The records of an earlier job in the folder: ``meshing.json``, else ``meshing.partial.json``."""
    names = {f.name for f in dataclasses.fields(MeshRecord)}
    return records.earlier(lambda r: MeshRecord(**{k: v for k, v in r.items() if k in names}))


@dataclass(frozen=True)
class _MeshContext:
    """What every meshing task in a worker process needs besides its latent (sent with each task)."""

    decoder_config: dict
    decoder_state: dict[str, np.ndarray]
    decoder_id: str
    meshing: MeshingConfig
    dense: bool
    decoder_chunk: int




def _mesh_task(context: _MeshContext, latent: np.ndarray):
    """Executor task: one mesh, on the CPU with one torch thread (the process's setting put back after)."""
    import torch

    from mvdeepsdf.decoder.network import process_decoder

    decoder = process_decoder(context.decoder_id, context.decoder_config, context.decoder_state)
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        extract = extract_mesh_dense if context.dense else extract_mesh
        return extract(decoder_sdf(decoder, latent, chunk_size=context.decoder_chunk), context.meshing)
    finally:
        torch.set_num_threads(before)


def open_mesh_workers(workers: int):
    """An executor of ``workers`` spawned processes that several :func:`mesh_latents` jobs can share
    (``executor=``; a context manager), or None for ``workers`` <= 1 (this process)."""
    from data_manifests.executor import ExecutorConfig, open_executor

    return open_executor(ExecutorConfig(workers=workers)) if workers > 1 else None


def mesh_latents(
    latents: Location,
    decoder_run: Location,
    out_dir: Location,
    config: MeshJobConfig | None = None,
    progress: Callable[[int, int, str], None] | None = None,
    executor: Any = None,
) -> list[MeshRecord]:
    """Mesh every selected row of ``latents`` with the decoder of ``decoder_run`` into ``out_dir``;
    keeps the complete meshes of an earlier job with the same inputs (module docstring).

    Args:
        latents: a latents shard file or folder, or its ``s3://`` URL.
        decoder_run: a decoder run folder (``decoder.pt``) or ``s3://`` prefix.
        out_dir: where the meshes and ``meshing.json`` go (created): a folder or an ``s3://`` prefix.
        config: the job; defaults to :class:`MeshJobConfig`'s.
        progress: called as ``progress(done, total, file_name)`` after each row.
        executor: an open executor of worker processes (:func:`open_mesh_workers`) to make the meshes in,
            shared with other jobs; None: ``config.workers`` processes of this job's own (or this process).
            Either way this process writes every file and record, in row order.

    Returns:
        One :class:`MeshRecord` per meshed row, in input order (``kept`` for those kept).

    Raises:
        MeshJobError: no rows selected, a latent size that does not match the decoder, or two
            rows that would write the same file.
    """
    config = config or MeshJobConfig()
    rows = read_latent_rows(latents)
    if config.instances:
        missing = sorted(set(config.instances) - {r.instance_id for r in rows})
        if missing:
            raise MeshJobError(f"{latents}: no row for instance(s) {missing}")
        rows = [r for r in rows if r.instance_id in config.instances]
    if config.kinds:
        rows = [r for r in rows if r.kind in config.kinds]
    if not rows:
        raise MeshJobError(f"{latents}: no latent rows to mesh (after the instance / kind filters)")

    device = resolve_device(config.device)
    if (executor is not None or config.workers > 1) and device.type != "cpu":
        raise MeshJobError(f"worker processes mesh on the CPU, not on {device}: use one worker (workers=1) with device {device}")
    decoder, decoder_id = load_decoder(decoder_run, device=device)
    dim = decoder.config.latent_size
    sizes = sorted({len(r.latent) for r in rows})
    if sizes != [dim]:
        raise MeshJobError(
            f"{latents}: latents have {sizes[0] if len(sizes) == 1 else sizes} values, but the decoder in "
            f"{decoder_run} expects latent_size {dim}: these codes were fitted against another decoder"
        )
    others = sorted({r.decoder_id for r in rows} - {decoder_id})
    if others:
        log.warning(
            "%d of %d rows were fitted against decoder(s) %s, not this decoder (%s): the meshes may be meaningless",
            sum(r.decoder_id != decoder_id for r in rows), len(rows), ", ".join(others), decoder_id,
        )

    names = [mesh_file_name(r, config.file_format) for r in rows]
    seen: dict[str, LatentRow] = {}
    for name, r in zip(names, rows):
        if name in seen:
            raise MeshJobError(
                f"{latents}: two rows would write {name} (kinds {seen[name].kind!r} and {r.kind!r}); "
                f"select one kind (--kind)"
            )
        seen[name] = r

    store = open_storage(out_dir)
    out = store.location
    with hold_folder_lock(store, "mvdeepsdf mesh"):  # before the earlier records are read
        store.make()
        hashes = [_input_hash(r, decoder_id, config) for r in rows]
        records_io = FileRecords(store, report=REPORT_NAME, partial=PARTIAL_NAME, key="meshes", verb="meshing")
        earlier = {rec.input_hash: rec for rec in _earlier_records(records_io)}
        keep = {
            h: dataclasses.replace(earlier[h], kept=True) for name, h in zip(names, hashes)
            if h in earlier and (earlier[h].file is None
                                 or (earlier[h].file == name and records_io.intact(dataclasses.asdict(earlier[h]))))
        }
        remake = {name for name, h in zip(names, hashes) if h not in keep}
        # Records stay valid unless their file is about to be rewritten; the partial record is written
        # before the old report goes and before any mesh file is touched.
        done = {h: rec for h, rec in earlier.items() if rec.file not in remake} | keep

        def save_partial() -> None:
            records_io.save_partial("mvdeepsdf mesh", [dataclasses.asdict(rec) for rec in done.values()])

        if keep:
            log.info("%s: keeping %d of %d meshes from an earlier job with the same inputs", out, len(keep), len(rows))
        save_partial()
        save_every = max(1, len(remake) // _PARTIAL_SAVES)  # the record is O(meshes): rewrite it ~100 times, not per mesh
        unsaved = 0
        store.remove(REPORT_NAME)
        extract = extract_mesh_dense if config.dense else extract_mesh
        records: list[MeshRecord] = []
        t0 = time.perf_counter()
        with contextlib.ExitStack() as stack:
            made = _made_elsewhere(stack, executor, config, decoder, decoder_id, [r for r, h in zip(rows, hashes) if h not in keep])
            for n_done, (name, r, h) in enumerate(zip(names, rows, hashes), start=1):
                if h in keep:
                    records.append(keep[h])
                    if progress is not None:
                        progress(n_done, len(rows), name)
                    continue
                if made is None:
                    result = extract(decoder_sdf(decoder, r.latent, chunk_size=config.decoder_chunk), config.meshing)
                else:
                    outcome = next(made)
                    if not outcome.ok:
                        raise RuntimeError(f"meshing {name} in a worker process failed: {outcome.failure.traceback or outcome.failure.reason}")
                    result = outcome.value
                if result.is_empty:
                    log.warning("%s: %s", name, result.message)
                else:
                    write_mesh(store.member(name), result.vertices, result.faces, config.file_format)
                    digest = store.sha256(name)  # what a later job checks before keeping the file
                records.append(
                    MeshRecord(
                        instance_id=r.instance_id,
                        sweep_index=r.sweep_index,
                        kind=r.kind,
                        file=None if result.is_empty else name,
                        evaluations=result.evaluations,
                        seconds=round(result.seconds, 4),
                        vertices=len(result.vertices),
                        faces=len(result.faces),
                        components=result.num_components(),
                        message=result.message,
                        input_hash=h,
                        sha256="" if result.is_empty else digest,
                    )
                )
                done[h] = records[-1]
                unsaved += 1
                if unsaved >= save_every:
                    save_partial()
                    unsaved = 0
                if progress is not None:
                    progress(n_done, len(rows), name)

        report = {
            "created_by": "mvdeepsdf mesh",
            "config": config.to_dict(),
            "latents": str(latents),
            "decoder_run": str(decoder_run),
            "decoder_id": decoder_id,
            "device": str(device),
            "seconds": round(time.perf_counter() - t0, 3),
            "meshes": [dataclasses.asdict(rec) for rec in records],
        }
        records_io.finish(report)
        log.info("meshed %d rows into %s (%d without a surface)", len(records), out, sum(rec.file is None for rec in records))
        return records


def seed_meshes(src: Location, dst: Location, select: Callable[[MeshRecord], bool]) -> int:
    """Copy the meshes of the finished meshing job in ``src`` that ``select`` picks into ``dst``, with their
    records, as the records of an earlier job there (``meshing.partial.json``).

    A :func:`mesh_latents` job into ``dst`` then keeps every copied mesh whose ``input_hash`` it shares (the
    same decoder, meshing settings, file format, row key and latent bits) instead of meshing it again, and
    meshes the other rows: the folder ends with the mesh files a job meshing every row writes, byte for
    byte; its ``meshing.json`` differs only in the ``kept`` flags and the timings. Records of an earlier job
    in ``dst`` stay valid unless their file is overwritten here.

    Returns:
        The number of records copied (a row without a surface has a record and no file).

    Raises:
        MeshJobError: ``src`` holds no finished meshing job, or a mesh file there no longer has the bytes
            its record holds.
    """
    source = open_storage(src)
    if not source.is_file(REPORT_NAME):
        raise MeshJobError(f"{source.member(REPORT_NAME)}: no finished meshing job to copy meshes from")
    chosen = [r for r in _earlier_records(FileRecords(source, report=REPORT_NAME, partial=PARTIAL_NAME, key="meshes",
                                                      verb="meshing")) if select(r)]
    store = open_storage(dst)
    with hold_folder_lock(store, "mvdeepsdf mesh"):
        store.make()
        records_io = FileRecords(store, report=REPORT_NAME, partial=PARTIAL_NAME, key="meshes", verb="meshing")
        written = {r.file for r in chosen if r.file is not None}
        earlier = [r for r in _earlier_records(records_io) if r.file is None or r.file not in written]
        copied = {r.input_hash: dataclasses.replace(r, kept=False) for r in chosen}
        records_io.save_partial("mvdeepsdf mesh (seeded)", [dataclasses.asdict(r) for r in earlier if r.input_hash not in copied]
                                + [dataclasses.asdict(r) for r in copied.values()])
        store.remove(REPORT_NAME)  # the records are the partial ones now (what a job reads after the report)
        for rec in chosen:
            if rec.file is None:
                continue
            data = source.read_bytes(rec.file)
            if rec.sha256 and hashlib.sha256(data).hexdigest() != rec.sha256:
                raise MeshJobError(f"{source.member(rec.file)}: its bytes differ from its record in {source.member(REPORT_NAME)}")
            store.write_atomic(rec.file, data)
    log.info("copied %d meshes from %s into %s", len(written), source.location, store.location)
    return len(chosen)
