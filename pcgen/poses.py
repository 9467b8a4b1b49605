"""Sensor poses around a vehicle, following MV-DeepSDF's use of PCGen (docs/method.md section 3).

All in the canonical vehicle frame (x forward, y left, z up, canonical units): the sensor sits at
horizontal distance ``range`` from the vehicle centre at azimuth ``azimuth_deg`` (counter-clockwise
from +x), ``height`` above the ground plane (the mesh's minimum z). One side of the vehicle is
chosen per instance and every sweep's azimuth lies in that half.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np

# numpy is imported by SensorPose.at: the command line reads PoseConfig's defaults at start-up.

__all__ = ["PoseConfig", "SensorPose", "sample_poses"]


@dataclass(frozen=True)
class PoseConfig:
    """Ranges of the pose protocol; defaults are the paper's."""

    sweeps: int = 6
    """Sweeps per vehicle."""
    range_min: float = 3.0
    """Smallest horizontal sensor distance from the vehicle centre, canonical units."""
    range_max: float = 15.0
    """Largest horizontal sensor distance, canonical units."""
    height_min: float = 0.8
    """Lowest sensor height above the ground plane, canonical units."""
    height_max: float = 1.2
    """Highest sensor height above the ground plane, canonical units."""

    def __post_init__(self) -> None:
        if self.sweeps < 1:
            raise ValueError(f"sweeps must be >= 1, got {self.sweeps}")
        if not 0 < self.range_min <= self.range_max:
            raise ValueError(f"need 0 < range_min <= range_max, got [{self.range_min}, {self.range_max}]")
        if not self.height_min <= self.height_max:
            raise ValueError(f"need height_min <= height_max, got [{self.height_min}, {self.height_max}]")


@dataclass(frozen=True)
class SensorPose:
    """Where one sweep's sensor is."""

    azimuth_deg: float
    """Azimuth of the sensor around the vehicle, degrees in [-180, 180]."""
    range: float
    """Horizontal distance from the vehicle centre, canonical units."""
    height: float
    """Height above the ground plane, canonical units."""
    origin: np.ndarray
    """(3,) float64 sensor position in the canonical frame."""

    @classmethod
    def at(cls, azimuth_deg: float, range: float, height: float, ground_z: float) -> SensorPose:
        """The pose at that azimuth (degrees), horizontal distance and height above the ground plane ``ground_z``."""
        import numpy as np

        rad = np.deg2rad(azimuth_deg)
        origin = np.array([range * np.cos(rad), range * np.sin(rad), ground_z + height])
        return cls(azimuth_deg=float(azimuth_deg), range=float(range), height=float(height), origin=origin)


def sample_poses(config: PoseConfig, seed: int, instance_id: str, ground_z: float) -> list[SensorPose]:
    """``config.sweeps`` poses on one random side of the vehicle; deterministic in (seed, instance_id).

    ``ground_z`` is the ground plane height in the canonical frame (the mesh's minimum z).
    """
    from pcgen.seeding import instance_rng

    rng = instance_rng(seed, instance_id, "poses")
    side = 1.0 if rng.random() < 0.5 else -1.0
    theta = side * rng.uniform(0.0, 180.0, config.sweeps)
    r = rng.uniform(config.range_min, config.range_max, config.sweeps)
    h = rng.uniform(config.height_min, config.height_max, config.sweeps)
    return [SensorPose.at(t, rr, hh, ground_z) for t, rr, hh in zip(theta, r, h)]
