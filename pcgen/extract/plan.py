"""Planning an extraction: read every label of an input folder and make one item per vehicle.

:func:`plan_extraction` reads the labels, calibrations, box and pose tables (small files) of
``ROOT`` and returns an :class:`ExtractPlan`: one :class:`~pcgen.extract.items.TrackItem` per
vehicle of a wanted category, in instance-id order, with the box pose of every labelled frame in
sensor coordinates. Scans are not read here (the job does, in its workers).

``ROOT`` is a local folder or an ``s3://bucket/prefix``, reached through a
:class:`~data_manifests.storage.Storage`; file locations in the items (scans, the ``source`` label
file) are then paths or URLs, while messages and the recorded input hashes name files relative to
the layout folder, so they are the same for the same data wherever it lies.

Layouts (KITTI: ``ROOT`` or ``ROOT/training``):

- ``kitti-tracking``: ``velodyne/<seq>/<frame:06d>.bin``, ``label_02/<seq>.txt``, ``calib/<seq>.txt``;
  instance ``<prefix>_<seq>_t<track:04d>``.
- ``kitti-object``: ``velodyne/<frame>.bin``, ``label_2/<frame>.txt``, ``calib/<frame>.txt``; every
  box a one-sweep set, instance ``<prefix>_<frame>_o<index:02d>`` (index = label line - 1).
- ``tracks``: see :mod:`pcgen.extract.tracks`; instance ``<prefix>_<track_id>``.

Bad input does not stop the plan: a track whose calibration is missing, which has a malformed label
line, too few labelled frames or two boxes in one frame gets a ``problem`` (recorded by the job as a
failure naming the file and line); a frame whose scan or pose is missing gets a frame ``problem``
(dropped by the job). Label lines that belong to no track of a wanted category are ignored; lines
that cannot be told apart become one failed item ``<prefix>_<seq>_labels`` (``<prefix>_boxes``).
Only a folder that is not of the format at all is a :class:`~pcgen.extract.items.LayoutError`.
"""

from __future__ import annotations

import hashlib
import logging
from collections import defaultdict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import numpy as np

from data_manifests.storage import Storage, StorageError, is_url, open_storage
from pcgen.extract.clouds import CLOUD_SUFFIXES
from pcgen.extract.config import ExtractConfig
from pcgen.extract.geometry import box_pose_from_yaw
from pcgen.extract.items import (
    ExtractError,
    FrameBox,
    LayoutError,
    TrackItem,
    frame_sort_key,
    track_category,
    track_size,
    where,
)
from pcgen.extract.kitti import (
    KittiCalibration,
    LabelProblem,
    read_calibration,
    read_object_labels,
    read_tracking_labels,
    rect_from_box,
)
from pcgen.extract.tracks import find_table, read_boxes, read_poses

__all__ = ["ExtractPlan", "plan_extraction", "KITTI_TRACKING_LAYOUT", "KITTI_OBJECT_LAYOUT", "TRACKS_LAYOUT"]

log = logging.getLogger(__name__)

KITTI_TRACKING_LAYOUT = "velodyne/<seq>/<frame>.bin, label_02/<seq>.txt, calib/<seq>.txt"
KITTI_OBJECT_LAYOUT = "velodyne/<frame>.bin, label_2/<frame>.txt, calib/<frame>.txt"
TRACKS_LAYOUT = "frames/<frame>.bin|.npy|.pcd|.ply, boxes.csv|boxes.parquet, optional poses.csv|poses.parquet"
_MAX_LISTED = 3
_S3_READERS = 16
"""Threads fetching the label and calibration objects of an ``s3://`` input."""


@dataclass(frozen=True)
class ExtractPlan:
    """What an extraction will do."""

    format: str
    root: Path | str
    """The layout folder (``ROOT`` or ``ROOT/training``): a path, or the normalised ``s3://`` URL."""
    items: list[TrackItem]
    """One per vehicle (and per unattributable problem), sorted by instance id."""
    inputs: dict[str, str] = field(default_factory=dict)
    """sha256 of every label, calibration, box and pose file read, by path relative to ``root``
    (the same for a local folder and an ``s3://`` copy of it)."""


def plan_extraction(root: str | Path, config: ExtractConfig) -> ExtractPlan:
    """Read the labels under ``root`` (a folder or an ``s3://`` prefix) in ``config.format``; see the module docstring.

    Raises:
        LayoutError: ``root`` is missing, cannot be reached, or is not of the format.
    """
    store = _open_root(root)
    planners = {"kitti-tracking": _plan_kitti_tracking, "kitti-object": _plan_kitti_object, "tracks": _plan_tracks}
    try:
        base, items, inputs = planners[config.format](store, config)
    except OSError as exc:  # S3 unreachable or refusing mid-way (a local error is raised as before)
        if not is_url(store):
            raise
        raise LayoutError(f"{store}: cannot read the inputs: {exc}") from None
    items = sorted(items, key=lambda it: it.instance_id)
    ids = [it.instance_id for it in items]
    if len(set(ids)) != len(ids):
        dupes = sorted({i for i in ids if ids.count(i) > 1})
        raise LayoutError(f"{base}: duplicate instance ids {dupes[:5]}")
    return ExtractPlan(format=config.format, root=base.location, items=items, inputs=dict(sorted(inputs.items())))


# -- helpers --------------------------------------------------------------------------------------
def _open_root(root: str | Path) -> Storage:
    """The storage of ``ROOT``; a LayoutError when nothing is there (a local file is left to the planners)."""
    try:
        store = open_storage(root)
        if is_url(store):
            if not store.exists():
                raise LayoutError(f"{store}: no such folder (no object under this S3 prefix; "
                                  "ROOT is a local folder or s3://bucket/prefix)")
        elif not Path(root).exists():
            raise LayoutError(f"{store}: no such folder")
    except StorageError as exc:
        raise LayoutError(str(exc)) from None
    return store


def _layout_root(root: Storage, marker: str, what: str, layout: str) -> Storage:
    """``root`` or ``root/training``, the first with a ``marker/`` folder."""
    if not root.exists():  # locally: a file
        raise LayoutError(f"{root}: not a folder")
    for base in (root, root.child("training")):
        if base.is_dir(marker):
            return base
    raise LayoutError(f"{root}: not a {what} folder: no {marker}/ in it or in training/ (expected {layout})")


def _need_dir(root: Storage, name: str, layout: str) -> Storage:
    """The sub-folder ``name`` of ``root``; a LayoutError naming it when it is missing."""
    if not root.is_dir(name):
        raise LayoutError(f"{root.member(name)}: no such folder (expected {layout})")
    return root.child(name)


def _summary(messages: list[str]) -> str:
    text = "; ".join(messages[:_MAX_LISTED])
    return text + (f"; and {len(messages) - _MAX_LISTED} more" if len(messages) > _MAX_LISTED else "")


def _hash(inputs: dict[str, str], base: Storage, name: str) -> None:
    """Record the sha256 of member ``name`` of ``base`` (a file of the layout) under that name."""
    inputs[name] = base.sha256(name)


def _read_hashed(inputs: dict[str, str], base: Storage, names: list[str]) -> dict[str, bytes | None]:
    """The bytes of the members ``names`` of ``base``, their sha256 recorded under their names.

    A missing member (or a local one that cannot be read) maps to None and is not hashed; its reader,
    given no bytes, reads it again and says why. Objects in S3 are fetched by several threads (one
    request each); one that exists but cannot be fetched is a StorageError (the inputs cannot be read).
    """
    def fetch(name: str) -> bytes | None:
        try:
            return base.read_bytes(name)
        except FileNotFoundError:
            return None
        except OSError as exc:
            if is_url(base):
                raise StorageError(f"{base.member(name)}: {exc}") from exc
            return None

    if is_url(base) and len(names) > 1:
        with ThreadPoolExecutor(max_workers=_S3_READERS) as pool:
            blobs = dict(zip(names, pool.map(fetch, names)))
    else:
        blobs = {name: fetch(name) for name in names}
    for name, data in blobs.items():
        if data is not None:
            inputs[name] = hashlib.sha256(data).hexdigest()
    return blobs


def _split_problems(problems: list[LabelProblem], config: ExtractConfig) -> tuple[dict[int, list[str]], list[str]]:
    """Label problems by track id, and those that cannot be given to a track; unwanted types dropped."""
    by_track: dict[int, list[str]] = defaultdict(list)
    loose: list[str] = []
    for p in problems:
        if p.type is not None and not config.wants(p.type):
            log.debug("ignoring a bad label line of an unwanted type: %s", p.message)
        elif p.track_id is not None and p.track_id >= 0:
            by_track[p.track_id].append(p.message)
        else:
            loose.append(p.message)
    return by_track, loose


def _sensor_from_box(calib: KittiCalibration, box) -> np.ndarray:
    """(4, 4) a KITTI label's box pose in the Velodyne frame."""
    return calib.velo_from_rect @ rect_from_box(box)


# -- KITTI label files ----------------------------------------------------------------------------
@dataclass(frozen=True)
class _LabelFile:
    """One KITTI label file (a tracking sequence or an object frame) and its calibration, read."""

    stem: str
    """The sequence (``"0000"``) or frame (``"000042"``)."""
    label: Path | str
    """Location of ``<label_dir>/<stem>.txt``."""
    data: bytes | None
    """Its bytes (None when unreadable: the label reader then says why)."""
    calib_path: Path | str
    """Location of ``calib/<stem>.txt``."""
    calib: KittiCalibration | None
    calib_problem: str | None
    """Why there is no calibration (the message names the file), or None."""


def _label_files(base: Storage, label_dir: str, what: str, inputs: dict[str, str]) -> list[_LabelFile]:
    """Every ``<label_dir>/*.txt`` of ``base`` by name, with its calibration; each file read is hashed into ``inputs``."""
    names = base.child(label_dir).list("*.txt")
    if not names:
        raise LayoutError(f"{base.member(label_dir)}: no label files ({what})")
    stems = [PurePosixPath(n).stem for n in names]
    labels = [f"{label_dir}/{n}" for n in names]
    calibs = [f"calib/{stem}.txt" for stem in stems]
    blobs = _read_hashed(inputs, base, labels + calibs)
    files = []
    for stem, label, calib_name in zip(stems, labels, calibs):
        calib_path = base.member(calib_name)
        try:
            calib, problem = read_calibration(calib_path, base.location, blobs[calib_name]), None
        except ExtractError as exc:
            calib, problem = None, str(exc)
        files.append(_LabelFile(stem, base.member(label), blobs[label], calib_path, calib, problem))
    return files


# -- KITTI tracking -------------------------------------------------------------------------------
def _plan_kitti_tracking(store: Storage, config: ExtractConfig) -> tuple[Storage, list[TrackItem], dict[str, str]]:
    base = _layout_root(store, "label_02", "KITTI tracking", KITTI_TRACKING_LAYOUT)
    velo = _need_dir(base, "velodyne", KITTI_TRACKING_LAYOUT)
    root = base.location
    prefix, min_frames = config.resolved_id_prefix, config.resolved_min_frames
    items: list[TrackItem] = []
    inputs: dict[str, str] = {}
    for lf in _label_files(base, "label_02", "<seq>.txt", inputs):
        seq, label_path = lf.stem, lf.label
        labels, problems = read_tracking_labels(label_path, root, lf.data)
        by_track, loose = _split_problems(problems, config)
        groups: dict[int, list] = defaultdict(list)
        for lab in labels:
            if lab.track_id >= 0 and lab.box is not None and config.wants(lab.type):
                groups[lab.track_id].append(lab)
        source = str(label_path)
        for tid in sorted(set(groups) | set(by_track)):
            rows = sorted(groups.get(tid, []), key=lambda lab: (lab.frame, lab.line))
            issues = list(by_track.get(tid, []))
            seen: dict[int, int] = {}
            for lab in rows:
                if lab.frame in seen:
                    issues.append(f"{where(label_path, lab.line, root)}: track {tid} has a second box in frame {lab.frame} "
                                  f"(first on line {seen[lab.frame]})")
                seen.setdefault(lab.frame, lab.line)
            if lf.calib_problem is not None:
                issues.insert(0, lf.calib_problem)
            if not issues and len(rows) < min_frames:
                issues.append(f"{where(label_path, root=root)}: track {tid} has {len(rows)} labelled frame(s), "
                              f"fewer than min_frames {min_frames}")
            frames = tuple(
                FrameBox(
                    frame_id=f"{lab.frame:06d}",
                    cloud_path=str(velo.member(f"{seq}/{lab.frame:06d}.bin")),
                    sensor_from_box=_sensor_from_box(lf.calib, lab.box),
                    label=where(label_path, lab.line, root),
                    size_m=lab.box.size_m,
                )
                for lab in rows
            ) if not issues else ()
            items.append(
                TrackItem(
                    instance_id=f"{prefix}_{seq}_t{tid:04d}",
                    source=source,
                    format=config.format,
                    track_id=str(tid),
                    category=track_category([lab.type for lab in rows]) if rows else "unknown",
                    frames=frames,
                    size_m=track_size([lab.box.size_m for lab in rows]) if rows else (1.0, 1.0, 1.0),
                    provenance={"sequence": seq, "calib": where(lf.calib_path, root=root)},
                    problem=_summary(issues) if issues else None,
                )
            )
        if loose:
            items.append(_loose_item(f"{prefix}_{seq}_labels", source, config, loose, "label line(s)"))
    return base, items, inputs


def _loose_item(instance_id: str, source: str, config: ExtractConfig, messages: list[str], what: str) -> TrackItem:
    return TrackItem(
        instance_id=instance_id,
        source=source,
        format=config.format,
        track_id=None,
        category="unknown",
        problem=f"{len(messages)} {what} that name no track: {_summary(messages)}",
    )


# -- KITTI object ---------------------------------------------------------------------------------
def _plan_kitti_object(store: Storage, config: ExtractConfig) -> tuple[Storage, list[TrackItem], dict[str, str]]:
    base = _layout_root(store, "label_2", "KITTI object", KITTI_OBJECT_LAYOUT)
    velo = _need_dir(base, "velodyne", KITTI_OBJECT_LAYOUT)
    root = base.location
    prefix = config.resolved_id_prefix
    items: list[TrackItem] = []
    inputs: dict[str, str] = {}
    for lf in _label_files(base, "label_2", "<frame>.txt", inputs):
        frame, label_path = lf.stem, lf.label
        labels, problems = read_object_labels(label_path, root, lf.data)
        wanted = [lab for lab in labels if lab.box is not None and config.wants(lab.type)]
        for lab in wanted:
            frames = () if lf.calib_problem else (
                FrameBox(
                    frame_id=frame,
                    cloud_path=str(velo.member(f"{frame}.bin")),
                    sensor_from_box=_sensor_from_box(lf.calib, lab.box),
                    label=where(label_path, lab.line, root),
                    size_m=lab.box.size_m,
                ),
            )
            items.append(
                TrackItem(
                    instance_id=f"{prefix}_{frame}_o{lab.index:02d}",
                    source=str(label_path),
                    format=config.format,
                    track_id=None,
                    category=lab.type,
                    frames=frames,
                    size_m=lab.box.size_m,
                    provenance={"calib": where(lf.calib_path, root=root), "label_line": lab.line},
                    problem=lf.calib_problem,
                )
            )
        for p in problems:
            if config.wants(p.type or ""):
                items.append(
                    TrackItem(
                        instance_id=f"{prefix}_{frame}_o{p.line - 1:02d}",
                        source=str(label_path),
                        format=config.format,
                        track_id=None,
                        category=p.type or "unknown",
                        problem=p.message,
                    )
                )
    return base, items, inputs


# -- generic tracks -------------------------------------------------------------------------------
def _frame_index(frames: Storage) -> dict[str, list[str]]:
    """Names of the point cloud files directly in ``frames/``, by name without suffix."""
    index: dict[str, list[str]] = defaultdict(list)
    for name in frames.list():
        if PurePosixPath(name).suffix.lower() in CLOUD_SUFFIXES:
            index[PurePosixPath(name).stem].append(name)
    return index


def _plan_tracks(store: Storage, config: ExtractConfig) -> tuple[Storage, list[TrackItem], dict[str, str]]:
    frames_dir = _need_dir(store, "frames", TRACKS_LAYOUT)
    root = store.location
    box_path = find_table(store, "boxes", required=True)
    pose_path = find_table(store, "poses", required=False)
    inputs: dict[str, str] = {}
    _hash(inputs, store, where(box_path, root=root))
    boxes, problems = read_boxes(box_path, root)
    poses, pose_problems = ({}, {})
    if pose_path is not None:
        _hash(inputs, store, where(pose_path, root=root))
        poses, pose_problems = read_poses(pose_path, root)
    files = _frame_index(frames_dir)
    prefix, min_frames = config.resolved_id_prefix, config.resolved_min_frames
    source = str(box_path)

    by_track: dict[str, list[str]] = defaultdict(list)
    loose: list[str] = []
    for p in problems:
        if p.category is not None and not config.wants(p.category):
            continue
        (by_track[p.track_id] if p.track_id is not None else loose).append(p.message)
    groups: dict[str, list] = defaultdict(list)
    for b in boxes:
        if config.wants(b.category):
            groups[b.track_id].append(b)

    items: list[TrackItem] = []
    for tid in sorted(set(groups) | set(by_track)):
        rows = sorted(groups.get(tid, []), key=lambda b: frame_sort_key(b.frame))
        issues = list(by_track.get(tid, []))
        seen: dict[str, str] = {}
        for b in rows:
            if b.frame in seen:
                issues.append(f"{b.where}: track {tid!r} has a second box in frame {b.frame!r} (first at {seen[b.frame]})")
            seen.setdefault(b.frame, b.where)
        if not issues and len(rows) < min_frames:
            issues.append(f"{where(box_path, root=root)}: track {tid!r} has {len(rows)} labelled frame(s), "
                          f"fewer than min_frames {min_frames}")
        frames = tuple(_tracks_frame(b, frames_dir, files, poses, pose_problems, pose_path, root)
                       for b in rows) if not issues else ()
        provenance = {"boxes": where(box_path, root=root)}
        if pose_path is not None:
            provenance["poses"] = where(pose_path, root=root)
        items.append(
            TrackItem(
                instance_id=f"{prefix}_{tid}",
                source=source,
                format=config.format,
                track_id=tid,
                category=track_category([b.category for b in rows]) if rows else "unknown",
                frames=frames,
                size_m=track_size([b.size_m for b in rows]) if rows else (1.0, 1.0, 1.0),
                provenance=provenance,
                problem=_summary(issues) if issues else None,
            )
        )
    if loose:
        items.append(_loose_item(f"{prefix}_boxes", source, config, loose, "box row(s)"))
    return store, items, inputs


def _tracks_frame(b, frames_dir: Storage, files: dict[str, list[str]], poses: dict, pose_problems: dict[str, str],
                  pose_path: Path | str | None, root: Path | str) -> FrameBox:
    """The FrameBox of one box row: its cloud file and pose, or the problem that makes it unusable."""
    problem = None
    found = files.get(b.frame, [])
    if not found:
        problem = f"frames/: no point cloud file for frame {b.frame!r} ({b.where}; files are matched by name without suffix)"
    elif len(found) > 1:
        problem = f"frames/: several files for frame {b.frame!r}: {', '.join(found)}"
    world = None
    if pose_path is not None and problem is None:
        if b.frame in pose_problems:
            problem = pose_problems[b.frame]
        elif b.frame not in poses:
            problem = f"{where(pose_path, root=root)}: no pose row for frame {b.frame!r} ({b.where})"
        else:
            world = poses[b.frame].world_from_sensor
    return FrameBox(
        frame_id=b.frame,
        cloud_path=str(frames_dir.member(found[0])) if found else f"{frames_dir}/{b.frame}",  # no file: only named
        sensor_from_box=box_pose_from_yaw(np.asarray(b.centre), b.yaw),
        label=b.where,
        size_m=b.size_m,
        world_from_sensor=world,
        problem=problem,
    )
