"""Where meshes come from: one ``--meshes`` argument resolved into a list of loadable instances.

Accepted: a ShapeNetCore.v2 root or synset folder (``<synset>/<model>/models/model_normalized.obj``),
a folder of mesh files (searched recursively), a single mesh file, or ``procedural:N[:SEED]``
(the built-in vehicles); several of them joined by ``;``, each with optional
``?forward=..&up=..&units=..`` (see :func:`resolve_meshes`).
"""

from __future__ import annotations

import hashlib
import logging
import os
import re
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from pcgen.mesh_units import DEFAULT_UNITS, REAL_LENGTH_M, UNITS  # UNITS re-exported; numpy-free, for the command line
from pcgen.meshes.bounds import axis_extents
from pcgen.meshes.checks import prepare_mesh
from pcgen.meshes.normalize import CANONICAL_AXES, SHAPENET_AXES, AxisConvention, NormalizedMesh, normalize_mesh

__all__ = [
    "MESH_SUFFIXES",
    "MeshError",
    "MeshItem",
    "UNITS",
    "LoadedMesh",
    "resolve_meshes",
    "load_mesh",
    "read_mesh_file",
]

log = logging.getLogger(__name__)

MESH_SUFFIXES = (".obj", ".ply", ".stl", ".off", ".glb", ".gltf")
_PROCEDURAL = re.compile(r"^procedural:(\d+)(?::(\d+))?$")
_SHAPENET_FILE = Path("models") / "model_normalized.obj"


class MeshError(ValueError):
    """A mesh cannot be used; the message names the file and the problem."""


@dataclass(frozen=True)
class MeshItem:
    """One vehicle to load: enough to find and normalise its mesh, nothing loaded yet."""

    instance_id: str
    """Stable key of the vehicle in every shard."""
    source: str
    """A file path, or ``procedural:<index>:<seed>``."""
    axes: AxisConvention
    """Axis convention of the source file."""
    real_length_m: float
    """Real vehicle length used for ``metres_per_unit`` (procedural: the generated length)."""
    metres_per_source_unit: float | None = None
    """The file's unit in metres (``--units``); when set, the real length is the mesh's own largest
    extent times this and ``real_length_m`` is ignored."""


@dataclass(frozen=True)
class LoadedMesh:
    """A normalised mesh ready to render, with its provenance."""

    item: MeshItem
    mesh: NormalizedMesh
    sha256: str
    """sha256 of the source file's bytes (procedural: of the generated vertex and face arrays)."""


def resolve_meshes(
    spec: str, axes: AxisConvention | None = None, real_length_m: float = REAL_LENGTH_M, units: str | None = DEFAULT_UNITS
) -> list[MeshItem]:
    """Resolve a ``--meshes`` argument into items sorted by instance id (procedural: by index).

    ``axes`` overrides the default convention (ShapeNet folders: forward -z, up +y; anything else:
    forward +x, up +z). ``units`` (a key of :data:`UNITS`) says the files are at real size in that
    unit, so each mesh's ``metres_per_unit`` comes from its own extent instead of ``real_length_m``
    (which suits unit-less sources such as ShapeNet); procedural vehicles ignore both.

    ``spec`` may join several sources with ``;`` (their instance ids must not repeat), and each
    source may state its own convention after ``?``, which overrides ``axes`` and ``units`` for it:
    ``procedural:40;$MVDEEPSDF_DATA/cars/apollocar3d?forward=+z&up=-y&units=m``. ``$NAME`` or
    ``${NAME}`` is replaced by that environment variable (unset: a :class:`MeshError` saying what to
    set), so dataset definitions can name data kept outside the repository without a path; relative
    paths are relative to the current directory.
    """
    parts = [part.strip() for part in spec.split(";")]
    if not all(parts):
        raise MeshError(f"--meshes {spec!r}: an empty source between ';'")
    items = [it for part in parts for it in _resolve_source(part, axes, real_length_m, units)]
    if len(parts) == 1:
        return items  # one source keeps its own order (procedural: by index)
    ids = [it.instance_id for it in items]
    dupes = sorted({i for i in ids if ids.count(i) > 1})
    if dupes:
        raise MeshError(f"--meshes {spec!r}: instance ids occur in several sources: {dupes[:5]}")
    return sorted(items, key=lambda it: it.instance_id)


_SOURCE_OPTIONS = ("forward", "up", "units")


_ENV_VARIABLE = re.compile(r"\$(?:\{(\w+)\}|(\w+))")


def expand_variables(spec: str) -> str:
    """``spec`` with each ``$NAME`` / ``${NAME}`` replaced by the environment variable's value.

    Raises:
        MeshError: a variable is not set (the message names it and what it should hold).
    """

    def value(m: re.Match) -> str:
        name = m.group(1) or m.group(2)
        if name not in os.environ:
            raise MeshError(
                f"--meshes {spec!r}: the environment variable {name} is not set; set it to the folder it stands for "
                f"(e.g. export {name}=/path/to/data)"
            )
        return os.environ[name]

    return _ENV_VARIABLE.sub(value, spec)


def _resolve_source(part: str, axes: AxisConvention | None, real_length_m: float, units: str | None) -> list[MeshItem]:
    """One source of :func:`resolve_meshes`, with its variables expanded and ``?key=value&...`` options applied."""
    spec, _, query = expand_variables(part).partition("?")
    options: dict[str, str] = {}
    for pair in filter(None, query.split("&")):
        key, eq, value = pair.partition("=")
        if key not in _SOURCE_OPTIONS or not eq or not value:
            raise MeshError(f"--meshes {part!r}: bad option {pair!r}; expected key=value with key in {' '.join(_SOURCE_OPTIONS)}")
        options[key] = value
    if "forward" in options or "up" in options:
        try:
            axes = AxisConvention(forward=options.get("forward", "+x"), up=options.get("up", "+z"))
        except ValueError as exc:
            raise MeshError(f"--meshes {part!r}: {exc}") from exc
    units = options.get("units", units)
    if units is not None and units not in UNITS:
        raise MeshError(f"--units {units!r}: choose one of {' '.join(UNITS)}")
    items = _resolve(spec, axes, real_length_m)
    if units is None:
        return items
    return [it if it.source.startswith("procedural:") else replace(it, metres_per_source_unit=UNITS[units]) for it in items]


def _resolve(spec: str, axes: AxisConvention | None, real_length_m: float) -> list[MeshItem]:
    m = _PROCEDURAL.match(spec)
    if m:
        from pcgen.meshes.procedural import procedural_instance_id

        n, seed = int(m.group(1)), int(m.group(2) or 0)
        if n < 1:
            raise MeshError(f"--meshes {spec!r}: need at least one procedural vehicle")
        return [
            MeshItem(procedural_instance_id(i, seed), f"procedural:{i}:{seed}", CANONICAL_AXES, 0.0)
            for i in range(n)
        ]
    if spec.startswith("procedural"):
        raise MeshError(f"--meshes {spec!r}: expected procedural:N or procedural:N:SEED, e.g. procedural:24")
    path = Path(spec)
    if not path.exists():
        raise MeshError(f"--meshes {spec!r}: no such file or folder")
    if path.is_file():
        if path.suffix.lower() not in MESH_SUFFIXES:
            raise MeshError(f"{path}: unsupported mesh type {path.suffix!r}; supported: {' '.join(MESH_SUFFIXES)}")
        return [MeshItem(path.stem, str(path), axes or CANONICAL_AXES, real_length_m)]
    shapenet = _shapenet_models(path)
    if shapenet:
        ids = [model.name for model in shapenet]
        dupes = sorted({i for i in ids if ids.count(i) > 1})
        if dupes:
            raise MeshError(f"{path}: model ids occur in several synsets: {dupes[:5]}; pass one synset folder")
        items = [MeshItem(model.name, str(model / _SHAPENET_FILE), axes or SHAPENET_AXES, real_length_m) for model in shapenet]
    else:
        files = sorted(p for p in path.rglob("*") if p.is_file() and p.suffix.lower() in MESH_SUFFIXES)
        if not files:
            raise MeshError(f"{path}: no mesh files ({' '.join(MESH_SUFFIXES)}) and no ShapeNet models found")
        items = [
            MeshItem(str(f.relative_to(path).with_suffix("")).replace("/", "__"), str(f), axes or CANONICAL_AXES, real_length_m)
            for f in files
        ]
    return sorted(items, key=lambda it: it.instance_id)


def _shapenet_models(path: Path) -> list[Path]:
    """Model folders under a synset folder or a ShapeNetCore.v2 root (sorted)."""
    direct = sorted(p.parent.parent for p in path.glob(f"*/{_SHAPENET_FILE.as_posix()}"))
    if direct:
        return direct
    return sorted(p.parent.parent for p in path.glob(f"*/*/{_SHAPENET_FILE.as_posix()}"))


def read_mesh_file(path: str | Path, data: bytes | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) float64 vertices and (F, 3) int64 faces of any trimesh-readable file, all parts concatenated.

    A PLY triangle mesh is read by :func:`pcgen.meshes.ply.read_ply` (numpy alone, the same arrays),
    anything else by trimesh. ``data``: the file's bytes when the caller has read them already (a PLY
    file is then not read again). Raises :class:`MeshError` naming the file for unreadable, empty or
    non-finite meshes.
    """
    path = Path(path)
    if path.suffix.lower() == ".ply":
        from pcgen.meshes.ply import read_ply

        fast = read_ply(_read_bytes(path) if data is None else data)
        if fast is not None:
            return check_arrays(*fast, str(path))
    return _read_with_trimesh(path)


def _read_bytes(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except OSError as exc:
        raise MeshError(f"{path}: cannot read mesh: {type(exc).__name__}: {exc}") from exc


def _read_with_trimesh(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """:func:`read_mesh_file` by trimesh, for every format (the reference of the fast PLY reader)."""
    import trimesh

    try:
        loaded = trimesh.load(path, force="mesh", process=False, skip_materials=True)
    except Exception as exc:  # trimesh raises many types for bad files
        raise MeshError(f"{path}: cannot read mesh: {type(exc).__name__}: {exc}") from exc
    if isinstance(loaded, trimesh.Scene):  # an empty scene stays a scene
        raise MeshError(f"{path}: mesh is empty (no geometry)")
    vertices = np.asarray(getattr(loaded, "vertices", np.empty((0, 3))), dtype=np.float64)
    faces = np.asarray(getattr(loaded, "faces", np.empty((0, 3))), dtype=np.int64)
    return check_arrays(vertices, faces, str(path))


def check_arrays(vertices: np.ndarray, faces: np.ndarray, name: str) -> tuple[np.ndarray, np.ndarray]:
    """Validate raw arrays; raises :class:`MeshError` naming ``name``."""
    if vertices.size == 0:
        raise MeshError(f"{name}: mesh is empty (no vertices)")
    if faces.size == 0 or faces.ndim != 2 or faces.shape[1] != 3:
        raise MeshError(f"{name}: mesh has no triangle faces")
    if not np.isfinite(vertices).all():  # one flat pass; the rows are counted only for the message
        bad = ~np.isfinite(vertices).all(axis=1)
        raise MeshError(f"{name}: {int(bad.sum())} of {len(vertices)} vertices are not finite (NaN or inf)")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise MeshError(f"{name}: face indices out of range [0, {len(vertices)})")
    referenced = np.zeros(len(vertices), dtype=bool)
    referenced[faces.ravel()] = True  # the vertices of np.unique(faces), without a sort
    if not np.max(axis_extents(vertices[referenced])) > 0:
        raise MeshError(f"{name}: mesh has zero extent")
    return vertices, faces


def load_mesh(item: MeshItem) -> LoadedMesh:
    """Load, check and normalise one item; raises :class:`MeshError` on any problem.

    Before normalisation, vertices used by no face are dropped and the mesh is checked for zero
    surface area and for an extent set by stray vertices or a small far part
    (:mod:`pcgen.meshes.checks`): such a mesh would normalise to a speck, so it is refused with the
    reason instead.
    """
    if item.source.startswith("procedural:"):
        from pcgen.meshes.procedural import build_vehicle_mesh, sample_vehicle_params

        _, index, seed = item.source.split(":")
        params = sample_vehicle_params(int(index), int(seed))
        mesh = build_vehicle_mesh(params)
        vertices, faces = check_arrays(np.asarray(mesh.vertices), np.asarray(mesh.faces), item.source)
        digest = hashlib.sha256(
            np.ascontiguousarray(vertices, "<f8").tobytes() + np.ascontiguousarray(faces, "<i8").tobytes()
        ).hexdigest()
        real_length = params.length
    else:
        data = _read_bytes(Path(item.source))  # read once: hashed and parsed
        digest = hashlib.sha256(data).hexdigest()
        vertices, faces = read_mesh_file(item.source, data)
        real_length = item.real_length_m
    vertices, faces, problem = prepare_mesh(vertices, faces, item.source)
    if problem is not None:
        raise MeshError(f"{item.source}: {problem}")
    if item.metres_per_source_unit is not None:
        real_length = item.metres_per_source_unit * float(np.max(vertices.max(axis=0) - vertices.min(axis=0)))
    try:
        normalized = normalize_mesh(vertices, faces, item.axes, real_length)
    except ValueError as exc:
        raise MeshError(f"{item.source}: {exc}") from exc
    return LoadedMesh(item=item, mesh=normalized, sha256=digest)
