"""The numpy backend: the reference maths of every update (the oracle of the Warp kernels)."""

from __future__ import annotations

import numpy as np

from services.perception.backends.base import Exclusion, GridBackend, ScanStats, clearing_test
from services.perception.config import OccupancyConfig
from services.perception.grid_cells import cell_centres, hit_cells
from services.perception.projection import return_points, sees_through
from services.perception.self_filter import camera_exclusion, lidar_exclusion, silhouette_rim
from services.perception.sensor_frames import DepthFrame, LidarFrame, drop_flying_pixels


def return_counts(values: np.ndarray, max_range_m: float) -> dict[str, int]:
    """points / invalid / no_return / beyond_range counts of a depth image or range image."""
    with np.errstate(invalid="ignore"):
        finite = np.isfinite(values)
        invalid = int(values.size - np.count_nonzero(finite & (values >= 0.0)))
        no_return = int(np.count_nonzero(values == 0.0))
        beyond = int(np.count_nonzero(finite & (values > max_range_m)))
    return {"points": int(values.size), "invalid": invalid, "no_return": no_return, "beyond_range": beyond}


class NumpyBackend(GridBackend):
    """Vectorised numpy on the CPU; the cell centres are cached on first use (12 bytes a cell)."""

    def __init__(self, config: OccupancyConfig) -> None:
        super().__init__(config)
        self._log_odds = np.zeros(config.shape, dtype=np.float32)
        self._keep_free = np.zeros(config.shape, dtype=bool)
        self._test = clearing_test(config)
        self._centres: np.ndarray | None = None

    def centres(self) -> np.ndarray:
        """(nx * ny * nz, 3) float32 cell centres in C order."""
        if self._centres is None:
            cfg = self.config
            centres = cell_centres(np.asarray(cfg.min_corner_m), cfg.resolution_m, cfg.shape)
            self._centres = centres.reshape(-1, 3).astype(np.float32)
        return self._centres

    def integrate_depth(self, frame: DepthFrame, exclusion: Exclusion | None) -> ScanStats:
        frame = drop_flying_pixels(frame, self.config.flying_pixel_jump_m)
        excluded = None
        if exclusion is not None and len(exclusion.samples_world):
            excluded = camera_exclusion(
                frame, exclusion.samples_world, exclusion.radius_m, exclusion.range_semi_axis_m
            )
            excluded |= silhouette_rim(frame.depth, frame.valid, excluded, exclusion.camera_rim_px)
        return self._integrate(frame, excluded)

    def integrate_lidar(self, frame: LidarFrame, exclusion: Exclusion | None) -> ScanStats:
        excluded = None
        if exclusion is not None and len(exclusion.samples_world):
            excluded = lidar_exclusion(frame, exclusion.samples_world, exclusion.radius_m)
        return self._integrate(frame, excluded)

    def _integrate(self, frame: DepthFrame | LidarFrame, excluded: np.ndarray | None) -> ScanStats:
        """Hits from the valid returns outside `excluded` (rows, columns) bool, then the miss update."""
        counts = return_counts(frame.returns, frame.max_range_m)
        usable = frame.valid if excluded is None else frame.valid & ~excluded
        counts["excluded_self"] = int(np.count_nonzero(frame.valid) - np.count_nonzero(usable))
        points = return_points(frame, usable)
        free = sees_through(self.centres(), frame, self._test)
        hits, outside, in_target = hit_cells(points, self.config, self._keep_free)
        cfg = self.config
        values = self._log_odds.reshape(-1)  # a view: the grid is C-contiguous
        free[hits] = False
        lo, hi = np.float32(cfg.min_log_odds), np.float32(cfg.max_log_odds)
        values[free] = np.clip(values[free] + np.float32(cfg.miss_log_odds), lo, hi)
        values[hits] = np.clip(values[hits] + np.float32(cfg.hit_log_odds), lo, hi)
        return ScanStats(
            **counts,
            outside=outside,
            excluded_target=in_target,
            kept=len(points) - outside - in_target,
            hit_voxels=len(hits),
            cleared_voxels=int(np.count_nonzero(free)),
        )

    def read(self) -> tuple[np.ndarray, np.ndarray]:
        return self._log_odds, self._keep_free

    def write(self, log_odds: np.ndarray, keep_free: np.ndarray) -> None:
        self._log_odds[...] = log_odds
        self._keep_free[...] = keep_free
