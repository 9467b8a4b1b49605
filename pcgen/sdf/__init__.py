"""DeepSDF-style SDF training samples of normalised meshes (``pcgen sdf``); no torch.

- :mod:`.config` -- :class:`SdfConfig` and its parts (no numpy: the command line's defaults).
- :mod:`.sampling` -- where the query points are drawn (near-surface Gaussian + uniform cube).
- :mod:`.distance` -- unsigned distance to the triangles (libigl exact, open3d float32, reference).
- :mod:`.orient` -- consistent, outward face orientation on non-watertight meshes.
- :mod:`.sign` -- inside / outside: fast generalised winding number, or ray parity.
- :mod:`.sign_check` -- an independent check of the signs: voxelise, close gaps, flood-fill.
- :mod:`.samples` -- one mesh's samples and its shard row (:class:`SdfConfig`).
- :mod:`.job` -- the batch job over many meshes (:func:`sdf_dataset`).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from data_manifests.lazy import resolve_lazy

# The names are re-exported lazily (PEP 562): ``pcgen.sdf.config`` (the command line reads its
# defaults at start-up) loads no numpy; the other modules load with the first name that needs them.
_EXPORTS: dict[str, tuple[str, ...]] = {
    "config": ("DISTANCE_BACKENDS", "SIGN_METHODS", "OrientConfig", "SamplingConfig", "SdfConfig", "SignCheckConfig"),
    "distance": ("point_triangle_distance_reference", "unsigned_distance"),
    "job": ("INSIDE_FRACTION_RANGE", "SdfSummary", "sdf_dataset"),
    "orient": ("OrientedMesh", "clean_mesh", "orient_outward"),
    "samples": ("SdfSamples", "compute_sdf_samples", "sdf_bound", "sdf_to_table"),
    "sampling": ("SampleCounts", "SamplePoints", "deepsdf_unit", "sample_points", "sample_surface", "split_counts"),
    "sign_check": ("SignCheck", "check_signs", "voxel_inside"),
    "sign": ("inside_mask", "winding_number_reference", "winding_numbers"),
}
_MODULE_OF = {name: module for module, names in _EXPORTS.items() for name in names}

__all__ = [
    "DISTANCE_BACKENDS",
    "unsigned_distance",
    "point_triangle_distance_reference",
    "OrientConfig",
    "OrientedMesh",
    "clean_mesh",
    "orient_outward",
    "SIGN_METHODS",
    "inside_mask",
    "winding_numbers",
    "winding_number_reference",
    "SignCheckConfig",
    "SignCheck",
    "check_signs",
    "voxel_inside",
    "SamplingConfig",
    "SampleCounts",
    "SamplePoints",
    "split_counts",
    "deepsdf_unit",
    "sample_surface",
    "sample_points",
    "SdfConfig",
    "SdfSamples",
    "compute_sdf_samples",
    "sdf_to_table",
    "sdf_bound",
    "INSIDE_FRACTION_RANGE",
    "SdfSummary",
    "sdf_dataset",
]


def __getattr__(name: str) -> Any:
    return resolve_lazy(__name__, name, _MODULE_OF, globals())


def __dir__() -> list[str]:
    return sorted({*globals(), *_MODULE_OF, *_EXPORTS})


if TYPE_CHECKING:  # what type checkers and IDEs see; at run time __getattr__ imports on first use
    from pcgen.sdf.config import DISTANCE_BACKENDS, SIGN_METHODS, OrientConfig, SamplingConfig, SdfConfig, SignCheckConfig
    from pcgen.sdf.distance import point_triangle_distance_reference, unsigned_distance
    from pcgen.sdf.job import INSIDE_FRACTION_RANGE, SdfSummary, sdf_dataset
    from pcgen.sdf.orient import OrientedMesh, clean_mesh, orient_outward
    from pcgen.sdf.samples import SdfSamples, compute_sdf_samples, sdf_bound, sdf_to_table
    from pcgen.sdf.sampling import SampleCounts, SamplePoints, deepsdf_unit, sample_points, sample_surface, split_counts
    from pcgen.sdf.sign import inside_mask, winding_number_reference, winding_numbers
    from pcgen.sdf.sign_check import SignCheck, check_signs, voxel_inside
