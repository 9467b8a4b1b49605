"""Opening a data set as a consumer: :func:`open_dataset` checks what it reads against the manifest.

Every reader of a sweep, SDF or latents folder (``mvdeepsdf fit-latents``, ``train-decoder``,
``train``, ``reconstruct``, ``evaluate``, the sweep subsets, the pipeline's stage checks) opens it
here, so they all refuse the same faults with the same messages:

At open (cheap: the manifest, file sizes and a listing; no shard is read)
    the folder and ``manifest.json`` exist, the manifest follows the declared schema, its kind is
    the expected one and its schema version one this package reads (the same major version), its
    status is ``complete``; every listed shard is a plain relative member, listed once, exists and
    has the recorded size; no ``<kind>-*.parquet`` file lies in the folder unlisted (a shard dropped
    from the manifest); the manifest agrees with itself where it records it: every instance of
    ``sources`` is in some shard's ``keys``, and ``totals`` (``instances``, ``sweeps`` /
    ``latents`` rows) match the shard records.

When a shard is read (before any of its rows is returned)
    its sha256 matches the manifest (``verify=True``, the default; computed over the bytes read, so
    the cost is one hash pass over data read anyway), it is readable Parquet whose file metadata
    names the manifest's kind and schema version, its row count and its distinct instance ids (in
    order) are those recorded, the columns asked for have the declared types, and for rendered
    sweeps every instance has ``expectations.sweeps_per_instance`` rows.

A failed check raises :class:`DatasetError`, a :class:`ValueError` whose message is one line:
``<location>/<shard>: <check> failed: <what>, <what to do>`` (``<location>: ...`` for checks of the
folder or the manifest). ``check`` uses the names of :mod:`data_manifests.validate`
(``shard.sha256``, ``manifest.status``...); ``pcgen validate`` reports every problem with the rows
too, this opener stops at the first fault of the data it is asked for.

``verify=False`` skips the sha256 only (every other check still runs); measured in
``benchmarks/bench_verify.py``.
"""

from __future__ import annotations

import hashlib
import logging
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import pyarrow as pa

if TYPE_CHECKING:
    import pyarrow.parquet as pq

from .manifest import MANIFEST_NAME, STATUS_COMPLETE, Manifest, ManifestError, member_name
from .schemas import KIND_KEY, VERSION_KEY, ShardKind, latents_kind, shard_kind
from .shards import ShardInfo
from .storage import Location, LocalStorage, Storage, StorageError, open_storage, read_schema

__all__ = ["DatasetError", "Dataset", "open_dataset", "latents_kind_of", "metadata_problems", "keys_problem"]

log = logging.getLogger(__name__)

LATENTS = "latents"
"""Manifest kind of latents folders (their :class:`ShardKind` depends on the latent size)."""

IN_MEMORY_MAX_BYTES = 1 << 30
"""A shard up to this size is read into memory once (hashed and parsed from those bytes); a larger
one is hashed in a streaming pass first, then read from storage."""

_REDO = {
    "sweeps": "re-create it with the `pcgen render` / `pcgen extract` command that wrote it",
    "sdf": "re-create it with the `pcgen sdf` command that wrote it",
    LATENTS: "re-create it with the `mvdeepsdf` command that wrote it",
}


class DatasetError(ValueError):
    """A data set folder that fails a check of :func:`open_dataset`; the message is one line.

    Attributes:
        location: The folder (or ``s3://`` prefix), as a string; ``None`` when not known.
        shard: The member the check is about (``"sweeps-00001.parquet"``, ``"manifest.json"``), or ``None``.
        check: The failed check, e.g. ``"shard.sha256"`` (``None`` for a consumer's own finding).
    """

    def __init__(self, message: str, *, location: str | None = None, shard: str | None = None, check: str | None = None):
        super().__init__(" ".join(str(message).split("\n")))
        self.location = location
        self.shard = shard
        self.check = check

    @classmethod
    def wrap(cls, exc: DatasetError) -> DatasetError:
        """The same error as this (sub)class (its message and attributes kept)."""
        return cls(str(exc), location=exc.location, shard=exc.shard, check=exc.check)


def _one_line(text: object) -> str:
    return " ".join(str(text).split())


def latents_kind_of(store: Storage, manifest: Manifest) -> ShardKind:
    """The latents kind of a folder: its latent size from the manifest totals or the first shard."""
    dim = manifest.totals.get("latent_size") if isinstance(manifest.totals, dict) else None
    if dim is None and manifest.shards:
        name = member_name(manifest.shards[0].path)
        if name is not None and store.is_file(name):
            field_type = read_schema(store.member(name)).field("latent").type
            dim = getattr(field_type, "list_size", None)
    if not isinstance(dim, int) or dim < 1:
        raise ValueError("latents manifest gives no latent size (totals.latent_size) and no readable shard")
    return latents_kind(dim)


def metadata_problems(meta: dict | None, manifest: Manifest, kind: ShardKind, info: ShardInfo) -> list[str]:
    """What is wrong with a shard's file metadata (kind, schema version) against the manifest and ``kind``."""
    meta = meta or {}
    got_kind, got_version = meta.get(KIND_KEY), meta.get(VERSION_KEY)
    if got_kind is None or got_version is None:
        missing = [k.decode() for k, v in ((KIND_KEY, got_kind), (VERSION_KEY, got_version)) if v is None]
        return [f"file metadata lacks {missing}"]
    k, v = got_kind.decode(errors="replace"), got_version.decode(errors="replace")
    problems = []
    if k != manifest.kind:
        problems.append(f"file kind {k!r} != manifest kind {manifest.kind!r}")
    if v != manifest.schema_version:
        problems.append(f"file schema version {v!r} != manifest schema version {manifest.schema_version!r}")
    if v != kind.version:
        problems.append(f"file schema version {v!r} != current {kind.name} {kind.version!r}")
    if info.schema_version != v:
        problems.append(f"manifest lists schema version {info.schema_version!r}, file has {v!r}")
    return problems


def keys_problem(keys: Sequence[str], info: ShardInfo) -> str | None:
    """How a shard's distinct instance ids (in order of first appearance) differ from the manifest's, or None."""
    keys = list(keys)
    if keys == list(info.keys):
        return None
    missing = [k for k in info.keys if k not in set(keys)]
    extra = [k for k in keys if k not in set(info.keys)]
    detail = "distinct instance ids differ from the manifest"
    if missing:
        detail += f"; listed but absent: {missing[:5]}"
    if extra:
        detail += f"; present but not listed: {extra[:5]}"
    if not missing and not extra:
        detail += " (order of appearance differs)"
    return detail


def _major(version: str) -> str:
    return str(version).split(".", 1)[0]


@dataclass(eq=False)
class Dataset:
    """A data set folder checked by :func:`open_dataset`; its shards are checked as they are read."""

    store: Storage
    """Where the folder lives."""
    manifest: Manifest
    """The folder's manifest (complete, of the expected kind)."""
    kind: ShardKind
    """The shard kind the shards are checked against (the manifest's schema version where this package knows it)."""
    shards: tuple[ShardInfo, ...]
    """The listed shards, in manifest order (each exists with its recorded size)."""
    columns: tuple[str, ...] | None = None
    """Columns read when a call gives none (``None``: every column)."""
    verify: bool = True
    """Whether each shard's sha256 is checked when it is read (once per shard and :class:`Dataset`)."""
    _hashed: set[str] = field(default_factory=set, init=False, repr=False)
    """Shards whose sha256 this object has checked: a second read (``scan()`` then ``vehicles()``)
    checks their size, metadata, rows and keys again but does not hash them again."""

    @property
    def location(self) -> Path | str:
        """The folder: a Path, or the ``s3://`` URL."""
        return self.store.location

    @property
    def config_hash(self) -> str:
        """The config hash of the job that wrote the data set."""
        return self.manifest.config_hash

    def member(self, info: ShardInfo) -> Path | str:
        """Full location of a shard (a Path, or an ``s3://`` URL)."""
        return self.store.member(member_name(info.path))

    def _fail(self, check: str, what: str, todo: str | None = None, shard: str | None = None) -> DatasetError:
        return _error(self.store, self.manifest.kind, check, what, todo, shard)

    # -- one shard -----------------------------------------------------------------------------
    def _open(self, info: ShardInfo, in_memory: bool) -> pq.ParquetFile:
        """The shard as a ParquetFile, its size and (``verify``) sha256 checked on the bytes read."""
        name = member_name(info.path)
        data = None
        verify = self.verify and name not in self._hashed
        try:
            if verify and in_memory and info.bytes <= IN_MEMORY_MAX_BYTES:
                data = self.store.read_bytes(name)
                size, digest = len(data), hashlib.sha256(data).hexdigest()
            else:
                size = self.store.size(name)
                digest = self.store.sha256(name) if verify and size == info.bytes else None
        except FileNotFoundError:
            raise self._fail("shard.exists", "listed shard file is missing", shard=name) from None
        except OSError as exc:
            raise self._fail("shard.readable", f"cannot read: {_one_line(exc)}", "check the storage", shard=name) from None
        if size != info.bytes:
            raise self._fail("shard.size", f"file has {size} bytes, the manifest says {info.bytes} (truncated or rewritten)",
                             shard=name)
        if digest is not None and digest != info.sha256:
            raise self._fail("shard.sha256", f"sha256 {digest[:16]}... != manifest {info.sha256[:16]}... "
                             "(the file is corrupt or was changed after it was written)", shard=name)
        if digest is not None:
            self._hashed.add(name)
        import pyarrow.parquet as pq  # here: importing the opener (e.g. for a command's --help) stays cheap

        try:
            return pq.ParquetFile(pa.BufferReader(data)) if data is not None else self.store.parquet_file(name)
        except (OSError, pa.ArrowException) as exc:
            raise self._fail("shard.readable", f"not a readable Parquet file: {_one_line(exc)}", shard=name) from None

    def _check_file(self, pf: pq.ParquetFile, info: ShardInfo, columns: Sequence[str] | None) -> None:
        name = member_name(info.path)
        problems = metadata_problems(pf.schema_arrow.metadata, self.manifest, self.kind, info)
        if problems:
            raise self._fail("shard.metadata", "; ".join(problems), shard=name)
        if pf.metadata.num_rows != info.rows:
            raise self._fail("shard.rows", f"file has {pf.metadata.num_rows} rows, the manifest says {info.rows}",
                             shard=name)
        schema = pf.schema_arrow
        for col in self.kind.schema.names if columns is None else columns:
            if col not in schema.names:
                raise self._fail("shard.schema", f"no column {col!r}", shard=name)
            if col in self.kind.schema.names and schema.field(col).type != self.kind.schema.field(col).type:
                raise self._fail("shard.schema", f"column {col!r} has type {schema.field(col).type}, expected "
                                 f"{self.kind.schema.field(col).type}", shard=name)

    def _check_rows(self, ids: pa.ChunkedArray | pa.Array, info: ShardInfo) -> None:
        """The shard's instance ids against the manifest's keys (and its sweeps per instance)."""
        import pyarrow.compute as pc

        name = member_name(info.path)
        if info.keys or info.rows == 0:
            problem = keys_problem([str(k) for k in pc.unique(ids).to_pylist()], info)
            if problem is not None:
                raise self._fail("shard.keys", problem, shard=name)
        want = self.manifest.expectations.get("sweeps_per_instance")
        if self.manifest.kind == "sweeps" and isinstance(want, int):
            for iid, n in Counter(ids.to_pylist()).items():  # a vehicle never spans two shards
                if n != want:
                    raise self._fail("shard.rows", f"instance {iid!r} has {n} rows, the manifest expects "
                                     f"{want} sweeps per instance (rows removed or added?)", shard=name)

    def read_shard(self, info: ShardInfo, columns: Sequence[str] | None = None) -> pa.Table:
        """One shard's ``columns`` (default :attr:`columns`; ``None``: all), after every check of the shard.

        Raises:
            DatasetError: naming the shard and the failed check.
        """
        columns = self.columns if columns is None else tuple(columns)
        pf = self._open(info, in_memory=True)
        try:
            self._check_file(pf, info, columns)
            read = None if columns is None else list(dict.fromkeys([*columns, "instance_id"]))
            try:
                table = pf.read(columns=read)
            except (OSError, pa.ArrowException) as exc:
                raise self._fail("shard.readable", f"reading failed: {_one_line(exc)}",
                                 shard=member_name(info.path)) from None
        finally:
            pf.close()
        if "instance_id" in table.column_names:
            self._check_rows(table.column("instance_id"), info)
        if columns is not None and "instance_id" not in columns:
            table = table.drop_columns(["instance_id"])
        return table

    def open_shard(self, info: ShardInfo, columns: Sequence[str] | None = None) -> pq.ParquetFile:
        """One shard as a :class:`pyarrow.parquet.ParquetFile` for reading parts of it (row groups, batches).

        Every check of :meth:`read_shard` is done first (``columns``: those whose types are checked);
        the sha256 in a streaming pass over the file, so memory never holds the whole shard.
        """
        columns = self.columns if columns is None else tuple(columns)
        pf = self._open(info, in_memory=False)
        try:
            self._check_file(pf, info, columns)
            if "instance_id" in pf.schema_arrow.names:
                self._check_rows(pf.read(columns=["instance_id"]).column(0), info)
        except BaseException:
            pf.close()
            raise
        return pf

    # -- every shard ---------------------------------------------------------------------------
    def iter_tables(self, columns: Sequence[str] | None = None) -> Iterator[tuple[ShardInfo, pa.Table]]:
        """``(shard, table of its columns)`` per shard, in manifest order, one shard in memory at a time."""
        for info in self.shards:
            yield info, self.read_shard(info, columns)

    def read_table(self, columns: Sequence[str] | None = None) -> pa.Table:
        """Every shard's ``columns`` in one table (an empty table of those columns when there is no shard)."""
        tables = [t for _, t in self.iter_tables(columns)]
        if tables:
            return pa.concat_tables(tables)
        cols = self.columns if columns is None else tuple(columns)
        schema = self.kind.schema if cols is None else pa.schema([self.kind.schema.field(c) for c in cols])
        return schema.empty_table()


def _error(store: Storage, kind_name: str, check: str, what: str, todo: str | None, shard: str | None) -> DatasetError:
    where = str(store.location) if shard is None else str(store.member(shard))
    todo = todo or _REDO.get(kind_name, "re-create it") + f" (`pcgen validate {store.location}` lists every problem)"
    return DatasetError(f"{where}: {check} failed: {_one_line(what)}, {todo}", location=str(store.location),
                        shard=shard, check=check)


def _resolve_kind(store: Storage, manifest: Manifest, kind: ShardKind | str) -> ShardKind:
    """The kind to check the shards against: the expected one, at the manifest's schema version where known."""
    name = kind if isinstance(kind, str) else kind.name
    if name == LATENTS:
        want = latents_kind_of(store, manifest) if isinstance(kind, str) else kind
    else:
        want = shard_kind(name) if isinstance(kind, str) else kind
    if manifest.schema_version == want.version:
        return want
    if name != LATENTS:
        try:
            return shard_kind(name, manifest.schema_version)
        except KeyError:
            pass
    if _major(manifest.schema_version) == _major(want.version):
        return ShardKind(name=want.name, schema=want.schema, version=manifest.schema_version)
    raise KeyError(f"schema version {manifest.schema_version!r}, this package reads {name} {want.version!r} "
                   f"(any {_major(want.version)}.x)")


def open_dataset(
    location: Location | Storage,
    kind: ShardKind | str,
    *,
    columns: Sequence[str] | None = None,
    verify: bool = True,
) -> Dataset:
    """Open a complete data set of ``kind`` for reading, after the checks at open (module docstring).

    Args:
        location: The folder, an ``s3://`` prefix, or a :class:`~data_manifests.storage.Storage`.
        kind: The expected kind: a :class:`ShardKind` or its name (``"sweeps"``, ``"sdf"``,
            ``"latents"``; a latents folder's latent size is taken from its manifest).
        columns: Columns read by default (``None``: all).
        verify: Check each shard's sha256 when it is read.

    Raises:
        DatasetError: one line naming the folder or shard and the failed check.
    """
    name = kind if isinstance(kind, str) else kind.name
    try:
        store = open_storage(location)
    except StorageError as exc:
        raise DatasetError(f"{location}: folder.exists failed: {_one_line(exc)}, check the location",
                           location=str(location), check="folder.exists") from None

    def fail(check: str, what: str, todo: str | None = None, shard: str | None = None) -> DatasetError:
        return _error(store, name, check, what, todo, shard)

    writer = {"sweeps": "pcgen render --out DIR", "sdf": "pcgen sdf --out DIR"}.get(name, "the command that writes it")
    try:
        if isinstance(store, LocalStorage) and store.root.exists() and not store.root.is_dir():
            raise fail("folder.exists", "not a folder", f"pass the folder holding {MANIFEST_NAME} and the shards")
        if not store.exists():
            raise fail("folder.exists", "no such folder", f"write one with `{writer}`")
        if not store.is_file(MANIFEST_NAME):
            raise fail("manifest.present", f"no {MANIFEST_NAME} here (not a {name} data set)", f"write one with `{writer}`")
        try:
            manifest = Manifest.load(store.member(MANIFEST_NAME))
        except ManifestError as exc:
            what = str(exc).removeprefix(f"{exc.path}: ")
            raise fail("manifest.parse", what, shard=MANIFEST_NAME) from None
        if manifest.kind != name:
            raise fail("manifest.kind", f"manifest kind is {manifest.kind!r}, expected {name!r}",
                       f"pass a folder of kind {name!r}", shard=MANIFEST_NAME)
        if manifest.status != STATUS_COMPLETE:
            raise fail("manifest.status", f"status is {manifest.status!r}: the job that wrote it is incomplete "
                       "(interrupted or still running)", "re-run the same command to finish it", shard=MANIFEST_NAME)
        try:
            resolved = _resolve_kind(store, manifest, kind)
        except (KeyError, ValueError) as exc:
            raise fail("manifest.schema_version", exc.args[0], shard=MANIFEST_NAME) from None
        _check_listing(store, manifest, fail)
    except StorageError as exc:
        raise fail("folder.exists", _one_line(exc), "check the location and the credentials") from None
    return Dataset(store=store, manifest=manifest, kind=resolved, shards=tuple(manifest.shards),
                   columns=None if columns is None else tuple(columns), verify=verify)


def _check_listing(store: Storage, manifest: Manifest, fail) -> None:
    """The cheap checks of the listed shards and of the manifest against itself (no shard is read)."""
    listed: set[str] = set()
    for info in manifest.shards:
        name = member_name(info.path)
        if name is None:
            raise fail("shard.path", f"shard path {info.path!r} is not a plain relative path inside the folder",
                       shard=MANIFEST_NAME)
        if name in listed:
            raise fail("shard.path", f"shard {info.path!r} is listed twice", shard=MANIFEST_NAME)
        listed.add(name)
        if not store.is_file(name):
            raise fail("shard.exists", "listed shard file is missing", shard=name)
        size = store.size(name)
        if size != info.bytes:
            raise fail("shard.size", f"file has {size} bytes, the manifest says {info.bytes} (truncated or rewritten)",
                       shard=name)
    for name in store.list(f"{manifest.kind}-*.parquet"):
        if name not in listed:
            raise fail("shard.unlisted", "shard file present but not listed in the manifest (dropped from it?)",
                       f"remove it if it does not belong here, else {_REDO.get(manifest.kind, 're-create the data set')}",
                       shard=name)

    rows = sum(s.rows for s in manifest.shards)
    totals = manifest.totals if isinstance(manifest.totals, dict) else {}
    rows_key = {"sweeps": "sweeps", LATENTS: "latents"}.get(manifest.kind)
    if rows_key is not None and isinstance(totals.get(rows_key), int) and totals[rows_key] != rows:
        raise fail("manifest.totals", f"totals.{rows_key} is {totals[rows_key]}, the listed shards hold {rows} rows",
                   shard=MANIFEST_NAME)
    if not all(s.keys or s.rows == 0 for s in manifest.shards):
        return  # keys not recorded: nothing to compare sources and instance totals with
    keys = {k for s in manifest.shards for k in s.keys}
    if isinstance(totals.get("instances"), int) and totals["instances"] != len(keys):
        raise fail("manifest.totals", f"totals.instances is {totals['instances']}, the listed shards hold "
                   f"{len(keys)} instances", shard=MANIFEST_NAME)
    failed = {f.get("instance_id") for f in manifest.failures if "sweep_index" not in f}
    for s in manifest.sources:
        iid = s.get("instance_id")
        if iid not in keys and iid not in failed:
            raise fail("manifest.sources", f"instance {iid!r} is listed in sources but in no listed shard "
                       "(a shard dropped from the manifest?)", shard=MANIFEST_NAME)
