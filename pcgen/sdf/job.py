"""The SDF batch job: many meshes -> SDF sample shards + manifest (``pcgen sdf``).

Built on the job engine (:func:`data_manifests.jobs.run_instance_job`), so it has the render job's guarantees: instance-id
order, the same bytes for any worker count, atomic shards and manifest, resume of an interrupted
run, failures recorded and skipped, a different config in the same folder refused, any executor
(local processes or Ray) and an ``s3://`` output prefix. One row per
mesh (:data:`~data_manifests.SDF_SAMPLES`), one Parquet row group per mesh so a loader can read
one mesh without the rest of its shard.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pyarrow as pa

from data_manifests import SDF_SAMPLES, Manifest
from data_manifests.executor import ExecutorConfig
from data_manifests.jobs import InstanceJob, JobOptions, JobSummary, run_instance_job, sum_int_column, summary_total
from data_manifests.storage import Location, open_storage
from pcgen.job import pcgen_job, source_record
from pcgen.job_defaults import SDF_JOB
from pcgen.meshes.sources import MeshError, MeshItem, load_mesh
from pcgen.sdf.samples import SdfConfig, compute_sdf_samples, sdf_bound, sdf_to_table
from pcgen.sdf.sign_check import check_signs

__all__ = ["INSIDE_FRACTION_RANGE", "SdfSummary", "sdf_dataset"]

INSIDE_FRACTION_RANGE = (0.02, 0.8)
"""Plausible share of negative samples per mesh; outside it the validator warns (a sign failure
makes it 0 or close to 1). Procedural cars measure about 0.43-0.46 with the default sampling."""

DEFAULT_MAX_ROWS = SDF_JOB.max_rows
"""Meshes per shard (:data:`pcgen.job_defaults.SDF_JOB`)."""


class SdfSummary(JobSummary):
    """What the SDF job did (meshes as instances); printed by the CLI."""

    samples = summary_total("samples", doc="Samples written.")
    inside_fraction = summary_total("inside_fraction", float, doc="Share of all samples with negative SDF.")


def _sdf_instance(item: MeshItem, config: SdfConfig, split: str) -> tuple[pa.Table, dict]:
    loaded = load_mesh(item)
    try:
        samples = compute_sdf_samples(loaded.mesh, item.instance_id, config)
    except ValueError as exc:  # e.g. no triangle with a non-zero area
        raise MeshError(f"{item.source}: cannot sample the SDF: {exc}") from exc
    if not np.any(samples.sdf < 0):
        raise MeshError(
            f"{item.source}: none of the {len(samples.sdf)} SDF samples is inside the mesh (sdf < 0 nowhere, "
            f"{config.sign} sign): the surface encloses no volume (flat, or open without an inside); not written"
        )
    record = source_record(loaded, split)
    if config.sign_check is not None:
        check = check_signs(loaded.mesh.vertices, loaded.mesh.faces, samples.xyz, samples.sdf, config.sign_check)
        if not check.ok:
            raise MeshError(f"{item.source}: {check.reason()}; not written")
        record["sign_check"] = {"compared": check.compared, "disagree": check.disagree, "fraction": check.fraction}
    return sdf_to_table(loaded, samples, config, split), record


def _inside_count(out: Location, manifest: Manifest) -> int:
    store = open_storage(out)
    total = 0
    for s in manifest.shards:
        pf = store.parquet_file(s.path)
        for g in range(pf.num_row_groups):  # one mesh at a time
            values = pf.read_row_group(g, columns=["sdf"]).column("sdf").combine_chunks().values
            total += int(np.count_nonzero(values.to_numpy(zero_copy_only=False) < 0))
    return total


def _sdf_job(config: SdfConfig) -> InstanceJob:
    def expectations(sources: list[dict]) -> dict:
        return {
            "samples_per_instance": config.sampling.num_samples,
            "xyz_bound": config.sampling.bound,
            "sdf_bound": sdf_bound(config.sampling),
            "inside_fraction": list(INSIDE_FRACTION_RANGE),
            "sign_method": config.sign,
        }

    def totals(out: Location, manifest: Manifest) -> dict:
        samples = sum_int_column(out, manifest, "num_samples")
        inside = _inside_count(out, manifest)
        return {"samples": samples, "inside_fraction": round(inside / samples, 6) if samples else 0.0}

    return pcgen_job(
        kind=SDF_SAMPLES,
        section="sdf",
        config=config.to_dict(),
        process=_sdf_instance,
        payload=config,
        expectations=expectations,
        totals=totals,
        row_group_size=1,
        summary=SdfSummary,
    )


def sdf_dataset(
    items: list[MeshItem],
    config: SdfConfig,
    out_dir: Location,
    *,
    workers: int = 1,
    executor: ExecutorConfig | None = None,
    splits: dict[str, str] | None = None,
    max_rows: int = SDF_JOB.max_rows,
    max_bytes: int = 128 * 2**20,
    shard_instances: int | None = SDF_JOB.shard_instances,
    overwrite: bool = SDF_JOB.overwrite,
    on_progress: Callable[[int, int, str], None] | None = None,
) -> SdfSummary:
    """Write SDF samples of ``items`` as shards under ``out_dir``; resumes an interrupted run.

    ``out_dir`` is a folder or an ``s3://`` prefix; ``executor`` runs the meshes (default:
    ``workers`` local processes; see :func:`data_manifests.jobs.run_instance_job`). ``splits`` maps instance id to split name (default ``"all"``). ``on_progress(done, total,
    instance_id)`` is called after each mesh. Raises :class:`pcgen.job.JobError` when the job
    cannot start.
    """
    options = JobOptions(workers=workers, executor=executor, splits=splits, max_rows=max_rows, max_bytes=max_bytes,
                         shard_instances=shard_instances, overwrite=overwrite, on_progress=on_progress)
    return run_instance_job(items, _sdf_job(config), out_dir, options)
