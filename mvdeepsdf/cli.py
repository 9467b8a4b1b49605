"""The ``mvdeepsdf`` command line (training and reconstruction commands arrive with stage one)."""

from __future__ import annotations

from typing import Annotated

import typer

app = typer.Typer(help="MV-DeepSDF: implicit vehicle reconstruction from multi-sweep LiDAR.", no_args_is_help=True, add_completion=False)


@app.command()
def info(
    device: Annotated[str, typer.Option(help="auto, cpu or cuda.")] = "auto",
) -> None:
    """Print the torch build and the compute device mvdeepsdf would use."""
    try:
        import torch
    except ImportError:
        typer.echo("mvdeepsdf needs torch: pip install 'mvdeepsdf-toolkit[train]' (see the README)", err=True)
        raise typer.Exit(2)
    chosen = ("cuda" if torch.cuda.is_available() else "cpu") if device == "auto" else device
    if chosen == "cuda" and not torch.cuda.is_available():
        typer.echo("error: --device cuda but no CUDA device is available", err=True)
        raise typer.Exit(2)
    typer.echo(f"torch {torch.__version__}; device {chosen}; threads {torch.get_num_threads()}")


@app.callback()
def _root() -> None:
    """MV-DeepSDF commands."""


def main() -> None:
    app()


if __name__ == "__main__":
    main()
