"""The render job (``pcgen render``): mesh instances -> LiDAR sweep shards + ``manifest.json``.

Built on the data layer's job engine (:mod:`data_manifests.jobs`: shards, manifest, workers and
executors, resume, the writer lock, the re-run check of a complete folder, tasks writing their own
shards), which this module re-exports for the other pcgen jobs (``pcgen sdf``, ``pcgen extract``).
:func:`pcgen_job` gives an :class:`~data_manifests.jobs.InstanceJob` pcgen's manifest author and
instance errors (a :class:`MeshError` or :class:`InstanceError` is recorded and skipped).

:func:`render_dataset` is the render job (LiDAR sweeps, :data:`~data_manifests.SWEEPS` shards).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pyarrow as pa

from data_manifests import SWEEPS, Manifest
from data_manifests.executor import ExecutorConfig
from data_manifests.jobs import (
    InstanceError,
    InstanceJob,
    JobError,
    JobOptions,
    JobSummary,
    ProcessFn,
    run_instance_job,
    sum_int_column,
    summary_total,
)
from data_manifests.storage import Location
from pcgen import __version__
from pcgen.job_defaults import RENDER_JOB
from pcgen.meshes.sources import MeshError, MeshItem, load_mesh
from pcgen.raycast import check_backend
from pcgen.render import RenderConfig, render_mesh, sweeps_to_table

__all__ = [
    "JobError",
    "InstanceError",
    "InstanceJob",
    "JobOptions",
    "JobSummary",
    "ProcessFn",
    "run_instance_job",
    "sum_int_column",
    "pcgen_job",
    "source_record",
    "RenderSummary",
    "render_dataset",
    "points_bound",
]


def pcgen_job(**fields: Any) -> InstanceJob:
    """An :class:`~data_manifests.jobs.InstanceJob` written by pcgen: its ``created_by``, and mesh
    and instance errors recorded as failures."""
    return InstanceJob(created_by=f"pcgen {__version__}", instance_errors=(MeshError, InstanceError), **fields)


def source_record(loaded: Any, split: str) -> dict:
    """The manifest ``sources`` entry of one loaded mesh (:class:`~pcgen.meshes.sources.LoadedMesh`)."""
    item = loaded.item
    return {
        "instance_id": item.instance_id,
        "source": item.source,
        "mesh_sha256": loaded.sha256,
        "metres_per_unit": loaded.mesh.metres_per_unit,
        "split": split,
        "axes": f"{item.axes.forward},{item.axes.up}",
        "real_length_m": 2.0 * loaded.mesh.metres_per_unit,
    }


# -- the render job -------------------------------------------------------------------------------
class RenderSummary(JobSummary):
    """What the render job did (vehicles as instances); printed by the CLI."""

    sweeps = summary_total("sweeps", doc="Sweeps written.")
    points = summary_total("points", doc="Points written.")


def points_bound(config: RenderConfig, min_metres_per_unit: float) -> float:
    """Half-size of the box every point must lie in: the unit cube plus 6 sigma of range noise."""
    lidar = config.effective_lidar
    return 1.0 + 6.0 * lidar.range_noise_m / max(min_metres_per_unit, 1e-9) + 0.01


def _render_instance(item: MeshItem, config: RenderConfig, split: str) -> tuple[pa.Table, dict]:
    loaded = load_mesh(item)
    table = sweeps_to_table(loaded, render_mesh(loaded, config), config, split)
    return table, source_record(loaded, split)


def _render_job(config: RenderConfig) -> InstanceJob:
    """The render job of ``config`` (what :func:`render_dataset` runs)."""
    def expectations(sources: list[dict]) -> dict:
        mpus = [s["metres_per_unit"] for s in sources]
        out = {
            "sweeps_per_instance": config.poses.sweeps,
            "range": [config.poses.range_min, config.poses.range_max],
            "height": [config.poses.height_min, config.poses.height_max],
            "one_side": True,
            "points_bound": points_bound(config, min(mpus) if mpus else 1.0),
        }
        if config.pose_pool is not None and mpus:  # poses from real tracks: their ranges and heights, on any side
            out.update(config.pose_pool.expectations(mpus))
            del out["one_side"]
        return out

    def totals(out: Location, manifest: Manifest) -> dict:
        return {"sweeps": sum(s.rows for s in manifest.shards), "points": sum_int_column(out, manifest, "num_points")}

    return pcgen_job(
        kind=SWEEPS,
        section="render",
        config=config.to_dict(),
        process=_render_instance,
        payload=config,
        expectations=expectations,
        totals=totals,
        summary=RenderSummary,
    )


def render_dataset(
    items: list[MeshItem],
    config: RenderConfig,
    out_dir: Location,
    *,
    workers: int = 1,
    executor: ExecutorConfig | None = None,
    splits: dict[str, str] | None = None,
    max_rows: int = RENDER_JOB.max_rows,
    max_bytes: int = 128 * 2**20,
    shard_instances: int | None = RENDER_JOB.shard_instances,
    overwrite: bool = RENDER_JOB.overwrite,
    on_progress: Callable[[int, int, str], None] | None = None,
    job_extra: dict | None = None,
) -> RenderSummary:
    """Render ``items`` into sweep shards under ``out_dir`` (a folder or ``s3://`` prefix); resumes.

    ``executor`` runs the vehicles (default: ``workers`` local processes; see
    :func:`data_manifests.jobs.run_instance_job`, also for ``shard_instances``: tasks that write their own shards). ``splits`` maps instance id to split name (default ``"all"``).
    ``on_progress(done, total, instance_id)`` is called after each vehicle. Returns a
    :class:`RenderSummary`.
    """
    try:
        check_backend(config.backend)
    except (ImportError, ValueError) as exc:
        raise JobError(f"ray-casting back end {config.backend!r} is not usable here: {exc}") from exc
    options = JobOptions(workers=workers, executor=executor, splits=splits, max_rows=max_rows, max_bytes=max_bytes,
                         shard_instances=shard_instances, overwrite=overwrite, on_progress=on_progress)
    return run_instance_job(items, _render_job(config), out_dir, options, job_extra=job_extra)
