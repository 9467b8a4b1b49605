"""The settings of ``pcgen compare``: :class:`CompareConfig` and the default DCD alpha, without numpy.

The comparison itself is in :mod:`pcgen.compare` (which re-exports these names); this module is what
the command line reads its defaults from at start-up.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["ALPHA_PER_M", "CompareConfig"]

ALPHA_PER_M = 10.0
"""Default DCD alpha, per metre: ``exp(-alpha d)`` is ``exp(-1)`` at d = 10 cm (:mod:`pcgen.compare`)."""


@dataclass(frozen=True)
class CompareConfig:
    """Everything besides the two folders that decides what ``pcgen compare`` writes."""

    lidar: str = "kitti"
    """Sensor (preset or file) whose beam table rings are estimated against."""
    alpha_per_m: float = ALPHA_PER_M
    """DCD alpha, per metre."""
    ring_offset: bool = True
    """Estimate one elevation offset per sweep before taking the nearest beam (False: offset 0)."""
    figure_sweeps: int = 4
    """Sweeps drawn sim over real (0: no overlay figures)."""
    figures: bool = True
    """Write the PNG figures (False: CSV, JSON and report only)."""
