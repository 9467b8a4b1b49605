"""Where a data set lives: a local folder or an object-store prefix (``s3://bucket/prefix``), one interface.

Jobs and readers reach their shards and manifests through a :class:`Storage` (a folder) made by
:func:`open_storage`, or through the file-level helpers (:func:`read_bytes`,
:func:`write_bytes_atomic`, :func:`write_json_atomic`, :func:`read_table`, :func:`read_schema`,
:func:`parquet_file`) for one member given by its full location. Every write of the toolkit goes
through :meth:`Storage.write_atomic` or these two helpers, which hand the bytes to
:mod:`data_manifests.atomic`:

- :class:`LocalStorage` -- a folder on disk. Writes go through :mod:`data_manifests.atomic`
  (temporary file, fsync, rename, fsync of the folder), so local files, their bytes and the
  temporary names are exactly what they were before this module existed.
- :class:`ObjectStorage` -- a prefix in S3 (or anything speaking its API: MinIO, moto) through
  :class:`pyarrow.fs.S3FileSystem`. An object is written in one upload of its complete bytes
  (:func:`data_manifests.atomic.put_object_atomic`); S3
  makes it visible only once the upload completes (a single PUT or a completed multipart upload),
  so a reader or a resumed job sees the whole object or none, never a partial one, and no
  temporary objects or renames are needed.

S3 settings come from the environment, as the AWS tools read them: credentials from the usual
chain (``AWS_ACCESS_KEY_ID`` / ``AWS_SECRET_ACCESS_KEY``, profiles, instance roles), the region
from ``AWS_REGION`` or ``AWS_DEFAULT_REGION``, and an endpoint other than AWS (MinIO, a local moto
server) from ``AWS_ENDPOINT_URL_S3`` or ``AWS_ENDPOINT_URL``, e.g. ``http://127.0.0.1:9000``.

A location is a URL when it starts with ``s3://``. A :class:`~pathlib.Path` made from such a URL
(``Path("s3://b/p")`` collapses the slashes to ``s3:/b/p``) is recognised too.
"""

from __future__ import annotations

import fnmatch
import hashlib
import json
import os
import re
import shutil
from abc import ABC, abstractmethod
from pathlib import Path, PurePosixPath
from typing import TYPE_CHECKING, Union

import pyarrow as pa

if TYPE_CHECKING:
    import pyarrow.parquet as pq

from .atomic import atomic_write_bytes, fsync_dir, put_object_atomic

__all__ = [
    "StorageError",
    "Storage",
    "LocalStorage",
    "ObjectStorage",
    "Location",
    "is_url",
    "as_location",
    "open_storage",
    "join",
    "split_member",
    "read_table",
    "read_schema",
    "parquet_file",
    "read_bytes",
    "write_bytes_atomic",
    "write_json_atomic",
    "is_file_location",
    "s3_filesystem",
]

Location = Union[str, "os.PathLike[str]"]
"""A local path or an ``s3://`` URL."""

_URL = re.compile(r"^s3:/+(?P<rest>.*)$")
_CHUNK = 1 << 20
_FILESYSTEMS: dict[tuple[str | None, str | None], object] = {}


class StorageError(OSError):
    """A location that cannot be used (bad URL, missing bucket, unreadable member); names it."""


def is_url(location: Location | Storage) -> bool:
    """Whether ``location`` names an object-store prefix (``s3://...``) rather than a local path."""
    if isinstance(location, Storage):
        return isinstance(location, ObjectStorage)
    return _URL.match(os.fspath(location)) is not None


def as_location(location: Location) -> Path | str:
    """A location as the toolkit keeps it: a :class:`~pathlib.Path` for a local path, the ``s3://``
    URL string as given for object storage (a ``Path`` would collapse its ``//``)."""
    return os.fspath(location) if is_url(location) else Path(location)


def _bucket_key(location: Location) -> tuple[str, str]:
    """``("bucket", "prefix/without/slashes")`` of an ``s3://`` location."""
    rest = _URL.match(os.fspath(location)).group("rest").strip("/")
    bucket, _, key = rest.partition("/")
    if not bucket:
        raise StorageError(f"{os.fspath(location)!r}: an S3 location needs a bucket, e.g. s3://bucket/prefix")
    parts = [p for p in key.split("/") if p]
    if any(p in (".", "..") for p in parts):
        raise StorageError(f"{os.fspath(location)!r}: '.' and '..' are not allowed in an S3 location")
    return bucket, "/".join(parts)


def s3_filesystem():
    """A :class:`pyarrow.fs.S3FileSystem` configured from the environment (see the module docstring).

    One file system per (endpoint, region) seen in the environment, made on first use.
    """
    from pyarrow import fs as pafs

    endpoint = os.environ.get("AWS_ENDPOINT_URL_S3") or os.environ.get("AWS_ENDPOINT_URL") or None
    region = os.environ.get("AWS_REGION") or os.environ.get("AWS_DEFAULT_REGION") or None
    key = (endpoint, region)
    if key not in _FILESYSTEMS:
        kwargs = {}
        if endpoint:
            kwargs["endpoint_override"] = endpoint
        if region:
            kwargs["region"] = region
        try:
            _FILESYSTEMS[key] = pafs.S3FileSystem(**kwargs)
        except (pa.ArrowException, OSError, ValueError) as exc:
            raise StorageError(f"cannot set up S3 access (endpoint {endpoint or 'AWS'}): {exc}") from exc
    return _FILESYSTEMS[key]


class Storage(ABC):
    """A folder of a data set: its members are named by relative POSIX paths (``manifest.json``)."""

    @property
    @abstractmethod
    def location(self) -> Path | str:
        """The folder as callers gave it: a :class:`~pathlib.Path`, or the normalised ``s3://`` URL."""

    @abstractmethod
    def member(self, name: str) -> Path | str:
        """Full location of a member: a Path, or a URL (accepted by :func:`read_table` and friends)."""

    @abstractmethod
    def exists(self) -> bool:
        """Whether the folder exists (an S3 prefix: whether any object lies under it)."""

    @abstractmethod
    def make(self) -> None:
        """Create the folder (S3: check that the bucket exists; prefixes need no creating)."""

    @abstractmethod
    def is_file(self, name: str) -> bool:
        """Whether the member exists and is a file."""

    @abstractmethod
    def size(self, name: str) -> int:
        """Size of a member in bytes; raises ``FileNotFoundError`` when it is missing."""

    @abstractmethod
    def read_bytes(self, name: str) -> bytes:
        """The bytes of a member; raises ``FileNotFoundError`` when it is missing."""

    @abstractmethod
    def open_input(self, name: str):
        """A random-access readable file of a member (for Parquet readers)."""

    @abstractmethod
    def write_atomic(self, name: str, data: bytes) -> None:
        """Write a member so that readers see the old content or all of ``data``, never part of it."""

    @abstractmethod
    def list(self, pattern: str = "*") -> list[str]:
        """Sorted names of the files directly in the folder that match the ``fnmatch`` ``pattern``."""

    @abstractmethod
    def list_tree(self, folder: str = "") -> list[str]:
        """Sorted relative POSIX names (from this folder) of every file under ``folder``, at any depth."""

    @abstractmethod
    def is_dir(self, name: str) -> bool:
        """Whether ``name`` is a sub-folder (an S3 prefix: whether any object lies under it)."""

    @abstractmethod
    def remove(self, name: str) -> None:
        """Delete a member (no error when it is missing)."""

    @abstractmethod
    def remove_all(self) -> None:
        """Delete the folder and everything in it (``--overwrite``)."""

    def sync(self) -> None:
        """Make earlier renames and deletions durable (local: fsync of the folder; S3: nothing)."""

    def child(self, name: str) -> "Storage":
        """The storage of the sub-folder ``name`` (need not exist yet)."""
        return open_storage(self.member(name))

    def read_text(self, name: str) -> str:
        """A member decoded as UTF-8."""
        return self.read_bytes(name).decode("utf-8")

    def sha256(self, name: str) -> str:
        """Hex sha256 of a member, read in 1 MiB chunks."""
        h = hashlib.sha256()
        with self.open_input(name) as f:
            while chunk := f.read(_CHUNK):
                h.update(chunk)
        return h.hexdigest()

    def parquet_file(self, name: str) -> pq.ParquetFile:
        """A :class:`pyarrow.parquet.ParquetFile` of a member."""
        import pyarrow.parquet as pq  # here: importing the data layer stays cheap

        return pq.ParquetFile(self.open_input(name))

    def read_table(self, name: str, columns: list[str] | None = None) -> pa.Table:
        """A Parquet member as a table (only ``columns`` when given)."""
        import pyarrow.parquet as pq

        return pq.read_table(self.open_input(name), columns=columns)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({str(self.location)!r})"

    def __str__(self) -> str:
        return str(self.location)


class LocalStorage(Storage):
    """A folder on the local file system; writes are atomic renames (:mod:`data_manifests.atomic`)."""

    def __init__(self, root: Location) -> None:
        self.root = Path(root)
        """The folder, as given (not resolved)."""

    @property
    def location(self) -> Path:
        return self.root

    def member(self, name: str) -> Path:
        return self.root / name

    def exists(self) -> bool:
        return self.root.is_dir()

    def make(self) -> None:
        self.root.mkdir(parents=True, exist_ok=True)

    def is_file(self, name: str) -> bool:
        return (self.root / name).is_file()

    def size(self, name: str) -> int:
        return (self.root / name).stat().st_size

    def read_bytes(self, name: str) -> bytes:
        return (self.root / name).read_bytes()

    def read_text(self, name: str) -> str:
        return (self.root / name).read_text(encoding="utf-8")

    def open_input(self, name: str):
        return open(self.root / name, "rb")

    def write_atomic(self, name: str, data: bytes) -> None:
        path = self.root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(path, data)

    def list(self, pattern: str = "*") -> list[str]:
        if not self.root.is_dir():
            return []
        return sorted(p.name for p in self.root.glob(pattern) if p.is_file())

    def list_tree(self, folder: str = "") -> list[str]:
        base = self.root / folder if folder else self.root
        if not base.is_dir():
            return []
        return sorted(p.relative_to(self.root).as_posix() for p in base.rglob("*") if p.is_file())

    def is_dir(self, name: str) -> bool:
        return (self.root / name).is_dir()

    def remove(self, name: str) -> None:
        (self.root / name).unlink(missing_ok=True)

    def remove_all(self) -> None:
        if self.root.exists():
            shutil.rmtree(self.root)

    def sync(self) -> None:
        fsync_dir(self.root)

    def parquet_file(self, name: str) -> pq.ParquetFile:
        import pyarrow.parquet as pq

        return pq.ParquetFile(self.root / name)

    def read_table(self, name: str, columns: list[str] | None = None) -> pa.Table:
        import pyarrow.parquet as pq

        return pq.read_table(self.root / name, columns=columns)


class ObjectStorage(Storage):
    """A prefix in S3 (``s3://bucket/prefix``) through :class:`pyarrow.fs.S3FileSystem`.

    Args:
        url: ``s3://bucket[/prefix]``.
        filesystem: A pyarrow file system to use instead of :func:`s3_filesystem` (tests).
    """

    def __init__(self, url: Location, filesystem=None) -> None:
        self.bucket, self.prefix = _bucket_key(url)
        self.url = f"s3://{self.bucket}" + (f"/{self.prefix}" if self.prefix else "")
        """The normalised URL."""
        self.fs = filesystem if filesystem is not None else s3_filesystem()
        self._base = f"{self.bucket}/{self.prefix}" if self.prefix else self.bucket

    @property
    def location(self) -> str:
        return self.url

    def _path(self, name: str) -> str:
        pure = PurePosixPath(name)
        if pure.is_absolute() or ".." in pure.parts or not pure.parts:
            raise StorageError(f"{self.url}: {name!r} is not a plain relative member name")
        return f"{self._base}/{pure.as_posix()}"

    def _info(self, path: str):
        try:
            return self.fs.get_file_info(path)
        except (pa.ArrowException, OSError) as exc:
            raise StorageError(f"s3://{path}: {exc}") from exc

    def member(self, name: str) -> str:
        return f"s3://{self._path(name)}"

    def exists(self) -> bool:
        from pyarrow.fs import FileType

        return self._info(self._base).type != FileType.NotFound

    def make(self) -> None:
        from pyarrow.fs import FileType

        if self._info(self.bucket).type == FileType.NotFound:
            raise StorageError(f"s3://{self.bucket}: no such bucket (create it first)")

    def is_file(self, name: str) -> bool:
        from pyarrow.fs import FileType

        return self._info(self._path(name)).type == FileType.File

    def size(self, name: str) -> int:
        from pyarrow.fs import FileType

        info = self._info(self._path(name))
        if info.type != FileType.File:
            raise FileNotFoundError(self.member(name))
        return int(info.size)

    def read_bytes(self, name: str) -> bytes:
        with self.open_input(name) as f:
            return f.read()

    def open_input(self, name: str):
        path = self._path(name)
        try:
            return self.fs.open_input_file(path)
        except FileNotFoundError:
            raise
        except (pa.ArrowException, OSError) as exc:
            if "not found" in str(exc).lower() or "nosuchkey" in str(exc).lower():
                raise FileNotFoundError(f"s3://{path}") from exc
            raise StorageError(f"s3://{path}: {exc}") from exc

    def write_atomic(self, name: str, data: bytes) -> None:
        path = self._path(name)
        try:
            put_object_atomic(self.fs, path, data)
        except (pa.ArrowException, OSError) as exc:
            raise StorageError(f"s3://{path}: write failed: {exc}") from exc

    def list(self, pattern: str = "*") -> list[str]:
        from pyarrow.fs import FileSelector, FileType

        try:
            infos = self.fs.get_file_info(FileSelector(self._base, recursive=False, allow_not_found=True))
        except (pa.ArrowException, OSError) as exc:
            raise StorageError(f"{self.url}: cannot list: {exc}") from exc
        names = (i.base_name for i in infos if i.type == FileType.File)
        return sorted(n for n in names if fnmatch.fnmatchcase(n, pattern))

    def list_tree(self, folder: str = "") -> list[str]:
        from pyarrow.fs import FileSelector, FileType

        base = self._path(folder) if folder else self._base
        try:
            infos = self.fs.get_file_info(FileSelector(base, recursive=True, allow_not_found=True))
        except (pa.ArrowException, OSError) as exc:
            raise StorageError(f"s3://{base}: cannot list: {exc}") from exc
        start = len(self._base) + 1
        return sorted(i.path[start:] for i in infos if i.type == FileType.File)

    def is_dir(self, name: str) -> bool:
        from pyarrow.fs import FileType

        return self._info(self._path(name)).type == FileType.Directory

    def remove(self, name: str) -> None:
        path = self._path(name)
        if self.is_file(name):
            try:
                self.fs.delete_file(path)
            except (pa.ArrowException, OSError) as exc:
                raise StorageError(f"s3://{path}: cannot delete: {exc}") from exc

    def remove_all(self) -> None:
        try:
            if not self.prefix:
                self.fs.delete_dir_contents(self.bucket, missing_dir_ok=True)
            elif self.exists():
                self.fs.delete_dir(self._base)  # the objects and any directory marker of the prefix
        except (pa.ArrowException, OSError) as exc:
            raise StorageError(f"{self.url}: cannot delete: {exc}") from exc


def open_storage(location: Location | Storage) -> Storage:
    """The :class:`Storage` of a folder: an ``s3://`` URL gives :class:`ObjectStorage`, anything else
    :class:`LocalStorage`; a :class:`Storage` is returned as it is."""
    if isinstance(location, Storage):
        return location
    return ObjectStorage(location) if is_url(location) else LocalStorage(location)


def join(location: Location, name: str) -> Path | str:
    """``location / name`` for a local path, ``location + "/" + name`` for a URL."""
    return open_storage(location).member(name)


def split_member(location: Location) -> tuple[Storage, str]:
    """``(storage of the parent folder, member name)`` of one file's location."""
    if is_url(location):
        bucket, key = _bucket_key(location)
        parent, _, name = key.rpartition("/")
        if not name:
            raise StorageError(f"{os.fspath(location)!r}: names a bucket, not an object")
        return ObjectStorage(f"s3://{bucket}/{parent}"), name
    p = Path(location)
    return LocalStorage(p.parent), p.name


def read_table(location: Location, columns: list[str] | None = None) -> pa.Table:
    """A Parquet file (local path or URL) as a table; locally the same call as ``pq.read_table``."""
    import pyarrow.parquet as pq

    if not is_url(location):
        return pq.read_table(location, columns=columns)
    store, name = split_member(location)
    return store.read_table(name, columns)


def read_schema(location: Location) -> pa.Schema:
    """The Arrow schema (with metadata) of a Parquet file (local path or URL)."""
    import pyarrow.parquet as pq

    if not is_url(location):
        return pq.read_schema(location)
    store, name = split_member(location)
    with store.open_input(name) as f:
        return pq.read_schema(f)


def read_bytes(location: Location) -> bytes:
    """The bytes of one file (local path or URL); ``FileNotFoundError`` when it is missing."""
    if not is_url(location):
        return Path(location).read_bytes()
    store, name = split_member(location)
    return store.read_bytes(name)


def is_file_location(location: Location) -> bool:
    """Whether ``location`` (local path or URL) names a file / an S3 object, not a folder, a prefix or nothing."""
    if not is_url(location):
        return Path(location).is_file()
    try:
        store, name = split_member(location)
    except StorageError:  # a bare bucket
        return False
    return store.is_file(name)


def write_bytes_atomic(location: Location, data: bytes) -> None:
    """Write one file (local path or URL) atomically; a local parent folder is created."""
    store, name = split_member(location)
    store.write_atomic(name, data)


def write_json_atomic(location: Location, obj: object, *, indent: int | None = 2, allow_nan: bool = False,
                      default=None) -> None:
    """:func:`write_bytes_atomic` of ``json.dumps(obj, indent=indent, allow_nan=allow_nan, default=default)``
    and a newline: the toolkit's one way of writing a JSON file (ASCII, keys in the object's order).

    Raises:
        ValueError: ``obj`` holds NaN or infinity and ``allow_nan`` is False (nothing is written).
    """
    text = json.dumps(obj, indent=indent, allow_nan=allow_nan, default=default) + "\n"
    write_bytes_atomic(location, text.encode("utf-8"))


def parquet_file(location: Location) -> pq.ParquetFile:
    """A :class:`pyarrow.parquet.ParquetFile` of a file (local path or URL)."""
    import pyarrow.parquet as pq

    if not is_url(location):
        return pq.ParquetFile(location)
    store, name = split_member(location)
    return store.parquet_file(name)
