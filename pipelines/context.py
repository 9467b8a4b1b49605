"""What the stages of a pipeline run share: the run's context, its errors, and the job configs
that more than one stage (or command) builds.

:mod:`pipelines.stages` and :mod:`pipelines.studies` both build on this module and never on each
other's internals; :mod:`pipelines.demo` renders through :func:`render_config` too.

The seed rule: the sweeps of a dataset are rendered with the dataset definition's ``seed`` (the
definition is the data), by ``pipelines demo`` and ``pipelines run`` alike, so the two render a
dataset to the same sweeps. The pipeline config's ``seed`` seeds everything after the render (SDF
sampling, training, latent fitting, reconstruction, evaluation). To render with another seed, use
a dataset definition that says so (``--dataset``).
"""

from __future__ import annotations

import dataclasses
import json
import logging
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any

from data_manifests import DatasetDefinition, load_dataset_definition
from pipelines.presets import PipelineConfig

if TYPE_CHECKING:
    from data_manifests import ExecutorConfig
    from mvdeepsdf.evaluation.scoring import EvalConfig
    from mvdeepsdf.fitting import FitProtocol
    from pcgen.render import RenderConfig

__all__ = [
    "SPLIT_FILE",
    "StageError",
    "PipelineError",
    "RunContext",
    "render_config",
    "render_configs",
    "fitting_protocol",
    "torch_workers",
    "training_processes",
    "fit_executor",
    "open_workers",
    "eval_config",
    "progress_step",
    "count_logger",
    "method_logger",
    "METHOD_ORDER",
    "mv_methods",
]

log = logging.getLogger(__name__)

SPLIT_FILE = "split.json"
"""The ``split`` stage's file in DIR/split: instance id -> split, and the resolved dataset definition."""


class StageError(RuntimeError):
    """A stage cannot run or its outputs are incomplete; the message says why."""


class PipelineError(RuntimeError):
    """A stage failed; ``stage`` names it and the message says why."""

    def __init__(self, stage: str, message: str) -> None:
        super().__init__(f"stage {stage!r} failed: {message}")
        self.stage = stage


@dataclass(frozen=True)
class RunContext:
    """One pipeline run: its config and its folder."""

    config: PipelineConfig
    """The resolved pipeline config."""
    out: Path
    """The run folder DIR."""
    workers: Any = field(default=None, compare=False, repr=False)
    """An open executor of :func:`torch_workers` processes (this one and the rest spawned) that every latent-fitting and meshing job
    of the run shares (spawned once, at the first such job; :func:`pipelines.run.run_pipeline` opens it), or
    None: each job spawns its own (when ``torch_workers`` > 1) or runs in this process."""

    def path(self, *parts: str) -> Path:
        """A path under DIR."""
        return self.out.joinpath(*parts)

    @cached_property
    def definition(self) -> DatasetDefinition:
        """The dataset definition of the run (its TOML read once, on first use)."""
        return load_dataset_definition(self.config.dataset)

    def splits(self) -> dict[str, str]:
        """Instance id -> split, as written by the ``split`` stage."""
        data = json.loads(self.path("split", SPLIT_FILE).read_text())
        return dict(data["splits"])

    def items(self, split: str | None = None) -> list:
        """The :class:`~pcgen.meshes.sources.MeshItem` of the run (of one split), sorted by id."""
        from pcgen.meshes.sources import resolve_meshes

        splits = self.splits()
        items = resolve_meshes(self.definition.meshes)
        return [it for it in items if split is None or splits[it.instance_id] == split]


METHOD_ORDER = ("deepsdf_best_single", "deepsdf_stacked", "mean_latent")
"""Baseline rows of the results, before the MV-DeepSDF methods (in :func:`mv_methods` order)."""


def mv_methods(config: PipelineConfig) -> dict[str, dict[str, str]]:
    """Method name -> {variant, sweeps, latents} of every MV-DeepSDF model the run trains."""
    methods = {"mvdeepsdf": {"variant": "full", "sweeps": "waymo", "latents": "sweep"}}
    if config.vdc:
        methods["mvdeepsdf_vdc"] = {"variant": "full", "sweeps": "vdc", "latents": "vdc_sweep"}
    for v in config.ablations:
        methods[f"mvdeepsdf_{v}"] = {"variant": v, "sweeps": "waymo", "latents": "sweep"}
    return methods


def render_config(definition: DatasetDefinition, lidar: str | None = None) -> RenderConfig:
    """How a dataset is rendered: its LiDAR (or ``lidar``), its sweeps per vehicle, and its seed.

    The one place the render seed is chosen (see the module docstring): ``pipelines demo``, the
    pipeline's ``render`` stage and its studies all render through here.
    """
    from pcgen.lidar import resolve_lidar
    from pcgen.poses import PoseConfig
    from pcgen.render import RenderConfig

    return RenderConfig(lidar=resolve_lidar(lidar or definition.lidar), poses=PoseConfig(sweeps=definition.sweeps_per_instance),
                        seed=definition.seed)


def render_configs(ctx: RunContext) -> dict[str, RenderConfig]:
    """Sweep folder name -> render config of a run: ``waymo`` (the dataset's LiDAR), and ``vdc``
    (the virtual depth camera) when the config asks for it."""
    configs = {"waymo": render_config(ctx.definition)}
    if ctx.config.vdc:
        configs["vdc"] = render_config(ctx.definition, lidar="vdc")
    return configs


def fitting_protocol(ctx: RunContext) -> FitProtocol:
    """The latent-fitting protocol of a run: the config's ``fit_protocol``, its iterations capped at ``fit_iterations``."""
    from mvdeepsdf.fitting import PROTOCOLS

    c = ctx.config
    p = PROTOCOLS[c.fit_protocol]
    if c.fit_iterations is not None and c.fit_iterations < p.iterations:
        p = dataclasses.replace(p, name=f"{p.name}_{c.fit_iterations}", iterations=c.fit_iterations,
                                min_iterations=min(p.min_iterations, c.fit_iterations))
    return p


def torch_workers(ctx: RunContext) -> int:
    """Processes of the run's latent-fitting and meshing jobs: the config's ``torch_workers`` on the CPU, 1
    (this process) on a GPU."""
    return _torch_workers(ctx.config)


def _torch_workers(c: PipelineConfig) -> int:
    if c.torch_workers <= 1:
        return 1
    from mvdeepsdf.runtime.runs import resolve_device

    return c.torch_workers if resolve_device(c.device).type == "cpu" else 1


def training_processes(ctx: RunContext) -> int:
    """Ranks of the run's training stages: the config's ``train_processes``, but on CUDA at most one per
    visible GPU (a preset's 2 CPU ranks, e.g. ``cpu``'s, on a one-GPU machine train on that GPU alone)."""
    c = ctx.config
    if c.train_processes <= 1:
        return 1
    from mvdeepsdf.runtime.runs import resolve_device

    if resolve_device(c.device).type != "cuda":
        return c.train_processes
    import torch

    n = min(c.train_processes, torch.cuda.device_count())
    if n < c.train_processes:
        log.warning("train_processes %d: only %d GPU(s) visible, training on %d", c.train_processes, n, n)
    return max(n, 1)


def fit_executor(ctx: RunContext) -> ExecutorConfig:
    """Where the run's latent-fitting jobs fit their batches: in :func:`torch_workers` processes (this one and the rest spawned) of
    one torch thread each when that is > 1 (the same latents, bit for bit, as this process with
    ``threads = 1``: :mod:`mvdeepsdf.fitting.job`; the run's shared :attr:`RunContext.workers` when open),
    else in this process."""
    from data_manifests import ExecutorConfig

    return ExecutorConfig(workers=torch_workers(ctx))


def open_workers(config: PipelineConfig) -> Any:
    """The executor of a run's :attr:`RunContext.workers` (a context manager; its processes spawn at its first
    job with more than one task), or None where :func:`torch_workers` is 1."""
    workers = _torch_workers(config)
    if workers <= 1:
        return None
    from mvdeepsdf.meshing.job import open_mesh_workers

    return open_mesh_workers(workers)


def eval_config(ctx: RunContext) -> EvalConfig:
    """The evaluation of a run on the synthetic protocol (Chamfer points, seed, figures from the config)."""
    from mvdeepsdf.evaluation.scoring import EvalConfig

    c = ctx.config
    return EvalConfig(protocol="synthetic", points=c.chamfer_points, seed=c.seed, figures=c.figures)


def progress_step(total: int, parts: int = 10) -> int:
    """How many of ``total`` items between two progress lines, for about ``parts`` lines."""
    return max(1, total // parts)


def count_logger(label: str) -> Callable[[int, int], None]:
    """``progress(done, total)`` that logs ``label: done/total`` about ten times over the job."""
    state = {"next": 0}

    def progress(done: int, total: int) -> None:
        if done >= state["next"] or done == total:
            log.info("%s: %d/%d", label, done, total)
            state["next"] = done + progress_step(total)

    return progress


def method_logger(label: str) -> Callable[[str, int, int], None]:
    """``progress(method, done, total)`` that logs ``label method: done/total meshes`` about four times per method."""
    state: dict[str, int] = {}

    def progress(method: str, done: int, total: int) -> None:
        if done >= state.get(method, 0) or done == total:
            log.info("%s %s: %d/%d meshes", label, method, done, total)
            state[method] = done + progress_step(total, 4)

    return progress
