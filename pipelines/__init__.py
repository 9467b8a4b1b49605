"""End-to-end jobs composing pcgen and mvdeepsdf, with presets."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from data_manifests.lazy import resolve_lazy

# The names are re-exported lazily (PEP 562): ``python -m pipelines --help`` imports pipelines.cli,
# which must not pull every stage (and what they import) in before a command runs.
_EXPORTS: dict[str, tuple[str, ...]] = {
    "context": ("PipelineError", "RunContext", "StageError"),
    "presets": ("PIPELINE_PRESETS", "PipelineConfig", "pipeline_preset"),
    "run": ("PipelineResult", "StageRecord", "run_pipeline"),
    "stages": ("STAGE_NAMES", "STAGES", "Stage"),
}
_MODULE_OF = {name: module for module, names in _EXPORTS.items() for name in names}

__all__ = [
    "PIPELINE_PRESETS",
    "PipelineConfig",
    "pipeline_preset",
    "PipelineError",
    "PipelineResult",
    "StageRecord",
    "run_pipeline",
    "STAGE_NAMES",
    "STAGES",
    "Stage",
    "StageError",
    "RunContext",
]


def __getattr__(name: str) -> Any:
    return resolve_lazy(__name__, name, _MODULE_OF, globals())


def __dir__() -> list[str]:
    return sorted({*globals(), *_MODULE_OF, *_EXPORTS})


if TYPE_CHECKING:  # what type checkers and IDEs see; at run time __getattr__ imports on first use
    from pipelines.context import PipelineError, RunContext, StageError
    from pipelines.presets import PIPELINE_PRESETS, PipelineConfig, pipeline_preset
    from pipelines.run import PipelineResult, StageRecord, run_pipeline
    from pipelines.stages import STAGE_NAMES, STAGES, Stage
