"""The stages of the end-to-end pipeline, each a small function with its inputs and outputs under DIR.

Every stage is a :class:`Stage`: a folder under DIR, the stages it reads from, the part of the
:class:`~pipelines.presets.PipelineConfig` its outputs depend on (hashed into its stamp), a
function that writes the folder and a check that the folder holds complete outputs. The runner
(:mod:`pipelines.run`) decides what to run again. What the stages share with the studies (the
:class:`~pipelines.context.RunContext`, :class:`~pipelines.context.StageError`, the render,
fitting and evaluation configs, and the seed rule) is in :mod:`pipelines.context`.

Folders::

    DIR/split/split.json          instance id -> split, and the resolved dataset definition
    DIR/sweeps/waymo, vdc/        sweep shards (``pcgen render``), all vehicles
    DIR/meshes/<id>.ply           ground-truth normalised meshes of the test vehicles
    DIR/sdf/                      SDF samples of the training vehicles (``pcgen sdf``)
    DIR/decoder/                  DeepSDF decoder run; decoder/latents = ground-truth latents
    DIR/latents/sweep, stacked, vdc_sweep/   per-sweep latents (all vehicles) and stacked latents (test vehicles)
    DIR/mv/<method>/              MV-DeepSDF runs: mvdeepsdf, mvdeepsdf_vdc, mvdeepsdf_<ablation>
    DIR/reconstruct/, DIR/evaluate/, DIR/report/
    DIR/studies/                  the sweeps-per-vehicle and points-per-sweep studies (:mod:`pipelines.studies`)
    DIR/real/                     real vehicles (``--real ROOT``) reconstructed and scored in the wild (:mod:`pipelines.real`)
    DIR/stages/<stage>.json       the stamps (config hash, status, seconds, summary)
"""

from __future__ import annotations

import dataclasses
import json
import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from data_manifests import DatasetError, Manifest, assign_split, open_dataset, write_bytes_atomic, write_json_atomic
from pipelines.context import (
    METHOD_ORDER,
    SPLIT_FILE,
    RunContext,
    StageError,
    count_logger,
    eval_config,
    fit_executor,
    fitting_protocol,
    method_logger,
    mv_methods,
    progress_step,
    render_configs,
    torch_workers,
    training_processes,
)
from pipelines.presets import PipelineConfig
from pipelines.torchrun import train_side_by_side, train_under_torchrun

__all__ = [
    "Stage",
    "STAGES",
    "STAGE_NAMES",
    "mv_methods",
]

log = logging.getLogger(__name__)

LAUNCH_DIR = ".torchrun"
"""Folder of the run (DIR/.torchrun) holding the job files of training stages run under torchrun."""


@dataclass(frozen=True)
class Stage:
    """One stage of the pipeline."""

    name: str
    """Stage name (used in messages, ``--until`` and the stamp)."""
    folder: str
    """Output folder under DIR (deleted when it holds the outputs of another config)."""
    deps: tuple[str, ...]
    """Names of the stages whose outputs this one reads."""
    config: Callable[[RunContext], dict[str, Any]]
    """The JSON-ready part of the config this stage's outputs depend on."""
    run: Callable[[RunContext], dict[str, Any]]
    """Writes the outputs; returns a small summary recorded in the stamp."""
    check: Callable[[RunContext], None]
    """Raises :class:`StageError` unless the outputs are complete."""
    resumable: bool = True
    """An interrupted run of the same config continues in the same folder (else it starts afresh)."""


# -- helpers --------------------------------------------------------------------------------------
def _complete(folder: Path, kind: str) -> Manifest:
    """The manifest of a stage's complete output data set of ``kind``, after the opener's checks at open.

    A cheap check (:func:`data_manifests.open_dataset` reads no shard here: the manifest, each
    listed shard's presence and size, no unlisted shard, sources and totals against the shard
    records); the shards' sha256, rows and keys are verified by the stage that reads them next.
    """
    try:
        return open_dataset(folder, kind).manifest
    except DatasetError as exc:
        raise StageError(str(exc)) from None


def _files(*paths: Path) -> None:
    for p in paths:
        if not p.is_file():
            raise StageError(f"{p} is missing")


# -- split ----------------------------------------------------------------------------------------
def _split_config(ctx: RunContext) -> dict[str, Any]:
    return {"dataset": ctx.definition.to_dict()}


def _split_run(ctx: RunContext) -> dict[str, Any]:
    from pcgen.meshes.sources import resolve_meshes

    definition = ctx.definition
    items = resolve_meshes(definition.meshes)
    splits = {it.instance_id: assign_split(it.instance_id, definition) for it in items}
    counts = {s: sum(v == s for v in splits.values()) for s in sorted(definition.splits)}
    for needed in ("train", "test"):
        if not counts.get(needed):
            raise StageError(f"dataset {definition.name!r} puts no vehicle in the {needed!r} split (counts {counts})")
    write_json_atomic(ctx.path("split", SPLIT_FILE), {"dataset": definition.to_dict(), "counts": counts, "splits": splits})
    log.info("split: %s", ", ".join(f"{k} {v}" for k, v in counts.items()))
    return {"counts": counts}


def _split_check(ctx: RunContext) -> None:
    _files(ctx.path("split", SPLIT_FILE))


# -- render ---------------------------------------------------------------------------------------
def _render_config(ctx: RunContext) -> dict[str, Any]:
    return {k: c.to_dict() for k, c in render_configs(ctx).items()}


def _render_run(ctx: RunContext) -> dict[str, Any]:
    from pcgen.job import render_dataset

    items, splits = ctx.items(), ctx.splits()
    out = {}
    for name, config in render_configs(ctx).items():
        every = progress_step(len(items))

        def progress(done: int, total: int, iid: str, name: str = name) -> None:
            if done % every == 0 or done == total:
                log.info("render %s: %d/%d vehicles", name, done, total)

        s = render_dataset(items, config, ctx.path("sweeps", name), workers=ctx.config.workers, splits=splits,
                           on_progress=progress)
        if s.failures:
            raise StageError(f"render {name}: {len(s.failures)} vehicles failed, e.g. {s.failures[0]}")
        out[name] = {"vehicles": s.instances, "sweeps": s.sweeps, "points": s.points}
    return out


def _render_check(ctx: RunContext) -> None:
    for name in render_configs(ctx):
        _complete(ctx.path("sweeps", name), "sweeps")


# -- ground-truth meshes --------------------------------------------------------------------------
def _meshes_config(ctx: RunContext) -> dict[str, Any]:
    return {"format": "ply", "split": "test"}


def _meshes_run(ctx: RunContext) -> dict[str, Any]:
    from pcgen.meshes.export import export_meshes

    written, failures = export_meshes(ctx.items("test"), ctx.path("meshes"), "ply")
    if failures:
        raise StageError(f"{len(failures)} meshes could not be exported, e.g. {failures[0]}")
    return {"meshes": len(written)}


def _meshes_check(ctx: RunContext) -> None:
    _files(*(ctx.path("meshes", f"{it.instance_id}.ply") for it in ctx.items("test")))


# -- SDF samples ----------------------------------------------------------------------------------
def _sdf_job_config(ctx: RunContext):
    from pcgen.sdf import SamplingConfig, SdfConfig, SignCheckConfig

    limit = ctx.config.sdf_sign_check
    return SdfConfig(sampling=SamplingConfig(num_samples=ctx.config.sdf_samples), seed=ctx.config.seed,
                     sign_check=None if limit is None else SignCheckConfig(max_disagreement=limit))


SIGN_CHECK_REASON = ": sign check: "
"""How the SDF job's failure reason for a mesh refused by the sign check reads (``<source>: sign check: ...``)."""


def _sdf_run(ctx: RunContext) -> dict[str, Any]:
    from pcgen.sdf import sdf_dataset

    items = ctx.items("train")
    every = progress_step(len(items))

    def progress(done: int, total: int, iid: str) -> None:
        if done % every == 0 or done == total:
            log.info("sdf: %d/%d meshes", done, total)

    s = sdf_dataset(items, _sdf_job_config(ctx), ctx.path("sdf"), workers=ctx.config.workers, splits=ctx.splits(),
                    on_progress=progress)
    # A mesh whose signs cannot be trusted is left out of the decoder's training (the others train it); any
    # other failure stops the stage.
    refused = [f for f in s.failures if SIGN_CHECK_REASON in f["reason"]]
    failed = [f for f in s.failures if SIGN_CHECK_REASON not in f["reason"]]
    if failed:
        raise StageError(f"{len(failed)} meshes failed, e.g. {failed[0]}")
    for f in refused:
        log.warning("sdf: %s left out of the decoder's training: %s", f["instance_id"], f["reason"])
    if s.instances == 0:
        raise StageError(f"every training mesh was refused by the sign check, e.g. {refused[0]['reason']}")
    return {"meshes": s.instances, "samples": s.samples, "inside_fraction": s.inside_fraction,
            "sign_check_refused": sorted(f["instance_id"] for f in refused)}


def _sdf_check(ctx: RunContext) -> None:
    _complete(ctx.path("sdf"), "sdf")


# -- decoder --------------------------------------------------------------------------------------
def _decoder_train_config(ctx: RunContext):
    from mvdeepsdf.decoder.train import train_preset

    c = ctx.config
    overrides: dict[str, Any] = {"splits": ("train",), "seed": c.seed, "device": c.device, "tensorboard": False}
    if c.decoder_epochs is not None:
        overrides["epochs"] = c.decoder_epochs
    if c.decoder_samples_per_shape is not None:
        overrides["samples_per_shape"] = c.decoder_samples_per_shape
    return train_preset(c.decoder_preset, **overrides).resolved()


def _decoder_config(ctx: RunContext) -> dict[str, Any]:
    d = _decoder_train_config(ctx).to_dict()
    for k in ("device", "tensorboard", "checkpoint_every", "chunk_samples"):
        d.pop(k, None)
    return d


def _decoder_run(ctx: RunContext) -> dict[str, Any]:
    from mvdeepsdf.decoder.train import CHECKPOINT_FILE, train_decoder

    cfg = _decoder_train_config(ctx)
    every = progress_step(cfg.epochs)

    def on_epoch(stats) -> None:
        if stats.epoch % every == 0 or stats.epoch == stats.epochs:
            log.info("decoder: epoch %d/%d, loss %.5f", stats.epoch, stats.epochs, stats.loss)

    resume = ctx.path("decoder", CHECKPOINT_FILE).is_file()  # an interrupted run of this config
    if training_processes(ctx) > 1:
        job = {"job": "decoder", "sdf": str(ctx.path("sdf")), "run": str(ctx.path("decoder")), "config": cfg.to_dict(),
               "resume": resume}
        return train_under_torchrun("decoder", [job], training_processes(ctx), ctx.path(LAUNCH_DIR), ctx.config.threads)[0]
    result = train_decoder(ctx.path("sdf"), ctx.path("decoder"), cfg, resume=resume, on_epoch=on_epoch)
    return {"decoder_id": result.decoder_id, "final_loss": result.final_loss, "shapes": len(result.instance_ids)}


def _decoder_check(ctx: RunContext) -> None:
    from mvdeepsdf.decoder.checkpoint import DECODER_FILE

    _files(ctx.path("decoder", DECODER_FILE))
    _complete(ctx.path("decoder", "latents"), "latents")


# -- per-sweep and stacked latents ----------------------------------------------------------------
def _latent_jobs(ctx: RunContext) -> dict[str, tuple[str, bool, tuple[str, ...]]]:
    """Latents folder -> (sweep folder, stacked, splits fitted (empty: all)).

    Per-sweep latents are fitted for every vehicle (training inputs of MV-DeepSDF, test inputs of
    every method); stacked latents only for the test vehicles (the DeepSDF+MS baseline)."""
    jobs = {"sweep": ("waymo", False, ()), "stacked": ("waymo", True, ("test",))}
    if ctx.config.vdc:
        jobs["vdc_sweep"] = ("vdc", False, ())
    return jobs


def _latents_config(ctx: RunContext) -> dict[str, Any]:
    jobs = {k: [sweeps, stacked, list(splits)] for k, (sweeps, stacked, splits) in _latent_jobs(ctx).items()}
    return {"protocol": fitting_protocol(ctx).to_dict(), "jobs": jobs}


def _latents_run(ctx: RunContext) -> dict[str, Any]:
    from mvdeepsdf.fitting import FitJobConfig, run_fit_job

    out = {}
    for name, (sweeps, stacked, splits) in _latent_jobs(ctx).items():
        config = FitJobConfig(
            sweeps=ctx.path("sweeps", sweeps), decoder=ctx.path("decoder"), out=ctx.path("latents", name),
            protocol=fitting_protocol(ctx), stacked=stacked, batch=ctx.config.fit_batch, device=ctx.config.device,
            seed=ctx.config.seed, splits=splits, executor=fit_executor(ctx),
        )
        s = run_fit_job(config, on_progress=count_logger(f"latents {name}"), executor=ctx.workers)
        out[name] = {"latents": s.latents, "vehicles": s.instances, "skipped_sweeps": len(s.failures)}
    return out


def _latents_check(ctx: RunContext) -> None:
    for name in _latent_jobs(ctx):
        _complete(ctx.path("latents", name), "latents")


# -- MV-DeepSDF -----------------------------------------------------------------------------------
def _mv_train_config(ctx: RunContext, variant: str):
    from mvdeepsdf.setnet.network import MVNetConfig
    from mvdeepsdf.setnet.train import TrainMVConfig

    c = ctx.config
    dim = _decoder_train_config(ctx).decoder.latent_size
    # The mean-latent start is the average-pooling model's (max pooling would start at the element-wise maximum
    # of the latents, which is no baseline and often no shape), so the ablations keep the default start.
    head_init = c.mv_head_init if variant == "full" else "default"
    net = MVNetConfig(latent_size=dim, feature_size=c.mv_feature_size, first_width=c.mv_first_width, variant=variant,
                      head_init=head_init)
    return TrainMVConfig(net=net, epochs=c.mv_epochs, lr=c.mv_lr, points_per_sweep=c.mv_points, train_split="train",
                         val_fraction=c.mv_val_fraction, seed=c.seed, tensorboard=False)


def _mv_config(ctx: RunContext) -> dict[str, Any]:
    return {m: {**spec, "train": _mv_train_config(ctx, spec["variant"]).to_dict()} for m, spec in mv_methods(ctx.config).items()}


def _mv_run(ctx: RunContext) -> dict[str, Any]:
    from mvdeepsdf.setnet.train import train_mv

    jobs = {}
    for method, spec in mv_methods(ctx.config).items():
        jobs[method] = {"job": "mv", "sweeps": str(ctx.path("sweeps", spec["sweeps"])),
                        "latents": str(ctx.path("latents", spec["latents"])), "targets": str(ctx.path("decoder", "latents")),
                        "run": str(ctx.path("mv", method)), "config": _mv_train_config(ctx, spec["variant"]).to_dict(),
                        "device": ctx.config.device, "resume": True}
    ranks, side = training_processes(ctx), _mv_side_by_side(ctx)
    batch = max(job["config"]["batch_vehicles"] for job in jobs.values())
    if ranks > 1 and (batch >= ranks or side <= 1):  # one torchrun launch trains every model on all ranks (CUDA: always)
        results = train_under_torchrun("train_mv", list(jobs.values()), ranks, ctx.path(LAUNCH_DIR), ctx.config.threads)
        return {method: r for method, r in zip(jobs, results) if r}
    if side > 1:  # a batch too small for the ranks (a rank would idle in every step): one model per process
        results = train_side_by_side("train_mv", list(jobs.values()), side, ctx.path(LAUNCH_DIR), ctx.config.threads)
        return {method: r for method, r in zip(jobs, results) if r}
    out = {}
    for method, job in jobs.items():
        cfg = _mv_train_config(ctx, mv_methods(ctx.config)[method]["variant"])
        every = progress_step(cfg.epochs, 5)

        def on_epoch(e, method: str = method, epochs: int = cfg.epochs) -> None:
            if e.epoch % every == 0 or e.epoch == epochs:
                log.info("train %s: epoch %d/%d, train MSE %.4g, val MSE %.4g", method, e.epoch, epochs, e.train_loss, e.val_loss)

        history = train_mv(job["sweeps"], job["latents"], job["targets"], job["run"], cfg, device=job["device"],
                           resume=True, on_epoch=on_epoch)
        if history:
            out[method] = {"train_loss": history[-1].train_loss, "vehicles": history[-1].vehicles}
    return out


def _mv_side_by_side(ctx: RunContext) -> int:
    """Processes training MV-DeepSDF models side by side: on the CPU ``train_processes`` or ``torch_workers``,
    whichever is more (each model alone in a process of one thread: the weights of ``threads = 1`` here)."""
    from mvdeepsdf.runtime.runs import resolve_device

    if resolve_device(ctx.config.device).type != "cpu":
        return 1
    return max(training_processes(ctx), torch_workers(ctx))


def _mv_check(ctx: RunContext) -> None:
    from mvdeepsdf.setnet.train import MODEL_FILE

    _files(*(ctx.path("mv", m, MODEL_FILE) for m in mv_methods(ctx.config)))


# -- reconstruct, evaluate, report ----------------------------------------------------------------
def _reconstruct_job(ctx: RunContext):
    from mvdeepsdf.evaluation.reconstruction import ModelSpec, ReconstructConfig

    c = ctx.config
    # Every model, the VDC-trained one included, reconstructs the test vehicles from the LiDAR sweeps.
    return ReconstructConfig(
        sweeps=ctx.path("sweeps", "waymo"), decoder=ctx.path("decoder"), out=ctx.path("reconstruct"),
        models=tuple(ModelSpec(m, ctx.path("mv", m)) for m in mv_methods(c)),
        latents=ctx.path("latents", "sweep"), stacked_latents=ctx.path("latents", "stacked"),
        resolution=c.mesh_resolution, split="test", batch=c.fit_batch, device=c.device, seed=c.seed,
        workers=torch_workers(ctx),
    )


def _reconstruct_config(ctx: RunContext) -> dict[str, Any]:
    d = _reconstruct_job(ctx).to_dict()
    for k in ("sweeps", "decoder", "out", "latents", "stacked_latents", "device", "batch", "workers"):
        d.pop(k, None)
    d["models"] = [m["name"] for m in d["models"]]
    return d


def _reconstruct_run(ctx: RunContext) -> dict[str, Any]:
    from mvdeepsdf.evaluation.reconstruction import reconstruct

    result = reconstruct(_reconstruct_job(ctx), progress=method_logger("reconstruct"), executor=ctx.workers)
    empty = {m.name: m.empty for m in result.methods if m.empty}
    if empty:
        log.warning("reconstruct: latents without a surface: %s", empty)
    return {"vehicles": len(result.instances), "methods": [m.name for m in result.methods], "empty": empty}


def _reconstruct_check(ctx: RunContext) -> None:
    from mvdeepsdf.evaluation.reconstruction import read_reconstruction

    try:
        methods = dict(read_reconstruction(ctx.path("reconstruct")))
    except ValueError as exc:
        raise StageError(str(exc)) from None
    missing = sorted((set(METHOD_ORDER) | set(mv_methods(ctx.config))) - set(methods))
    if missing:
        raise StageError(f"{ctx.path('reconstruct')}: no meshes for method(s) {missing}")


def _evaluate_run(ctx: RunContext) -> dict[str, Any]:
    from mvdeepsdf.evaluation.scoring import evaluate
    from mvdeepsdf.evaluation.reconstruction import read_reconstruction

    folders = dict(read_reconstruction(ctx.path("reconstruct")))
    order = [*METHOD_ORDER, *mv_methods(ctx.config)]
    methods = [(m, folders[m]) for m in order]
    result = evaluate(methods, ctx.path("evaluate"), eval_config(ctx), gt_meshes=ctx.path("meshes"),
                      sweeps=ctx.path("sweeps", "waymo"))
    for m in result.methods:
        log.info("evaluate %s: CD x 1e3 mean %.3f, median %.3f (n = %d)", m.method, m.mean, m.median, m.n)
    # The in-the-wild protocol on the same meshes: ACD and recall against the stacked test sweeps.
    wild = evaluate(methods, ctx.path("evaluate", "wild"), _wild_eval_job(ctx), sweeps=ctx.path("sweeps", "waymo"))
    return {"vehicles": len(result.instances), "cd_mean": {m.method: round(m.mean, 4) for m in result.methods},
            "acd_mean": {m.method: round(m.mean, 4) for m in wild.methods}}


def _wild_eval_job(ctx: RunContext):
    return dataclasses.replace(eval_config(ctx), protocol="wild", figures=0)


def _evaluate_check(ctx: RunContext) -> None:
    _files(*(ctx.path("evaluate", f) for f in ("results.csv", "results.md", "per_vehicle.csv")))
    _files(*(ctx.path("evaluate", "wild", f) for f in ("results.csv", "results.md")))


def _studies_config(ctx: RunContext) -> dict[str, Any]:
    from pipelines.studies import studies_config

    return studies_config(ctx)


def _studies_run(ctx: RunContext) -> dict[str, Any]:
    from pipelines.studies import run_studies

    return run_studies(ctx)


def _studies_check(ctx: RunContext) -> None:
    from pipelines.studies import check_studies

    check_studies(ctx)


def _real_run(ctx: RunContext) -> dict[str, Any]:
    from pipelines.real import run_real

    return run_real(ctx)


def _real_config(ctx: RunContext) -> dict[str, Any]:
    from pipelines.real import real_config

    return real_config(ctx)


def _real_check(ctx: RunContext) -> None:
    from pipelines.real import check_real

    check_real(ctx)


REPORT_FILES = ("results.csv", "results.md", "per_vehicle.csv")
"""Files of the evaluation copied into DIR/report/ (with ``figures/``)."""


def _copy(src: Path, dst: Path) -> None:
    """Copy one file's bytes, atomically (a folder of ``dst`` is made as needed)."""
    write_bytes_atomic(dst, src.read_bytes())


def _report_run(ctx: RunContext) -> dict[str, Any]:
    src, dst = ctx.path("evaluate"), ctx.path("report")
    dst.mkdir(parents=True, exist_ok=True)
    for name in REPORT_FILES:
        if name != "results.md":  # written below, with the run's stage times
            _copy(src / name, dst / name)
    for figure in sorted(src.joinpath("figures").rglob("*")):
        if figure.is_file():
            _copy(figure, dst / figure.relative_to(src))
    _copy(src / "wild" / "results.csv", dst / "results_wild.csv")
    wild_md = [line for line in src.joinpath("wild", "results.md").read_text().strip().splitlines() if not line.startswith("# ")]
    while wild_md and not wild_md[0].strip():
        wild_md.pop(0)
    study_lines = ["", "## The same meshes in the wild protocol (ground truth: the stacked test sweeps)", "",
                   *wild_md]
    studies = ctx.path("studies")
    if (studies / "studies.md").is_file():
        _copy(studies / "studies.csv", dst / "studies.csv")
        study_md = studies.joinpath("studies.md").read_text().rstrip()
        if study_md:
            study_lines += ["", "## Studies", "", study_md]
    real = ctx.path("real")
    if (real / "results_real.md").is_file():
        _copy(real / "results_real.csv", dst / "results_real.csv")
        study_lines += ["", real.joinpath("results_real.md").read_text().rstrip()]
        for figure in sorted(real.joinpath("evaluate", "figures").rglob("*")):
            if figure.is_file():
                _copy(figure, dst / "figures_real" / figure.relative_to(real / "evaluate" / "figures"))
    stamps = ctx.path("stages")
    times = []
    for name in STAGE_NAMES:
        stamp = stamps / f"{name}.json"
        seconds = json.loads(stamp.read_text()).get("seconds") if stamp.is_file() else None
        if seconds is not None:  # this stage (report) is still running
            times.append((name, seconds))
    c = ctx.config
    lines = [src.joinpath("results.md").read_text().rstrip(), *study_lines, "", "## Run", "",
             f"Preset `{c.name}`, dataset `{c.dataset}` ({json.dumps(json.loads(ctx.path('split', SPLIT_FILE).read_text())['counts'])}); "
             f"the resolved config is `pipeline.json`.", "", "| stage | seconds |", "| --- | ---: |"]
    lines += [f"| {n} | {t:.1f} |" for n, t in times]
    write_bytes_atomic(dst / "results.md", ("\n".join(lines) + "\n").encode("utf-8"))
    return {"files": sorted(p.name for p in dst.iterdir())}


def _report_check(ctx: RunContext) -> None:
    _files(*(ctx.path("report", f) for f in (*REPORT_FILES, "results_wild.csv")))


STAGES: tuple[Stage, ...] = (
    Stage("split", "split", (), _split_config, _split_run, _split_check, resumable=False),
    Stage("render", "sweeps", ("split",), _render_config, _render_run, _render_check),
    Stage("meshes", "meshes", ("split",), _meshes_config, _meshes_run, _meshes_check, resumable=False),
    Stage("sdf", "sdf", ("split",), lambda ctx: _sdf_job_config(ctx).to_dict(), _sdf_run, _sdf_check),
    Stage("decoder", "decoder", ("sdf",), _decoder_config, _decoder_run, _decoder_check),
    Stage("latents", "latents", ("render", "decoder"), _latents_config, _latents_run, _latents_check),
    Stage("train_mv", "mv", ("render", "latents", "decoder"), _mv_config, _mv_run, _mv_check),
    Stage("reconstruct", "reconstruct", ("latents", "train_mv", "decoder"), _reconstruct_config, _reconstruct_run,
          _reconstruct_check, resumable=False),
    Stage("evaluate", "evaluate", ("reconstruct", "meshes"),
          lambda ctx: {"synthetic": eval_config(ctx).to_dict(), "wild": _wild_eval_job(ctx).to_dict()}, _evaluate_run,
          _evaluate_check, resumable=False),
    Stage("studies", "studies", ("render", "latents", "train_mv", "decoder", "meshes"), _studies_config, _studies_run,
          _studies_check),
    Stage("real", "real", ("decoder", "train_mv"), _real_config, _real_run, _real_check),
    Stage("report", "report", ("evaluate", "studies", "real"), lambda ctx: {"files": list(REPORT_FILES)}, _report_run,
          _report_check, resumable=False),
)
"""The stages, in the order they run (every stage comes after the stages it reads)."""

STAGE_NAMES: tuple[str, ...] = tuple(s.name for s in STAGES)
"""Stage names in run order."""
