"""Real LiDAR sweeps of vehicles from labelled scans: ``pcgen extract`` (KITTI tracking, KITTI object, generic tracks).

Each labelled vehicle becomes one instance of the sweep shard schema (``data_manifests.SWEEPS``),
one sweep per frame, in the canonical vehicle frame of the synthetic data (x heading, y left, z up,
origin the box centre, length spanning [-1, 1]), ``is_real`` true, plus its stacked, outlier-free
ground-truth cloud.

- :mod:`.config` -- :class:`ExtractConfig`, the formats and the defaults (no numpy).
- :mod:`.kitti` -- KITTI calibration, object and tracking labels, Velodyne scans, label boxes.
- :mod:`.tracks` -- the generic format's box and pose tables.
- :mod:`.clouds` -- point cloud files (.bin, .npy, .pcd, .ply).
- :mod:`.geometry` -- rigid transforms between sensor and box frames.
- :mod:`.crop` -- box crop, ground removal, canonical frame and sensor pose.
- :mod:`.outliers` -- statistical outlier removal.
- :mod:`.items`, :mod:`.plan` -- the per-vehicle work items and the planner that reads the labels.
- :mod:`.sweeps`, :mod:`.job` -- the rows of a vehicle and the batch job.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from data_manifests.lazy import resolve_lazy

# The names are re-exported lazily (PEP 562): ``pcgen.extract.config`` (the command line reads its
# defaults at start-up) loads no numpy; the extraction's modules load with the first name that needs them.
_EXPORTS: dict[str, tuple[str, ...]] = {
    "clouds": ("CLOUD_SUFFIXES", "PointCloud", "read_point_cloud"),
    "config": ("FORMATS", "TRACK_FORMATS", "ExtractConfig"),
    "crop": ("BoxCrop", "SensorPose", "canonical_sensor_pose", "crop_box", "points_in_box"),
    "items": ("ExtractError", "FrameBox", "LayoutError", "TrackItem"),
    "job": ("GROUND_TRUTH_DIR", "WORLD_POSES_DIR", "ExtractSummary", "extract_dataset", "extract_track"),
    "kitti": (
        "KittiBox", "KittiCalibration", "LabelProblem", "OBJECT_FIELDS", "ObjectLabel", "TRACKING_FIELDS", "TrackingLabel",
        "box_corners_rect", "read_calibration", "read_object_labels", "read_tracking_labels", "read_velodyne",
        "rect_from_box",
    ),
    "outliers": ("outlier_mask", "outlier_mask_reference", "remove_outliers"),
    "plan": ("ExtractPlan", "plan_extraction"),
    "tracks": ("BOX_COLUMNS", "POSE_COLUMNS", "read_boxes", "read_poses"),
}
_MODULE_OF = {name: module for module, names in _EXPORTS.items() for name in names}

# The modules re-exported in part name their names here; a module re-exported whole adds its own __all__.
_OWN_ALL = [
    "FORMATS",
    "TRACK_FORMATS",
    "ExtractConfig",
    "ExtractPlan",
    "plan_extraction",
    "extract_dataset",
    "extract_track",
    "ExtractSummary",
    "GROUND_TRUTH_DIR",
    "WORLD_POSES_DIR",
    "ExtractError",
    "LayoutError",
    "FrameBox",
    "TrackItem",
    "BOX_COLUMNS",
    "POSE_COLUMNS",
    "read_boxes",
    "read_poses",
    "CLOUD_SUFFIXES",
    "PointCloud",
    "read_point_cloud",
    "outlier_mask",
    "outlier_mask_reference",
    "remove_outliers",
]
_WHOLE = ("crop", "kitti")


def __getattr__(name: str) -> Any:
    return resolve_lazy(__name__, name, _MODULE_OF, globals(), _OWN_ALL, _WHOLE)


def __dir__() -> list[str]:
    return sorted({*globals(), *_MODULE_OF, *_EXPORTS})


if TYPE_CHECKING:  # what type checkers and IDEs see; at run time __getattr__ imports on first use
    from pcgen.extract import crop, kitti
    from pcgen.extract.clouds import CLOUD_SUFFIXES, PointCloud, read_point_cloud
    from pcgen.extract.config import FORMATS, TRACK_FORMATS, ExtractConfig
    from pcgen.extract.crop import BoxCrop, SensorPose, canonical_sensor_pose, crop_box, points_in_box
    from pcgen.extract.items import ExtractError, FrameBox, LayoutError, TrackItem
    from pcgen.extract.job import GROUND_TRUTH_DIR, WORLD_POSES_DIR, ExtractSummary, extract_dataset, extract_track
    from pcgen.extract.kitti import (
        OBJECT_FIELDS, TRACKING_FIELDS, KittiBox, KittiCalibration, LabelProblem, ObjectLabel, TrackingLabel,
        box_corners_rect, read_calibration, read_object_labels, read_tracking_labels, read_velodyne, rect_from_box,
    )
    from pcgen.extract.outliers import outlier_mask, outlier_mask_reference, remove_outliers
    from pcgen.extract.plan import ExtractPlan, plan_extraction
    from pcgen.extract.tracks import BOX_COLUMNS, POSE_COLUMNS, read_boxes, read_poses
