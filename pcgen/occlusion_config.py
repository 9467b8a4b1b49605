"""The occlusion settings of pose replay (``--occlusion``): :class:`OcclusionConfig`, without numpy.

The occluders file and the beam-footprint test are in :mod:`pcgen.occlusion` (which re-exports these
names); this module is what the command line reads its defaults from at start-up.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["OCCLUSION_MODES", "OcclusionConfig"]

OCCLUSION_MODES = ("auto", "off")
"""``auto``: use the poses folder's occluders when it has them; ``off``: never."""


@dataclass(frozen=True)
class OcclusionConfig:
    """How replayed returns are occluded by the real scene (:mod:`pcgen.occlusion`); saved in the replay's config."""

    mode: str = "auto"
    """``auto`` (use the poses folder's occluders when it has them) or ``off``."""
    margin_m: float = 0.3
    """A real point occludes a return only when nearer than the simulated hit by more than this (metres):
    above the disagreement of a CAD mesh with the real surface along a ray (the real and replayed sweeps
    of KITTI lie 6 to 14 cm apart per track, 15 to 25 cm on average between nearest neighbours) and the
    label box's error, so the vehicle's own points just outside its grown box never hide it; small
    enough that a car parked half a metre in front still does."""
    azimuth_tolerance_steps: float = 0.5
    """Half-width of the footprint in azimuth, in column steps of the replay sensor (at most 1)."""
    elevation_tolerance_spacings: float = 0.5
    """Half-height of the footprint, in gaps to the neighbouring beam below / above (at most 1)."""
    active: bool = False
    """Set by the replay: ``mode`` is auto and the poses folder has occluders (:meth:`resolved`)."""

    def __post_init__(self) -> None:
        if self.mode not in OCCLUSION_MODES:
            raise ValueError(f"--occlusion {self.mode!r}: choose {' or '.join(OCCLUSION_MODES)}")
        if not self.margin_m >= 0:
            raise ValueError(f"occlusion margin must be >= 0 m, got {self.margin_m}")
        for name in ("azimuth_tolerance_steps", "elevation_tolerance_spacings"):
            value = getattr(self, name)
            if not 0.0 < value <= 1.0:
                raise ValueError(f"occlusion {name} must be in (0, 1], got {value}")
        if self.active and self.mode != "auto":
            raise ValueError("occlusion cannot be active with mode 'off'")

    def resolved(self, instances_with_occluders: int) -> "OcclusionConfig":
        """The config as applied to a poses folder with occluder files for that many vehicles."""
        return OcclusionConfig(self.mode, self.margin_m, self.azimuth_tolerance_steps, self.elevation_tolerance_spacings,
                               active=self.mode == "auto" and instances_with_occluders > 0)

    def to_dict(self) -> dict:
        """JSON-ready, with what was done in words (``note``)."""
        if self.mode == "off":
            note = "off: no occlusion"
        elif self.active:
            note = "auto: returns behind the real occluders of the poses folder are removed"
        else:
            note = "auto: the poses folder has no occluders (extracted without them, or rendered): no occlusion"
        return {"mode": self.mode, "active": self.active, "margin_m": self.margin_m,
                "azimuth_tolerance_steps": self.azimuth_tolerance_steps,
                "elevation_tolerance_spacings": self.elevation_tolerance_spacings, "note": note}
