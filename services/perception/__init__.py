"""The perception service core: sensor frames -> a self-filtered log-odds occupancy grid."""

from services.perception.backends import Exclusion, ScanStats
from services.perception.config import (
    HeldObjectConfig,
    OccupancyConfig,
    PerceptionNodeConfig,
    SelfFilterConfig,
    TargetClearingConfig,
)
from services.perception.live_map import FrameReport, LiveMap
from services.perception.occupancy import OccupancyMap
from services.perception.sensor_frames import DepthFrame, LidarFrame, LidarLayout

__all__ = [
    "DepthFrame",
    "Exclusion",
    "FrameReport",
    "HeldObjectConfig",
    "LidarFrame",
    "LidarLayout",
    "LiveMap",
    "OccupancyConfig",
    "OccupancyMap",
    "PerceptionNodeConfig",
    "ScanStats",
    "SelfFilterConfig",
    "TargetClearingConfig",
]
