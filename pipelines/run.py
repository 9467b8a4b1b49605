"""The end-to-end runner: stages in order, each skipped when its outputs exist and validate.

A stage's stamp ``DIR/stages/<stage>.json`` records its config hash (the hash of the part of the
config the stage depends on and of the hashes of the stages it reads) and its status. A stage is
not run again when its stamp says ``complete`` with the same hash and its outputs pass its check.
A stamp with another hash (or a folder without a stamp) means the folder belongs to another
config: it is deleted and the stage runs afresh. A ``running`` stamp with the same hash is an
interrupted run: resumable stages continue in place (the jobs underneath resume from their
complete shards and checkpoints). A stage that fails raises :class:`PipelineError` naming it.

The runner holds the writer's lock of DIR (:mod:`data_manifests.lock`) for the whole run, so a
second pipeline into the same DIR refuses at once (:class:`~data_manifests.FolderLockedError`);
the jobs of the stages lock their own folders under DIR as they write them (under torchrun, rank 0
of the training processes does).
"""

from __future__ import annotations

import contextlib
import json
import logging
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from data_manifests import config_hash, write_json_atomic
from data_manifests.lock import hold_folder_lock
from pipelines.presets import PipelineConfig
from pipelines.context import PipelineError, RunContext, StageError, open_workers
from pipelines.stages import STAGE_NAMES, STAGES, Stage

__all__ = ["PIPELINE_FILE", "STAMPS_DIR", "PipelineError", "StageRecord", "PipelineResult", "stage_hashes", "run_pipeline"]

log = logging.getLogger(__name__)

PIPELINE_FILE = "pipeline.json"
"""The resolved pipeline config, in DIR."""
STAMPS_DIR = "stages"
"""Folder of the stage stamps, in DIR (``<stage>.json``; kept out of the data folders, which validate their files)."""


@dataclass(frozen=True)
class StageRecord:
    """What the runner did with one stage."""

    name: str
    """The stage."""
    status: str
    """``ran`` or ``skipped`` (outputs already complete for this config)."""
    seconds: float
    """Wall time of the stage in this call (0 when skipped)."""
    summary: dict[str, Any] = field(default_factory=dict)
    """The stage's summary (from the stamp when skipped)."""


@dataclass(frozen=True)
class PipelineResult:
    """The outcome of :func:`run_pipeline`."""

    out: Path
    """The run folder."""
    stages: tuple[StageRecord, ...]
    """One record per stage run or skipped, in order."""
    seconds: float
    """Wall time of the call."""

    @property
    def ran(self) -> tuple[str, ...]:
        """Names of the stages that did work in this call."""
        return tuple(s.name for s in self.stages if s.status == "ran")


def _write_json(path: Path, obj: Any) -> None:
    write_json_atomic(path, obj, allow_nan=True, default=str)  # a summary may hold a NaN metric


def _read_stamp(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def _stage_hash(stage: Stage, ctx: RunContext, hashes: dict[str, str]) -> str:
    return config_hash({"stage": stage.name, "config": stage.config(ctx), "inputs": {d: hashes[d] for d in stage.deps}})


def stage_hashes(ctx: RunContext, stages: tuple[Stage, ...] = STAGES) -> dict[str, str]:
    """Stage name -> config hash of its outputs (its own config and its inputs' hashes)."""
    hashes: dict[str, str] = {}
    for s in stages:
        hashes[s.name] = _stage_hash(s, ctx, hashes)
    return hashes


def _valid(stage: Stage, ctx: RunContext) -> str | None:
    """None when the outputs pass the stage's check, else why not."""
    try:
        stage.check(ctx)
    except (StageError, OSError, ValueError) as exc:
        return str(exc)
    return None


def run_pipeline(
    config: PipelineConfig,
    out: str | Path,
    *,
    until: str | None = None,
    stages: tuple[Stage, ...] = STAGES,
) -> PipelineResult:
    """Run every stage up to ``until`` (default: all) into ``out``; see the module docstring.

    Raises:
        PipelineError: a stage failed (``.stage`` names it); stages before it keep their outputs.
        ValueError: ``until`` is not a stage name.
        FolderLockedError: another pipeline (or job) is writing ``out``.
    """
    names = [s.name for s in stages]
    if until is not None and until not in names:
        raise ValueError(f"unknown stage {until!r}; stages: {', '.join(STAGE_NAMES)}")
    t_start = time.perf_counter()
    Path(out).mkdir(parents=True, exist_ok=True)
    # One pipeline per DIR (the jobs lock their stage folders); one set of worker processes for the run's
    # latent-fitting and meshing jobs (torch_workers), spawned at the first of them.
    with hold_folder_lock(Path(out), "pipeline run"), contextlib.ExitStack() as stack:
        workers = open_workers(config)
        ctx = RunContext(config=config, out=Path(out), workers=None if workers is None else stack.enter_context(workers))
        _write_json(ctx.path(PIPELINE_FILE), config.to_dict())
        if config.threads > 0:
            import torch

            torch.set_num_threads(config.threads)
        hashes: dict[str, str] = {}
        todo = stages if until is None else stages[: names.index(until) + 1]
        records: list[StageRecord] = []
        for i, stage in enumerate(todo, start=1):
            folder = ctx.path(stage.folder)
            stamp_path = ctx.path(STAMPS_DIR, f"{stage.name}.json")
            stamp = _read_stamp(stamp_path)
            tag = f"[{i}/{len(todo)}] {stage.name}"
            try:  # resolving the stage's config can fail too (an unknown dataset, preset or protocol)
                h = hashes[stage.name] = _stage_hash(stage, ctx, hashes)
            except Exception as exc:
                log.error("%s failed: %s", tag, exc)
                raise PipelineError(stage.name, f"{type(exc).__name__}: {exc}") from exc
            if stamp is not None and stamp.get("config_hash") == h and stamp.get("status") == "complete":
                why = _valid(stage, ctx)
                if why is None:
                    log.info("%s: complete (config %s), skipped", tag, h[:12])
                    records.append(StageRecord(stage.name, "skipped", 0.0, dict(stamp.get("summary", {}))))
                    continue
                log.warning("%s: stamped complete but %s; running it again", tag, why)
            resume = stamp is not None and stamp.get("config_hash") == h and stage.resumable
            if folder.exists() and not resume:
                log.info("%s: %s holds outputs of another config or an unfinished run; starting afresh", tag, folder)
                shutil.rmtree(folder)
            log.info("%s: running%s", tag, " (resuming)" if resume and folder.exists() else "")
            _write_json(stamp_path, {"stage": stage.name, "config_hash": h, "status": "running"})
            t0 = time.perf_counter()
            try:
                summary = stage.run(ctx)
                stage.check(ctx)
            except PipelineError:
                raise
            except Exception as exc:
                log.error("%s failed: %s", tag, exc)
                raise PipelineError(stage.name, str(exc) if isinstance(exc, StageError) else f"{type(exc).__name__}: {exc}") from exc
            seconds = time.perf_counter() - t0
            _write_json(stamp_path, {"stage": stage.name, "config_hash": h, "status": "complete",
                                      "seconds": round(seconds, 3), "summary": summary})
            log.info("%s: done in %.1f s", tag, seconds)
            records.append(StageRecord(stage.name, "ran", seconds, summary))
        return PipelineResult(out=ctx.out, stages=tuple(records), seconds=time.perf_counter() - t_start)
