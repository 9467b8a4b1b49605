"""Command line of the pipelines."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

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


@app.callback()
def _root() -> None:
    """Pipelines."""


def main() -> None:
    app()
