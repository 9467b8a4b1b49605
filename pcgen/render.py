"""Rendering one vehicle into its sweeps: mesh -> poses -> scans -> one Arrow table of rows.

The batch job over many vehicles (workers, shards, manifest, resume) is in :mod:`pcgen.job`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from data_manifests import SWEEPS
from data_manifests.arrow_arrays import bool_array, fixed_size_list_array, full_array, list_array, numeric_array, string_array
from pcgen.meshes.sources import LoadedMesh, MeshError
from pcgen.pose_pool import sample_pool_poses
from pcgen.poses import SensorPose, sample_poses
from pcgen.raycast import make_caster
from pcgen.render_config import RenderConfig  # re-exported: numpy-free, for the command line
from pcgen.scan import SweepPoints, scan_sweeps
from pcgen.seeding import instance_rng

__all__ = ["RenderConfig", "RenderedSweep", "render_mesh", "sweeps_to_table"]


@dataclass(frozen=True)
class RenderedSweep:
    """One sweep of one vehicle with its pose."""

    sweep_index: int
    pose: SensorPose
    phase_deg: float
    """Azimuth of the sensor's column 0, degrees in [0, 360)."""
    scan: SweepPoints


def render_mesh(loaded: LoadedMesh, config: RenderConfig) -> list[RenderedSweep]:
    """All sweeps of one normalised vehicle; deterministic in (config, instance id).

    Raises :class:`~pcgen.meshes.sources.MeshError` (recorded as the vehicle's failure by the job)
    when every sweep is empty: a vehicle the sensor never sees is no training data, and writing it
    would hide a broken mesh.
    """
    mesh = loaded.mesh
    iid = loaded.item.instance_id
    lidar = config.effective_lidar
    caster = make_caster(mesh.vertices, mesh.faces, config.backend)
    bounds = mesh.bounds if config.cull else None
    if config.pose_pool is None:
        poses = sample_poses(config.poses, config.seed, iid, mesh.ground_z)
    else:
        poses = sample_pool_poses(config.pose_pool, config.poses.sweeps, config.seed, iid, mesh.ground_z, mesh.metres_per_unit)
    phases = instance_rng(config.seed, iid, "phase").uniform(0.0, 360.0, len(poses))
    rngs = [instance_rng(config.seed, iid, f"noise/{k}") if config.noise else None for k in range(len(poses))]
    scans = scan_sweeps(
        caster, lidar, [p.origin for p in poses], [float(x) for x in phases], mesh.metres_per_unit, rngs, bounds,
        box=mesh.bounds,
    )
    if scans and not any(len(scan) for scan in scans):
        lo, hi = mesh.bounds
        raise MeshError(
            f"{loaded.item.source}: all {len(scans)} sweeps have 0 points: the {lidar.name} sensor never hits the "
            f"mesh (sensor {min(p.range for p in poses):.3g}-{max(p.range for p in poses):.3g} units away, its range "
            f"{lidar.max_range_m / mesh.metres_per_unit:.3g} units; mesh of {len(mesh.faces)} faces within "
            f"{np.round(lo, 3).tolist()} to {np.round(hi, 3).tolist()}, {mesh.metres_per_unit:g} m per unit)"
        )
    return [RenderedSweep(k, pose, float(phase), scan) for k, (pose, phase, scan) in enumerate(zip(poses, phases, scans))]


def sweeps_to_table(
    loaded: LoadedMesh, sweeps: list[RenderedSweep], config: RenderConfig, split: str
) -> pa.Table:
    """One row per sweep in the declared sweep schema.

    The arrays are built from their buffers (:mod:`data_manifests.arrow_arrays`: ``pa.array`` would
    import pandas); the values and types are those the schema declares.
    """
    n = len(sweeps)
    counts = np.array([len(s.scan) for s in sweeps], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int32)

    def cat(name: str, type: pa.DataType) -> pa.ListArray:
        values = np.concatenate([getattr(s.scan, name) for s in sweeps]) if n else np.empty(0)
        return list_array(offsets, numeric_array(values, type))

    def per_sweep(values: list, type: pa.DataType) -> pa.Array:
        return numeric_array(np.array(values, dtype=np.float64 if pa.types.is_floating(type) else np.int64), type)

    pts = np.concatenate([s.scan.points for s in sweeps]).astype(np.float32)
    origins = np.stack([s.pose.origin for s in sweeps]).astype(np.float32)
    lidar = config.effective_lidar
    iid = loaded.item.instance_id
    columns = {
        "instance_id": string_array(iid, n),
        "sweep_index": per_sweep([s.sweep_index for s in sweeps], pa.int32()),
        "lidar": string_array(lidar.name, n),
        "lidar_config_hash": string_array(lidar.config_hash(), n),
        "azimuth_deg": per_sweep([s.pose.azimuth_deg for s in sweeps], pa.float32()),
        "range": per_sweep([s.pose.range for s in sweeps], pa.float32()),
        "height": per_sweep([s.pose.height for s in sweeps], pa.float32()),
        "sensor_origin": fixed_size_list_array(origins, 3, pa.float32()),
        "azimuth_phase_deg": per_sweep([s.phase_deg for s in sweeps], pa.float32()),
        "num_points": numeric_array(counts, pa.int32()),
        "points": list_array(offsets, fixed_size_list_array(pts, 3, pa.float32())),
        "ring": cat("ring", pa.int16()),
        "column": cat("column", pa.int32()),
        "return_range": cat("return_range", pa.float32()),
        "incidence_deg": cat("incidence_deg", pa.float32()),
        "intensity": cat("intensity", pa.float32()),
        "split": string_array(split, n),
        "source": string_array(loaded.item.source, n),
        "mesh_sha256": string_array(loaded.sha256, n),
        "metres_per_unit": full_array(loaded.mesh.metres_per_unit, n, pa.float32()),
        "seed": full_array(config.seed, n, pa.int64()),
        "is_real": bool_array(np.zeros(n, dtype=bool)),
        "frame_id": pa.nulls(n, pa.string()),  # rendered sweeps have no source frame or track
        "track_id": pa.nulls(n, pa.string()),
    }
    return pa.Table.from_arrays([columns[f.name] for f in SWEEPS.schema], schema=SWEEPS.schema)
