"""LiDAR sensor models: presets and custom sensor files."""

from pcgen.lidar.sensors import (
    PRESET_NAMES,
    DropModel,
    LidarConfig,
    SensorConfigError,
    lidar_from_dict,
    list_presets,
    load_preset,
    load_sensor_file,
    resolve_lidar,
)

__all__ = [
    "PRESET_NAMES",
    "DropModel",
    "LidarConfig",
    "SensorConfigError",
    "lidar_from_dict",
    "list_presets",
    "load_preset",
    "load_sensor_file",
    "resolve_lidar",
]
