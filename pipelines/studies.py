"""The paper's two input studies (docs/method.md section 6) as one pipeline stage, ``studies``.

- Sweeps per vehicle: the test vehicles are rendered again with ``max(study_sweep_counts)``
  sweeps (the same LiDAR and pose protocol), per-sweep latents are fitted once, and each count k
  uses the first k sweeps and their latents. The paper: MV-DeepSDF's ACD 3.47 / 3.36 / 3.32 for
  3 / 6 / 9 sweeps. The first k sweeps' codes are those of the most sweeps' setting, so their
  single-sweep meshes are made once, there, and copied into the smaller settings
  (:func:`mvdeepsdf.meshing.job.seed_meshes`: the same files a meshing of their own writes). (The
  main render's sweeps are not the first sweeps of this one: a vehicle's poses are drawn per
  count, so no latent of the ``latents`` stage is one of these.)
- Points per sweep: every test sweep of the main render is reduced to p points by farthest point
  sampling *before* anything sees it, so the per-sweep latents are fitted on p points and
  MV-DeepSDF reads p points (the paper: with 128 instead of 256 points DeepSDF goes from 6.26 to
  12.52, MV-DeepSDF only from 3.36 to 3.47). The main table fits latents on whole sweeps (about
  1,000 points each here), so its rows are not the p = 256 rows.

Each setting is scored like the main table (synthetic protocol, the same ground-truth meshes)
with MV-DeepSDF (the model trained on the main sweeps), DeepSDF's best single sweep and the mean
of the per-sweep latents. Folders::

    DIR/studies/sweeps/render, latents           the re-render with the most sweeps, its latents
    DIR/studies/sweeps/k<k>/{sweeps,latents,reconstruct,evaluate}
    DIR/studies/points/p<p>/{sweeps,latents,reconstruct,evaluate}
    DIR/studies/studies.csv, studies.md          one row per (study, setting, method)
"""

from __future__ import annotations

import csv
import dataclasses
import io
import logging
from pathlib import Path
from typing import Any

from data_manifests import write_bytes_atomic
from pipelines.context import (
    RunContext,
    StageError,
    count_logger,
    eval_config,
    fit_executor,
    fitting_protocol,
    render_configs,
    torch_workers,
)

__all__ = ["STUDY_METHODS", "STUDIES_CSV", "STUDIES_MD", "studies_config", "run_studies", "check_studies"]

log = logging.getLogger(__name__)

STUDY_METHODS = ("deepsdf_best_single", "mean_latent", "mvdeepsdf")
"""Methods scored in every study setting (``mvdeepsdf``: the main MV-DeepSDF model)."""
STUDIES_CSV = "studies.csv"
STUDIES_MD = "studies.md"
_FIELDS = ["study", "setting", "method", "cd_mean", "cd_median", "n"]


def studies_config(ctx: RunContext) -> dict[str, Any]:
    """The part of the config the studies' outputs depend on."""
    c = ctx.config
    render = render_configs(ctx)["waymo"]
    return {"sweep_counts": list(c.study_sweep_counts), "points": list(c.study_points), "render": render.to_dict(),
            "protocol": fitting_protocol(ctx).to_dict(), "eval": eval_config(ctx).to_dict(), "resolution": c.mesh_resolution}


def _fit(ctx: RunContext, sweeps: Path, out: Path, label: str) -> None:
    from mvdeepsdf.fitting import FitJobConfig, run_fit_job

    c = ctx.config
    run_fit_job(FitJobConfig(sweeps=sweeps, decoder=ctx.path("decoder"), out=out, protocol=fitting_protocol(ctx),
                             batch=c.fit_batch, device=c.device, seed=c.seed, executor=fit_executor(ctx)),
                on_progress=count_logger(f"studies {label} latents"), executor=ctx.workers)


def _score(ctx: RunContext, folder: Path, sweeps: Path, latents: Path, label: str, *,
           max_sweeps: int | None = None, points: int | None = None) -> list[dict[str, Any]]:
    """Reconstruct the vehicles of ``sweeps`` with the study's methods and evaluate them; rows of the table."""
    from mvdeepsdf.evaluation.scoring import evaluate
    from mvdeepsdf.evaluation.reconstruction import ModelSpec, ReconstructConfig, read_reconstruction, reconstruct

    c = ctx.config
    job = ReconstructConfig(
        sweeps=sweeps, decoder=ctx.path("decoder"), out=folder / "reconstruct",
        models=(ModelSpec("mvdeepsdf", ctx.path("mv", "mvdeepsdf")),), latents=latents,
        baselines=("deepsdf_best_single", "mean_latent"), resolution=c.mesh_resolution, max_sweeps=max_sweeps,
        points_per_sweep=points, batch=c.fit_batch, device=c.device, seed=c.seed, workers=torch_workers(ctx),
    )
    reconstruct(job, executor=ctx.workers)
    meshes = dict(read_reconstruction(folder / "reconstruct"))
    result = evaluate([(m, meshes[m]) for m in STUDY_METHODS], folder / "evaluate", dataclasses.replace(eval_config(ctx), figures=0),
                      gt_meshes=ctx.path("meshes"), sweeps=sweeps)
    rows = []
    for m in result.methods:
        log.info("studies %s %s: CD x 1e3 mean %.3f, median %.3f (n = %d)", label, m.method, m.mean, m.median, m.n)
        rows.append({"method": m.method, "cd_mean": m.mean, "cd_median": m.median, "n": m.n})
    return rows


def _single_meshes(folder: Path) -> Path:
    """The single-sweep meshes of a study setting (what :func:`_score`'s reconstruction writes)."""
    return folder / "reconstruct" / "deepsdf_best_single" / "meshes"


def run_studies(ctx: RunContext) -> dict[str, Any]:
    """Write every study setting and the tables (see the module docstring)."""
    from mvdeepsdf.data.subsets import subset_latents, subset_sweeps
    from mvdeepsdf.meshing.job import seed_meshes
    from pcgen.job import render_dataset

    c = ctx.config
    root = ctx.path("studies")
    rows: list[dict[str, Any]] = []
    if c.study_sweep_counts:
        most = max(c.study_sweep_counts)
        base = render_configs(ctx)["waymo"]
        config = dataclasses.replace(base, poses=dataclasses.replace(base.poses, sweeps=most))
        test = ctx.items("test")
        s = render_dataset(test, config, root / "sweeps" / "render", workers=c.workers,
                           splits={it.instance_id: "test" for it in test})
        if s.failures:
            raise StageError(f"studies render: {len(s.failures)} vehicles failed, e.g. {s.failures[0]}")
        _fit(ctx, root / "sweeps" / "render", root / "sweeps" / "latents", f"{most} sweeps")
        scored: dict[int, list[dict[str, Any]]] = {}
        for k in sorted(set(c.study_sweep_counts), reverse=True):  # the most sweeps first: its single-sweep meshes serve all
            folder = root / "sweeps" / f"k{k}"
            sub = subset_sweeps(root / "sweeps" / "render", folder / "sweeps", max_sweeps=k)
            subset_latents(root / "sweeps" / "latents", folder / "latents", sub.keys)
            if k != most:
                keys = set(sub.keys)
                seed_meshes(_single_meshes(root / "sweeps" / f"k{most}"), _single_meshes(folder),
                            lambda r: (r.instance_id, r.sweep_index) in keys)
            scored[k] = _score(ctx, folder, folder / "sweeps", folder / "latents", f"{k} sweeps", max_sweeps=k)
        for k in sorted(c.study_sweep_counts):
            rows += [{"study": "sweeps_per_vehicle", "setting": k, **r} for r in scored[k]]
    for p in sorted(c.study_points, reverse=True):
        folder = root / "points" / f"p{p}"
        subset_sweeps(ctx.path("sweeps", "waymo"), folder / "sweeps", points=p, split="test")
        _fit(ctx, folder / "sweeps", folder / "latents", f"{p} points")
        for r in _score(ctx, folder, folder / "sweeps", folder / "latents", f"{p} points", points=p):
            rows.append({"study": "points_per_sweep", "setting": p, **r})
    _write_tables(root, rows)
    return {"rows": len(rows), "cd_mean": {f"{r['study']}:{r['setting']}:{r['method']}": round(r["cd_mean"], 4) for r in rows}}


def _write_tables(root: Path, rows: list[dict[str, Any]]) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=_FIELDS, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({**r, "cd_mean": f"{r['cd_mean']:.6g}", "cd_median": f"{r['cd_median']:.6g}"})
    write_bytes_atomic(root / STUDIES_CSV, buf.getvalue().encode("utf-8"))
    write_bytes_atomic(root / STUDIES_MD, studies_markdown(rows).encode("utf-8"))


def studies_markdown(rows: list[dict[str, Any]]) -> str:
    """The two study tables (CD x 1e3 mean / median per setting and method), Markdown."""
    from mvdeepsdf.evaluation.scoring import METHOD_TITLES

    lines: list[str] = []
    for study, title, unit in (("sweeps_per_vehicle", "Sweeps per vehicle", "sweeps"),
                               ("points_per_sweep", "Points per sweep", "points")):
        part = [r for r in rows if r["study"] == study]
        if not part:
            continue
        settings = sorted({r["setting"] for r in part}, reverse=study == "points_per_sweep")
        lines += [f"### {title}", "", "CD x 1e3 mean / median on the test vehicles (n per cell in the CSV).", "",
                  "| method | " + " | ".join(f"{s} {unit}" for s in settings) + " |",
                  "| --- |" + " ---: |" * len(settings)]
        for m in STUDY_METHODS:
            cells = []
            for s in settings:
                hit = [r for r in part if r["setting"] == s and r["method"] == m]
                cells.append(f"{hit[0]['cd_mean']:.2f} / {hit[0]['cd_median']:.2f}" if hit else "-")
            lines.append(f"| {METHOD_TITLES.get(m, m)} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def check_studies(ctx: RunContext) -> None:
    """Raises :class:`StageError` unless the study tables exist (when any study is configured)."""
    if not (ctx.config.study_sweep_counts or ctx.config.study_points):
        return
    for name in (STUDIES_CSV, STUDIES_MD):
        if not ctx.path("studies", name).is_file():
            raise StageError(f"{ctx.path('studies', name)} is missing")
