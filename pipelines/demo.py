"""The embedded-default job: render the built-in vehicles, validate the shards, write a preview."""

from __future__ import annotations

import logging
import time
from pathlib import Path

__all__ = ["run_demo"]

log = logging.getLogger(__name__)


def run_demo(out: str | Path, dataset: str = "procedural_default", workers: int = 2) -> int:
    """Render -> validate -> preview; returns the process exit code (0 when the data validates).

    The sweeps are rendered with the dataset definition's seed, as ``pipelines run`` renders them
    (:func:`pipelines.context.render_config`), so both give the same sweeps of one dataset.
    """
    # Imported here: the command line reads run_demo's defaults at start-up (``--help`` stays cheap).
    from rich.console import Console

    from data_manifests import assign_split, load_dataset_definition, validate_dataset
    from pcgen.job import render_dataset
    from pcgen.meshes.sources import resolve_meshes
    from pcgen.preview import preview_dataset
    from pipelines.context import render_config

    console = Console(stderr=True)
    out = Path(out)
    definition = load_dataset_definition(dataset)
    items = resolve_meshes(definition.meshes)
    config = render_config(definition)
    splits = {it.instance_id: assign_split(it.instance_id, definition) for it in items}
    sweeps_dir = out / "sweeps"
    start = time.perf_counter()
    with console.status(f"rendering {len(items)} vehicles ({definition.meshes}, {definition.lidar})"):
        summary = render_dataset(items, config, sweeps_dir, workers=workers, splits=splits)
    console.print(
        f"rendered {summary.instances} vehicles, {summary.sweeps} sweeps, {summary.points} points "
        f"in {time.perf_counter() - start:.1f} s ({len(summary.failures)} failures) -> {sweeps_dir}"
    )
    report = validate_dataset(sweeps_dir)
    console.print(report.render_text())
    png = preview_dataset(sweeps_dir, out / "preview.png")
    console.print(f"preview: {png}")
    return 0 if report.ok and not summary.failures else 1
