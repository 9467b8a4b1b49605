"""End-to-end jobs composing pcgen and mvdeepsdf, with presets."""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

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
    if name in _MODULE_OF:
        value = getattr(importlib.import_module(f"{__name__}.{_MODULE_OF[name]}"), name)
    elif name.startswith("__"):  # a dunder lookup (pickle, inspect, pytest): never a submodule
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    else:
        try:
            value = importlib.import_module(f"{__name__}.{name}")  # a submodule: pipelines.stages
        except ModuleNotFoundError as exc:
            if exc.name != f"{__name__}.{name}":
                raise
            raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *_MODULE_OF, *_EXPORTS})


if TYPE_CHECKING:  # what type checkers and IDEs see; at run time __getattr__ imports on first use
    from pipelines.context import PipelineError, RunContext, StageError
    from pipelines.presets import PIPELINE_PRESETS, PipelineConfig, pipeline_preset
    from pipelines.run import PipelineResult, StageRecord, run_pipeline
    from pipelines.stages import STAGE_NAMES, STAGES, Stage
