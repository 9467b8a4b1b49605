"""The ``real`` stage: real vehicles from labelled scans, reconstructed by every method with the run's models.

``python -m pipelines run --preset P --out DIR --real ROOT [--real-format kitti-tracking|kitti-object|tracks]``
adds this stage to a run: it needs the run's decoder and MV-DeepSDF models (trained on rendered
sweeps) and nothing else of it, so it can be added to a finished run (only it and the report run).

Folders, under DIR/real::

    sweeps_all/        ``pcgen extract ROOT``: every usable sweep of every tracked vehicle (+ ground_truth/)
    sweeps/            the sweeps the methods read: at most ``real_sweeps`` per vehicle, by ``real_sweep_rule``
                       (numbered 0, 1, ... in track order; ``frame_id`` names the scan, the manifest the source index)
    latents/sweep/     per-sweep latents of those sweeps (DeepSDF best single sweep, mean latent, MV-DeepSDF's inputs)
    latents/stacked/   one latent per vehicle fitted to those sweeps stacked (DeepSDF + MS)
    reconstruct/       every method's meshes (:mod:`mvdeepsdf.evaluation.reconstruction`), and
                       deepsdf_densest_single/: DeepSDF on the chosen sweep with the most points
    evaluate/          the wild protocol; its ground truth is *all* of a track's sweeps, stacked and cleaned
    results_real.csv   one row per method: method, acd_mean, acd_median, recall_mean, n, ...
    results_real.md    the table, with how it was made

Every method reads the same chosen sweeps, so the comparison is like for like; the ground truth
holds every sweep of the track, the chosen ones included (the paper's in-the-wild protocol).
The paper's single-sweep baseline is scored by its best sweep, chosen with the ground truth: an
oracle. The table adds DeepSDF on the densest chosen sweep, a choice a car on the road can make.

Sweep choice (:func:`mvdeepsdf.data.subsets.choose_sweeps`): ``spread`` (default) takes the
sweeps at evenly spaced positions of the track, first and last included, so the chosen views
cover the whole pass as the synthetic poses cover the car; ``densest`` takes the sweeps with
the most points. A track with at most ``real_sweeps`` sweeps keeps all; ``real_sweeps = 0``
keeps every sweep.

Recall: the table uses the *distance* reading of the paper's threshold (share of ground-truth
points within distance t = 0.1 canonical units of the reconstruction, about 0.2 m on a 4.5 m
car). The squared reading (squared distance <= 0.1, i.e. within 0.32 units, about 0.7 m) puts
almost every method at 99-100 % on real tracks and separates nothing (docs/evaluation.md).
"""

from __future__ import annotations

import csv
import io
import logging
from pathlib import Path
from typing import Any

from data_manifests import write_bytes_atomic
from pipelines.context import (
    METHOD_ORDER,
    RunContext,
    StageError,
    count_logger,
    eval_config,
    fit_executor,
    fitting_protocol,
    method_logger,
    mv_methods,
    torch_workers,
)

__all__ = ["DENSEST_SINGLE", "REAL_CSV", "REAL_MD", "REAL_FIELDS", "real_config", "run_real", "check_real", "real_markdown"]

log = logging.getLogger(__name__)

REAL_CSV = "results_real.csv"
"""The real table, in DIR/real (and copied into DIR/report)."""
REAL_MD = "results_real.md"
"""The real table as Markdown, in DIR/real (appended to DIR/report/results.md)."""
DENSEST_SINGLE = "deepsdf_densest_single"
"""The real table's non-oracle single-sweep row: DeepSDF on the chosen sweep with the most points."""
REAL_FIELDS = ("method", "acd_mean", "acd_median", "recall_mean", "n", "missing", "recall_reading",
               "sweeps_per_vehicle", "sweep_rule")
"""Columns of :data:`REAL_CSV`."""


def _extract_config(ctx: RunContext):
    from pcgen.extract import ExtractConfig

    return ExtractConfig(format=ctx.config.real_format, categories=tuple(ctx.config.real_categories))


def _eval_config(ctx: RunContext):
    import dataclasses

    return dataclasses.replace(eval_config(ctx), protocol="wild", recall_squared=False)


def real_config(ctx: RunContext) -> dict[str, Any]:
    """The part of the run's config the real stage's outputs depend on (no ``--real``: nothing)."""
    c = ctx.config
    if c.real is None:
        return {"real": None}
    return {"real": str(Path(c.real).resolve()) if "://" not in c.real else c.real,
            "extract": _extract_config(ctx).to_dict(), "sweeps": c.real_sweeps, "rule": c.real_sweep_rule,
            "fit": fitting_protocol(ctx).to_dict(), "resolution": c.mesh_resolution,
            "methods": sorted(mv_methods(c)), "eval": _eval_config(ctx).to_dict()}


def run_real(ctx: RunContext, folder: str = "real", all_sweeps: Path | None = None) -> dict[str, Any]:
    """Extract, choose the sweeps, fit, reconstruct and score the real vehicles (module docstring).

    ``folder``: where under DIR (the stage's ``real``; :mod:`pipelines.real_study` runs variants
    elsewhere); ``all_sweeps``: an extracted folder to use instead of extracting again.
    """
    c = ctx.config
    if c.real is None:
        return {"real": None}
    root = ctx.path(folder)
    if all_sweeps is None:
        all_sweeps = _extract(ctx, root / "sweeps_all")
    sweeps, chosen = _choose(ctx, all_sweeps, root / "sweeps")
    latents = _fit(ctx, sweeps, root / "latents")
    methods = _reconstruct(ctx, sweeps, latents, root / "reconstruct")
    methods.insert(1, (DENSEST_SINGLE, _densest_single(sweeps, dict(methods)["deepsdf_best_single"],
                                                        root / "reconstruct" / DENSEST_SINGLE)))
    result = _evaluate(ctx, methods, all_sweeps, sweeps, root / "evaluate")
    rows = [{"method": m.method, "acd_mean": f"{m.mean:.6g}", "acd_median": f"{m.median:.6g}",
             "recall_mean": f"{m.recall:.6g}", "n": m.n, "missing": m.missing, "recall_reading": "distance",
             "sweeps_per_vehicle": c.real_sweeps, "sweep_rule": c.real_sweep_rule} for m in result.methods]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(REAL_FIELDS), lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    write_bytes_atomic(root / REAL_CSV, buf.getvalue().encode("utf-8"))
    write_bytes_atomic(root / REAL_MD, real_markdown(ctx, rows, chosen).encode("utf-8"))
    for m in result.methods:
        log.info("real %s: ACD x 1e3 mean %.3f, median %.3f, recall %.1f %% (n = %d)", m.method, m.mean, m.median,
                 m.recall, m.n)
    return {"vehicles": len(result.instances), "sweeps": sum(len(v) for v in chosen.values()),
            "acd_mean": {m.method: round(m.mean, 4) for m in result.methods}}


def _extract(ctx: RunContext, out: Path) -> Path:
    from pcgen.extract import LayoutError, extract_dataset, plan_extraction

    config = _extract_config(ctx)
    try:
        plan = plan_extraction(ctx.config.real, config)
    except LayoutError as exc:
        raise StageError(f"--real {ctx.config.real}: {exc}") from None
    s = extract_dataset(plan, config, out, workers=ctx.config.workers, on_progress=lambda d, t, i: None)
    for f in s.failures:
        log.warning("real: %s not used: %s", f["instance_id"], f["reason"])
    if s.instances == 0:
        raise StageError(f"--real {ctx.config.real}: no vehicle could be extracted ({len(s.failures)} failed)")
    log.info("real: %d vehicles extracted from %s (%d failed)", s.instances, ctx.config.real, len(s.failures))
    return out


def _choose(ctx: RunContext, all_sweeps: Path, out: Path) -> tuple[Path, dict[str, list[int]]]:
    from mvdeepsdf.data.subsets import choose_sweeps, subset_sweeps, sweep_counts

    counts = sweep_counts(all_sweeps)
    k = ctx.config.real_sweeps or max(len(v) for v in counts.values())
    chosen = choose_sweeps(counts, k, ctx.config.real_sweep_rule)
    subset_sweeps(all_sweeps, out, keep=chosen)
    return out, chosen


def _fit(ctx: RunContext, sweeps: Path, out: Path) -> dict[str, Path]:
    from mvdeepsdf.fitting import FitJobConfig, run_fit_job

    folders = {}
    for name, stacked in (("sweep", False), ("stacked", True)):
        config = FitJobConfig(sweeps=sweeps, decoder=ctx.path("decoder"), out=out / name, protocol=fitting_protocol(ctx),
                              stacked=stacked, batch=ctx.config.fit_batch, device=ctx.config.device, seed=ctx.config.seed,
                              executor=fit_executor(ctx))
        run_fit_job(config, on_progress=count_logger(f"real latents {name}"), executor=ctx.workers)
        folders[name] = out / name
    return folders


def _reconstruct(ctx: RunContext, sweeps: Path, latents: dict[str, Path], out: Path) -> list[tuple[str, Path]]:
    from mvdeepsdf.evaluation.reconstruction import ModelSpec, ReconstructConfig, read_reconstruction, reconstruct

    c = ctx.config
    config = ReconstructConfig(
        sweeps=sweeps, decoder=ctx.path("decoder"), out=out, models=tuple(ModelSpec(m, ctx.path("mv", m)) for m in mv_methods(c)),
        latents=latents["sweep"], stacked_latents=latents["stacked"], resolution=c.mesh_resolution, batch=c.fit_batch,
        device=c.device, seed=c.seed, workers=torch_workers(ctx),
    )
    reconstruct(config, progress=method_logger("real reconstruct"), executor=ctx.workers)
    folders = dict(read_reconstruction(out))
    return [(m, folders[m]) for m in (*METHOD_ORDER, *mv_methods(c))]


def _densest_single(sweeps: Path, per_sweep: Path, out: Path) -> Path:
    """A method folder holding, per vehicle, DeepSDF's mesh of its densest chosen sweep (``<id>.ply``).

    The best single sweep is chosen with the ground truth (an oracle no vehicle on the road has);
    this row picks the sweep by what the car sees (the most points; ties: the lower index), falling
    back to the next densest when a sweep's latent gave no surface."""
    from mvdeepsdf.data.subsets import sweep_counts
    from mvdeepsdf.evaluation.scoring import list_meshes

    meshes = list_meshes("deepsdf_best_single", per_sweep).meshes
    out.mkdir(parents=True, exist_ok=True)
    for iid, counts in sorted(sweep_counts(sweeps).items()):
        files = {k: path for k, path in meshes.get(iid, [])}
        order = [k for k, _ in sorted(counts, key=lambda s: (-s[1], s[0])) if k in files]
        if order:
            path = Path(files[order[0]])
            write_bytes_atomic(out / f"{iid}{path.suffix}", path.read_bytes())
    return out


def _evaluate(ctx: RunContext, methods: list[tuple[str, Path]], all_sweeps: Path, sweeps: Path, out: Path):
    from mvdeepsdf.evaluation.scoring import evaluate

    return evaluate(methods, out, _eval_config(ctx), sweeps=all_sweeps, input_sweeps=sweeps)


def real_markdown(ctx: RunContext, rows: list[dict[str, Any]], chosen: dict[str, list[int]]) -> str:
    """The real table (ACD x 1e3 mean / median, recall in %, n) with the settings that made it."""
    from mvdeepsdf.evaluation.scoring import METHOD_TITLES

    c = ctx.config
    counts = sorted(len(v) for v in chosen.values())
    t = _eval_config(ctx).recall_threshold
    lines = [f"## Real vehicles: `{c.real}` ({c.real_format})", "",
             "| method | ACD mean | ACD median | recall (%) | n |", "| --- | ---: | ---: | ---: | ---: |"]
    for r in rows:
        lines.append(f"| {METHOD_TITLES.get(r['method'], r['method'])} | {float(r['acd_mean']):.2f} | "
                     f"{float(r['acd_median']):.2f} | {float(r['recall_mean']):.2f} | {r['n']} |")
    lines += ["", f"Every method reads the same sweeps: at most {c.real_sweeps or 'all'} per vehicle, chosen by the "
              f"`{c.real_sweep_rule}` rule ({counts[0]} to {counts[-1]} per vehicle); the ground truth is all of a "
              "track's sweeps stacked, outliers removed. ACD x 1e3 in squared canonical units (the box's half-length "
              f"is 1); recall: share of the ground-truth points within distance {t:g} of the reconstruction (the "
              "distance reading: the squared one is near 100 % for every method here). The best single sweep is an "
              "oracle: the sweep whose mesh scores best against the ground truth; the densest single sweep is "
              "chosen without it (the sweep with the most points).", ""]
    return "\n".join(lines)


def check_real(ctx: RunContext) -> None:
    """Raises :class:`StageError` unless the real table exists (when ``--real`` is given)."""
    if ctx.config.real is None:
        return
    for name in (REAL_CSV, REAL_MD):
        if not ctx.path("real", name).is_file():
            raise StageError(f"{ctx.path('real', name)} is missing")
