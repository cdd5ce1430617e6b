"""The contract of an occupancy backend: it owns the grid and integrates one sensor frame into it."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from services.perception.config import OccupancyConfig
from services.perception.projection import SeeThroughTest
from services.perception.sensor_frames import DepthFrame, LidarFrame


@dataclass(frozen=True, kw_only=True)
class Exclusion:
    """What one sensor must not mark: the robot's (and held object's) samples at the frame's stamp.

    Attributes:
        samples_world: (N, 3) m.
        radius_m: r_E, the exclusion radius about each sample.
        range_semi_axis_m: a camera ellipsoid's semi-axis along the ray (>= radius_m).
        camera_rim_px: a camera also discards every return within this many pixels (Chebyshev)
            of an excluded return nearer than it: the silhouette rim (`self_filter.silhouette_rim`).
    """

    samples_world: np.ndarray
    radius_m: float
    range_semi_axis_m: float
    camera_rim_px: int = 0


@dataclass(frozen=True, kw_only=True)
class ScanStats:
    """What one frame did; every return lands in exactly one of the first seven counts.

    Attributes:
        points: pixels (beams) of the frame.
        invalid: NaN, inf or negative values.
        no_return: zeros.
        beyond_range: returns past the frame's max range.
        excluded_self: returns discarded by the self-filter (robot or held object).
        outside: kept returns outside the grid.
        excluded_target: returns in a kept-free (task target) cell.
        kept: returns integrated as hits.
        hit_voxels: distinct cells that took the hit update.
        cleared_voxels: cells that took the miss update (forward projection).
    """

    points: int
    invalid: int = 0
    no_return: int = 0
    beyond_range: int = 0
    excluded_self: int = 0
    outside: int = 0
    excluded_target: int = 0
    kept: int = 0
    hit_voxels: int = 0
    cleared_voxels: int = 0

    @property
    def dropped(self) -> int:
        """Returns that carried no surface: invalid + no_return + beyond_range."""
        return self.invalid + self.no_return + self.beyond_range


def clearing_test(config: OccupancyConfig) -> SeeThroughTest:
    """The see-through test that clears a cell of the grid `config` describes."""
    return SeeThroughTest(
        margin_m=config.clear_margin_m, radius_m=config.cell_half_diagonal_m, max_px=config.max_footprint_px
    )


class GridBackend(ABC):
    """Holds the (nx, ny, nz) float32 log-odds and the kept-free cell mask of one grid.

    `integrate_*` apply one frame (hits, then the miss update of cleared cells
    that took no hit, then the clamp) and return its counts; they never raise
    for bad values in the frame (those are counted). `integrate_depth` first
    drops the image's flying pixels (config.flying_pixel_jump_m). `read` and `write` move
    the whole state between the backend and the host (numpy arrays).
    """

    def __init__(self, config: OccupancyConfig) -> None:
        self.config = config

    @abstractmethod
    def integrate_depth(self, frame: DepthFrame, exclusion: Exclusion | None) -> ScanStats: ...

    @abstractmethod
    def integrate_lidar(self, frame: LidarFrame, exclusion: Exclusion | None) -> ScanStats: ...

    @abstractmethod
    def read(self) -> tuple[np.ndarray, np.ndarray]:
        """(log_odds (nx, ny, nz) float32, keep_free (nx, ny, nz) bool), host arrays (copies or views)."""

    @abstractmethod
    def write(self, log_odds: np.ndarray, keep_free: np.ndarray) -> None:
        """Replace the state with host arrays of the grid's shape."""
