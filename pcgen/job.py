"""The render batch job: many vehicles -> sweep shards + manifest, with workers and resume.

Vehicles are rendered in instance-id order (by worker processes when ``workers > 1``) and written
by the parent process in that same order, so shard content and layout do not depend on the number
of workers. The manifest is rewritten atomically (status ``in_progress``) after every shard, so an
interrupted run resumes from its complete, checksummed shards and yields the same bytes as an
uninterrupted one. A vehicle that fails is recorded in the manifest with its reason and skipped.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import shutil
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa

from data_manifests import (
    MANIFEST_NAME,
    SWEEPS,
    Manifest,
    ShardInfo,
    ShardWriter,
    config_hash,
    recover_shards,
)
from pcgen import __version__
from pcgen.meshes.sources import MeshError, MeshItem, load_mesh
from pcgen.raycast import check_backend
from pcgen.render import RenderConfig, sweeps_to_table, render_mesh

__all__ = ["JobError", "RenderSummary", "render_dataset", "points_bound"]

log = logging.getLogger(__name__)


class JobError(RuntimeError):
    """The job cannot start (e.g. the output folder holds a different job)."""


@dataclass
class RenderSummary:
    """What the job did; printed by the CLI."""

    out_dir: Path
    instances: int = 0
    """Vehicles written (including those kept from an earlier, interrupted run)."""
    sweeps: int = 0
    points: int = 0
    failures: list[dict] = field(default_factory=list)
    seconds: float = 0.0
    resumed_instances: int = 0
    """Vehicles found complete in shards of an earlier run and not rendered again."""
    already_complete: bool = False


def points_bound(config: RenderConfig, min_metres_per_unit: float) -> float:
    """Half-size of the box every point must lie in: the unit cube plus 6 sigma of range noise."""
    lidar = config.effective_lidar
    return 1.0 + 6.0 * lidar.range_noise_m / max(min_metres_per_unit, 1e-9) + 0.01


def _render_one(task: tuple[MeshItem, RenderConfig, str]) -> tuple[str, pa.Table | None, dict | None, dict | None]:
    """Worker: (instance id, table or None, source record, failure or None)."""
    item, config, split = task
    try:
        loaded = load_mesh(item)
        table = sweeps_to_table(loaded, render_mesh(loaded, config), config, split)
        source = {
            "instance_id": item.instance_id,
            "source": item.source,
            "mesh_sha256": loaded.sha256,
            "metres_per_unit": loaded.mesh.metres_per_unit,
            "split": split,
            "axes": f"{item.axes.forward},{item.axes.up}",
            "real_length_m": 2.0 * loaded.mesh.metres_per_unit,
        }
        return item.instance_id, table, source, None
    except MeshError as exc:
        return item.instance_id, None, None, {"instance_id": item.instance_id, "source": item.source, "reason": str(exc)}
    except Exception as exc:  # a batch job records every failure and goes on
        log.exception("rendering %s failed", item.instance_id)
        reason = f"{type(exc).__name__}: {exc}"
        return item.instance_id, None, None, {"instance_id": item.instance_id, "source": item.source, "reason": reason}


def _results(tasks: list, workers: int) -> Iterator[tuple]:
    if workers <= 1 or len(tasks) <= 1:
        yield from map(_render_one, tasks)
        return
    ctx = mp.get_context("spawn")  # embree and open3d hold threads; never fork them
    with ctx.Pool(processes=workers) as pool:
        yield from pool.imap(_render_one, tasks, chunksize=1)


def render_dataset(
    items: list[MeshItem],
    config: RenderConfig,
    out_dir: str | Path,
    *,
    workers: int = 1,
    splits: dict[str, str] | None = None,
    max_rows: int = 1200,
    max_bytes: int = 128 * 2**20,
    overwrite: bool = False,
    on_progress: Callable[[int, int, str], None] | None = None,
    job_extra: dict | None = None,
) -> RenderSummary:
    """Render ``items`` into sweep shards under ``out_dir``; resumes an interrupted run.

    ``splits`` maps instance id to split name (default ``"all"``). ``on_progress(done, total,
    instance_id)`` is called after each vehicle. Returns a :class:`RenderSummary`.
    """
    start = time.perf_counter()
    try:
        check_backend(config.backend)
    except (ImportError, ValueError) as exc:
        raise JobError(f"ray-casting back end {config.backend!r} is not usable here: {exc}") from exc
    out = Path(out_dir)
    items = sorted(items, key=lambda it: it.instance_id)
    ids = [it.instance_id for it in items]
    if len(set(ids)) != len(ids):
        dupes = sorted({i for i in ids if ids.count(i) > 1})
        raise JobError(f"duplicate instance ids: {dupes[:5]}")
    splits = splits or {}
    job_config = {
        "render": config.to_dict(),
        "instances": ids,
        "sources": [it.source for it in items],
        "splits": {i: splits.get(i, "all") for i in ids},
        "max_rows": max_rows,
        "max_bytes": max_bytes,
        **(job_extra or {}),
    }
    chash = config_hash(job_config)
    manifest_path = out / MANIFEST_NAME
    if overwrite and out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)

    summary = RenderSummary(out_dir=out)
    kept: list[ShardInfo] = []
    sources: list[dict] = []
    failures: list[dict] = []
    if manifest_path.exists():
        manifest = Manifest.load(manifest_path)
        if manifest.config_hash != chash:
            raise JobError(
                f"{manifest_path} was written by a different job (config hash {manifest.config_hash[:12]} "
                f"!= {chash[:12]}); use another --out or pass --overwrite"
            )
        if manifest.status == "complete":
            summary.already_complete = True
            _fill_summary(summary, manifest)
            summary.seconds = time.perf_counter() - start
            return summary
        kept = recover_shards(out, manifest)
        done = {k for s in kept for k in s.keys}
        sources = [s for s in manifest.sources if s["instance_id"] in done]
        failures = list(manifest.failures)
        summary.resumed_instances = len(done)
        log.info("resuming %s: %d complete shards, %d vehicles kept", out, len(kept), len(done))
    else:
        # Nothing else may be in the way: stray shards from an unknown job would be mistaken.
        strays = sorted(p.name for p in out.glob("*.parquet"))
        if strays:
            raise JobError(f"{out} holds shards but no {MANIFEST_NAME} ({strays[:3]}...); use another --out or --overwrite")

    skip = {k for s in kept for k in s.keys} | {f["instance_id"] for f in failures}
    todo = [it for it in items if it.instance_id not in skip]

    manifest = Manifest(
        kind=SWEEPS.name,
        schema_version=SWEEPS.version,
        status="in_progress",
        created_by=f"pcgen {__version__}",
        config=job_config,
        config_hash=chash,
        expectations={},
        sources=sources,
        shards=list(kept),
        failures=failures,
        totals={},
    )
    pending_sources: list[dict] = []

    def commit(info: ShardInfo) -> None:
        manifest.shards.append(info)
        moved = [s for s in pending_sources if s["instance_id"] in set(info.keys)]
        manifest.sources.extend(moved)
        pending_sources[:] = [s for s in pending_sources if s not in moved]
        manifest.write(manifest_path)

    manifest.write(manifest_path)
    tasks = [(it, config, splits.get(it.instance_id, "all")) for it in items if it.instance_id not in skip]
    done_count = len(items) - len(todo)
    with ShardWriter(out, SWEEPS, start_index=len(kept), max_rows=max_rows, max_bytes=max_bytes, on_close=commit) as writer:
        for iid, table, source, failure in _results(tasks, workers):
            if failure is not None:
                log.warning("skipping %s: %s", iid, failure["reason"])
                manifest.failures.append(failure)
            else:
                pending_sources.append(source)
                writer.write(table)
            done_count += 1
            if on_progress is not None:
                on_progress(done_count, len(items), iid)

    mpus = [s["metres_per_unit"] for s in manifest.sources]
    manifest.expectations = {
        "sweeps_per_instance": config.poses.sweeps,
        "range": [config.poses.range_min, config.poses.range_max],
        "height": [config.poses.height_min, config.poses.height_max],
        "one_side": True,
        "points_bound": points_bound(config, min(mpus) if mpus else 1.0),
    }
    manifest.status = "complete"
    manifest.totals = _totals(out, manifest, time.perf_counter() - start)
    manifest.write(manifest_path)
    _fill_summary(summary, manifest)
    summary.seconds = time.perf_counter() - start
    return summary


def _totals(out: Path, manifest: Manifest, seconds: float) -> dict:
    import pyarrow.parquet as pq

    points = 0
    for s in manifest.shards:
        col = pq.read_table(out / s.path, columns=["num_points"]).column("num_points")
        points += int(np.sum(col.to_numpy()))
    return {
        "instances": len(manifest.sources),
        "sweeps": sum(s.rows for s in manifest.shards),
        "points": points,
        "failures": len(manifest.failures),
        "seconds": round(seconds, 3),
    }


def _fill_summary(summary: RenderSummary, manifest: Manifest) -> None:
    totals = manifest.totals
    summary.instances = int(totals.get("instances", 0))
    summary.sweeps = int(totals.get("sweeps", 0))
    summary.points = int(totals.get("points", 0))
    summary.failures = list(manifest.failures)
