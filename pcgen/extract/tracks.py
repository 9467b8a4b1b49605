"""The generic tracks format: box and pose tables of a folder of frames.

Layout of ``ROOT``::

    frames/<frame>.bin|.npy|.pcd|.ply   one point cloud per frame, sensor frame (x forward, y left, z up), metres
    boxes.csv  (or boxes.parquet)       one row per (frame, track): the vehicle's 3D box in that frame
    poses.csv  (or poses.parquet)       optional: the sensor's pose in a world frame, one row per frame

``boxes`` columns (any order; other columns are ignored): ``frame`` (the frame file's name without
suffix), ``track_id`` (letters, digits, ``.``, ``_``, ``-``), ``category``, ``x y z`` (box
**centre**, sensor frame, metres), ``length width height`` (metres, along heading, left, up),
``yaw`` (heading in radians about +z, counter-clockwise from +x).

``poses`` columns: ``frame`` and ``m00 m01 m02 m03 m10 ... m33``: the 4 x 4 ``world_from_sensor``
matrix, row-major (``p_world = M @ p_sensor``); the last row must be ``0 0 0 1`` and the rotation
a rotation. The extraction records each sweep's ``world_from_box`` from it.

Rows are located for messages as ``boxes.csv line N`` (the header is line 1) or ``boxes.parquet row N``
(from 0). ``ROOT`` is a local folder or an ``s3://`` prefix (:mod:`data_manifests.storage`).
"""

from __future__ import annotations

import csv
import io
import math
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import numpy as np

from data_manifests.storage import Storage, as_location, read_bytes, read_table
from pcgen.extract.geometry import ROTATION_TOLERANCE, rotation_error
from pcgen.extract.items import LayoutError, where

__all__ = [
    "BOX_COLUMNS",
    "POSE_COLUMNS",
    "TRACK_ID_PATTERN",
    "BoxRow",
    "PoseRow",
    "RowProblem",
    "find_table",
    "read_boxes",
    "read_poses",
]

BOX_COLUMNS = ("frame", "track_id", "category", "x", "y", "z", "length", "width", "height", "yaw")
"""Columns every ``boxes`` table must have."""
POSE_COLUMNS = ("frame",) + tuple(f"m{i}{j}" for i in range(4) for j in range(4))
"""Columns of a ``poses`` table: the frame and the row-major 4 x 4 world_from_sensor matrix."""
TRACK_ID_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
"""Track ids become part of instance ids and file names."""


@dataclass(frozen=True)
class BoxRow:
    """One box of the ``boxes`` table."""

    frame: str
    track_id: str
    category: str
    centre: tuple[float, float, float]
    """Box centre, sensor frame, metres."""
    size_m: tuple[float, float, float]
    """(length, width, height), metres."""
    yaw: float
    """Heading about +z, radians."""
    where: str
    """``"boxes.csv line 7"``."""


@dataclass(frozen=True)
class PoseRow:
    """One sensor pose of the ``poses`` table."""

    frame: str
    world_from_sensor: np.ndarray
    """(4, 4) float64."""
    where: str


@dataclass(frozen=True)
class RowProblem:
    """A table row that could not be read."""

    where: str
    track_id: str | None
    """The row's track id when it could be read (``boxes`` only)."""
    category: str | None
    frame: str | None
    message: str
    """What is wrong, naming the file and line."""


def find_table(root: Storage, stem: str, required: bool) -> Path | str | None:
    """The location of ``ROOT/<stem>.csv`` or ``ROOT/<stem>.parquet`` (a path, or a URL on S3);
    a LayoutError when both or (if required) neither exist."""
    found = [root.member(name) for name in (f"{stem}.csv", f"{stem}.parquet") if root.is_file(name)]
    if len(found) == 2:
        raise LayoutError(f"{root}: both {stem}.csv and {stem}.parquet exist; keep one")
    if not found:
        if required:
            raise LayoutError(f"{root}: no {stem}.csv or {stem}.parquet (the tracks format needs one)")
        return None
    return found[0]


def _rows(path: Path | str, columns: tuple[str, ...], root: Path | str) -> Iterator[tuple[str, dict[str, str]]]:
    """(location, {column: text}) per data row of a CSV or Parquet table; LayoutError for a bad header."""
    path = as_location(path)
    name = where(path, root=root)
    if PurePosixPath(str(path)).suffix == ".csv":
        try:
            data = read_bytes(path)
        except OSError as exc:
            raise LayoutError(f"{name}: cannot read: {exc}") from None
        # Decoded as open(path, newline="", encoding="utf-8-sig") would: a spreadsheet's BOM is not part of the header.
        with io.TextIOWrapper(io.BytesIO(data), encoding="utf-8-sig", newline="") as f:
            reader = csv.reader(f)
            try:
                header = [h.strip() for h in next(reader)]
            except StopIteration:
                raise LayoutError(f"{name}: empty file (expected a header line with {', '.join(columns)})") from None
            except (csv.Error, UnicodeDecodeError) as exc:
                raise LayoutError(f"{name} line 1: cannot parse the header: {exc}") from None
            missing = [c for c in columns if c not in header]
            if missing:
                raise LayoutError(f"{name} line 1: header lacks column(s) {missing}; needs {', '.join(columns)}")
            idx = {c: header.index(c) for c in columns}
            try:
                for values in reader:
                    loc = f"{name} line {reader.line_num}"
                    if not values or all(not v.strip() for v in values):
                        continue
                    if len(values) != len(header):
                        yield loc, {"__error__": f"expected {len(header)} comma-separated values, got {len(values)}",
                                    **{c: values[i].strip() for c, i in idx.items() if i < len(values)}}
                        continue
                    yield loc, {c: values[i].strip() for c, i in idx.items()}
            except (csv.Error, UnicodeDecodeError) as exc:
                raise LayoutError(f"{name} line {reader.line_num}: cannot parse: {exc}") from None
        return
    import pyarrow as pa

    try:
        table = read_table(path)
    except (OSError, pa.ArrowException) as exc:
        raise LayoutError(f"{name}: cannot read Parquet: {exc}") from None
    missing = [c for c in columns if c not in table.column_names]
    if missing:
        raise LayoutError(f"{name}: lacks column(s) {missing}; needs {', '.join(columns)}")
    for c in ("frame", "track_id"):
        kind = table.schema.field(c).type if c in columns else None
        if kind is not None and not (pa.types.is_string(kind) or pa.types.is_integer(kind)):
            raise LayoutError(f"{name}: column {c!r} is {kind}; expected strings or integers")
    data = {c: table.column(c).to_pylist() for c in columns}
    for r in range(table.num_rows):
        yield f"{name} row {r}", {c: "" if data[c][r] is None else str(data[c][r]) for c in columns}


def _number(row: dict[str, str], col: str) -> float:
    try:
        v = float(row[col])
    except (KeyError, ValueError):
        raise ValueError(f"{col} is not a number: {row.get(col, '')!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{col} is not finite: {row[col]!r}")
    return v


def read_boxes(path: Path | str, root: Path | str) -> tuple[list[BoxRow], list[RowProblem]]:
    """The rows of a ``boxes`` table (a path or URL; ``root`` its folder) and the rows that could not be read.

    Raises:
        LayoutError: the table cannot be read at all or lacks a required column.
    """
    boxes, problems = [], []
    for loc, row in _rows(path, BOX_COLUMNS, root):
        frame, track, category = row.get("frame", ""), row.get("track_id", ""), row.get("category", "")
        try:
            if "__error__" in row:
                raise ValueError(row["__error__"])
            if not frame:
                raise ValueError("frame is empty")
            if not TRACK_ID_PATTERN.match(track):
                raise ValueError(f"track_id {track!r} may only hold letters, digits, '.', '_' and '-'")
            if not category:
                raise ValueError("category is empty")
            size = tuple(_number(row, c) for c in ("length", "width", "height"))
            if min(size) <= 0:
                raise ValueError(f"length, width and height must be positive, got {size[0]:g} {size[1]:g} {size[2]:g}")
            centre = tuple(_number(row, c) for c in ("x", "y", "z"))
            boxes.append(BoxRow(frame, track, category, centre, size, _number(row, "yaw"), loc))
        except ValueError as exc:
            ok_track = track if TRACK_ID_PATTERN.match(track) else None
            problems.append(RowProblem(loc, ok_track, category or None, frame or None, f"{loc}: {exc}"))
    return boxes, problems


def read_poses(path: Path | str, root: Path | str) -> tuple[dict[str, PoseRow], dict[str, str]]:
    """Sensor poses by frame of a ``poses`` table (a path or URL; ``root`` its folder), and the frames
    whose pose row is unusable (frame -> message).

    Raises:
        LayoutError: the table cannot be read at all or lacks a required column.
    """
    poses: dict[str, PoseRow] = {}
    problems: dict[str, str] = {}
    for loc, row in _rows(path, POSE_COLUMNS, root):
        frame = row.get("frame", "")
        try:
            if "__error__" in row:
                raise ValueError(row["__error__"])
            if not frame:
                raise ValueError("frame is empty")
            m = np.array([_number(row, c) for c in POSE_COLUMNS[1:]], dtype=np.float64).reshape(4, 4)
            if np.abs(m[3] - (0.0, 0.0, 0.0, 1.0)).max() > 1e-6:
                raise ValueError(f"the last matrix row must be 0 0 0 1, got {' '.join(f'{v:g}' for v in m[3])}")
            err = rotation_error(m[:3, :3])
            if err > ROTATION_TOLERANCE:
                raise ValueError(f"the rotation part is not a rotation (off by {err:.3g})")
            if frame in poses or frame in problems:
                raise ValueError(f"frame {frame!r} has a second pose row")
            poses[frame] = PoseRow(frame, m, loc)
        except ValueError as exc:
            if frame:
                poses.pop(frame, None)
                problems.setdefault(frame, f"{loc}: {exc}")
            else:
                raise LayoutError(f"{loc}: {exc}") from None
    return poses, problems
