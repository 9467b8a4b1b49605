"""The defaults of the output options of pcgen's batch jobs, without numpy or pyarrow.

:func:`pcgen.job.render_dataset`, :func:`pcgen.sdf.sdf_dataset` and :func:`pcgen.extract.extract_dataset`
take the defaults of their ``max_rows``, ``shard_instances`` and ``overwrite`` keywords from the records
here, and the command line its ``--max-rows``, ``--shard-instances`` and ``--overwrite`` defaults
(:func:`~data_manifests.config_defaults.config_default`) without importing the jobs at start-up.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["JobDefaults", "RENDER_JOB", "SDF_JOB", "EXTRACT_JOB"]


@dataclass(frozen=True)
class JobDefaults:
    """The keyword defaults of one job function's output options."""

    max_rows: int
    """Roll over to a new shard after this many rows (only between instances)."""
    shard_instances: int | None = None
    """None: the tasks return rows and the job's process writes the shards (else tasks of this many instances write their own)."""
    overwrite: bool = False
    """Keep the output folder (resume); True: delete its contents first."""


RENDER_JOB = JobDefaults(max_rows=1200)
"""Of :func:`pcgen.job.render_dataset` (``pcgen render``): sweeps per shard."""
SDF_JOB = JobDefaults(max_rows=64)
"""Of :func:`pcgen.sdf.sdf_dataset` (``pcgen sdf``): meshes per shard (about 4 MB each at 250k samples;
``max_bytes`` usually closes a shard first)."""
EXTRACT_JOB = JobDefaults(max_rows=1200)
"""Of :func:`pcgen.extract.extract_dataset` (``pcgen extract``): sweeps per shard."""
