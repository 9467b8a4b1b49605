"""Reading one frame's point cloud file, whatever its format, into points and intensities.

Supported (by suffix, case-insensitive):

- ``.bin``: little-endian float32 records of ``bin_columns`` values, ``x y z intensity`` by default
  (4 columns, the KITTI layout); column 4 is the intensity, further columns are ignored.
- ``.npy``: a numeric array (N, 3) or (N, >= 4) (column 4 the intensity).
- ``.pcd``: ``DATA ascii``, ``binary`` or ``binary_compressed`` (LZF, decoded here in Python: slower);
  fields ``x y z`` and, when present, ``intensity`` (or ``intensities``, ``reflectance``); the header's
  ``VIEWPOINT`` is ignored (points are taken as sensor-frame coordinates).
- ``.ply``: ``ascii``, ``binary_little_endian`` or ``binary_big_endian``; the ``vertex`` element's
  ``x y z`` and optional intensity property; elements after the vertices (faces) are ignored.

PCD and PLY are parsed here rather than by open3d, whose readers return uninitialised values for
a truncated or malformed file instead of failing. Every format gives points (N, 3) float32 in the
sensor frame (metres) and intensity (N,) float32 or None; points with a non-finite coordinate
(e.g. organised clouds' NaN padding) are dropped. A file is a local path or an ``s3://`` URL, read
whole through :mod:`data_manifests.storage` and decoded from its bytes.
"""

from __future__ import annotations

import io
import os
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import numpy as np

from data_manifests.storage import as_location, is_url, read_bytes
from pcgen.extract.items import ExtractError, where
from pcgen.extract.kitti import read_velodyne

__all__ = ["CLOUD_SUFFIXES", "PointCloud", "read_point_cloud", "lzf_decompress"]

CLOUD_SUFFIXES = (".bin", ".npy", ".pcd", ".ply")
"""Point cloud file types a frame may be stored as."""
INTENSITY_NAMES = ("intensity", "intensities", "reflectance")
"""Field names taken as the intensity, in order of preference."""

_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8",
              ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}
_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


@dataclass(frozen=True)
class PointCloud:
    """One frame's returns."""

    points: np.ndarray
    """(N, 3) float32 positions, sensor frame, metres; all finite."""
    intensity: np.ndarray | None
    """(N,) float32 intensity as recorded (KITTI: reflectance in [0, 1]), or None when absent."""


def read_point_cloud(path: str | Path, bin_columns: int = 4, root: str | Path | None = None) -> PointCloud:
    """Read a ``.bin``, ``.npy``, ``.pcd`` or ``.ply`` point cloud (see the module docstring).

    ``path`` and ``root`` are local paths or ``s3://`` URLs; messages name the file relative to ``root``.

    Raises:
        ExtractError: the file is missing, of an unknown type, or cannot be decoded (the message
            names the file).
        OSError: an ``s3://`` file exists but cannot be fetched (a transient failure, not a bad frame).
    """
    path = as_location(path)
    given_suffix = PurePosixPath(os.fspath(path)).suffix
    suffix = given_suffix.lower()
    name = where(path, root=root)
    if suffix not in CLOUD_SUFFIXES:
        raise ExtractError(f"{name}: unknown point cloud type {given_suffix!r}; supported: {' '.join(CLOUD_SUFFIXES)}")
    try:
        data = read_bytes(path)
    except (FileNotFoundError, IsADirectoryError):
        raise ExtractError(f"{name}: point cloud file not found") from None
    except OSError as exc:
        if is_url(path):  # S3 unreachable or refusing says nothing of the frame: fail the task (Ray retries it)
            raise
        raise ExtractError(f"{name}: cannot read: {exc}") from None
    if suffix == ".bin":
        points, intensity = read_velodyne(path, bin_columns, root, data)
    elif suffix == ".npy":
        points, intensity = _read_npy(data, name)
    else:
        records = _read_pcd(data, name) if suffix == ".pcd" else _read_ply(data, name)
        points, intensity = _xyz_intensity(records, name)
    finite = np.isfinite(points).all(axis=1)
    if not finite.all():
        points = points[finite]
        intensity = None if intensity is None else intensity[finite]
    return PointCloud(
        points=np.ascontiguousarray(points, dtype=np.float32),
        intensity=None if intensity is None else np.ascontiguousarray(intensity, dtype=np.float32),
    )


def _read_npy(data: bytes, name: str) -> tuple[np.ndarray, np.ndarray | None]:
    """x, y, z (N, 3) and the intensity (column 4, or None) of the bytes of a ``.npy`` file."""
    try:
        arr = np.load(io.BytesIO(data), allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise ExtractError(f"{name}: cannot read .npy: {exc}") from None
    if arr.ndim != 2 or arr.shape[1] < 3 or not np.issubdtype(arr.dtype, np.number):
        raise ExtractError(f"{name}: expected a numeric (N, 3) or (N, >=4) array, got {arr.dtype} {arr.shape}")
    return arr[:, :3].astype(np.float32), (arr[:, 3].astype(np.float32) if arr.shape[1] >= 4 else None)


def _xyz_intensity(records: np.ndarray, name: str) -> tuple[np.ndarray, np.ndarray | None]:
    """x, y, z and the intensity field of a structured record array."""
    fields = records.dtype.names or ()
    missing = [f for f in "xyz" if f not in fields]
    if missing:
        raise ExtractError(f"{name}: no {', '.join(missing)} field(s); fields are {list(fields)}")
    points = np.stack([records[f].astype(np.float64) for f in "xyz"], axis=1)
    for key in INTENSITY_NAMES:
        if key in fields:
            return points, records[key].astype(np.float32)
    return points, None


def _header(data: bytes, end_marker: bytes, name: str, what: str) -> tuple[list[str], int]:
    """Header lines up to and including the one starting with ``end_marker``, and the offset after it."""
    pos, lines = 0, []
    while True:
        nl = data.find(b"\n", pos)
        if nl < 0 or len(lines) > 200:
            raise ExtractError(f"{name}: not a {what} file (no '{end_marker.decode()}' header line)")
        line = data[pos:nl].decode("latin-1").strip()
        pos = nl + 1
        lines.append(line)
        if line.startswith(end_marker.decode()):
            return lines, pos


def _values(text: str, count: int, name: str, what: str) -> np.ndarray:
    """``count`` numbers (float64) from whitespace-separated text."""
    tokens = text.split()
    if len(tokens) < count:
        raise ExtractError(f"{name}: {what} holds {len(tokens)} values, the header declares {count}")
    try:
        return np.array(tokens[:count], dtype=np.float64)
    except ValueError:
        raise ExtractError(f"{name}: {what} holds a value that is not a number") from None


# -- PCD ------------------------------------------------------------------------------------------
def _read_pcd(data: bytes, name: str) -> np.ndarray:
    lines, offset = _header(data, b"DATA", name, "PCD")
    head = {}
    for line in lines:
        parts = line.split()
        if parts and not parts[0].startswith("#"):
            head[parts[0]] = parts[1:]
    for key in ("FIELDS", "SIZE", "TYPE", "POINTS", "DATA"):
        if key not in head:
            raise ExtractError(f"{name}: not a PCD file (no {key} line in its header)")
    fields, sizes, types = head["FIELDS"], head["SIZE"], head["TYPE"]
    counts = head.get("COUNT", ["1"] * len(fields))
    if not len(fields) == len(sizes) == len(types) == len(counts):
        raise ExtractError(f"{name}: PCD header FIELDS, SIZE, TYPE and COUNT differ in length")
    try:
        n = int(head["POINTS"][0])
        dtype = np.dtype([
            (f if f != "_" else f"_pad{i}", _PCD_TYPES[(t, int(s))], (int(c),) if int(c) > 1 else ())
            for i, (f, s, t, c) in enumerate(zip(fields, sizes, types, counts))
        ])
    except (KeyError, ValueError, IndexError) as exc:
        raise ExtractError(f"{name}: PCD header has an unsupported or malformed field type ({exc})") from None
    mode = head["DATA"][0] if head["DATA"] else ""
    body = data[offset:]
    if mode == "ascii":
        per_point = sum(int(c) for c in counts)
        flat = _values(body.decode("latin-1"), n * per_point, name, "PCD data")
        records = np.zeros(n, dtype=dtype)
        cols = flat.reshape(n, per_point)
        start = 0
        for field_name in dtype.names:
            width = int(np.prod(dtype[field_name].shape or (1,)))
            records[field_name] = cols[:, start:start + width].reshape(records[field_name].shape)
            start += width
        return records
    if mode == "binary":
        if len(body) < n * dtype.itemsize:
            raise ExtractError(f"{name}: PCD data holds {len(body)} bytes, {n} points need {n * dtype.itemsize}")
        return np.frombuffer(body, dtype=dtype.newbyteorder("<"), count=n)
    if mode == "binary_compressed":
        if len(body) < 8:
            raise ExtractError(f"{name}: binary_compressed PCD data is truncated")
        packed, unpacked = (int(v) for v in np.frombuffer(body[:8], "<u4"))
        raw = lzf_decompress(body[8:8 + packed], unpacked, name)
        if len(raw) != n * dtype.itemsize:
            raise ExtractError(
                f"{name}: binary_compressed PCD data unpacks to {len(raw)} bytes, {n} points need {n * dtype.itemsize}"
            )
        # PCL stores the compressed data field by field (all x, then all y, ...).
        records = np.zeros(n, dtype=dtype)
        start = 0
        for field_name in dtype.names:
            sub = dtype[field_name]
            size = n * sub.itemsize
            column = np.frombuffer(raw[start:start + size], dtype=sub.base.newbyteorder("<"))
            records[field_name] = column.reshape(records[field_name].shape)
            start += size
        return records
    raise ExtractError(f"{name}: unknown PCD DATA mode {mode!r} (ascii, binary or binary_compressed)")


def lzf_decompress(packed: bytes, size: int, name: str = "<data>") -> bytes:
    """LZF decompression (liblzf's format, used by PCD ``binary_compressed``) into ``size`` bytes."""
    out = bytearray()
    ip, n = 0, len(packed)
    while ip < n:
        ctrl = packed[ip]
        ip += 1
        if ctrl < 32:  # a literal run of ctrl + 1 bytes
            run = ctrl + 1
            if ip + run > n:
                raise ExtractError(f"{name}: corrupt LZF data (literal run past the end)")
            out += packed[ip:ip + run]
            ip += run
            continue
        length = ctrl >> 5  # a back reference
        if length == 7:
            if ip >= n:
                raise ExtractError(f"{name}: corrupt LZF data (truncated back reference)")
            length += packed[ip]
            ip += 1
        if ip >= n:
            raise ExtractError(f"{name}: corrupt LZF data (truncated back reference)")
        ref = len(out) - ((ctrl & 0x1F) << 8) - packed[ip] - 1
        ip += 1
        length += 2
        if ref < 0:
            raise ExtractError(f"{name}: corrupt LZF data (reference before the start)")
        if ref + length <= len(out):
            out += out[ref:ref + length]
        else:  # overlapping copy, byte by byte
            for k in range(length):
                out.append(out[ref + k])
    if len(out) != size:
        raise ExtractError(f"{name}: LZF data unpacks to {len(out)} bytes, the header says {size}")
    return bytes(out)


# -- PLY ------------------------------------------------------------------------------------------
def _read_ply(data: bytes, name: str) -> np.ndarray:
    if not data.startswith(b"ply"):
        raise ExtractError(f"{name}: not a PLY file (first line is not 'ply')")
    lines, offset = _header(data, b"end_header", name, "PLY")
    fmt, elements = None, []  # [(name, count, [(prop, type)] or None for list properties)]
    for line in lines[1:]:
        parts = line.split()
        if not parts:
            continue
        if parts[0] == "format" and len(parts) >= 2:
            fmt = parts[1]
        elif parts[0] == "element" and len(parts) == 3 and parts[2].isdigit():
            elements.append((parts[1], int(parts[2]), []))
        elif parts[0] == "property" and elements:
            if parts[1] == "list":
                elements[-1][2].append((parts[-1], None))
            elif len(parts) == 3 and parts[1] in _PLY_TYPES:
                elements[-1][2].append((parts[2], _PLY_TYPES[parts[1]]))
            else:
                raise ExtractError(f"{name}: unsupported PLY property line {line!r}")
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise ExtractError(f"{name}: unknown PLY format {fmt!r}")
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise ExtractError(f"{name}: PLY header has no 'element vertex N' line")
    before = elements[: names.index("vertex")]
    _, n, props = elements[names.index("vertex")]
    if any(t is None for _, t in props) or any(t is None for e in before for _, t in e[2]):
        raise ExtractError(f"{name}: PLY list properties in or before the vertex element are not supported")
    order = "<" if fmt != "binary_big_endian" else ">"
    dtype = np.dtype([(p, order + t) for p, t in props])
    body = data[offset:]
    if fmt == "ascii":
        text_lines = body.decode("latin-1").splitlines()
        skip = sum(e[1] for e in before)
        flat = _values("\n".join(text_lines[skip:skip + n]), n * len(props), name, "PLY vertex data")
        cols = flat.reshape(n, len(props))
        records = np.zeros(n, dtype=dtype)
        for k, (p, _) in enumerate(props):
            records[p] = cols[:, k]
        return records
    skip = sum(e[1] * np.dtype([(p, t) for p, t in e[2]]).itemsize for e in before)
    if len(body) < skip + n * dtype.itemsize:
        raise ExtractError(f"{name}: PLY data holds {len(body)} bytes, {n} vertices need {skip + n * dtype.itemsize}")
    return np.frombuffer(body, dtype=dtype, count=n, offset=skip)
