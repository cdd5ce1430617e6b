"""OccupancyMap: a uniform log-odds voxel grid fed by depth images and LiDAR sweeps."""

from __future__ import annotations

import logging

import numpy as np

from services.perception.backends import Exclusion, GridBackend, ScanStats, make_backend
from services.perception.config import OccupancyConfig
from services.perception.grid_cells import cell_centres, hit_cells
from services.perception.sensor_frames import DepthFrame, LidarFrame
from vlpsa.types import GridLevel

logger = logging.getLogger(__name__)


def _read_only(array: np.ndarray) -> np.ndarray:
    view = array.view()
    view.flags.writeable = False
    return view


class OccupancyMap:
    """Per-cell log-odds L, probability p = 1 / (1 + exp(-L)), OctoMap's update rule.

    Each frame adds `hit_log_odds` once to every cell holding a kept return
    (returns are rounded into cells: floor((p - min_corner) / resolution)),
    and `miss_log_odds` to every other cell the frame sees through (forward
    projection, services/perception/projection.py), then clamps to
    [min_log_odds, max_log_odds]. A cell is occupied when
    L > logit(occupied_probability). Cells start at L = 0 (p = 0.5, unknown).

    Kept-free cells (task targets, `set_keep_free`) take no hits. The
    per-sensor `Exclusion` (the robot's samples at the frame's stamp) drops the
    returns the robot explains before they become hits. The arithmetic runs
    in the backend `config.backend` names.
    """

    def __init__(self, config: OccupancyConfig | None = None, backend: GridBackend | None = None) -> None:
        """`backend`: a backend built for `config` (or for the map, when config is None), e.g. a
        WarpBackend with non-default options; None: the one `config.backend` names."""
        if backend is not None:
            if config is not None and backend.config != config:
                raise ValueError("OccupancyMap: the backend was built for another OccupancyConfig")
            config = backend.config
        self._config = config if config is not None else OccupancyConfig()
        self._backend: GridBackend = backend if backend is not None else make_backend(self._config)
        self._min_corner = np.asarray(self._config.min_corner_m, dtype=float)
        self._last_stamp_s: float | None = None

    @property
    def config(self) -> OccupancyConfig:
        return self._config

    @property
    def shape(self) -> tuple[int, int, int]:
        return self._config.shape

    @property
    def log_odds(self) -> np.ndarray:
        """(nx, ny, nz) float32 log-odds, read-only."""
        return _read_only(self._backend.read()[0])

    @property
    def keep_free(self) -> np.ndarray:
        """(nx, ny, nz) bool, the cells that take no hits, read-only."""
        return _read_only(self._backend.read()[1])

    @property
    def last_stamp_s(self) -> float | None:
        """Stamp of the last integrated frame (s), None before any."""
        return self._last_stamp_s

    def clear(self) -> None:
        """Forget every observation: every cell back to L = 0 (kept-free cells stay so)."""
        self._backend.write(np.zeros(self.shape, dtype=np.float32), self.keep_free)
        self._last_stamp_s = None

    def set_keep_free(self, mask: np.ndarray) -> None:
        """Cells (nx, ny, nz) bool that take no hits from now on; those above L = 0 drop to 0 (unknown)."""
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != self.shape:
            raise ValueError(f"keep-free mask must have shape {self.shape}, got {mask.shape}")
        log_odds = self.log_odds.copy()
        log_odds[mask] = np.minimum(log_odds[mask], 0.0)
        self._backend.write(log_odds, mask)

    def cell_centres(self) -> np.ndarray:
        """(nx, ny, nz, 3) m, the world position of every cell centre."""
        return cell_centres(self._min_corner, self._config.resolution_m, self.shape)

    def integrate_depth(self, frame: DepthFrame, exclusion: Exclusion | None = None) -> ScanStats:
        """Hits from the image's valid, non-excluded pixels; misses where it sees through.

        Flying pixels (`sensor_frames.flying_pixels`, config.flying_pixel_jump_m) count as invalid
        (the backend drops them: on a GPU, on the device).
        """
        stats = self._backend.integrate_depth(frame, exclusion)
        self._after(frame.sensor, frame.stamp_s, stats)
        return stats

    def integrate_lidar(self, frame: LidarFrame, exclusion: Exclusion | None = None) -> ScanStats:
        """Hits from the sweep's valid, non-excluded beams; misses where it sees through."""
        stats = self._backend.integrate_lidar(frame, exclusion)
        self._after(frame.sensor, frame.stamp_s, stats)
        return stats

    def integrate_points(self, points_world: np.ndarray, stamp_s: float) -> ScanStats:
        """Hits only, from an unstructured cloud (N, 3) m in world; non-finite rows are counted as invalid.

        No clearing: without a beam layout nothing says what the cloud saw through.

        Raises:
            ValueError: `points_world` is not (N, 3).
        """
        points = np.asarray(points_world, dtype=float)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"points_world must have shape (N, 3), got {points.shape}")
        finite = np.all(np.isfinite(points), axis=1)
        log_odds, keep_free = (a.copy() for a in self._backend.read())
        hits, outside, in_target = hit_cells(points[finite], self._config, keep_free)
        cfg = self._config
        values = log_odds.reshape(-1)
        lo, hi = cfg.min_log_odds, cfg.max_log_odds
        values[hits] = np.clip(values[hits] + np.float32(cfg.hit_log_odds), lo, hi)
        self._backend.write(log_odds, keep_free)
        kept = int(np.count_nonzero(finite)) - outside - in_target
        stats = ScanStats(
            points=len(points),
            invalid=len(points) - int(np.count_nonzero(finite)),
            outside=outside,
            excluded_target=in_target,
            kept=kept,
            hit_voxels=len(hits),
        )
        self._after("points", stamp_s, stats)
        return stats

    def occupied(self) -> np.ndarray:
        """(nx, ny, nz) bool, L > logit(occupied_probability)."""
        return self.log_odds > self._config.occupied_log_odds

    def probabilities(self) -> np.ndarray:
        """(nx, ny, nz) float32 occupancy probabilities in (0, 1)."""
        return (1.0 / (1.0 + np.exp(-self.log_odds))).astype(np.float32)

    def probabilities_u8(self) -> np.ndarray:
        """(nx, ny, nz) uint8, round(255 * p)."""
        return np.rint(255.0 * self.probabilities()).astype(np.uint8)

    def as_grid_level(self) -> GridLevel:
        """The map as a `GridLevel` of uint8 probabilities (`probabilities_u8()`).

        `GridLevel.origin` is the centre of cell (0, 0, 0), i.e.
        `min_corner_m + resolution_m / 2`. Threshold with
        `round(255 * occupied_probability)` or use `occupied()` for the Poisson domain.
        """
        origin = self._min_corner + 0.5 * self._config.resolution_m
        return GridLevel(origin=origin, spacing_m=self._config.resolution_m, values=self.probabilities_u8())

    def _after(self, sensor: str, stamp_s: float, stats: ScanStats) -> None:
        self._last_stamp_s = float(stamp_s)
        if stats.invalid:
            logger.debug("%s at %.3f s: %d invalid returns", sensor, stamp_s, stats.invalid)
