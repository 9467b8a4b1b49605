"""The resolved configuration of an extraction: everything that decides its output.

Without numpy: the command line reads its defaults from here at start-up. The constants of the outlier
removal (:mod:`.outliers`) and the occluder window (:mod:`.occluders`) are stated here and re-exported there.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

__all__ = ["FORMATS", "TRACK_FORMATS", "DEFAULT_SPLIT", "SOR_K", "SOR_STD_RATIO", "WINDOW_MARGIN_DEG", "ExtractConfig"]

FORMATS = ("kitti-tracking", "kitti-object", "tracks")
"""Input formats ``pcgen extract`` reads."""
TRACK_FORMATS = ("kitti-tracking", "tracks")
"""Formats with tracks over several frames (``kitti-object`` has one frame per vehicle)."""
DEFAULT_SPLIT = "test"
"""Split name of every extracted vehicle unless the job is given another (``pcgen extract --split``)."""
SOR_K = 20
"""Neighbours per point of the statistical outlier removal (docs/method.md section 6)."""
SOR_STD_RATIO = 2.0
"""Standard deviations above the mean neighbour distance beyond which a point is an outlier."""
WINDOW_MARGIN_DEG = 1.0
"""Default widening of the box's angular window of the occluders, degrees."""


@dataclass(frozen=True)
class ExtractConfig:
    """How real scans become sweep sets; saved in the manifest (its hash guards resume)."""

    format: str
    """One of :data:`FORMATS`."""
    categories: tuple[str, ...] = ("Car", "Van")
    """Box categories to extract, compared case-insensitively."""
    margin_m: float = 0.1
    """The box is enlarged by this on every side before cropping (label error, mirrors)."""
    ground_height_m: float = 0.1
    """Points lower than the box bottom plus this are ground and removed."""
    min_frames: int | None = None
    """Fewest usable frames a track needs (None: 3 for track formats, 1 for ``kitti-object``)."""
    min_points: int = 10
    """Fewest points a frame needs after ground removal to become a sweep."""
    sor_k: int = SOR_K
    """Neighbours of the statistical outlier removal of the ground-truth cloud."""
    sor_std_ratio: float = SOR_STD_RATIO
    """Standard deviations of the outlier removal."""
    lidar: str | None = None
    """Sensor name in the ``lidar`` column (None: ``kitti`` for KITTI formats, ``unknown`` otherwise)."""
    id_prefix: str | None = None
    """Instance id prefix (None: the format name), e.g. ``kitti-tracking`` -> ``kitti-tracking_0000_t0003``."""
    bin_columns: int = 4
    """float32 values per point in ``.bin`` scans (x y z intensity ...)."""
    occluder_window_deg: float = WINDOW_MARGIN_DEG
    """The occluders of a sweep (``occluders/``) are the scan's points in the grown box's angular window
    widened by this on every side, degrees (:mod:`pcgen.extract.occluders`)."""

    def __post_init__(self) -> None:
        if self.format not in FORMATS:
            raise ValueError(f"unknown format {self.format!r}; choose one of {', '.join(FORMATS)}")
        if not self.categories or any(not c.strip() for c in self.categories):
            raise ValueError(f"categories must be non-empty names, got {list(self.categories)}")
        if self.margin_m < 0 or self.ground_height_m < 0:
            raise ValueError(f"margin and ground height must be >= 0 m, got {self.margin_m} and {self.ground_height_m}")
        if self.min_frames is not None and self.min_frames < 1:
            raise ValueError(f"min_frames must be >= 1, got {self.min_frames}")
        if self.format == "kitti-object" and self.min_frames not in (None, 1):
            raise ValueError(f"kitti-object has one frame per vehicle; min_frames {self.min_frames} would skip them all")
        if self.min_points < 1:
            raise ValueError(f"min_points must be >= 1, got {self.min_points}")
        if self.sor_k < 1 or self.sor_std_ratio <= 0:
            raise ValueError(f"outlier removal needs k >= 1 and std ratio > 0, got {self.sor_k} and {self.sor_std_ratio}")
        if not 0.0 <= self.occluder_window_deg < 90.0:
            raise ValueError(f"occluder_window_deg must be in [0, 90), got {self.occluder_window_deg}")
        if self.bin_columns < 3:
            raise ValueError(f"bin_columns must be >= 3 (x y z), got {self.bin_columns}")
        prefix = self.resolved_id_prefix
        if not prefix or any(ch in prefix for ch in "/\\ "):
            raise ValueError(f"id prefix {prefix!r} must be non-empty without '/', '\\' or spaces")

    @property
    def resolved_min_frames(self) -> int:
        """:attr:`min_frames` with its default filled in."""
        if self.min_frames is not None:
            return self.min_frames
        return 3 if self.format in TRACK_FORMATS else 1

    @property
    def resolved_lidar(self) -> str:
        """:attr:`lidar` with its default filled in."""
        if self.lidar is not None:
            return self.lidar
        return "kitti" if self.format.startswith("kitti") else "unknown"

    @property
    def resolved_id_prefix(self) -> str:
        """:attr:`id_prefix` with its default filled in."""
        return self.id_prefix if self.id_prefix is not None else self.format

    def wants(self, category: str) -> bool:
        """Whether boxes of ``category`` are extracted."""
        return category.lower() in {c.lower() for c in self.categories}

    def to_dict(self) -> dict:
        """JSON-ready resolved config (defaults filled in)."""
        d = dataclasses.asdict(self)
        d.update(
            categories=list(self.categories),
            min_frames=self.resolved_min_frames,
            lidar=self.resolved_lidar,
            id_prefix=self.resolved_id_prefix,
        )
        return d
