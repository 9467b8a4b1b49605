"""Presets of the end-to-end pipeline: one frozen config per machine size, in a registry.

``ci`` runs in minutes on 2 CPU cores (`make demo`), ``cpu`` in about 55 minutes on a quiet 2-core VM and
about 100 on a busy one (estimated; the run whose numbers docs/benchmarks.md reports), ``paper`` uses the
reference sizes (a GPU job). Variants come from :func:`pipeline_preset` with overrides (``dataclasses.replace``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from data_manifests.config_fields import check_fields, config_from_dict, config_to_dict

__all__ = ["PipelineConfig", "PIPELINE_PRESETS", "pipeline_preset"]

_TUPLE_FIELDS = ("ablations", "study_sweep_counts", "study_points", "real_categories")
"""The tuple fields of :class:`PipelineConfig` (lists in its JSON)."""

@dataclass(frozen=True)
class PipelineConfig:
    """Everything one end-to-end run depends on (saved as DIR/pipeline.json)."""

    name: str
    """Preset name (recorded only)."""
    dataset: str = "procedural_default"
    """Dataset definition (name in ``data_manifests/datasets/`` or a .toml path): meshes, LiDAR, sweeps, splits."""
    vdc: bool = True
    """Also render virtual-depth-camera sweeps and train the ``mvdeepsdf_vdc`` model on them."""
    sdf_samples: int = 250_000
    """SDF samples per training mesh (DeepSDF's reference: about 500k)."""
    sdf_sign_check: float | None = None
    """Check each training mesh's SDF signs against a voxel flood fill (:mod:`pcgen.sdf.sign_check`) and leave
    out of the decoder's training the meshes where more than this share of the compared samples disagree
    (recorded in the SDF folder's failures); None: no check (watertight sources: the procedural vehicles)."""
    decoder_preset: str = "cpu"
    """Training preset of ``mvdeepsdf.decoder.train.TRAIN_PRESETS`` (decoder architecture and schedule)."""
    decoder_epochs: int | None = None
    """Decoder epochs; None: the training preset's."""
    decoder_samples_per_shape: int | None = None
    """SDF samples per shape per epoch; None: the training preset's."""
    fit_protocol: str = "fast"
    """Latent-fitting protocol of ``mvdeepsdf.fitting.PROTOCOLS``."""
    fit_iterations: int | None = None
    """Cap on the fitting iterations per latent; None: the protocol's."""
    fit_batch: int = 16
    """Latents optimised together."""

    mv_epochs: int = 20
    """MV-DeepSDF epochs (the paper: 20)."""
    mv_lr: float = 1e-5
    """MV-DeepSDF Adam learning rate (the paper: 1e-5)."""
    mv_feature_size: int = 1024
    """PCN global feature size (the paper: 1024)."""
    mv_first_width: int = 256
    """PCN first-stage width (the paper: 256)."""
    mv_points: int = 256
    """FPS points per sweep (the paper: 256)."""
    mv_head_init: str = "default"
    """Initialisation of the final map of the ``full`` MV-DeepSDF models (``mvdeepsdf.setnet.variants.HEAD_INITS``):
    ``default`` (the paper's) or ``mean_latent`` (start at the mean-latent baseline); the ablations keep ``default``."""
    mv_val_fraction: float = 0.1
    """Share of the training vehicles held out for MV-DeepSDF's validation loss."""
    ablations: tuple[str, ...] = ("encoder_only", "multiplicative", "max_pool")
    """MV-DeepSDF ablation variants trained besides ``full`` (``mvdeepsdf.setnet.variants.MV_VARIANTS``)."""
    study_sweep_counts: tuple[int, ...] = (3, 6, 9)
    """Sweeps per vehicle of the sweep-count study (the paper: 3 / 6 / 9); empty: no such study."""
    study_points: tuple[int, ...] = (256, 128)
    """Points per sweep of the points study (the paper: 256 / 128); empty: no such study."""
    mesh_resolution: int = 256
    """Marching-cubes grid points per axis of the reconstructions."""
    chamfer_points: int = 30_000
    """Points sampled on each mesh for the Chamfer distance (the paper: 30,000)."""
    figures: int = 4
    """Test vehicles drawn in DIR/report/figures (sweeps, every method's mesh, the ground truth)."""
    real: str | None = None
    """Root of labelled real scans (``pcgen extract``'s ROOT) for the ``real`` stage (:mod:`pipelines.real`): its
    vehicles reconstructed by every method with the run's models and scored in the wild; None: no such stage."""
    real_format: str = "kitti-tracking"
    """Layout of :attr:`real`: ``kitti-tracking``, ``kitti-object`` or ``tracks`` (docs/real-data.md)."""
    real_categories: tuple[str, ...] = ("Car", "Van")
    """Box categories of :attr:`real` taken as vehicles."""
    real_sweeps: int = 6
    """Sweeps per real vehicle the methods read (the paper: 6); 0: all of the track's sweeps."""
    real_sweep_rule: str = "spread"
    """How a longer track's sweeps are chosen (``mvdeepsdf.data.subsets.choose_sweeps``): ``spread`` (evenly over
    the track) or ``densest`` (the most points)."""
    workers: int = 2
    """Worker processes of the render and SDF jobs."""
    threads: int = 0
    """torch CPU threads (0: torch's default; per process under ``train_processes``)."""
    torch_workers: int = 1
    """Processes of the latent-fitting and meshing jobs (latents, reconstruct, studies, real) on the CPU: > 1 fits
    their batches and makes their meshes in that many processes (this one and the rest spawned) of one torch thread each (no step waits
    for another, so they keep a busy machine's cores working where threads stall on each other): the same
    latents and meshes as this process with ``threads = 1`` (:func:`pipelines.context.torch_workers`; 1 on a
    GPU); not part of any stage's hash."""
    train_processes: int = 1
    """Processes of the decoder and MV-DeepSDF training stages: > 1 runs them under torchrun
    (DistributedDataParallel, :mod:`pipelines.torchrun`; on CUDA at most one per visible GPU:
    :func:`pipelines.context.training_processes`); not part of any stage's hash."""
    device: str = "auto"
    """``auto``, ``cpu`` or ``cuda[:i]`` for training, fitting and meshing."""
    seed: int = 0
    """Seed of every stage after the render (SDF sampling, training, latent fitting, reconstruction, evaluation);
    the sweeps are rendered with the dataset definition's seed, as ``pipelines demo`` renders them (:mod:`pipelines.context`)."""

    def __post_init__(self) -> None:
        from mvdeepsdf.setnet.variants import MV_VARIANTS

        if isinstance(self.ablations, str):
            raise ValueError("ablations must be a tuple of variant names, not a string")
        bad = sorted((set(self.ablations) - set(MV_VARIANTS)) | ({"full"} & set(self.ablations)))
        if bad:
            raise ValueError(f"ablations {bad}: choose among {[v for v in MV_VARIANTS if v != 'full']}")
        for name in ("sdf_samples", "fit_batch", "torch_workers", "mv_epochs", "mv_feature_size", "mv_first_width", "mv_points",
                     "mesh_resolution", "chamfer_points", "workers", "train_processes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("study_sweep_counts", "study_points"):
            values = getattr(self, name)
            if isinstance(values, (str, int)) or any(int(v) != v or v < 1 for v in values):
                raise ValueError(f"{name} must be a tuple of positive integers, got {values!r}")
        if self.sdf_sign_check is not None and not 0.0 <= self.sdf_sign_check <= 1.0:
            raise ValueError(f"sdf_sign_check must be in [0, 1] or None, got {self.sdf_sign_check}")
        from mvdeepsdf.data.subsets import SWEEP_RULES
        from pcgen.extract.config import FORMATS

        if self.real_format not in FORMATS:
            raise ValueError(f"real_format {self.real_format!r}: choose among {list(FORMATS)}")
        if self.real_sweep_rule not in SWEEP_RULES:
            raise ValueError(f"real_sweep_rule {self.real_sweep_rule!r}: choose among {list(SWEEP_RULES)}")
        if self.real_sweeps < 0:
            raise ValueError(f"real_sweeps must be >= 0 (0: all), got {self.real_sweeps}")
        if isinstance(self.real_categories, str) or not self.real_categories:
            raise ValueError(f"real_categories must be a non-empty tuple of names, got {self.real_categories!r}")
        if self.threads < 0 or self.figures < 0:
            raise ValueError(f"threads and figures must be >= 0, got {self.threads}, {self.figures}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict."""
        return config_to_dict(self, tuple_fields=_TUPLE_FIELDS)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PipelineConfig:
        """Inverse of :meth:`to_dict`; unknown keys are an error naming them."""
        return config_from_dict(cls, d, "pipeline config", tuple_fields=_TUPLE_FIELDS)


PIPELINE_PRESETS: dict[str, PipelineConfig] = {
    # Minutes on 2 CPU cores: 12 vehicles, the tiny decoder, short schedules, coarse meshes.
    "ci": PipelineConfig(
        name="ci", dataset="procedural_ci", sdf_samples=50_000, decoder_preset="tiny", decoder_epochs=150,
        fit_iterations=80, mv_epochs=30, mv_lr=1e-3, mv_feature_size=128, mv_first_width=64, mv_points=128,
        mv_val_fraction=0.0, mv_head_init="mean_latent", mesh_resolution=64, chamfer_points=10_000, threads=1,
    ),
    # 48 vehicles, the CPU decoder with its training preset's 1000 epochs (2.5 s each for 36 shapes at 6 x 128
    # on one core), 588 latents to fit and 528 meshes to make. Both cores without threads that wait on each
    # other: the decoder trains on two torchrun ranks of one thread (1.4x on a quiet VM, 0.9x on a busy one,
    # where two threads lose 0.6x), the five MV-DeepSDF models side by side in two processes, and the latents
    # and meshes are made in two processes of one thread (torch_workers: the same bits as one process).
    # 36 minutes on the quiet 2-core VM on 2026-12-21 (52.5 on a busier spell, MV-DeepSDF then under torchrun),
    # 24.1 on the faster 2-core VM of 2026-12-24 (same table);
    # about 100 on a busy one (docs/benchmarks.md, "The cpu pipeline run" and "Where the cpu pipeline's time goes").
    # MV-DeepSDF starts at the mean-latent baseline (mv_head_init): with 36 training vehicles the paper's
    # default initialisation never learns to pass the sweep latents through (docs/benchmarks.md).
    "cpu": PipelineConfig(
        name="cpu", dataset="procedural_cpu", sdf_samples=100_000, decoder_preset="cpu",
        mv_epochs=40, mv_lr=3e-4, mv_feature_size=512, mv_first_width=128, mv_points=256, mv_head_init="mean_latent",
        mesh_resolution=128,
        chamfer_points=30_000, threads=1, torch_workers=2, train_processes=2,
    ),
    # Real shapes: the cpu preset's models on the 79 ApolloCar3D CAD cars (63 train, 16 test). These meshes are
    # open, so the SDF signs of each training car are checked by a flood fill and the cars that fail it (5 of 79
    # at 1 %) are left out of the decoder's training. Fewer decoder epochs (63 shapes, 16 steps an epoch) and
    # no studies keep it near an hour on 2 cores (58 min with --real on 2026-12-21, MV-DeepSDF's 5.6 of them since
    # run side by side in the two torch_workers processes, the same weights; 35.4 min on the faster VM of 2026-12-24).
    "apollo": PipelineConfig(
        name="apollo", dataset="apollo_cars", sdf_samples=100_000, sdf_sign_check=0.01, decoder_preset="cpu",
        decoder_epochs=600, mv_epochs=40, mv_lr=3e-4, mv_feature_size=512, mv_first_width=128, mv_points=256,
        mv_head_init="mean_latent", study_sweep_counts=(), study_points=(), mesh_resolution=128,
        chamfer_points=30_000, threads=1, torch_workers=2,
    ),
    # The reference sizes (a GPU job).
    "paper": PipelineConfig(
        name="paper", dataset="procedural_paper", sdf_samples=500_000, decoder_preset="paper", fit_protocol="paper",
        mv_epochs=20, mv_lr=1e-5, mv_feature_size=1024, mv_first_width=256, mv_points=256, mesh_resolution=256,
        chamfer_points=30_000,
    ),
}
"""Named pipeline presets; ``python -m pipelines run --preset NAME`` offers these."""


def pipeline_preset(name: str, **overrides: Any) -> PipelineConfig:
    """The preset ``name`` with ``overrides`` applied.

    Raises:
        ValueError: ``name`` is no preset (the message lists them), or an override is no field of
            :class:`PipelineConfig` (the message names it and the fields).
    """
    if name not in PIPELINE_PRESETS:
        raise ValueError(f"unknown pipeline preset {name!r}; presets: {', '.join(PIPELINE_PRESETS)}")
    check_fields(PipelineConfig, overrides, "pipeline config")
    return dataclasses.replace(PIPELINE_PRESETS[name], **overrides)
