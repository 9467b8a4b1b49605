"""Mesh sources, normalisation to the canonical frame, and the built-in procedural vehicles."""

from pcgen.meshes.normalize import CANONICAL_AXES, SHAPENET_AXES, AxisConvention, NormalizedMesh, normalize_mesh
from pcgen.meshes.sources import MESH_SUFFIXES, LoadedMesh, MeshError, MeshItem, load_mesh, read_mesh_file, resolve_meshes

__all__ = [
    "CANONICAL_AXES",
    "SHAPENET_AXES",
    "AxisConvention",
    "NormalizedMesh",
    "normalize_mesh",
    "MESH_SUFFIXES",
    "LoadedMesh",
    "MeshError",
    "MeshItem",
    "load_mesh",
    "read_mesh_file",
    "resolve_meshes",
]
