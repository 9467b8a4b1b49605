"""``mvdeepsdf reconstruct``: sweeps -> one latent and one mesh per vehicle, per method.

Inputs: a sweep folder (``pcgen render``), the decoder run (``mvdeepsdf train-decoder``), one or
more MV-DeepSDF runs (``mvdeepsdf train``), and optionally the per-sweep latents
(``mvdeepsdf fit-latents``; fitted on the way with the ``fast`` protocol when not given) and the
stacked latents (``fit-latents --stacked``). Every method is reconstructed on the same vehicles,
so :mod:`mvdeepsdf.evaluation.scoring` compares them like for like.

Methods (the names are the ``method`` column of the evaluation):

- ``<name>`` for each MV-DeepSDF run (default name ``mvdeepsdf``): the set network's predicted
  latent per vehicle (latents kind ``predicted``), decoded to one mesh.
- ``mean_latent``: the mean of the vehicle's per-sweep latents (the paper's non-learning baseline;
  kind ``predicted``, protocol ``mean_latent``).
- ``deepsdf_best_single``: one mesh per sweep from the per-sweep latents (``<id>_sweep<k>.ply``);
  the evaluation scores the vehicle by its best sweep.
- ``deepsdf_stacked``: one mesh per vehicle from the stacked latents (DeepSDF+MS).

Output layout (all files atomic; ``reconstruct.json`` written last)::

    OUT/reconstruct.json              config, decoder id, vehicles, methods (name, kind, folders)
    OUT/sweep_latents/                per-sweep latents, when fitted here
    OUT/<method>/latents/             latents folder (not for deepsdf_best_single / _stacked)
    OUT/<method>/meshes/              <instance_id>.ply (or _sweep<k>.ply) + meshing.json

Every input (sweeps, decoder, MV-DeepSDF runs, latents) and the output may be a local folder or an
``s3://`` prefix (:mod:`data_manifests.storage`). A re-run into the same output resumes: the
per-sweep latents fit resumes (:func:`mvdeepsdf.fitting.run_fit_job`) and meshes whose inputs did
not change are kept (:func:`mvdeepsdf.meshing.job.mesh_latents`).

All geometry is in the canonical vehicle frame.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import re
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from data_manifests.opener import DatasetError
from data_manifests.lock import hold_folder_lock
from data_manifests.storage import Location, as_location, is_url, open_storage, write_json_atomic
from mvdeepsdf import __version__
from mvdeepsdf.data.latents import LatentTable, read_latents, write_latents
from mvdeepsdf.decoder.checkpoint import load_decoder
from mvdeepsdf.fitting import PROTOCOLS, FitJobConfig, run_fit_job
from mvdeepsdf.meshing.extract import MESH_FORMATS, MeshingConfig
from mvdeepsdf.meshing.job import MeshJobConfig, MeshRecord, mesh_latents, open_mesh_workers
from mvdeepsdf.runtime.runs import resolve_device
from mvdeepsdf.setnet.dataset import SweepSetDataset, VehicleSet, collate_sets
from mvdeepsdf.setnet.train import load_mv_model

__all__ = [
    "BASELINES",
    "RECONSTRUCT_FILE",
    "ReconstructError",
    "ModelSpec",
    "ReconstructConfig",
    "MethodOutput",
    "ReconstructResult",
    "parse_named",
    "model_specs",
    "reconstruct",
    "read_reconstruction",
]

log = logging.getLogger(__name__)

BASELINES = ("deepsdf_best_single", "deepsdf_stacked", "mean_latent")
"""Baseline method names :func:`reconstruct` knows (``deepsdf_stacked`` needs stacked latents)."""
RECONSTRUCT_FILE = "reconstruct.json"
"""The record of a reconstruction, written last in its output folder."""
DEFAULT_MODEL_NAME = "mvdeepsdf"
"""Method name of an MV-DeepSDF run given without a name."""
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]*$")


class ReconstructError(ValueError):
    """Inputs of a reconstruction that do not fit together; the message names the folder."""


@dataclass(frozen=True)
class ModelSpec:
    """One MV-DeepSDF run to reconstruct with."""

    name: str
    """Method name (a folder name in the output and the ``method`` of the evaluation)."""
    run: Path | str
    """MV-DeepSDF run folder or ``s3://`` prefix (holds ``model.pt``; its ``config.json`` gives points per sweep)."""


def parse_named(value: str, default_name: str) -> tuple[str, Path | str]:
    """``"NAME=PATH"`` -> (NAME, PATH); a bare ``"PATH"`` (or an existing path holding ``=``) -> (default_name, PATH).

    PATH is a :class:`~pathlib.Path`, or an ``s3://`` URL string.
    """
    if "=" in value and not is_url(value) and not Path(value).exists():
        name, path = value.split("=", 1)
        if not _NAME.match(name):
            raise ReconstructError(f"{value!r}: method name {name!r} must be letters, digits, '_', '.', '+' or '-'")
        return name, as_location(path)
    return default_name, as_location(value)


@dataclass(frozen=True)
class ReconstructConfig:
    """Everything ``mvdeepsdf reconstruct`` needs."""

    sweeps: Path | str
    """Sweep data set folder or ``s3://`` prefix (``pcgen render`` output)."""
    decoder: Path | str
    """Decoder run folder or ``s3://`` prefix (``decoder.pt``; the MV runs were trained on its latents)."""
    out: Path | str
    """Output folder or ``s3://`` prefix (layout in the module docstring)."""
    models: tuple[ModelSpec, ...] = ()
    """MV-DeepSDF runs, each a method; names must be unique and not a baseline's."""
    latents: Path | str | None = None
    """Per-sweep latents folder or ``s3://`` prefix (kind ``sweep``); None: fit them into ``OUT/sweep_latents``."""
    stacked_latents: Path | str | None = None
    """Stacked latents folder or ``s3://`` prefix (kind ``stacked``) for ``deepsdf_stacked``; None: that baseline is skipped."""
    baselines: tuple[str, ...] = BASELINES
    """Baselines to produce (a subset of :data:`BASELINES`)."""
    resolution: int = 128
    """Marching-cubes grid points per axis over [-bound, bound]^3."""
    bound: float = 1.05
    """Half-size of the meshing cube, canonical units."""
    file_format: str = "ply"
    """Mesh file format: ``ply`` or ``obj``."""
    split: str | None = None
    """Reconstruct only vehicles of this sweep split (None: all)."""
    instances: tuple[str, ...] = ()
    """Reconstruct only these instance ids (empty: all)."""
    max_sweeps: int | None = None
    """Use at most this many sweeps per vehicle (None: each MV run's training setting, else all)."""
    points_per_sweep: int | None = None
    """FPS points per sweep (None: each MV run's training setting, else 256)."""
    fit_protocol: str = "fast"
    """Protocol for fitting missing per-sweep latents."""
    batch: int = 16
    """Vehicles per MV-DeepSDF forward pass (and latents per fitting batch)."""
    device: str = "auto"
    """``auto``, ``cpu`` or ``cuda[:i]``."""
    seed: int = 0
    """Seed of latent fitting and of nothing else (prediction and meshing are deterministic)."""
    workers: int = 1
    """Processes making the meshes of every method on the CPU, one torch thread each, spawned once for the
    whole reconstruction (:func:`mvdeepsdf.meshing.job.open_mesh_workers`; the same meshes as this process
    with one thread); 1: this process."""

    def __post_init__(self) -> None:
        for key in ("sweeps", "decoder", "out", "latents", "stacked_latents"):  # Paths, or URL strings
            value = getattr(self, key)
            if value is not None:
                object.__setattr__(self, key, as_location(value))
        names = [m.name for m in self.models]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ReconstructError(f"MV-DeepSDF method name(s) {dup} given twice; name them NAME=RUN")
        clash = sorted(set(names) & set(BASELINES))
        if clash:
            raise ReconstructError(f"MV-DeepSDF method name(s) {clash} are baseline names")
        bad = sorted(set(self.baselines) - set(BASELINES))
        if bad:
            raise ReconstructError(f"unknown baseline(s) {bad}; baselines: {BASELINES}")
        if self.file_format not in MESH_FORMATS:
            raise ReconstructError(f"file_format must be one of {MESH_FORMATS}, got {self.file_format!r}")
        if self.fit_protocol not in PROTOCOLS:
            raise ReconstructError(f"unknown fitting protocol {self.fit_protocol!r}; protocols: {', '.join(PROTOCOLS)}")
        if self.resolution < 2 or self.batch < 1 or self.workers < 1:
            raise ReconstructError(f"resolution must be >= 2, batch and workers >= 1: {self.resolution}, {self.batch}, {self.workers}")
        if not self.models and not self.baselines:
            raise ReconstructError("nothing to reconstruct: give an MV-DeepSDF run (--model) or a baseline")

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d = {k: (str(v) if isinstance(v, Path) else v) for k, v in d.items()}
        d["models"] = [{"name": m.name, "run": str(m.run)} for m in self.models]
        d["baselines"], d["instances"] = list(self.baselines), list(self.instances)
        return d


@dataclass(frozen=True)
class MethodOutput:
    """What one method produced."""

    name: str
    """Method name."""
    per_sweep: bool
    """True: one mesh per sweep (scored by the best sweep); False: one mesh per vehicle."""
    meshes: Path | str
    """Folder (or ``s3://`` prefix) of meshes + ``meshing.json``."""
    latents: Path | str | None
    """Latents folder (or ``s3://`` prefix) the meshes were decoded from."""
    records: tuple[MeshRecord, ...] = ()
    """One record per meshed latent (file None when no surface was found)."""

    @property
    def empty(self) -> int:
        """Latents that gave no surface."""
        return sum(r.file is None for r in self.records)

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "per_sweep": self.per_sweep, "meshes": str(self.meshes),
                "latents": None if self.latents is None else str(self.latents),
                "meshed": len(self.records), "empty": self.empty}


@dataclass
class ReconstructResult:
    """What :func:`reconstruct` did."""

    out: Path | str
    """The output folder (or ``s3://`` prefix)."""
    instances: list[str] = field(default_factory=list)
    """Vehicles reconstructed, in sweep-folder order."""
    methods: list[MethodOutput] = field(default_factory=list)
    """One entry per method, in output order (MV runs first, then baselines)."""
    fitted_latents: int = 0
    """Per-sweep latents fitted by this run (0 when given)."""
    decoder_id: str = ""
    """The decoder the latents belong to."""
    seconds: float = 0.0
    """Wall time."""


def _read(folder: Path | str, kind: str, decoder_id: str, dim: int) -> LatentTable:
    try:
        table = read_latents(folder)
    except (DatasetError, OSError) as exc:
        raise ReconstructError(f"{folder}: not a latents folder: {exc}") from None
    kinds = sorted(set(table.kind))
    if kinds != [kind]:
        raise ReconstructError(f"{folder}: latents of kind(s) {kinds}, expected only {kind!r}")
    if table.latents.shape[1] != dim:
        raise ReconstructError(f"{folder}: latents have size {table.latents.shape[1]}, the decoder expects {dim}")
    others = sorted(set(table.decoder_ids) - {decoder_id})
    if others:
        raise ReconstructError(f"{folder}: latents were fitted against decoder {others[0]}, not {decoder_id}")
    return table


def _run_settings(spec: ModelSpec) -> dict[str, Any]:
    run = open_storage(spec.run)
    try:
        if not run.is_file("config.json"):
            return {}
        return json.loads(run.read_text("config.json"))
    except (OSError, json.JSONDecodeError) as exc:
        raise ReconstructError(f"{run.member('config.json')}: unreadable MV-DeepSDF run config: {exc}") from None


def _sets(config: ReconstructConfig, latents: Path | str, points: int, max_sweeps: int | None) -> list[VehicleSet]:
    data = SweepSetDataset(config.sweeps, latents, None, points_per_sweep=points, split=config.split, max_sweeps=max_sweeps)
    items = list(data)
    if config.instances:
        items = [it for it in items if it.instance_id in set(config.instances)]
    return items


def _mesh(config: ReconstructConfig, name: str, latents: Path | str, meshes: Path | str, instances: list[str], kind: str,
          progress: Callable[[str, int, int], None] | None, workers: Any = None) -> tuple[MeshRecord, ...]:
    if not instances:  # an empty filter would mean "every row"
        return ()
    job = MeshJobConfig(
        meshing=MeshingConfig(resolution=config.resolution, bound=config.bound), file_format=config.file_format,
        instances=tuple(instances), kinds=(kind,), device=config.device,
    )
    cb = None if progress is None else (lambda done, total, _name: progress(name, done, total))
    return tuple(mesh_latents(latents, config.decoder, meshes, job, progress=cb, executor=workers))


def reconstruct(
    config: ReconstructConfig,
    progress: Callable[[str, int, int], None] | None = None,
    executor: Any = None,
) -> ReconstructResult:
    """Reconstruct every selected vehicle with every method (see the module docstring).

    Args:
        config: the job.
        progress: called as ``progress(stage, done, total)``; stage is ``"fit"`` or a method name.
        executor: an open executor of local worker processes to make the meshes (and fit missing
            latents) in, e.g. one that several jobs share; None: ``config.workers`` processes of this
            job's own (or this process).

    Returns:
        A :class:`ReconstructResult`; ``OUT/reconstruct.json`` holds the same.

    Raises:
        RunError: a missing decoder or MV-DeepSDF run.
        SweepDataError: a missing or incomplete sweep folder.
        ReconstructError: latents of another kind, size or decoder; an MV run with another latent
            size; no vehicle to reconstruct.
    """
    t0 = time.perf_counter()
    store = open_storage(config.out)
    out = store.location
    device = resolve_device(config.device)
    decoder, decoder_id = load_decoder(config.decoder, device="cpu")
    dim = decoder.config.latent_size
    del decoder
    models = []
    for spec in config.models:
        model = load_mv_model(spec.run, device=device)
        if model.config.latent_size != dim:
            raise ReconstructError(
                f"{spec.run}: the MV-DeepSDF model predicts latents of size {model.config.latent_size}, "
                f"the decoder in {config.decoder} expects {dim}"
            )
        models.append((spec, model, _run_settings(spec)))
    stacked = None
    if "deepsdf_stacked" in config.baselines and config.stacked_latents is not None:
        stacked = _read(config.stacked_latents, "stacked", decoder_id, dim)
    elif "deepsdf_stacked" in config.baselines:
        log.warning("no stacked latents given (fit-latents --stacked): the deepsdf_stacked baseline is skipped")

    if (config.workers > 1 or executor is not None) and device.type != "cpu":
        raise ReconstructError(f"worker processes mesh on the CPU, not on {device}: use workers=1 with device {device}")
    with hold_folder_lock(store, "mvdeepsdf reconstruct"), contextlib.ExitStack() as stack:  # its jobs lock their sub-folders too
        pool = None if executor is not None else open_mesh_workers(config.workers)
        workers = executor if pool is None else stack.enter_context(pool)  # one set of processes for every method
        result = ReconstructResult(out=out, decoder_id=decoder_id)
        store.make()
        store.remove(RECONSTRUCT_FILE)  # written again last
        sweep_latents = config.latents if config.latents is not None else store.member("sweep_latents")
        if config.latents is None:
            log.info("fitting per-sweep latents (%s protocol) into %s", config.fit_protocol, sweep_latents)
            fit = FitJobConfig(
                sweeps=config.sweeps, decoder=config.decoder, out=sweep_latents,
                protocol=PROTOCOLS[config.fit_protocol], batch=config.batch, device=config.device, seed=config.seed,
            )
            cb = None if progress is None else (lambda done, total: progress("fit", done, total))
            summary = run_fit_job(fit, on_progress=cb, executor=workers)
            result.fitted_latents = summary.fitted
        table = _read(sweep_latents, "sweep", decoder_id, dim)

        cache: dict[tuple[int, int | None], list[VehicleSet]] = {}

        def sets(points: int, max_sweeps: int | None) -> list[VehicleSet]:
            key = (points, max_sweeps)
            if key not in cache:
                cache[key] = _sets(config, sweep_latents, points, max_sweeps)
            return cache[key]

        base = sets(config.points_per_sweep or 256, config.max_sweeps)
        if not base:
            raise ReconstructError(
                f"{config.sweeps}: no vehicle with sweeps and per-sweep latents in {sweep_latents}"
                + (f" (split {config.split!r})" if config.split else "") + (f" (instances {list(config.instances)})" if config.instances else "")
            )
        if config.instances:
            missing = sorted(set(config.instances) - {it.instance_id for it in base})
            if missing:
                raise ReconstructError(f"{config.sweeps}: no sweeps with latents for instance(s) {missing}")
        instances = [it.instance_id for it in base]
        result.instances = instances

        for spec, model, settings in models:
            points = config.points_per_sweep or int(settings.get("points_per_sweep") or 256)
            max_sweeps = config.max_sweeps if config.max_sweeps is not None else settings.get("max_sweeps")
            items = {it.instance_id: it for it in sets(points, max_sweeps)}
            ordered = [items[i] for i in instances if i in items]
            preds = []
            with torch.no_grad():
                for a in range(0, len(ordered), config.batch):
                    batch = collate_sets(ordered[a : a + config.batch])
                    preds.append(model(batch.points.to(device), batch.latents.to(device), batch.lengths.to(device)).float().cpu().numpy())
            lat_dir, meshes = store.member(f"{spec.name}/latents"), store.member(f"{spec.name}/meshes")
            write_latents(
                lat_dir, [it.instance_id for it in ordered], np.concatenate(preds), decoder_id=decoder_id,
                protocol=f"mvdeepsdf:{spec.name}", kind="predicted",
                sweep_index=[None] * len(ordered), iterations=None,
                config={"method": spec.name, "run": str(spec.run), "points_per_sweep": points, "max_sweeps": max_sweeps,
                        "sweep_latents": str(sweep_latents), "net": model.config.to_dict()},
                sources=[{"instance_id": it.instance_id, "source": "mvdeepsdf", "sweeps": int(len(it.points))} for it in ordered],
                created_by=f"mvdeepsdf {__version__} reconstruct",
            )
            records = _mesh(config, spec.name, lat_dir, meshes, [it.instance_id for it in ordered], "predicted", progress, workers)
            result.methods.append(MethodOutput(spec.name, False, meshes, lat_dir, records))

        if "mean_latent" in config.baselines:
            lat_dir, meshes = store.member("mean_latent/latents"), store.member("mean_latent/meshes")
            write_latents(
                lat_dir, instances, np.stack([it.latents.mean(axis=0) for it in base]), decoder_id=decoder_id,
                protocol="mean_latent", kind="predicted", sweep_index=[None] * len(base),
                config={"method": "mean_latent", "sweep_latents": str(sweep_latents), "max_sweeps": config.max_sweeps},
                sources=[{"instance_id": it.instance_id, "source": "mean_latent", "sweeps": int(len(it.latents))} for it in base],
                created_by=f"mvdeepsdf {__version__} reconstruct",
            )
            records = _mesh(config, "mean_latent", lat_dir, meshes, instances, "predicted", progress, workers)
            result.methods.append(MethodOutput("mean_latent", False, meshes, lat_dir, records))

        if "deepsdf_best_single" in config.baselines:
            have = set(table.instance_ids)
            chosen = [i for i in instances if i in have]
            meshes = store.member("deepsdf_best_single/meshes")
            records = _mesh(config, "deepsdf_best_single", sweep_latents, meshes, chosen, "sweep", progress, workers)
            result.methods.append(MethodOutput("deepsdf_best_single", True, meshes, sweep_latents, records))

        if stacked is not None:
            have = set(stacked.instance_ids)
            chosen = [i for i in instances if i in have]
            lacking = len(instances) - len(chosen)
            if lacking:
                log.warning("%s: no stacked latent for %d of %d vehicles", config.stacked_latents, lacking, len(instances))
            if chosen:
                meshes = store.member("deepsdf_stacked/meshes")
                records = _mesh(config, "deepsdf_stacked", config.stacked_latents, meshes, chosen, "stacked", progress, workers)
                result.methods.append(MethodOutput("deepsdf_stacked", False, meshes, config.stacked_latents, records))

        result.seconds = time.perf_counter() - t0
        write_json_atomic(store.member(RECONSTRUCT_FILE), {
            "created_by": f"mvdeepsdf {__version__} reconstruct",
            "config": config.to_dict(),
            "decoder_id": decoder_id,
            "device": str(device),
            "sweep_latents": str(sweep_latents),
            "fitted_latents": result.fitted_latents,
            "instances": instances,
            "methods": [m.to_dict() for m in result.methods],
            "seconds": round(result.seconds, 3),
        })
        log.info("reconstructed %d vehicles with %d methods into %s", len(instances), len(result.methods), out)
        return result


def read_reconstruction(folder: Location) -> list[tuple[str, Path | str]]:
    """``(method name, meshes folder)`` of every method in a :func:`reconstruct` output folder (or
    ``s3://`` prefix); a meshes folder is a Path, or an ``s3://`` URL.

    Raises:
        ReconstructError: no complete ``reconstruct.json`` there.
    """
    root = open_storage(folder)
    path = root.member(RECONSTRUCT_FILE)
    try:
        if not root.is_file(RECONSTRUCT_FILE):
            raise ReconstructError(f"{path}: not a finished reconstruction (written by `mvdeepsdf reconstruct`)")
        data = json.loads(root.read_text(RECONSTRUCT_FILE))
        methods = [(m["name"], as_location(m["meshes"])) for m in data["methods"]]
        # Meshes live in FOLDER/<method>/meshes; prefer that, so a moved or relative folder still works.
        return [(name, root.member(f"{name}/meshes") if root.is_dir(f"{name}/meshes") else meshes) for name, meshes in methods]
    except (OSError, json.JSONDecodeError, KeyError, TypeError) as exc:
        raise ReconstructError(f"{path}: unreadable reconstruction record: {exc}") from None


def model_specs(models: Sequence[str]) -> tuple[ModelSpec, ...]:
    """``--model`` values (``RUN`` or ``NAME=RUN``) -> specs.

    A bare first run is named ``mvdeepsdf``, a later bare run after its folder (``runs/mv_vdc`` ->
    ``mv_vdc``).
    """
    specs = []
    for i, value in enumerate(models):
        fallback = Path(value).name if i and _NAME.match(Path(value).name or "") else f"{DEFAULT_MODEL_NAME}_{i}"
        name, run = parse_named(value, DEFAULT_MODEL_NAME if i == 0 else fallback)
        specs.append(ModelSpec(name, run))
    return tuple(specs)
