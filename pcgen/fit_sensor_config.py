"""The settings of ``pcgen fit-sensor``: :class:`FitSensorConfig`, without numpy.

The fit itself is in :mod:`pcgen.fit_sensor` (which re-exports the class); this module is what the
command line reads its defaults from at start-up.
"""

from __future__ import annotations

from dataclasses import dataclass

from pcgen.compare_config import ALPHA_PER_M
from pcgen.occlusion_config import OcclusionConfig

__all__ = ["FitSensorConfig"]


@dataclass(frozen=True)
class FitSensorConfig:
    """Everything besides the folders and meshes that decides the fit."""

    lidar: str = "kitti"
    """The starting sensor (preset or file): its beams, range and FPA are kept, its drop and noise are the start."""
    fit_fraction: float = 0.5
    """Share of the vehicles (by the sha256 of the instance id) in the fit set; the rest are held out."""
    fit_vehicles: tuple[str, ...] = ()
    """Instance ids to fit on instead of the hash split (``fit_fraction`` is then unused); the rest are held
    out. Empty: the hash split."""
    seed: int = 0
    """Seed of the replay's phases (rows without one) and of the noise and drop streams."""
    fit_columns: bool = True
    """Measure ``columns`` from the real azimuth step first (False: keep the sensor's)."""
    passes: int = 3
    """Most coordinate-descent passes."""
    alpha_per_m: float = ALPHA_PER_M
    """DCD alpha, per metre."""
    occlusion: str = OcclusionConfig().mode
    """Occlusion by the real occluders of the folder, as ``pcgen render --poses --occlusion``: ``auto`` or ``off``."""
    learned_drop: str = "auto"
    """The learned per-ray drop after the parametric fit: ``auto`` (fit it, write it only when its held-out
    objective beats the parametric fit's), ``on`` (fit and write it), ``off`` (parametric only)."""
