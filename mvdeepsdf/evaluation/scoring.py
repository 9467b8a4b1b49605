"""``mvdeepsdf evaluate``: score methods' meshes with the paper's protocols (docs/method.md section 6).

- ``synthetic`` (ground-truth meshes known): Chamfer distance, 30,000 area-weighted points on the
  ground-truth mesh and on the reconstruction, the sum of the two directions' mean squared
  nearest-neighbour distances (:func:`mvdeepsdf.evaluation.metrics.chamfer_distance`); mean and median over
  the vehicles, x 1e3.
- ``wild`` (no mesh): the ground truth X is all sweeps of the vehicle stacked, cleaned by
  statistical outlier removal (k = 20, std ratio 2); ACD(X, Y) = mean over X of the squared
  distance to the nearest of 30,000 points Y on the reconstruction (x 1e3) and recall = share of X
  with that squared distance <= t (t = 0.1, printed in percent).

Units: every distance is in the canonical vehicle frame (largest half-extent 1), so CD and ACD are
squared canonical units (x 1e3 in the tables) and ``t`` a squared distance in canonical units. The
paper normalises into DeepSDF's unit sphere instead, so its numbers compare with ours only up to
the square of the ratio of the two scales (about 1.15^2 for a car: see docs/evaluation.md);
``EvalConfig(unit_sphere=True)`` (``--unit-sphere``) scores in that normalisation instead, dividing
each vehicle's points by 1.03 x the farthest vertex of its ground-truth mesh (then t applies there).

A method whose meshes are per sweep (``<id>_sweep<k>.ply``; ``deepsdf_best_single``) is scored by
its best sweep: the per-sweep mesh with the lowest CD (synthetic) or ACD (wild). Methods are
compared on the same vehicles: those with ground truth that every method reconstructed (the
``missing`` column counts the others per method).

Each method folder is a meshes folder written by ``mvdeepsdf mesh`` / ``reconstruct``
(``meshing.json`` + meshes) or any folder of ``<instance_id>.ply`` / ``<instance_id>_sweep<k>.ply``.
Ground-truth meshes: a folder of normalised ``<instance_id>.ply`` (``pcgen meshes export``).

Output in ``out``: ``results.csv`` (one row per method), ``results.md`` (the paper's table),
``per_vehicle.csv``, ``evaluation.json`` (config and inputs), ``figures/<instance_id>.png`` for the
first ``figures`` vehicles (a grid: rows = the input sweeps, each method's best mesh with its score,
the ground truth; columns = a side and a top view) and ``figures/overview.png`` (every vehicle: the
main method, ``mvdeepsdf`` or else the last, over the ground truth; :mod:`mvdeepsdf.evaluation.figures`),
all written atomically.

Every input folder (method meshes, ground-truth meshes, sweeps) and ``out`` may be a local folder
or an ``s3://`` prefix (:mod:`data_manifests.storage`).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import logging
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np

from data_manifests.config_fields import config_to_dict
from data_manifests.lock import hold_folder_lock
from data_manifests.storage import Location, Storage, StorageError, open_storage, write_json_atomic
from mvdeepsdf import __version__
from mvdeepsdf.meshing.extract import read_mesh
from mvdeepsdf.meshing.job import REPORT_NAME
from mvdeepsdf.evaluation import figures as report_figures
from mvdeepsdf.evaluation.metrics import (
    CHAMFER_POINTS,
    RECALL_THRESHOLD,
    chamfer_distance,
    nearest_sq_distances,
    sample_surface,
    statistical_outlier_removal,
)

__all__ = [
    "PROTOCOLS",
    "METHOD_TITLES",
    "EvaluateError",
    "EvalConfig",
    "MethodMeshes",
    "VehicleScore",
    "MethodScore",
    "EvalResult",
    "list_meshes",
    "load_mesh",
    "best_single",
    "score_mesh",
    "evaluate",
    "results_markdown",
]

log = logging.getLogger(__name__)

PROTOCOLS = ("synthetic", "wild")
"""Evaluation protocols (docs/method.md section 6)."""

METHOD_TITLES = {
    "deepsdf_best_single": "DeepSDF (best single sweep)",
    "deepsdf_densest_single": "DeepSDF (densest single sweep)",
    "deepsdf_stacked": "DeepSDF + MS (stacked)",
    "mean_latent": "Mean of the sweep latents",
    "mvdeepsdf": "MV-DeepSDF",
}
"""Paper-style row titles of the known method names (others are printed as they are)."""

MESH_SUFFIXES = (".ply", ".obj", ".off", ".stl")
"""Mesh files a method or ground-truth folder may hold."""
_SWEEP_FILE = re.compile(r"^(?P<id>.+)_sweep(?P<k>\d+)$")
SCALE = 1e3
"""Factor of the reported CD / ACD values (the paper's x 1e3)."""


class EvaluateError(ValueError):
    """Inputs of an evaluation that cannot be used; the message names the folder or file."""


@dataclass(frozen=True)
class EvalConfig:
    """How the meshes are scored."""

    protocol: str = "synthetic"
    """``synthetic`` (ground-truth meshes) or ``wild`` (stacked sweeps as ground truth)."""
    points: int = CHAMFER_POINTS
    """Points sampled on each mesh (the paper's 30,000)."""
    seed: int = 0
    """Ground-truth meshes are sampled with ``seed``, reconstructions with ``seed + 1``."""
    recall_threshold: float = RECALL_THRESHOLD
    """``wild``: recall threshold t, canonical (or unit-sphere) units, on the squared distance or the distance."""
    recall_squared: bool = True
    """``wild``: t bounds the squared distance (docs/method.md's reading); False: the distance (see :mod:`mvdeepsdf.evaluation.metrics`)."""
    sor_k: int = 20
    """``wild``: neighbours of the statistical outlier removal."""
    sor_std_ratio: float = 2.0
    """``wild``: a point is an outlier when its mean neighbour distance exceeds mean + ratio * std."""
    figures: int = 8
    """Vehicles with a grid figure (the first ones, in evaluation order); > 0 also writes
    ``figures/overview.png`` of every vehicle; 0: no figures."""
    figure_points: int = 4000
    """Points drawn per panel of a figure (and kept per vehicle for the overview)."""
    instances: tuple[str, ...] = ()
    """Evaluate only these instance ids (empty: all)."""
    unit_sphere: bool = False
    """Score in DeepSDF's unit-sphere units (the paper's): divide every vehicle's points by
    ``1.03 * max |v|`` of its ground-truth mesh (canonical frame, origin at the box centre); needs
    ground-truth meshes, also under ``wild``."""

    def __post_init__(self) -> None:
        if self.protocol not in PROTOCOLS:
            raise EvaluateError(f"unknown protocol {self.protocol!r}; choose one of {PROTOCOLS}")
        if self.points < 1 or self.figures < 0 or self.figure_points < 1 or self.sor_k < 1:
            raise EvaluateError(f"points, figure_points and sor_k must be >= 1 and figures >= 0: {self}")
        if not self.recall_threshold > 0:
            raise EvaluateError(f"recall_threshold must be > 0, got {self.recall_threshold}")

    def to_dict(self) -> dict[str, Any]:
        return config_to_dict(self, tuple_fields=("instances",))


@dataclass(frozen=True)
class MethodMeshes:
    """The mesh files of one method."""

    name: str
    """Method name."""
    folder: Path | str
    """The folder (or ``s3://`` prefix) the meshes are in."""
    meshes: dict[str, list[tuple[int | None, Path | str]]]
    """instance id -> its ``(sweep_index or None, file)`` meshes (Paths, or ``s3://`` URLs)."""

    @property
    def per_sweep(self) -> bool:
        """True when the meshes are per sweep (scored by the best sweep)."""
        return any(k is not None for files in self.meshes.values() for k, _ in files)


@dataclass(frozen=True)
class VehicleScore:
    """One method on one vehicle (values not x 1e3; squared canonical or unit-sphere units)."""

    method: str
    """Method name."""
    instance_id: str
    """The vehicle."""
    value: float
    """CD (synthetic) or ACD (wild) of the chosen mesh."""
    recall: float | None
    """``wild``: recall in [0, 1] of the chosen mesh; None for ``synthetic``."""
    sweep_index: int | None
    """The chosen (best) sweep of a per-sweep method; None otherwise."""
    candidates: int
    """Meshes the choice was made among (1 for a per-vehicle method)."""


@dataclass(frozen=True)
class MethodScore:
    """One row of ``results.csv``."""

    method: str
    """Method name."""
    n: int
    """Vehicles scored."""
    mean: float
    """Mean CD / ACD x 1e3."""
    median: float
    """Median CD / ACD x 1e3."""
    recall: float | None
    """``wild``: mean recall in percent."""
    missing: int
    """Vehicles with ground truth that this method did not reconstruct."""
    per_sweep: bool
    """Scored by the best single sweep."""


@dataclass
class EvalResult:
    """What :func:`evaluate` computed and wrote."""

    protocol: str
    """The protocol used."""
    methods: list[MethodScore] = field(default_factory=list)
    """One summary per method, in input order."""
    vehicles: list[VehicleScore] = field(default_factory=list)
    """Per vehicle and method."""
    instances: list[str] = field(default_factory=list)
    """The vehicles all methods were compared on."""
    files: dict[str, Path | str] = field(default_factory=dict)
    """``results_csv``, ``results_md``, ``per_vehicle_csv``, ``report``, ``figures`` and ``overview`` paths (or URLs)."""


# -- inputs ----------------------------------------------------------------------------------------
def _listed_meshes(name: str, root: Storage) -> dict[str, list[tuple[int | None, Path | str]]]:
    """instance id -> ``(sweep_index, file)`` of a meshes folder, from ``meshing.json`` or the file names."""
    meshes: dict[str, list[tuple[int | None, Path | str]]] = {}
    report = root.member(REPORT_NAME)
    if root.is_file(REPORT_NAME):
        try:
            records = json.loads(root.read_text(REPORT_NAME))["meshes"]
        except (OSError, json.JSONDecodeError, KeyError) as exc:
            raise EvaluateError(f"{report}: unreadable meshing record: {exc}") from None
        for r in records:
            if r.get("file") is None:
                log.warning("method %s: %s (sweep %s) has no mesh: %s", name, r["instance_id"], r.get("sweep_index"), r.get("message"))
                continue
            if not root.is_file(r["file"]):
                raise EvaluateError(f"{report} lists {r['file']}, which is missing")
            meshes.setdefault(r["instance_id"], []).append((r.get("sweep_index"), root.member(r["file"])))
        return meshes
    files = (PurePosixPath(n) for n in root.list_tree())
    for rel in sorted((p for p in files if p.suffix.lower() in MESH_SUFFIXES), key=lambda p: p.parts):
        stem = rel.with_suffix("").as_posix()
        m = _SWEEP_FILE.match(stem)
        iid, k = (m["id"], int(m["k"])) if m else (stem, None)
        meshes.setdefault(iid, []).append((k, root.member(rel.as_posix())))
    return meshes


def list_meshes(name: str, folder: Location) -> MethodMeshes:
    """The meshes of one method folder or ``s3://`` prefix (``meshing.json`` when present, else the file names).

    ``folder`` may be the meshes folder or a method folder holding ``meshes/``.

    Raises:
        EvaluateError: a missing folder, or one without meshes.
    """
    try:
        root = open_storage(folder)
        if root.is_dir("meshes") and not root.is_file(REPORT_NAME):
            root = root.child("meshes")
        if not root.exists():
            raise EvaluateError(f"method {name!r}: {root} is not a folder")
        meshes = _listed_meshes(name, root)
    except StorageError as exc:
        raise EvaluateError(f"method {name!r}: {exc}") from None
    if not meshes:
        raise EvaluateError(f"method {name!r}: no meshes in {root}")
    return MethodMeshes(name, root.location, meshes)


def load_mesh(path: Location) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3) float64, faces (F, 3) int64) of a mesh file (a path or an ``s3://`` URL), as
    stored (no processing).

    Raises:
        EvaluateError: missing, unreadable, or no faces.
    """
    try:
        v, f = read_mesh(path)
    except ValueError as exc:  # names the file
        raise EvaluateError(str(exc)) from None
    except OSError as exc:
        raise EvaluateError(f"{path}: cannot read mesh: {exc}") from None
    if len(f) == 0:
        raise EvaluateError(f"{path}: mesh has no faces")
    return v, f


def _gt_mesh_path(gt: Storage, instance_id: str) -> Path | str | None:
    for suffix in MESH_SUFFIXES:
        if gt.is_file(f"{instance_id}{suffix}"):
            return gt.member(f"{instance_id}{suffix}")
    return None


# -- scoring ---------------------------------------------------------------------------------------
def score_mesh(gt_points: np.ndarray, mesh_points: np.ndarray, protocol: str, t: float = RECALL_THRESHOLD,
               squared: bool = True) -> tuple[float, float | None]:
    """(CD or ACD, recall or None) of one reconstruction, unscaled.

    Args:
        gt_points: (N, 3) ground truth: points on the true mesh (synthetic) or the cleaned stacked
            sweeps (wild), canonical frame.
        mesh_points: (M, 3) points sampled on the reconstruction, canonical frame.
        protocol: ``synthetic`` (symmetric Chamfer, no recall) or ``wild`` (ACD and recall at t).
        squared: recall bounds the squared distance by t (else the distance).
    """
    if protocol == "synthetic":
        return chamfer_distance(gt_points, mesh_points), None
    d = nearest_sq_distances(gt_points, mesh_points)
    return float(d.mean()), float((d <= (t if squared else t * t)).mean())


def best_single(scores: Sequence[tuple[int | None, float, float | None]]) -> tuple[int | None, float, float | None]:
    """The ``(sweep_index, value, recall)`` with the lowest value (ties: the first)."""
    if not scores:
        raise ValueError("best_single needs at least one score")
    return min(scores, key=lambda s: s[1])


def _stacked_sweeps(sweeps: Location, wanted: set[str] | None) -> dict[str, list[np.ndarray]]:
    from mvdeepsdf.data.sweeps import SweepReader

    out: dict[str, list[np.ndarray]] = {}
    for vehicle in SweepReader(sweeps).vehicles():
        if wanted is None or vehicle.instance_id in wanted:
            out[vehicle.instance_id] = [s.points for s in vehicle.sweeps]
    return out


def evaluate(
    methods: Mapping[str, Location] | Sequence[tuple[str, Location]],
    out: Location,
    config: EvalConfig | None = None,
    *,
    gt_meshes: Location | None = None,
    sweeps: Location | None = None,
    input_sweeps: Location | None = None,
) -> EvalResult:
    """Score every method's meshes and write the tables and figures (module docstring).

    Every folder may be a local folder or an ``s3://`` prefix.

    Args:
        methods: method name -> meshes folder, in the order of the output rows.
        out: output folder (created).
        config: protocol and sampling; defaults to :class:`EvalConfig`'s (synthetic).
        gt_meshes: folder of ground-truth ``<instance_id>.ply`` (needed by ``synthetic``).
        sweeps: sweep folder (needed by ``wild``; for ``synthetic`` only drawn in the figures).
        input_sweeps: the sweeps the methods read, when they are fewer than ``sweeps`` (a real track's
            chosen sweeps, with all of them as the ground truth): drawn in the figures' sweeps row
            instead of ``sweeps``; None: ``sweeps``.

    Returns:
        An :class:`EvalResult`.

    Raises:
        EvaluateError: a missing input, no vehicle that every method reconstructed and that has
            ground truth, or duplicate method names.
    """
    config = config or EvalConfig()
    items = list(methods.items()) if isinstance(methods, Mapping) else list(methods)
    if not items:
        raise EvaluateError("no methods to evaluate")
    names = [n for n, _ in items]
    if len(set(names)) != len(names):
        raise EvaluateError(f"method names given twice: {sorted({n for n in names if names.count(n) > 1})}")
    listed = [list_meshes(n, f) for n, f in items]
    gt = _gt_storage(gt_meshes)
    if config.protocol == "synthetic":
        if gt is None:
            raise EvaluateError("the synthetic protocol needs --gt-meshes (a folder of <instance_id>.ply)")
        if not gt.exists():
            raise EvaluateError(f"{gt}: no such ground-truth mesh folder")
    elif sweeps is None:
        raise EvaluateError("the wild protocol needs --sweeps (the ground truth is the stacked sweeps)")
    if config.unit_sphere and (gt is None or not gt.exists()):
        raise EvaluateError("unit-sphere units need the ground-truth meshes (--gt-meshes) for each vehicle's scale")

    union = sorted({i for m in listed for i in m.meshes})
    if config.instances:
        union = [i for i in union if i in set(config.instances)]
    stacked = _stacked_sweeps(sweeps, set(union)) if sweeps is not None else {}
    drawn_sweeps = stacked if input_sweeps is None else _stacked_sweeps(input_sweeps, set(union))
    if config.protocol == "synthetic" or config.unit_sphere:
        with_mesh = [i for i in union if _gt_mesh_path(gt, i) is not None]
    if config.protocol == "synthetic":
        have_gt = with_mesh
        lacking = sorted(set(union) - set(have_gt))
        if lacking:
            log.warning("no ground-truth mesh in %s for %d vehicle(s), e.g. %s", gt, len(lacking), lacking[:3])
    else:
        have_gt = [i for i in union if i in stacked and sum(len(p) for p in stacked[i]) >= 2]
        if config.unit_sphere:
            have_gt = [i for i in have_gt if i in set(with_mesh)]
        lacking = sorted(set(union) - set(have_gt))
        if lacking:
            log.warning("no sweeps (with >= 2 points) in %s for %d vehicle(s), e.g. %s", sweeps, len(lacking), lacking[:3])
    common = [i for i in have_gt if all(i in m.meshes for m in listed)]
    if not common:
        raise EvaluateError(
            f"no vehicle has ground truth and a mesh from every method ({len(have_gt)} with ground truth; "
            f"methods: {', '.join(f'{m.name} ({len(m.meshes)})' for m in listed)})"
        )
    for m in listed:
        lost = sum(i not in m.meshes for i in have_gt)
        if lost:
            log.warning("method %s lacks %d of %d vehicles with ground truth; compared on the %d all methods have",
                        m.name, lost, len(have_gt), len(common))

    result = EvalResult(protocol=config.protocol, instances=common)
    out_dir = open_storage(out)
    with hold_folder_lock(out_dir, "mvdeepsdf evaluate"):
        out_dir.make()
        draw = set(common[: config.figures])
        panels: dict[str, dict[str, Any]] = {}
        main = report_figures.main_method([m.name for m in listed])
        overview: list[report_figures.OverviewCell] = []
        fp = config.figure_points
        for n_done, iid in enumerate(common, start=1):
            gt_mesh = load_mesh(_gt_mesh_path(gt, iid)) if config.protocol == "synthetic" or config.unit_sphere else None
            scale = 1.03 * float(np.linalg.norm(gt_mesh[0], axis=1).max()) if config.unit_sphere else 1.0
            if config.protocol == "synthetic":
                gt_points = sample_surface(*gt_mesh, n=config.points, seed=config.seed) / scale
            else:
                raw = np.concatenate(stacked[iid]).astype(np.float64)
                gt_points = statistical_outlier_removal(raw, k=config.sor_k, std_ratio=config.sor_std_ratio) / scale
            if iid in draw:  # subsampled now: only what is drawn is kept
                panels[iid] = {"gt": report_figures.subsample(gt_points, fp), "methods": {},
                               "sweeps": [np.asarray(p, dtype=np.float64) / scale for p in drawn_sweeps.get(iid) or []]}
            for m in listed:
                scores, clouds = [], {}
                for k, path in m.meshes[iid]:
                    pts = sample_surface(*load_mesh(path), n=config.points, seed=config.seed + 1) / scale
                    value, rec = score_mesh(gt_points, pts, config.protocol, config.recall_threshold, config.recall_squared)
                    scores.append((k, value, rec))
                    clouds[k] = pts
                k, value, rec = best_single(scores)
                result.vehicles.append(VehicleScore(m.name, iid, value, rec, k, len(scores)))
                if iid in draw:
                    panels[iid]["methods"][m.name] = (report_figures.subsample(clouds[k], fp), value, rec, k)
                if m.name == main and config.figures > 0:
                    overview.append(report_figures.OverviewCell(
                        iid, report_figures.subsample(clouds[k], fp).astype(np.float32),
                        report_figures.subsample(gt_points, fp).astype(np.float32),
                        SCALE * value, None if rec is None else 100.0 * rec, k))
            log.info("evaluated %d / %d: %s", n_done, len(common), iid)

        for m in listed:
            rows = [v for v in result.vehicles if v.method == m.name]
            values = np.array([v.value for v in rows])
            recall = None if config.protocol == "synthetic" else 100.0 * float(np.mean([v.recall for v in rows]))
            result.methods.append(MethodScore(
                method=m.name, n=len(rows), mean=SCALE * float(values.mean()), median=SCALE * float(np.median(values)),
                recall=recall, missing=sum(i not in m.meshes for i in have_gt), per_sweep=m.per_sweep,
            ))

        result.files = _write(result, out_dir, config, listed, panels, gt_meshes, sweeps, (main, overview))
        return result


def _gt_storage(gt_meshes: Location | None) -> Storage | None:
    """The ground-truth mesh folder, or None when not given."""
    try:
        return None if gt_meshes is None else open_storage(gt_meshes)
    except StorageError as exc:
        raise EvaluateError(f"--gt-meshes: {exc}") from None


# -- outputs ---------------------------------------------------------------------------------------
def _csv(rows: list[dict[str, Any]], fields: list[str]) -> bytes:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=fields, lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    return buf.getvalue().encode()


def results_markdown(result: EvalResult, config: EvalConfig | None = None) -> str:
    """The results as a Markdown table shaped like the paper's (x 1e3; lower is better)."""
    config = config or EvalConfig(protocol=result.protocol)
    lines = [f"# Reconstruction results ({result.protocol} protocol)", ""]
    units = ("squared unit-sphere units (DeepSDF's normalisation: 1.03 x the farthest ground-truth vertex is 1)"
             if config.unit_sphere else "squared canonical units (largest half-extent 1)")
    if result.protocol == "synthetic":
        lines += ["| method | CD mean | CD median | n |", "| --- | ---: | ---: | ---: |"]
        for m in result.methods:
            lines.append(f"| {METHOD_TITLES.get(m.method, m.method)} | {m.mean:.2f} | {m.median:.2f} | {m.n} |")
        note = (f"Chamfer distance x 1e3 (lower is better): {config.points} points on each mesh, the sum of the two "
                "directions' mean squared nearest-neighbour distances, in " + units + ".")
    else:
        lines += ["| method | ACD mean | ACD median | recall (%) | n |", "| --- | ---: | ---: | ---: | ---: |"]
        for m in result.methods:
            lines.append(f"| {METHOD_TITLES.get(m.method, m.method)} | {m.mean:.2f} | {m.median:.2f} | {m.recall:.2f} | {m.n} |")
        note = (f"ACD x 1e3 (lower is better): mean squared distance from the stacked sweeps (outliers removed, k = "
                f"{config.sor_k}, std ratio {config.sor_std_ratio:g}) to {config.points} points on the reconstruction, "
                f"in {units}; recall: share of those points within " + ("squared " if config.recall_squared else "")
                + f"distance {config.recall_threshold:g}.")
    lines += ["", note, f"Compared on the same {len(result.instances)} vehicles; per-sweep methods are scored by their "
              "best single sweep.", ""]
    return "\n".join(lines)


def _write(result: EvalResult, out: Storage, config: EvalConfig, listed: list[MethodMeshes], panels: dict[str, dict[str, Any]],
           gt_meshes: Location | None, sweeps: Location | None,
           overview: tuple[str, list[report_figures.OverviewCell]] | None = None) -> dict[str, Path | str]:
    files: dict[str, Path | str] = {}
    wild = result.protocol == "wild"
    units = "unit_sphere" if config.unit_sphere else "canonical"
    if wild:
        fields = ["method", "acd_mean", "acd_median", "recall", "n", "missing", "per_sweep", "protocol", "units"]
        rows = [{"method": m.method, "acd_mean": f"{m.mean:.6g}", "acd_median": f"{m.median:.6g}", "recall": f"{m.recall:.6g}",
                 "n": m.n, "missing": m.missing, "per_sweep": m.per_sweep, "protocol": "wild", "units": units} for m in result.methods]
    else:
        fields = ["method", "cd_mean", "cd_median", "n", "missing", "per_sweep", "protocol", "units"]
        rows = [{"method": m.method, "cd_mean": f"{m.mean:.6g}", "cd_median": f"{m.median:.6g}", "n": m.n,
                 "missing": m.missing, "per_sweep": m.per_sweep, "protocol": "synthetic", "units": units} for m in result.methods]
    files["results_csv"] = out.member("results.csv")
    out.write_atomic("results.csv", _csv(rows, fields))
    key = "acd" if wild else "cd"
    vfields = ["method", "instance_id", key, "recall", "sweep_index", "candidates"]
    vrows = [{"method": v.method, "instance_id": v.instance_id, key: f"{SCALE * v.value:.6g}",
              "recall": "" if v.recall is None else f"{100 * v.recall:.6g}",
              "sweep_index": "" if v.sweep_index is None else v.sweep_index, "candidates": v.candidates} for v in result.vehicles]
    files["per_vehicle_csv"] = out.member("per_vehicle.csv")
    out.write_atomic("per_vehicle.csv", _csv(vrows, vfields))
    files["results_md"] = out.member("results.md")
    out.write_atomic("results.md", results_markdown(result, config).encode())
    if panels:
        files["figures"] = out.member("figures")
        for iid, panel in panels.items():
            name = f"figures/{iid.replace('/', '__')}.png"
            rows = [report_figures.MethodCloud(METHOD_TITLES.get(m.name, m.name), points, SCALE * value,
                                               None if rec is None else 100.0 * rec, k)
                    for m in listed for points, value, rec, k in [panel["methods"][m.name]]]
            out.write_atomic(name, report_figures.vehicle_figure(iid, panel["gt"], rows, panel["sweeps"],
                                                                 protocol=config.protocol, max_points=config.figure_points))
    if overview is not None and overview[1]:
        main, cells = overview
        if "overview" in {iid.replace("/", "__") for iid in panels}:  # the page wins
            log.warning("figures/overview.png is the overview page, not the figure of the vehicle 'overview'")
        files["figures"] = out.member("figures")
        files["overview"] = out.member("figures/overview.png")
        out.write_atomic("figures/overview.png", report_figures.overview_figure(
            cells, METHOD_TITLES.get(main, main), protocol=config.protocol))
    files["report"] = out.member("evaluation.json")
    write_json_atomic(files["report"], {
        "created_by": f"mvdeepsdf {__version__} evaluate",
        "config": config.to_dict(),
        "methods": {m.name: str(m.folder) for m in listed},
        "gt_meshes": None if gt_meshes is None else str(gt_meshes),
        "sweeps": None if sweeps is None else str(sweeps),
        "instances": result.instances,
        "results": [dataclasses.asdict(m) for m in result.methods],
    })
    log.info("wrote %s", ", ".join(str(p) for p in files.values()))
    return files
