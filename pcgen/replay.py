"""Pose replay (``pcgen render --poses DIR``): render each sweep of a sweep folder again, from its own pose.

For every row (sweep) of the sweep folder ``DIR`` (``pcgen extract`` output: real KITTI sweeps, or
any ``pcgen render`` output) one sweep is rendered with the sensor at that row's ``sensor_origin``
in the canonical box frame, at the row's scale (``metres_per_unit``), keeping the row's
``instance_id``, ``sweep_index``, ``frame_id``, ``track_id``, pose fields (``azimuth_deg``,
``range``, ``height``) and split. The rows written are ordinary rendered sweeps (``is_real``
false, the mesh's ``source`` and ``mesh_sha256``), in the schema of ``pcgen render``.

Frames and scale: the mesh is normalised like every source (canonical frame: x forward, y left, z
up, origin at the bounding-box centre, largest half-extent 1) and then given the row's metres per
unit, so one canonical unit is the real vehicle's box half-length (``size_m[0] / 2``): the mesh's
length spans the box's and its centre sits at the box centre (extraction's canonical frame is the
box frame divided by half its length). The metric sensor parameters (max range, range noise, FPA
gap, intensity) are converted with that scale.

The sensor: level (its z axis is the box frame's +z: KITTI boxes are upright) and spinning, so
only its position matters; the beam table comes from ``--lidar``. Each sweep goes through the same
casting path as a sampled pose of ``pcgen render`` (:func:`pcgen.scan.scan_sweeps`, culled to the
mesh's bounding box unless ``cull`` is off): only the poses are given instead of sampled. The
sensor's azimuth phase (where column 0 points) is the row's ``azimuth_phase_deg`` when it has one
(a rendered row: the replay of a rendered folder on its own mesh gives its points again), else drawn
from ``(seed, instance id)`` as ``pcgen render`` draws it; noise and drop use the render job's
per-sweep streams ``noise/<sweep_index>``.

Occlusion (``occlusion``, :mod:`pcgen.occlusion`): when the poses folder lists an occluders file per
vehicle (``pcgen extract`` writes ``occluders/<instance_id>.npz``: the real points between the sensor
and the vehicle) and the mode is ``auto`` (the default), a replayed return is removed when a real
point of the same sweep lies in its beam footprint nearer than the return by more than ``margin_m``.
It is applied to the finished sweep (after noise and drop, whose per-return draws are made before
anything is removed), so the other returns are those of the unoccluded replay, bit for bit. A folder
without occluders (a rendered one, or an older extraction) is replayed without occlusion, and the
manifest's ``config.replay.occlusion`` says so (``active`` false, ``note``); ``off`` never occludes
(and does not read the occluders files).

Meshes (``--meshes SOURCE``):

- a folder: one mesh per instance id (``<instance_id>.ply``, ``.obj`` or another mesh suffix,
  e.g. ``pcgen meshes match`` output or ``mvdeepsdf reconstruct``'s ``OUT/<method>/meshes/``);
  an instance without one is a recorded failure (exit code 1), not a crash;
- anything else :func:`pcgen.meshes.sources.resolve_meshes` takes (a mesh file, ``procedural:N``...):
  a source of one mesh gives that mesh to every vehicle; a source of several gives each vehicle the
  mesh of its instance id (missing: a recorded failure).

It runs on the job engine (:func:`data_manifests.jobs.run_instance_job`: resume, atomic shards,
manifest, same bytes for any worker count); the manifest's config records the poses folder (its
location, its manifest's config hash and a digest of its shards' sha256) and the mesh source, and
each instance's source record the mesh it used (``source``, ``mesh_sha256``) and the frames.
"""

from __future__ import annotations

import dataclasses
import hashlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from data_manifests import SWEEPS, Manifest
from data_manifests.jobs import InstanceError, JobError, JobOptions, run_instance_job, sum_int_column
from data_manifests.manifest import member_name
from data_manifests.opener import open_dataset
from data_manifests.storage import Location
from pcgen.job import RenderSummary, pcgen_job, points_bound, source_record
from pcgen.lidar import LidarConfig
from pcgen.meshes.normalize import AxisConvention
from pcgen.meshes.sources import MESH_SUFFIXES, LoadedMesh, MeshError, MeshItem, expand_variables, load_mesh, resolve_meshes
from pcgen.occlusion import OcclusionConfig, Occluders, OccludersError, footprint_ranges, occluded_mask, read_occluders
from pcgen.poses import SensorPose
from pcgen.raycast import check_backend, make_caster
from pcgen.render import RenderedSweep, sweeps_to_table
from pcgen.scan import Hider, scan_sweeps
from pcgen.seeding import instance_rng

__all__ = ["ReplayConfig", "PoseRow", "ReplayItem", "ReplayPlan", "plan_replay", "occlusion_hider", "replay_instance",
           "replay_dataset"]

POSE_COLUMNS = ("instance_id", "sweep_index", "sensor_origin", "azimuth_deg", "range", "height", "azimuth_phase_deg",
                "metres_per_unit", "split", "frame_id", "track_id")
"""Columns of the poses folder that replay reads (``frame_id`` / ``track_id`` when its schema has them)."""
SUFFIX_PREFERENCE = (".ply", ".obj", *(s for s in MESH_SUFFIXES if s not in (".ply", ".obj")))
"""Which file of a per-instance mesh folder is used when an instance id has several."""


@dataclass(frozen=True)
class ReplayConfig:
    """Everything that decides the content of a replayed sweep data set besides the poses and meshes."""

    lidar: LidarConfig
    """The sensor (noise and drop included unless ``noise`` is false)."""
    seed: int = 0
    """Seed of the phases of rows without one, and of noise and drop."""
    noise: bool = True
    """False: no range noise and no ray drop (exact geometry)."""
    backend: str = "open3d"
    """Ray-casting back end (as ``pcgen render``)."""
    cull: bool = True
    """Cast only the beams that can reach the mesh's bounding box (same output, faster)."""
    occlusion: OcclusionConfig = field(default_factory=OcclusionConfig)
    """Occlusion by the poses folder's real occluders (:mod:`pcgen.occlusion`); :func:`replay_dataset`
    sets its ``active`` flag from the plan."""

    @property
    def effective_lidar(self) -> LidarConfig:
        """The sensor as rendered: noise and drop removed when ``noise`` is false."""
        return self.lidar if self.noise else self.lidar.without_noise()

    def to_dict(self) -> dict:
        lidar = self.effective_lidar
        return {"lidar": lidar.to_dict(), "lidar_config_hash": lidar.config_hash(), "seed": self.seed,
                "noise": self.noise, "backend": self.backend, "cull": self.cull, "occlusion": self.occlusion.to_dict()}


@dataclass(frozen=True)
class PoseRow:
    """One sweep's pose, read from the poses folder."""

    sweep_index: int
    origin: tuple[float, float, float]
    """Sensor position in the canonical box frame (as stored: float32 values)."""
    azimuth_deg: float
    range: float
    height: float
    phase_deg: float | None
    """The row's azimuth phase (None: not recorded, e.g. a real row)."""
    metres_per_unit: float
    frame_id: str | None
    track_id: str | None


@dataclass(frozen=True)
class ReplayItem:
    """One vehicle to replay: its poses and its mesh (or why it has none). Picklable."""

    instance_id: str
    source: str
    """The mesh file (or procedural source) used, or the one looked for."""
    mesh: MeshItem | None
    """None when no mesh was found (``problem`` says why)."""
    poses: tuple[PoseRow, ...]
    problem: str | None = None
    occluders: Occluders | None = None
    """The vehicle's real occluders (None: the poses folder has none for it, or they were not read)."""


@dataclass(frozen=True)
class ReplayPlan:
    """What :func:`replay_dataset` runs: the items and where their poses and meshes came from."""

    items: list[ReplayItem]
    splits: dict[str, str]
    """Split of every instance, from the poses rows."""
    poses: dict
    """``location``, ``config_hash``, ``shards_sha256`` (digest of its shards' sha256), ``instances``, ``sweeps``,
    ``occluders`` (vehicles with an occluders file read) and ``occluders_sha256`` (digest of their sha256)."""
    meshes: str
    """The ``--meshes`` source as given."""


def _finite(value: Any) -> float | None:
    return None if value is None or not np.isfinite(value) else float(value)


def _read_poses(poses: Location) -> tuple[dict[str, list[PoseRow]], dict[str, str], dict, Any]:
    """The poses rows by instance id, the splits, the ``poses`` info of the plan and the opened dataset."""
    dataset = open_dataset(poses, "sweeps")
    names = [c for c in POSE_COLUMNS if c in dataset.kind.schema.names]
    table = dataset.read_table(names)
    cols = {c: table.column(c).to_pylist() for c in names}
    n = table.num_rows
    rows: dict[str, list[PoseRow]] = {}
    splits: dict[str, str] = {}
    for i in range(n):
        iid = cols["instance_id"][i]
        origin = cols["sensor_origin"][i]
        rows.setdefault(iid, []).append(PoseRow(
            sweep_index=int(cols["sweep_index"][i]),
            origin=tuple(float(v) for v in origin),
            azimuth_deg=float(cols["azimuth_deg"][i]),
            range=float(cols["range"][i]),
            height=float(cols["height"][i]),
            phase_deg=_finite(cols["azimuth_phase_deg"][i]),
            metres_per_unit=float(cols["metres_per_unit"][i]),
            frame_id=cols["frame_id"][i] if "frame_id" in cols else None,
            track_id=cols["track_id"][i] if "track_id" in cols else None,
        ))
        splits.setdefault(iid, cols["split"][i])
    for iid in rows:
        rows[iid].sort(key=lambda r: r.sweep_index)
    digest = hashlib.sha256("".join(s.sha256 for s in dataset.shards).encode()).hexdigest()
    info = {"location": str(dataset.location), "config_hash": dataset.config_hash, "shards_sha256": digest,
            "instances": len(rows), "sweeps": n}
    return rows, splits, info, dataset


def _read_occluders(dataset, ids: set[str]) -> tuple[dict[str, Occluders], dict[str, str], dict]:
    """The occluders files the poses folder's source records list (``occluders`` + ``occluders_sha256``),
    read and checked: (by instance id, problems by instance id, the ``occluders`` info of the plan)."""
    found: dict[str, Occluders] = {}
    problems: dict[str, str] = {}
    digests = []
    for source in dataset.manifest.sources:
        iid, rel = source.get("instance_id"), source.get("occluders")
        if iid not in ids or not isinstance(rel, str):
            continue
        name = member_name(rel)
        where = str(dataset.store.member(rel))
        try:
            if name is None or not dataset.store.is_file(name):
                raise OccludersError(f"{where}: occluders file of {iid!r} is missing")
            found[iid] = read_occluders(dataset.store.read_bytes(name), where, source.get("occluders_sha256"))
            digests.append(f"{iid}:{source.get('occluders_sha256')}")
        except (OccludersError, OSError) as exc:
            problems[iid] = str(exc)
    digest = hashlib.sha256("\n".join(sorted(digests)).encode()).hexdigest() if digests else None
    return found, problems, {"occluders": len(found), "occluders_sha256": digest}


def _folder_meshes(folder: Path, query: str, axes: AxisConvention | None, real_length_m: float,
                   units: str | None) -> dict[str, MeshItem]:
    """Mesh items of a per-instance folder by instance id (its files' relative paths without suffix)."""
    files = sorted(p for p in folder.rglob("*") if p.is_file() and p.suffix.lower() in MESH_SUFFIXES)
    chosen: dict[str, Path] = {}
    for f in sorted(files, key=lambda p: SUFFIX_PREFERENCE.index(p.suffix.lower())):
        chosen.setdefault(str(f.relative_to(folder).with_suffix("")).replace("/", "__"), f)
    out = {}
    for iid, f in chosen.items():
        [item] = resolve_meshes(str(f) + (f"?{query}" if query else ""), axes, real_length_m, units)
        out[iid] = dataclasses.replace(item, instance_id=iid)
    return out


def plan_replay(poses: Location, meshes: str, axes: AxisConvention | None = None, real_length_m: float = 4.5,
                units: str | None = None, occluders: bool = True) -> ReplayPlan:
    """Read the poses folder (through the verifying opener) and find each vehicle's mesh (module docstring).

    With ``occluders`` the occluders files its manifest lists are read too (checked against their sha256);
    a missing or damaged one makes that vehicle a recorded failure.

    Raises:
        DatasetError: the poses folder is not a complete, intact sweep folder.
        MeshError: the mesh source cannot be resolved (no such file, a folder without meshes...).
    """
    rows, splits, info, dataset = _read_poses(poses)
    if not rows:
        raise MeshError(f"{poses}: the poses folder holds no sweeps")
    found, broken, occ_info = _read_occluders(dataset, set(rows)) if occluders else ({}, {}, {"occluders": 0, "occluders_sha256": None})
    info.update(occ_info)
    path, _, query = expand_variables(meshes).partition("?")
    per_instance = Path(path).is_dir() and not path.startswith("procedural")
    if per_instance:
        by_id = _folder_meshes(Path(path), query, axes, real_length_m, units)
        if not by_id:
            raise MeshError(f"--meshes {meshes!r}: no mesh files ({' '.join(MESH_SUFFIXES)}) in the folder")
        shared = None
    else:
        resolved = resolve_meshes(meshes, axes, real_length_m, units)
        shared = resolved[0] if len(resolved) == 1 else None
        by_id = {it.instance_id: it for it in resolved}
    items = []
    for iid in sorted(rows):
        item = shared or by_id.get(iid)
        if item is not None:
            items.append(ReplayItem(iid, item.source, item, tuple(rows[iid]), broken.get(iid), found.get(iid)))
            continue
        if per_instance:
            looked = str(Path(path) / f"{iid}.ply")
            problem = f"no mesh for instance {iid!r} in {path} (looked for {iid}.ply, .obj or another mesh file)"
        else:
            looked = meshes
            problem = f"no mesh for instance {iid!r} in --meshes {meshes!r} ({len(by_id)} meshes, none of that id)"
        items.append(ReplayItem(iid, looked, None, tuple(rows[iid]), problem))
    return ReplayPlan(items=items, splits=splits, poses=info, meshes=meshes)


def _loaded_for(item: ReplayItem) -> LoadedMesh:
    """The item's mesh, normalised, given the instance id and the rows' metres per unit."""
    if item.problem is not None or item.mesh is None:
        raise InstanceError(item.problem or f"{item.instance_id}: no mesh")
    scales = sorted({p.metres_per_unit for p in item.poses})
    if len(scales) != 1 or not scales[0] > 0:
        raise InstanceError(f"{item.instance_id}: its rows give metres_per_unit {scales}; need one positive value")
    loaded = load_mesh(item.mesh)
    mesh = dataclasses.replace(loaded.mesh, metres_per_unit=scales[0])
    return LoadedMesh(item=dataclasses.replace(loaded.item, instance_id=item.instance_id), mesh=mesh, sha256=loaded.sha256)


def occlusion_hider(occluders: np.ndarray, lidar: LidarConfig, phase_deg: float, origin: np.ndarray,
                    metres_per_unit: float, config: OcclusionConfig) -> Hider | None:
    """The :data:`pcgen.scan.Hider` of one sweep: its returns hidden by ``occluders`` ((K, 3) canonical points of
    the same sweep, seen from ``origin`` (3,); :mod:`pcgen.occlusion`); None when there are none."""
    if len(occluders) == 0:
        return None

    def hider(ring: np.ndarray, column: np.ndarray, return_range: np.ndarray) -> np.ndarray:
        ranges = footprint_ranges(lidar, phase_deg, origin, ring, column, occluders, config)
        return occluded_mask(ranges, return_range, metres_per_unit, config)

    return hider


def replay_instance(item: ReplayItem, config: ReplayConfig, split: str) -> tuple[pa.Table, dict]:
    """One vehicle's replayed sweeps (rows) and its source record; raises :class:`InstanceError` or
    :class:`MeshError` (recorded failures) when it has no usable mesh or no sweep hits it."""
    loaded = _loaded_for(item)
    mesh, iid, lidar = loaded.mesh, item.instance_id, config.effective_lidar
    poses = [SensorPose(azimuth_deg=p.azimuth_deg, range=p.range, height=p.height, origin=np.asarray(p.origin, np.float64))
             for p in item.poses]
    drawn = instance_rng(config.seed, iid, "phase").uniform(0.0, 360.0, len(poses))
    phases = [p.phase_deg if p.phase_deg is not None else float(d) for p, d in zip(item.poses, drawn)]
    rngs = [instance_rng(config.seed, iid, f"noise/{p.sweep_index}") if config.noise else None for p in item.poses]
    occluding = config.occlusion.active and item.occluders is not None
    hiders = [occlusion_hider(item.occluders.of_sweep(p.sweep_index), lidar, float(ph), np.asarray(p.origin, np.float64),
                              mesh.metres_per_unit, config.occlusion) if occluding else None
              for p, ph in zip(item.poses, phases)]
    caster = make_caster(mesh.vertices, mesh.faces, config.backend)
    scans = scan_sweeps(caster, lidar, [p.origin for p in poses], phases, mesh.metres_per_unit, rngs,
                        mesh.bounds if config.cull else None, box=mesh.bounds, hiders=hiders)
    if not any(len(s) + s.hidden for s in scans):
        raise MeshError(f"{item.source}: all {len(scans)} replayed sweeps of {iid} have 0 points: the {lidar.name} "
                        f"sensor never hits the mesh at {mesh.metres_per_unit:g} m per unit")
    occlusion = None
    if occluding:
        occlusion = {"occluder_points": int(len(item.occluders.points)), "removed_returns": sum(s.hidden for s in scans)}
    sweeps = [RenderedSweep(p.sweep_index, pose, float(ph), scan)
              for p, pose, ph, scan in zip(item.poses, poses, phases, scans)]
    table = sweeps_to_table(loaded, sweeps, config, split)
    for name in ("frame_id", "track_id"):
        values = pa.array([getattr(p, name) for p in item.poses], pa.string())
        table = table.set_column(table.schema.get_field_index(name), SWEEPS.schema.field(name), values)
    record = source_record(loaded, split)
    record.update({
        "mesh_instance_id": item.mesh.instance_id if item.mesh is not None else None,
        "replayed_sweeps": len(sweeps),
        "frames": [p.frame_id for p in item.poses],
        "track_id": next((p.track_id for p in item.poses if p.track_id is not None), None),
        "occlusion": occlusion,
    })
    return table, record


def _replay_job(config: ReplayConfig):
    def expectations(sources: list[dict]) -> dict:
        mpus = [s["metres_per_unit"] for s in sources]
        return {"points_bound": points_bound(config, min(mpus) if mpus else 1.0)}

    def totals(out: Location, manifest: Manifest) -> dict:
        return {"sweeps": sum(s.rows for s in manifest.shards), "points": sum_int_column(out, manifest, "num_points")}

    return pcgen_job(kind=SWEEPS, section="replay", config=config.to_dict(), process=replay_instance, payload=config,
                     expectations=expectations, totals=totals, summary=RenderSummary)


def replay_dataset(
    plan: ReplayPlan,
    config: ReplayConfig,
    out_dir: Location,
    *,
    workers: int = 1,
    executor: Any = None,
    splits: dict[str, str] | None = None,
    max_rows: int = 1200,
    max_bytes: int = 128 * 2**20,
    shard_instances: int | None = None,
    overwrite: bool = False,
    on_progress: Callable[[int, int, str], None] | None = None,
) -> RenderSummary:
    """Replay every vehicle of ``plan`` into sweep shards under ``out_dir`` (resumes; see the module docstring).

    ``splits`` replaces the poses rows' splits (e.g. from a dataset definition). Raises
    :class:`~data_manifests.jobs.JobError` when the job cannot start.
    """
    try:
        check_backend(config.backend)
    except (ImportError, ValueError) as exc:
        raise JobError(f"ray-casting back end {config.backend!r} is not usable here: {exc}") from exc
    config = dataclasses.replace(config, occlusion=config.occlusion.resolved(sum(it.occluders is not None for it in plan.items)))
    options = JobOptions(workers=workers, executor=executor, splits=splits or plan.splits, max_rows=max_rows,
                         max_bytes=max_bytes, shard_instances=shard_instances, overwrite=overwrite, on_progress=on_progress)
    extra = {"poses": plan.poses, "meshes": plan.meshes,
             "mesh_of": {it.instance_id: it.mesh.source if it.mesh is not None else None for it in plan.items}}
    return run_instance_job(plan.items, _replay_job(config), out_dir, options, job_extra=extra)
