"""Stage two: MV-DeepSDF, the set network that maps a vehicle's sweeps and per-sweep latents to one latent.

- :mod:`.network` -- :class:`MVDeepSDF` (PCN encoder, merge, pooling, linear map), :class:`MVNetConfig`
  and the ablation variants.
- :mod:`.dataset` -- :class:`SweepSetDataset`: sweep shards joined with per-sweep and ground-truth
  latents, one :class:`VehicleSet` per vehicle, split across ranks; :func:`collate_sets` pads them.
- :mod:`.train` -- :func:`train_mv`, the ``mvdeepsdf train`` job, and :func:`load_mv_model`.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from data_manifests.lazy import resolve_lazy

# Re-exported lazily (PEP 562): ``mvdeepsdf.setnet.variants`` (the names configs validate against)
# loads without torch; the first name that needs a network imports it.
_EXPORTS: dict[str, tuple[str, ...]] = {
    "variants": ("MV_VARIANTS", "HEAD_INITS"),
    "network": ("MVNetConfig", "PCNEncoder", "MVDeepSDF"),
    "dataset": ("VehicleSet", "SetBatch", "SweepSetDataset", "collate_sets"),
    "train": ("TrainMVConfig", "MVEpoch", "train_mv", "load_mv_model", "MODEL_FILE", "CHECKPOINT_FILE"),
}
_MODULE_OF = {name: module for module, names in _EXPORTS.items() for name in names}

__all__ = [
    "MVNetConfig",
    "MV_VARIANTS",
    "HEAD_INITS",
    "PCNEncoder",
    "MVDeepSDF",
    "VehicleSet",
    "SetBatch",
    "SweepSetDataset",
    "collate_sets",
    "TrainMVConfig",
    "MVEpoch",
    "train_mv",
    "load_mv_model",
    "MODEL_FILE",
    "CHECKPOINT_FILE",
]


def __getattr__(name: str) -> Any:
    return resolve_lazy(__name__, name, _MODULE_OF, globals())


def __dir__() -> list[str]:
    return sorted({*globals(), *_MODULE_OF, *_EXPORTS})


if TYPE_CHECKING:  # what type checkers and IDEs see; at run time __getattr__ imports on first use
    from mvdeepsdf.setnet.dataset import SetBatch, SweepSetDataset, VehicleSet, collate_sets
    from mvdeepsdf.setnet.network import MVDeepSDF, MVNetConfig, PCNEncoder
    from mvdeepsdf.setnet.train import CHECKPOINT_FILE, MODEL_FILE, MVEpoch, TrainMVConfig, load_mv_model, train_mv
    from mvdeepsdf.setnet.variants import HEAD_INITS, MV_VARIANTS
