"""The unit of extraction work: one tracked vehicle and its labelled frames, plus the errors.

A :class:`TrackItem` is what the planner (:mod:`pcgen.extract.plan`) makes of the labels of one
vehicle: its boxes, one :class:`FrameBox` per labelled frame, each with the point cloud file to
crop. Items are small and picklable; the batch job (:mod:`pcgen.extract.job`) turns each into the
sweep rows of one instance. Problems found while planning travel with the item (``problem`` on the
track, ``problem`` on one frame) so that the job records them in the manifest like any other.
"""

from __future__ import annotations

import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from data_manifests.storage import is_url
from pcgen.job import InstanceError, JobError

__all__ = [
    "ExtractError",
    "LayoutError",
    "FrameBox",
    "TrackItem",
    "where",
    "track_size",
    "track_category",
    "frame_sort_key",
]


class ExtractError(InstanceError):
    """One track, frame or input line cannot be used; the message names the file (and line)."""


class LayoutError(JobError):
    """The input folder cannot be read at all (missing ROOT, wrong layout): a job-level error."""


def _relative(path: str | Path, root: str | Path | None) -> str:
    """``path`` relative to ``root`` when inside it (local paths or ``s3://`` URLs), else all of it."""
    if is_url(path):
        url, base = os.fspath(path), os.fspath(root).rstrip("/") if root is not None else None
        return url[len(base) + 1:] if base and url.startswith(base + "/") else url
    p = Path(path)
    if root is not None:
        try:
            p = p.relative_to(root)
        except ValueError:
            pass
    return p.as_posix()


def where(path: str | Path, line: int | None = None, root: str | Path | None = None) -> str:
    """``"label_02/0000.txt line 17"``: a file (relative to ``root`` when inside it) and a line.

    ``path`` and ``root`` are local paths or ``s3://`` URLs; a file outside ``root`` is named in full.
    """
    text = _relative(path, root)
    return f"{text} line {line}" if line is not None else text


@dataclass(frozen=True)
class FrameBox:
    """One labelled frame of a track: the 3D box of the vehicle and the scan it is cut from."""

    frame_id: str
    """The source frame, as in its file name (KITTI: ``"000042"``)."""
    cloud_path: str
    """Point cloud file of the frame (a local path or an ``s3://`` URL), in sensor coordinates."""
    sensor_from_box: np.ndarray
    """(4, 4) float64 box pose: box frame (x heading, y left, z up, origin the box centre) to sensor frame."""
    label: str
    """Where the box came from, e.g. ``"label_02/0000.txt line 17"`` (for messages and provenance)."""
    size_m: tuple[float, float, float]
    """This frame's labelled (length, width, height) in metres (the track uses their median)."""
    world_from_sensor: np.ndarray | None = None
    """(4, 4) float64 sensor pose in the world (generic format with ``poses.csv``), else None."""
    problem: str | None = None
    """Why this frame cannot be used (found while planning); the job drops it with this reason."""


@dataclass(frozen=True)
class TrackItem:
    """One vehicle to extract: one instance of the output, one sweep per usable frame."""

    instance_id: str
    """Key of the vehicle in every shard, e.g. ``"kitti-tracking_0000_t0003"``."""
    source: str
    """The label file the track comes from, as a path or ``s3://`` URL (the ``source`` column)."""
    format: str
    """Input format name (``kitti-tracking``, ``kitti-object``, ``tracks``)."""
    track_id: str | None
    """The source's track id (None for single-frame sets such as KITTI object)."""
    category: str
    """The track's category (most frequent label of its frames)."""
    frames: tuple[FrameBox, ...] = ()
    """Labelled frames in frame order."""
    size_m: tuple[float, float, float] = (1.0, 1.0, 1.0)
    """(length, width, height) in metres used for every frame: the median of the frames' labels."""
    provenance: dict = field(default_factory=dict)
    """Extra JSON-ready facts for the manifest's source record (sequence, calibration file, ...)."""
    problem: str | None = None
    """Why the whole track cannot be used (found while planning); the job records it as a failure."""


def frame_sort_key(frame_id: str) -> tuple:
    """Numeric frame ids in numeric order, then any others by name (``"9" < "10" < "a"``)."""
    return (0, int(frame_id), frame_id) if frame_id.isdigit() else (1, 0, frame_id)


def track_size(sizes: list[tuple[float, float, float]]) -> tuple[float, float, float]:
    """Median (length, width, height) over a track's frames: one size per vehicle."""
    med = np.median(np.asarray(sizes, dtype=np.float64), axis=0)
    return (float(med[0]), float(med[1]), float(med[2]))


def track_category(categories: list[str]) -> str:
    """The most frequent category of a track's frames; ties go to the one seen first."""
    counts = Counter(categories)
    best = max(counts.values())
    return next(c for c in categories if counts[c] == best)
