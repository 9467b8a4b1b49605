"""Command line of the pipelines."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

app = typer.Typer(help="End-to-end jobs.", no_args_is_help=True, add_completion=False)


@app.command()
def demo(
    out: Annotated[Path, typer.Option("--out", help="Output folder.")] = Path("out/demo"),
    dataset: Annotated[str, typer.Option(help="Dataset definition (name or .toml).")] = "procedural_default",
    workers: Annotated[int, typer.Option(help="Worker processes.")] = 2,
) -> None:
    """Render the built-in vehicles with the Waymo pattern, validate them, write a preview PNG."""
    from pipelines.demo import run_demo

    code = run_demo(out, dataset, workers)
    raise typer.Exit(code)


@app.command()
def run(
    out: Annotated[Path, typer.Option("--out", help="Run folder: every stage's outputs, pipeline.json, report/.")],
    preset: Annotated[str, typer.Option(help="Pipeline preset: ci (minutes on 2 cores), cpu (1-2 hours), paper (GPU).")] = "ci",
    until: Annotated[Optional[str], typer.Option(help="Stop after this stage (split, render, meshes, sdf, decoder, latents, train_mv, reconstruct, evaluate, report).")] = None,
    dataset: Annotated[Optional[str], typer.Option(help="Dataset definition (name or .toml) instead of the preset's.")] = None,
    device: Annotated[Optional[str], typer.Option(help="auto, cpu or cuda (default: the preset's).")] = None,
    workers: Annotated[Optional[int], typer.Option(help="Worker processes of the render and SDF jobs (default: the preset's).")] = None,
    threads: Annotated[Optional[int], typer.Option(help="torch CPU threads, 0: torch's default (default: the preset's).")] = None,
    train_processes: Annotated[Optional[int], typer.Option(help="Train the decoder and MV-DeepSDF on this many local processes under torchrun (gloo on CPU, nccl on CUDA; default: the preset's, 1).")] = None,
) -> None:
    """Run the whole pipeline (split, render, meshes, SDF, decoder, latents, MV-DeepSDF, reconstruct, evaluate, report).

    A stage whose outputs exist for the same config is skipped; a failed stage is named and the exit code is 1.
    """
    import logging

    from pipelines.presets import pipeline_preset
    from pipelines.run import PipelineError, run_pipeline

    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    logging.getLogger("pipelines").setLevel(logging.INFO)
    overrides = {"dataset": dataset, "device": device, "workers": workers, "threads": threads, "train_processes": train_processes}
    try:
        config = pipeline_preset(preset, **{k: v for k, v in overrides.items() if v is not None})
    except ValueError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2)
    try:
        result = run_pipeline(config, out, until=until)
    except PipelineError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1)
    except ValueError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2)
    ran = ", ".join(result.ran) or "nothing (all stages complete)"
    typer.echo(f"pipeline {preset} -> {out}: ran {ran} in {result.seconds:.1f} s", err=True)


@app.callback()
def _root() -> None:
    """Pipelines."""


def main() -> None:
    app()
