"""SDF samples of one normalised mesh: query points, unsigned distance, sign -> one Arrow row.

``sdf = -d`` inside and ``+d`` outside, where ``d`` is the distance to the nearest triangle
(:mod:`pcgen.sdf.distance`) and inside / outside comes from :mod:`pcgen.sdf.sign`; canonical
frame and units (multiply by ``metres_per_unit`` for metres). Distances are computed at the
float32-rounded points that are stored, so a row is self-consistent to float32 precision.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from data_manifests import SDF_SAMPLES
from pcgen.meshes.normalize import NormalizedMesh
from pcgen.meshes.sources import LoadedMesh
from pcgen.sdf.config import SdfConfig  # re-exported: numpy-free, for the command line
from pcgen.sdf.distance import unsigned_distance
from pcgen.sdf.orient import orient_outward
from pcgen.sdf.sampling import SampleCounts, SamplingConfig, sample_points
from pcgen.sdf.sign import inside_mask
from pcgen.seeding import instance_rng

__all__ = ["SdfConfig", "SdfSamples", "compute_sdf_samples", "sdf_to_table", "sdf_bound"]


@dataclass(frozen=True)
class SdfSamples:
    """The SDF samples of one mesh."""

    xyz: np.ndarray
    """(N, 3) float32 query points, canonical frame; blocks coarse | fine | uniform (see ``counts``)."""
    sdf: np.ndarray
    """(N,) float32 signed distance, canonical units, negative inside."""
    counts: SampleCounts
    """Block sizes of ``xyz``."""
    seconds: dict[str, float]
    """Wall time of each stage: ``sampling``, ``distance``, ``sign``."""

    @property
    def inside_fraction(self) -> float:
        """Share of samples with negative SDF."""
        return float(np.mean(self.sdf < 0))


def sdf_bound(config: SamplingConfig) -> float:
    """Largest possible ``|sdf|``: any point of ``[-b, b]^3`` to any point of the mesh in ``[-1, 1]^3``."""
    return float(np.sqrt(3.0) * (config.bound + 1.0))


def compute_sdf_samples(mesh: NormalizedMesh, instance_id: str, config: SdfConfig) -> SdfSamples:
    """Sample one canonical-frame mesh; deterministic in (mesh, config, instance id)."""
    t0 = time.perf_counter()
    rng = instance_rng(config.seed, instance_id, "sdf")
    pts = sample_points(mesh.vertices, mesh.faces, config.sampling, rng)
    q = pts.xyz.astype(np.float64)
    t1 = time.perf_counter()
    dist = unsigned_distance(mesh.vertices, mesh.faces, q, config.distance)
    t2 = time.perf_counter()
    if config.sign == "winding":
        inside = inside_mask(mesh.vertices, mesh.faces, q, "winding", oriented=orient_outward(mesh.vertices, mesh.faces, config.orient))
    else:
        inside = inside_mask(mesh.vertices, mesh.faces, q, config.sign)
    t3 = time.perf_counter()
    sdf = np.where(inside, -dist, dist).astype(np.float32)
    return SdfSamples(
        xyz=pts.xyz,
        sdf=sdf,
        counts=pts.counts,
        seconds={"sampling": t1 - t0, "distance": t2 - t1, "sign": t3 - t2},
    )


def _list_of_vec3(xyz: np.ndarray) -> pa.ListArray:
    flat = pa.array(np.ascontiguousarray(xyz, dtype=np.float32).ravel(), pa.float32())
    vec = pa.FixedSizeListArray.from_arrays(flat, 3)
    return pa.ListArray.from_arrays(pa.array([0, len(xyz)], pa.int32()), vec)


def sdf_to_table(loaded: LoadedMesh, samples: SdfSamples, config: SdfConfig, split: str) -> pa.Table:
    """The one-row :data:`~data_manifests.SDF_SAMPLES` table of one mesh."""
    n = len(samples.sdf)
    columns = {
        "instance_id": pa.array([loaded.item.instance_id], pa.string()),
        "num_samples": pa.array([n], pa.int32()),
        "xyz": _list_of_vec3(samples.xyz),
        "sdf": pa.ListArray.from_arrays(pa.array([0, n], pa.int32()), pa.array(samples.sdf, pa.float32())),
        "split": pa.array([split], pa.string()),
        "source": pa.array([loaded.item.source], pa.string()),
        "mesh_sha256": pa.array([loaded.sha256], pa.string()),
        "metres_per_unit": pa.array([loaded.mesh.metres_per_unit], pa.float32()),
        "seed": pa.array([config.seed], pa.int64()),
        "sign_method": pa.array([config.sign], pa.string()),
    }
    schema = SDF_SAMPLES.schema
    return pa.Table.from_arrays([columns[f.name].cast(f.type) for f in schema], schema=schema)
