"""Writing Parquet shards of one shard kind, atomically and deterministically.

A :class:`ShardWriter` buffers *groups* of rows (all sweeps of one vehicle at a time) and closes a
shard only between groups, once the buffer reaches ``max_rows`` rows or ``max_bytes`` Arrow bytes.
The shard layout is therefore a deterministic function of the sequence of groups written, and no
vehicle is ever split across two shards.

Each shard is written to a hidden temporary file in the output directory
(``.<name>.<pid>.tmp``), flushed and fsynced, then renamed to its final name
``<prefix>-<index:05d>.parquet`` with :func:`os.replace`, and the directory is fsynced; under an
``s3://`` prefix it is uploaded as one complete object (:mod:`data_manifests.storage`). A reader
therefore only ever sees complete shards. Once a shard is on disk the writer reports a
:class:`ShardInfo` (name, rows, bytes, sha256, schema version, instance ids) to ``on_close``; a job
appends it to its manifest.

The same groups give the same file bytes: Parquet files written by pyarrow hold no timestamps, and
``created_by`` is the fixed string of the installed pyarrow version.
"""

from __future__ import annotations

import hashlib
import logging
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import pyarrow as pa

from .schemas import ShardKind
from .storage import Location, open_storage

__all__ = [
    "ShardInfo",
    "ShardWriter",
    "shard_name",
    "sha256_file",
    "conform_table",
    "DEFAULT_MAX_ROWS",
    "DEFAULT_MAX_BYTES",
    "DEFAULT_ROW_GROUP_SIZE",
]

log = logging.getLogger(__name__)

DEFAULT_MAX_ROWS = 4096
"""Default row (sweep) threshold at which a shard is closed."""
DEFAULT_MAX_BYTES = 256 * 2**20
"""Default threshold, in uncompressed Arrow bytes (``Table.nbytes``), at which a shard is closed."""
DEFAULT_ROW_GROUP_SIZE = 128
"""Default Parquet row-group size in rows (a sweep row holds tens of thousands of points)."""

_HASH_CHUNK = 1 << 20


@dataclass(frozen=True)
class ShardInfo:
    """What a manifest records about one closed shard."""

    path: str
    """File name relative to the output directory (POSIX separators), e.g. ``"sweeps-00003.parquet"``."""
    rows: int
    """Number of rows in the shard (one row per sweep for the ``sweeps`` kind)."""
    bytes: int
    """Size of the file in bytes."""
    sha256: str
    """Hex sha256 of the file bytes."""
    schema_version: str
    """Schema version of the shard kind the file was written with."""
    keys: list[str] = field(default_factory=list)
    """Distinct ``instance_id`` values of the shard, in order of first appearance."""

    def to_dict(self) -> dict[str, Any]:
        """The JSON-ready form stored in a manifest's ``shards`` list."""
        return {
            "path": self.path,
            "rows": int(self.rows),
            "bytes": int(self.bytes),
            "sha256": self.sha256,
            "schema_version": self.schema_version,
            "keys": list(self.keys),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ShardInfo:
        """Inverse of :meth:`to_dict` (the dict is assumed already schema-checked)."""
        return cls(
            path=str(d["path"]),
            rows=int(d["rows"]),
            bytes=int(d["bytes"]),
            sha256=str(d["sha256"]),
            schema_version=str(d["schema_version"]),
            keys=[str(k) for k in d.get("keys", [])],
        )


def parquet_encoding(schema: pa.Schema) -> dict[str, Any]:
    """Encoding options that suit shard columns: fast to write, small, still filterable.

    Dictionary encoding only for string columns (it is slow and useless on point lists),
    statistics only for scalar columns (they serve predicate push-down such as
    ``instance_id = ...``), and byte-stream split for float lists (better compression of coordinates).
    """
    scalar = [f.name for f in schema if not _is_list(f.type)]
    strings = [f.name for f in schema if pa.types.is_string(f.type)]
    float_leaves = [_leaf_path(f) for f in schema if _is_list(f.type) and pa.types.is_floating(_leaf_type(f.type))]
    return {"use_dictionary": strings, "write_statistics": scalar, "use_byte_stream_split": float_leaves}


def _is_list(t: pa.DataType) -> bool:
    return pa.types.is_list(t) or pa.types.is_large_list(t) or pa.types.is_fixed_size_list(t)


def _leaf_type(t: pa.DataType) -> pa.DataType:
    while _is_list(t):
        t = t.value_type
    return t


def _leaf_path(f: pa.Field) -> str:
    """Parquet column path of a list field's leaf, e.g. ``points.list.element.list.element``."""
    path, t = f.name, f.type
    while _is_list(t):
        path += ".list.element"
        t = t.value_type
    return path


def shard_name(prefix: str, index: int) -> str:
    """The file name of shard ``index``: ``f"{prefix}-{index:05d}.parquet"``."""
    return f"{prefix}-{index:05d}.parquet"


def sha256_file(path: str | os.PathLike[str]) -> str:
    """Hex sha256 of a file's bytes, read in 1 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(_HASH_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def _castable(src: pa.DataType, dst: pa.DataType) -> bool:
    """Whether a column of type ``src`` may be cast to ``dst`` without changing its meaning.

    Numbers cast to numbers (a lossy integer cast still fails later, as Arrow's safe cast checks
    values), strings to strings, and lists to lists of castable items. Anything else -- a string
    that would be parsed as a number, say -- is a mistyped column.
    """
    if src == dst:
        return True
    numeric = (pa.types.is_integer, pa.types.is_floating)
    if any(t(src) for t in numeric) and any(t(dst) for t in numeric):
        return True
    stringy = (pa.types.is_string, pa.types.is_large_string, pa.types.is_string_view)
    if any(t(src) for t in stringy) and any(t(dst) for t in stringy):
        return True
    listy = (pa.types.is_list, pa.types.is_large_list, pa.types.is_fixed_size_list)
    if any(t(src) for t in listy) and any(t(dst) for t in listy):
        return _castable(src.value_type, dst.value_type)
    if pa.types.is_null(src):
        return True  # an all-null column; the nullability check decides
    return False


def _conform_column(name: str, col: pa.ChunkedArray | pa.Array, fld: pa.Field) -> pa.ChunkedArray:
    if isinstance(col, pa.Array):
        col = pa.chunked_array([col], type=col.type)
    if col.type != fld.type:
        if not _castable(col.type, fld.type):
            raise ValueError(f"column {name!r} has type {col.type}, expected {fld.type}")
        try:
            col = col.cast(fld.type, safe=True)
        except (pa.ArrowInvalid, pa.ArrowNotImplementedError, pa.ArrowTypeError) as exc:
            raise ValueError(
                f"column {name!r} of type {col.type} cannot be cast to {fld.type}: {exc}"
            ) from None
    if not fld.nullable and col.null_count:
        raise ValueError(f"column {name!r} holds {col.null_count} null(s) but is not nullable")
    return col


def conform_table(data: Any, schema: pa.Schema) -> pa.Table:
    """Return ``data`` as a table with exactly ``schema`` (column order, types, metadata).

    ``data`` is a ``pa.Table``, a ``pa.RecordBatch``, a mapping of column name to values, or an
    iterable of row dicts. Numeric columns are cast (with Arrow's safe cast) to the declared type.

    Raises:
        ValueError: naming the column, when a column is missing, unexpected, mistyped, or holds
            nulls where the schema does not allow them.
    """
    if isinstance(data, pa.RecordBatch):
        data = pa.Table.from_batches([data])
    if isinstance(data, pa.Table):
        present = set(data.column_names)
        get = data.column
    else:
        if isinstance(data, Mapping):
            columns = dict(data)
        else:
            rows = list(data)
            for i, row in enumerate(rows):
                if not isinstance(row, Mapping):
                    raise ValueError(f"row {i} is a {type(row).__name__}, expected a mapping")
                unexpected = sorted(set(row) - set(schema.names))
                if unexpected:
                    raise ValueError(f"row {i} has unexpected column(s) {unexpected}")
                missing = [n for n in schema.names if n not in row]
                if missing:
                    raise ValueError(f"missing column {missing[0]!r} in row {i}")
            columns = {n: [row[n] for row in rows] for n in schema.names}
        present = set(columns)

        def get(name: str) -> pa.ChunkedArray:
            fld = schema.field(name)
            try:
                return pa.chunked_array([pa.array(columns[name], type=fld.type)], type=fld.type)
            except (pa.ArrowInvalid, pa.ArrowTypeError, TypeError, ValueError) as exc:
                raise ValueError(f"column {name!r} cannot be converted to {fld.type}: {exc}") from None

    missing = [n for n in schema.names if n not in present]
    if missing:
        raise ValueError(f"missing column(s) {missing}; first missing: {missing[0]!r}")
    unexpected = sorted(present - set(schema.names))
    if unexpected:
        raise ValueError(f"unexpected column(s) {unexpected}")
    cols = [_conform_column(f.name, get(f.name), f) for f in schema]
    return pa.Table.from_arrays(cols, schema=schema)


class ShardWriter:
    """Context manager writing Parquet shards of one :class:`~data_manifests.schemas.ShardKind`.

    Example::

        with ShardWriter(out_dir, SWEEPS, on_close=manifest.shards.append) as w:
            for vehicle in vehicles:
                w.write(sweeps_table(vehicle))  # all sweeps of one vehicle, N rows

    Args:
        out_dir: Directory the shards are written to (created if missing), or an ``s3://`` prefix.
        kind: The shard kind; every group is conformed to ``kind.schema``.
        prefix: File name prefix; defaults to ``kind.name``.
        start_index: Index of the first shard (a resumed job passes the number of kept shards).
        max_rows: Close the shard once it holds at least this many rows.
        max_bytes: Close the shard once its buffered Arrow ``nbytes`` reach this.
        on_close: Called with the :class:`ShardInfo` of every shard, after it is durably on disk.
        compression: Parquet compression codec.
        row_group_size: Parquet row-group size in rows.
    """

    def __init__(
        self,
        out_dir: Location,
        kind: ShardKind,
        *,
        prefix: str | None = None,
        start_index: int = 0,
        max_rows: int = DEFAULT_MAX_ROWS,
        max_bytes: int = DEFAULT_MAX_BYTES,
        on_close: Callable[[ShardInfo], Any] | None = None,
        compression: str = "zstd",
        row_group_size: int | None = DEFAULT_ROW_GROUP_SIZE,
    ) -> None:
        if max_rows < 1:
            raise ValueError(f"max_rows must be >= 1, got {max_rows}")
        if max_bytes < 1:
            raise ValueError(f"max_bytes must be >= 1, got {max_bytes}")
        if start_index < 0:
            raise ValueError(f"start_index must be >= 0, got {start_index}")
        self.storage = open_storage(out_dir)
        """Where the shards go (:class:`~data_manifests.storage.Storage`)."""
        self.out_dir = self.storage.location
        """The output folder: a Path, or the ``s3://`` URL."""
        self.kind = kind
        self.prefix = kind.name if prefix is None else prefix
        if not self.prefix or "/" in self.prefix or os.sep in self.prefix:
            raise ValueError(f"invalid shard prefix {self.prefix!r}")
        self.max_rows = int(max_rows)
        self.max_bytes = int(max_bytes)
        self.on_close = on_close
        self.compression = compression
        self.row_group_size = row_group_size
        self.next_index = int(start_index)
        """Index the next shard will get."""
        self.shards: list[ShardInfo] = []
        """Shards closed by this writer, in order."""
        self._schema = kind.with_metadata()
        self._buffer: list[pa.Table] = []
        self._rows = 0
        self._bytes = 0
        self._closed = False
        self.storage.make()

    # -- context manager ------------------------------------------------------------------------
    def __enter__(self) -> ShardWriter:
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is None:
            self.close()
        else:
            self.discard()

    # -- writing --------------------------------------------------------------------------------
    def write(self, table_or_rows: Any) -> None:
        """Append one group of rows; close the shard afterwards if a threshold is reached.

        Args:
            table_or_rows: A ``pa.Table`` / ``pa.RecordBatch`` / mapping of columns / iterable of
                row dicts holding one group (e.g. all sweeps of one vehicle, N rows).

        Raises:
            ValueError: a column is missing, unexpected or mistyped (the message names it).
            RuntimeError: the writer is already closed.
        """
        if self._closed:
            raise RuntimeError("ShardWriter is closed")
        table = conform_table(table_or_rows, self.kind.schema)
        if table.num_rows:
            self._buffer.append(table)
            self._rows += table.num_rows
            self._bytes += table.nbytes
        if self._rows and (self._rows >= self.max_rows or self._bytes >= self.max_bytes):
            self._flush()

    def close(self) -> None:
        """Write the last partial shard (if any rows are buffered) and close the writer."""
        if self._closed:
            return
        if self._rows:
            self._flush()
        self._closed = True

    def discard(self) -> None:
        """Drop buffered rows without writing them and close the writer."""
        if self._rows:
            log.warning("discarding %d buffered %s rows (no shard written)", self._rows, self.kind.name)
        self._buffer.clear()
        self._rows = 0
        self._bytes = 0
        self._closed = True

    def _flush(self) -> ShardInfo:
        import pyarrow.parquet as pq  # here: importing the data layer (e.g. for a command's --help) stays cheap

        table = pa.concat_tables(self._buffer).combine_chunks()
        table = table.replace_schema_metadata(self._schema.metadata)
        self._buffer.clear()
        self._rows = 0
        self._bytes = 0

        sink = pa.BufferOutputStream()
        pq.write_table(
            table,
            sink,
            compression=self.compression,
            row_group_size=self.row_group_size,
            store_schema=True,
            **parquet_encoding(self.kind.schema),
        )
        data = sink.getvalue().to_pybytes()
        name = shard_name(self.prefix, self.next_index)
        self.storage.write_atomic(name, data)

        # The distinct ids in order of first appearance (pc.unique's order), without importing pyarrow.compute (~0.1 s).
        keys = [str(k) for k in dict.fromkeys(table.column("instance_id").to_pylist())] if (
            "instance_id" in table.column_names
        ) else []
        info = ShardInfo(
            path=name,
            rows=table.num_rows,
            bytes=len(data),
            sha256=hashlib.sha256(data).hexdigest(),
            schema_version=self.kind.version,
            keys=keys,
        )
        self.next_index += 1
        self.shards.append(info)
        log.info("wrote %s: %d rows, %d bytes, %d keys", name, info.rows, info.bytes, len(keys))
        if self.on_close is not None:
            self.on_close(info)
        return info

    def __repr__(self) -> str:
        return (
            f"ShardWriter({str(self.out_dir)!r}, kind={self.kind.name!r}, prefix={self.prefix!r}, "
            f"next_index={self.next_index}, buffered_rows={self._rows})"
        )

