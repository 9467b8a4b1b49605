"""What decides a rendered sweep data set: :class:`RenderConfig`, without numpy.

Rendering is in :mod:`pcgen.render` (which re-exports the class) and the batch job in :mod:`pcgen.job`;
this module is what the command line reads its defaults from at start-up.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from pcgen.poses import PoseConfig

if TYPE_CHECKING:
    from pcgen.lidar import LidarConfig
    from pcgen.pose_pool import PosePool

__all__ = ["RenderConfig"]


@dataclass(frozen=True)
class RenderConfig:
    """Everything that decides the content of a sweep data set."""

    lidar: LidarConfig
    """The sensor (noise and drop included unless ``noise`` is false)."""
    poses: PoseConfig = field(default_factory=PoseConfig)
    """The pose protocol."""
    seed: int = 0
    """Global seed; each instance's randomness comes from (seed, instance id) alone."""
    noise: bool = True
    """False: no range noise and no ray drop (exact geometry)."""
    backend: str = "open3d"
    """Ray-casting back end: ``open3d`` (faster scene builds, the default) or ``embreex``; both Embree."""
    cull: bool = True
    """Cast only the beams that can reach the vehicle's bounding box (same output, faster)."""
    pose_pool: PosePool | None = None
    """Real viewpoints to draw the poses from (``--poses-like DIR``, :mod:`pcgen.pose_pool`) instead of the
    ranges of ``poses`` (whose ``sweeps`` still applies); None: the sampled protocol."""

    def __post_init__(self) -> None:
        effective = self.lidar if self.noise else self.lidar.without_noise()
        object.__setattr__(self, "_effective", effective)  # frozen; derived once

    @property
    def effective_lidar(self) -> LidarConfig:
        """The sensor as rendered: noise and drop removed when ``noise`` is false."""
        return self.__dict__["_effective"]

    def to_dict(self) -> dict:
        """JSON-ready resolved config, saved in the manifest (its hash guards resume)."""
        out = {
            "lidar": self.effective_lidar.to_dict(),
            "lidar_config_hash": self.effective_lidar.config_hash(),
            "poses": dataclasses.asdict(self.poses),
            "seed": self.seed,
            "noise": self.noise,
            "backend": self.backend,
            "cull": self.cull,
        }
        if self.pose_pool is not None:  # only then: configs without a pool keep their hashes
            out["pose_pool"] = self.pose_pool.to_dict()
        return out
