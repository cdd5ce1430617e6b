"""The numpy backend: the reference maths of every update (the oracle of the Warp kernels)."""

from __future__ import annotations

import numpy as np

from services.perception.backends.base import Exclusion, GridBackend, ScanStats
from services.perception.config import OccupancyConfig
from services.perception.projection import back_project, camera_free, lidar_free, lidar_points
from services.perception.self_filter import camera_exclusion, lidar_exclusion
from services.perception.sensor_frames import DepthFrame, LidarFrame


def return_counts(values: np.ndarray, max_range_m: float) -> dict[str, int]:
    """points / invalid / no_return / beyond_range counts of a depth image or range image."""
    with np.errstate(invalid="ignore"):
        finite = np.isfinite(values)
        invalid = int(values.size - np.count_nonzero(finite & (values >= 0.0)))
        no_return = int(np.count_nonzero(values == 0.0))
        beyond = int(np.count_nonzero(finite & (values > max_range_m)))
    return {"points": int(values.size), "invalid": invalid, "no_return": no_return, "beyond_range": beyond}


def hit_cells(
    points_world: np.ndarray, config: OccupancyConfig, keep_free: np.ndarray
) -> tuple[np.ndarray, int, int]:
    """(distinct flat cells hit, points outside the grid, points in kept-free cells) of (P, 3) points.

    A point p lies in cell floor((p - min_corner) / resolution); cells are half-open.
    """
    shape = config.shape
    cells = np.floor((points_world - np.asarray(config.min_corner_m)) / config.resolution_m)
    inside = np.all((cells >= 0) & (cells < np.asarray(shape)), axis=1)
    flat = np.ravel_multi_index(cells[inside].astype(np.intp).T, shape)
    in_target = keep_free.reshape(-1)[flat]
    outside = int(len(points_world) - len(flat))
    return np.unique(flat[~in_target]), outside, int(np.count_nonzero(in_target))


class NumpyBackend(GridBackend):
    """Vectorised numpy on the CPU; the cell centres are cached on first use (12 bytes a cell)."""

    def __init__(self, config: OccupancyConfig) -> None:
        super().__init__(config)
        self._log_odds = np.zeros(config.shape, dtype=np.float32)
        self._keep_free = np.zeros(config.shape, dtype=bool)
        self._min_corner = np.asarray(config.min_corner_m, dtype=float)
        self._centres: np.ndarray | None = None

    def centres(self) -> np.ndarray:
        """(nx * ny * nz, 3) float32 cell centres in C order."""
        if self._centres is None:
            res = self.config.resolution_m
            axes = [self._min_corner[a] + res * (np.arange(n) + 0.5) for a, n in enumerate(self.config.shape)]
            grid = np.meshgrid(*axes, indexing="ij")
            self._centres = np.stack([g.ravel() for g in grid], axis=1).astype(np.float32)
        return self._centres

    def integrate_depth(self, frame: DepthFrame, exclusion: Exclusion | None) -> ScanStats:
        counts = return_counts(frame.depth, frame.max_range_m)
        usable = frame.valid
        if exclusion is not None and len(exclusion.samples_world):
            mask = camera_exclusion(
                frame, exclusion.samples_world, exclusion.radius_m, exclusion.range_semi_axis_m
            )
            usable = usable & ~mask
        counts["excluded_self"] = int(np.count_nonzero(frame.valid) - np.count_nonzero(usable))
        points = back_project(frame.depth, frame.K, frame.world_T_camera, usable)
        cfg = self.config
        free = camera_free(
            self.centres(),
            frame.clearing_depth,
            frame.K,
            frame.world_T_camera,
            margin_m=cfg.clear_margin_m,
            radius_m=cfg.cell_half_diagonal_m,
            max_px=cfg.max_footprint_px,
        )
        return self._apply(points, free, counts)

    def integrate_lidar(self, frame: LidarFrame, exclusion: Exclusion | None) -> ScanStats:
        counts = return_counts(frame.ranges, frame.max_range_m)
        usable = frame.valid
        if exclusion is not None and len(exclusion.samples_world):
            usable = usable & ~lidar_exclusion(frame, exclusion.samples_world, exclusion.radius_m)
        counts["excluded_self"] = int(np.count_nonzero(frame.valid) - np.count_nonzero(usable))
        points = lidar_points(frame.ranges, frame.layout, frame.world_T_sensor, usable)
        cfg = self.config
        free = lidar_free(
            self.centres(),
            frame.clearing_ranges,
            frame.layout,
            frame.world_T_sensor,
            margin_m=cfg.clear_margin_m,
            radius_m=cfg.cell_half_diagonal_m,
            max_px=cfg.max_footprint_px,
        )
        return self._apply(points, free, counts)

    def hit_cells(self, points_world: np.ndarray) -> tuple[np.ndarray, int, int]:
        """`hit_cells` of (P, 3) world points with this grid's kept-free mask."""
        return hit_cells(points_world, self.config, self._keep_free)

    def _apply(self, points: np.ndarray, free: np.ndarray, counts: dict[str, int]) -> ScanStats:
        hits, outside, in_target = self.hit_cells(points)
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
