"""The extraction job: every planned vehicle -> its real sweeps, as sweep shards plus ground truth.

Built on the job engine (:func:`data_manifests.jobs.run_instance_job`, as the render job), so it has the same
guarantees: vehicles processed in instance-id order by ``workers`` processes and written in that
order (the same bytes for any worker count), shards and ``manifest.json`` written atomically, an
interrupted run resumed from its complete shards, a different config in the same folder refused,
and a vehicle that cannot be used recorded in ``failures`` with the reason and skipped.

Per vehicle (:func:`extract_track`), for each labelled frame: read the scan, crop the box grown by
``margin_m``, remove the ground, divide by ``length / 2`` into the canonical frame, and put the
sensor origin in that frame. A frame whose scan is missing or unreadable, whose box holds no point,
or which keeps fewer than ``min_points`` after ground removal is dropped (listed in the source
record's ``dropped_frames`` with the reason); a track left with fewer than ``min_frames`` sweeps
is a failure. Beside the shards:

- ``ground_truth/<instance_id>.npy``: (M, 3) float32, all sweeps of the vehicle stacked in the
  canonical frame and cleaned by statistical outlier removal (k = 20, 2 std; docs/method.md section 6),
  the in-the-wild evaluation's ground truth;
- ``world_poses/<instance_id>.npy`` (tracks format with a poses table): (S, 4, 4) float64
  ``world_from_box`` of every sweep, in sweep order;
- ``occluders/<instance_id>.npz``: the scan points that can hide the vehicle in each sweep
  (outside the grown box, in its angular window widened by ``occluder_window_deg``, nearer than its
  farthest corner; :mod:`pcgen.extract.occluders`), ``points`` (M, 3) float32 in the canonical frame
  of the sweep points and ``sweep_index`` (M,) int32 (:mod:`pcgen.occlusion`, which pose replay uses).

All are listed with their sha256 in the source record. The task returns their bytes with its rows
and the parent process writes them atomically through the output's storage (a local folder or an
``s3://`` prefix) before the shard listing the vehicle is committed, so workers (e.g. Ray tasks on
other machines) never need to see the output. The inputs (``ROOT``) are a local folder or an
``s3://`` prefix: a task gets only its item (box poses and the scan locations, paths or URLs) and
reads its scans itself, from that folder or from S3 (credentials and endpoint from its environment).
"""

from __future__ import annotations

import hashlib
import io
import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyarrow as pa

from data_manifests import SWEEPS, Manifest
from data_manifests.jobs import InstanceJob, JobOptions, JobSummary, run_instance_job, sum_int_column, summary_total
from data_manifests.storage import Location
from pcgen.extract.clouds import read_point_cloud
from pcgen.extract.config import DEFAULT_SPLIT, ExtractConfig
from pcgen.extract.crop import canonical_sensor_pose, crop_box
from pcgen.extract.items import ExtractError, LayoutError, TrackItem, where
from pcgen.extract.occluders import select_occluders
from pcgen.extract.outliers import outlier_mask
from pcgen.extract.plan import ExtractPlan
from pcgen.extract.sweeps import RealSweep, real_sweeps_table
from pcgen.job import pcgen_job
from pcgen.job_defaults import EXTRACT_JOB
from pcgen.occlusion import OCCLUDERS_DIR, occluders_bytes

__all__ = ["GROUND_TRUTH_DIR", "WORLD_POSES_DIR", "OCCLUDERS_DIR", "ExtractPayload", "ExtractSummary", "extract_track", "extract_dataset"]

log = logging.getLogger(__name__)

GROUND_TRUTH_DIR = "ground_truth"
"""Folder (inside the output) of the per-vehicle ground-truth clouds."""
WORLD_POSES_DIR = "world_poses"
"""Folder (inside the output) of the per-vehicle world poses (tracks format with poses)."""
_MAX_REASONS = 3


@dataclass(frozen=True)
class ExtractPayload:
    """What every worker needs besides the item (picklable)."""

    config: ExtractConfig
    root: str
    """The input layout folder, a path or an ``s3://`` URL (file names in messages are relative to it)."""


def _npy_bytes(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array, allow_pickle=False)
    return buf.getvalue()


def _side_file(files: dict[str, bytes], folder: str, instance_id: str, array: np.ndarray) -> tuple[str, str]:
    """Add ``folder/<instance_id>.npy`` (the .npy bytes of ``array``) to ``files``; return (relative path, sha256)."""
    data = _npy_bytes(array)
    rel = f"{folder}/{instance_id}.npy"
    files[rel] = data
    return rel, hashlib.sha256(data).hexdigest()


def _listing(dropped: list[dict]) -> str:
    text = "; ".join(f"frame {d['frame']}: {d['reason']}" for d in dropped[:_MAX_REASONS])
    return text + (f"; and {len(dropped) - _MAX_REASONS} more" if len(dropped) > _MAX_REASONS else "")


def extract_track(item: TrackItem, payload: ExtractPayload, split: str) -> tuple[pa.Table, dict, dict[str, bytes]]:
    """The sweep rows, source record and side files (member name -> .npy bytes) of one vehicle
    (see the module docstring); nothing is written.

    Raises:
        ExtractError: the vehicle cannot be used (planning problem, or too few usable frames);
            the message names the files and lines.
    """
    if item.problem is not None:
        raise ExtractError(item.problem)
    cfg = payload.config
    root = payload.root
    size = item.size_m
    metres_per_unit = size[0] / 2.0
    sweeps: list[RealSweep] = []
    dropped: list[dict] = []
    labels: list[str] = []
    world_from_box: list[np.ndarray] = []
    occluders: list[np.ndarray] = []  # per sweep: (K, 3) float32 canonical occluder points
    in_box = ground = 0
    for fb in item.frames:
        try:
            if fb.problem is not None:
                raise ExtractError(fb.problem)
            cloud = read_point_cloud(fb.cloud_path, cfg.bin_columns, root)
            crop = crop_box(cloud.points, cloud.intensity, fb.sensor_from_box, size, cfg.margin_m, cfg.ground_height_m)
            scan = where(fb.cloud_path, root=root)
            if crop.in_box == 0:
                raise ExtractError(f"{fb.label}: box with no points in {scan}")
            if len(crop.points) == 0:
                raise ExtractError(f"{fb.label}: empty crop: all {crop.in_box} points of the box in {scan} are ground "
                                   f"(lower than the box bottom + {cfg.ground_height_m:g} m)")
            if len(crop.points) < cfg.min_points:
                raise ExtractError(f"{fb.label}: {len(crop.points)} points in {scan} after ground removal, "
                                   f"fewer than min_points {cfg.min_points}")
        except ExtractError as exc:
            dropped.append({"frame": fb.frame_id, "reason": str(exc)})
            continue
        in_box += crop.in_box
        ground += crop.ground
        labels.append(fb.label)
        sweeps.append(
            RealSweep(
                frame_id=fb.frame_id,
                points=(crop.points / metres_per_unit).astype(np.float32),
                intensity=crop.intensity,
                pose=canonical_sensor_pose(fb.sensor_from_box, size),
            )
        )
        hiding = select_occluders(cloud.points, fb.sensor_from_box, size, cfg.margin_m, cfg.occluder_window_deg)
        occluders.append((hiding / metres_per_unit).astype(np.float32))
        if fb.world_from_sensor is not None:
            world_from_box.append(fb.world_from_sensor @ fb.sensor_from_box)

    min_frames = cfg.resolved_min_frames
    if len(sweeps) < min_frames:
        if len(item.frames) == 1 and dropped:
            raise ExtractError(dropped[0]["reason"])
        what = f"track {item.track_id}" if item.track_id is not None else item.instance_id
        raise ExtractError(
            f"{where(item.source, root=root)}: {what}: {len(sweeps)} usable frame(s) of {len(item.frames)}, "
            f"fewer than min_frames {min_frames}: {_listing(dropped)}"
        )

    files: dict[str, bytes] = {}
    stacked = np.concatenate([s.points for s in sweeps]).astype(np.float32)
    truth = stacked[~outlier_mask(stacked, cfg.sor_k, cfg.sor_std_ratio)]
    truth_path, truth_sha = _side_file(files, GROUND_TRUTH_DIR, item.instance_id, truth)
    table = real_sweeps_table(
        item.instance_id,
        item.track_id,
        sweeps,
        lidar=cfg.resolved_lidar,
        split=split,
        source=item.source,
        metres_per_unit=metres_per_unit,
    )
    record = {
        "instance_id": item.instance_id,
        "source": item.source,
        "mesh_sha256": None,
        "metres_per_unit": metres_per_unit,
        "split": split,
        "format": item.format,
        "category": item.category,
        "track_id": item.track_id,
        **item.provenance,
        "size_m": [float(v) for v in size],
        "frames": [s.frame_id for s in sweeps],
        "labels": labels,
        "dropped_frames": dropped,
        "points_in_box": in_box,
        "ground_points_removed": ground,
        "ground_truth": truth_path,
        "ground_truth_points": int(len(truth)),
        "ground_truth_sha256": truth_sha,
    }
    data = occluders_bytes(np.concatenate(occluders), np.repeat(np.arange(len(sweeps)), [len(o) for o in occluders]))
    record["occluders"] = f"{OCCLUDERS_DIR}/{item.instance_id}.npz"
    files[record["occluders"]] = data
    record["occluders_sha256"] = hashlib.sha256(data).hexdigest()
    record["occluder_points"] = int(sum(len(o) for o in occluders))
    if world_from_box:
        if len(world_from_box) != len(sweeps):  # the planner gives every frame a pose or a problem
            raise ExtractError(f"{item.instance_id}: {len(sweeps) - len(world_from_box)} sweep(s) without a world pose")
        record["world_poses"], record["world_poses_sha256"] = _side_file(
            files, WORLD_POSES_DIR, item.instance_id, np.stack(world_from_box)
        )
    return table, record, files


class ExtractSummary(JobSummary):
    """What an extraction did (vehicles as instances; failures: the vehicles skipped); printed by the CLI."""

    sweeps = summary_total("sweeps", doc="Sweeps written.")
    points = summary_total("points", doc="Points written.")
    dropped_frames = summary_total("dropped_frames", doc="Labelled frames of written vehicles that gave no sweep.")
    ground_points_removed = summary_total("ground_points_removed", doc="Ground points removed from the written sweeps.")


def points_bound(sources: list[dict], margin_m: float) -> float:
    """Half-size of the cube every canonical point lies in: the largest grown half-extent over length / 2."""
    bound = 1.0
    for s in sources:
        length, width, height = s["size_m"]
        bound = max(bound, (max(length, width, height) / 2.0 + margin_m) / (length / 2.0))
    return bound * (1.0 + 1e-5)


def _extract_job(plan: ExtractPlan, config: ExtractConfig) -> InstanceJob:
    def expectations(sources: list[dict]) -> dict:
        return {"points_bound": points_bound(sources, config.margin_m)} if sources else {}

    def totals(out_dir: Location, manifest: Manifest) -> dict:
        return {
            "sweeps": sum(s.rows for s in manifest.shards),
            "points": sum_int_column(out_dir, manifest, "num_points"),
            "dropped_frames": sum(len(s.get("dropped_frames", [])) for s in manifest.sources),
            "ground_points_removed": sum(int(s.get("ground_points_removed", 0)) for s in manifest.sources),
        }

    return pcgen_job(
        kind=SWEEPS,
        section="extract",
        config=config.to_dict(),
        process=extract_track,
        payload=ExtractPayload(config=config, root=str(plan.root)),
        expectations=expectations,
        totals=totals,
        summary=ExtractSummary,
    )


def extract_dataset(
    plan: ExtractPlan,
    config: ExtractConfig,
    out_dir: Location,
    *,
    workers: int = 1,
    executor: Any = None,
    split: str = DEFAULT_SPLIT,
    max_rows: int = EXTRACT_JOB.max_rows,
    max_bytes: int = 128 * 2**20,
    shard_instances: int | None = EXTRACT_JOB.shard_instances,
    overwrite: bool = EXTRACT_JOB.overwrite,
    on_progress: Callable[[int, int, str], None] | None = None,
) -> ExtractSummary:
    """Extract every vehicle of ``plan`` into sweep shards under ``out_dir``; resumes an interrupted run.

    ``out_dir`` is a folder or an ``s3://`` prefix; the side files (``ground_truth/``,
    ``world_poses/``) are written there through the same storage as the shards, by this process
    (or, with ``shard_instances``, by the tasks, which then write their shards too; see
    :func:`data_manifests.jobs.run_instance_job`).
    All vehicles get split ``split``. ``on_progress(done, total, instance_id)`` is called after each.
    ``executor`` (a :class:`data_manifests.ExecutorConfig`, e.g. Ray) replaces ``workers``; its
    tasks read the scans under the plan's root, so every worker must see that folder (a local one
    on every machine, or an ``s3://`` prefix with S3 credentials in the workers' environment).

    Raises:
        LayoutError: the plan holds no vehicle.
        JobError: the output folder holds another job.
    """
    if config.format != plan.format:
        raise ValueError(f"plan of format {plan.format!r} given with a config of format {config.format!r}")
    if not plan.items:
        raise LayoutError(f"{plan.root}: no boxes of categories {', '.join(config.categories)} found")
    options = JobOptions(workers=workers, executor=executor, splits={it.instance_id: split for it in plan.items},
                         max_rows=max_rows, max_bytes=max_bytes, shard_instances=shard_instances, overwrite=overwrite,
                         on_progress=on_progress)
    return run_instance_job(plan.items, _extract_job(plan, config), out_dir, options,
                            job_extra={"root": str(plan.root), "inputs": plan.inputs})
