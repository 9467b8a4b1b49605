"""Meshes from latent codes: SDF grids, marching cubes, mesh files, and the ``mvdeepsdf mesh`` job.

- :mod:`.extract` -- :func:`extract_mesh` (coarse to fine) beside :func:`extract_mesh_dense` (the
  reference), :class:`MeshingConfig`, :func:`decoder_sdf`, closed meshes, :func:`write_mesh` /
  :func:`read_mesh`.
- :mod:`.job` -- :func:`mesh_latents`: one mesh per latents row, ``meshing.json``, resume.
"""

from __future__ import annotations

from .extract import (
    SdfFn, MeshingConfig, MeshResult, NoSurfaceError, decoder_sdf, extract_mesh_dense, extract_mesh,
    grid_coordinates, connected_components, encode_mesh, write_mesh, read_mesh, MESH_FORMATS,
)
from .job import (
    MeshJobError, MeshJobConfig, LatentRow, MeshRecord, REPORT_NAME, PARTIAL_NAME, read_latent_rows,
    mesh_file_name, mesh_latents, seed_meshes,
)
from . import extract, job

# Each module re-exported whole: its own __all__ names its public names once.
__all__: list[str] = []
__all__ += extract.__all__
__all__ += job.__all__
