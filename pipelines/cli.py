"""Command line of the pipelines."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

import pipelines.demo
from pipelines.real_study import DEFAULT_VARIANTS
from data_manifests.config_defaults import comma_list, config_default
from data_manifests.exit_codes import NOTHING_DONE, check_output_folder, cli_group, job_exit_code

# Exit codes: the rule of data_manifests.exit_codes (0 all done, 1 some items failed and recorded,
# 2 nothing done / usage error); cli_group() turns usage errors and OS errors into one line, exit 2.
app = typer.Typer(help="End-to-end jobs (exit codes: 0 all done, 1 a later stage failed, 2 nothing done or a usage error).",
                  no_args_is_help=True, add_completion=False, cls=cli_group("pipelines"))


@app.command()
def demo(
    out: Annotated[Path, typer.Option("--out", help="Output folder.")] = Path("out/demo"),
    dataset: Annotated[str, typer.Option(help="Dataset definition (name or .toml).")] = config_default(pipelines.demo.run_demo, "dataset"),
    workers: Annotated[int, typer.Option(min=1, help="Worker processes.")] = config_default(pipelines.demo.run_demo, "workers"),
) -> None:
    """Render the built-in vehicles with the Waymo pattern, validate them, write a preview PNG.

    Exit code 0: rendered and valid; 1: some vehicles failed or the data does not validate; 2: nothing done."""
    check_output_folder(out)
    from data_manifests import DatasetDefinitionError, load_dataset_definition
    from pcgen.job import JobError
    from pcgen.meshes.sources import MeshError
    from pipelines.demo import run_demo

    try:
        load_dataset_definition(dataset)  # a bad --dataset: one line, before anything is written
        code = run_demo(out, dataset, workers)
    except (DatasetDefinitionError, MeshError, JobError, ValueError, KeyError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(NOTHING_DONE)
    raise typer.Exit(code)


@app.command()
def run(
    out: Annotated[Path, typer.Option("--out", help="Run folder: every stage's outputs, pipeline.json, report/.")],
    preset: Annotated[str, typer.Option(help="Pipeline preset: ci (minutes on 2 cores), cpu (about an hour on 2 cores), apollo (real CAD cars, about an hour), paper (GPU).")] = "ci",
    until: Annotated[Optional[str], typer.Option(help="Stop after this stage (split, render, meshes, sdf, decoder, latents, train_mv, reconstruct, evaluate, studies, real, report).")] = None,
    dataset: Annotated[Optional[str], typer.Option(help="Dataset definition (name or .toml) instead of the preset's.")] = None,
    device: Annotated[Optional[str], typer.Option(help="auto, cpu or cuda (default: the preset's).")] = None,
    workers: Annotated[Optional[int], typer.Option(min=1, help="Worker processes of the render and SDF jobs (default: the preset's).")] = None,
    threads: Annotated[Optional[int], typer.Option(min=0, help="torch CPU threads, 0: torch's default (default: the preset's).")] = None,
    train_processes: Annotated[Optional[int], typer.Option(min=1, help="Train the decoder and MV-DeepSDF on this many local processes under torchrun (gloo on CPU, nccl on CUDA; default: the preset's, 1).")] = None,
    real: Annotated[Optional[str], typer.Option(help="Root of labelled real scans (as for pcgen extract): the real stage reconstructs its vehicles with the run's models and writes report/results_real.csv.")] = None,
    real_format: Annotated[Optional[str], typer.Option(help="Layout of --real: kitti-tracking (default), kitti-object or tracks.")] = None,
    real_categories: Annotated[Optional[str], typer.Option(help="Comma-separated box categories of --real taken as vehicles (default Car,Van).")] = None,
    real_sweeps: Annotated[Optional[int], typer.Option(min=0, help="Sweeps per real vehicle the methods read (default 6, the paper's; 0: all).")] = None,
    real_sweep_rule: Annotated[Optional[str], typer.Option(help="How a longer track's sweeps are chosen: spread (evenly over the track, default) or densest.")] = None,
) -> None:
    """Run the whole pipeline (split, render, meshes, SDF, decoder, latents, MV-DeepSDF, reconstruct, evaluate, studies,
    real vehicles with --real, report).

    A stage whose outputs exist for the same config is skipped; a failed stage is named. Exit code 0: every
    stage done; 1: a stage failed after earlier stages were done (kept; running again resumes); 2: nothing
    done (a usage error, or the first stage failed).
    """
    check_output_folder(out)
    import logging

    from data_manifests import DatasetDefinitionError, load_dataset_definition
    from pipelines.presets import pipeline_preset
    from pipelines.run import STAGES, PipelineError, run_pipeline

    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    logging.getLogger("pipelines").setLevel(logging.INFO)
    overrides = {"dataset": dataset, "device": device, "workers": workers, "threads": threads, "train_processes": train_processes,
                 "real": real, "real_format": real_format, "real_sweeps": real_sweeps, "real_sweep_rule": real_sweep_rule,
                 "real_categories": None if real_categories is None else comma_list(real_categories)}
    try:
        config = pipeline_preset(preset, **{k: v for k, v in overrides.items() if v is not None})
    except ValueError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2)
    try:  # the dataset definition: checked before the run folder is made
        load_dataset_definition(config.dataset)
    except DatasetDefinitionError as exc:
        typer.echo(f"error: --dataset: {exc}", err=True)
        raise typer.Exit(NOTHING_DONE)
    names = [s.name for s in STAGES]
    if until is not None and until not in names:
        typer.echo(f"error: --until {until!r}: choose one of {', '.join(names)}", err=True)
        raise typer.Exit(NOTHING_DONE)
    try:
        result = run_pipeline(config, out, until=until)
    except PipelineError as exc:
        typer.echo(f"error: {exc}", err=True)
        done = names.index(exc.stage) if exc.stage in names else 0  # stages run in order: those before it are done
        raise typer.Exit(job_exit_code(done, 1))
    except ValueError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2)
    ran = ", ".join(result.ran) or "nothing (all stages complete)"
    typer.echo(f"pipeline {preset} -> {out}: ran {ran} in {result.seconds:.1f} s", err=True)


@app.command("real-study")
def real_study(
    out: Annotated[Path, typer.Option("--out", help="A finished run folder with a real table (pipelines run --real ROOT).")],
    variants: Annotated[str, typer.Option(help="Comma-separated <rule>_<sweeps> variants (rule spread or densest; sweeps a number or all).")] = ",".join(DEFAULT_VARIANTS),
) -> None:
    """The real table again with other sweep choices: same models, same tracks and ground truth (DIR/real_study/)."""
    import logging

    from pipelines.context import StageError
    from pipelines.real_study import run_real_study

    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    logging.getLogger("pipelines").setLevel(logging.INFO)
    try:
        rows = run_real_study(out, comma_list(variants))
    except (StageError, ValueError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(NOTHING_DONE)
    typer.echo(f"real study -> {out / 'real_study'}: {len(rows)} rows (study.csv, study.md)", err=True)


@app.callback()
def _root() -> None:
    """Pipelines."""


def main() -> None:
    app()
