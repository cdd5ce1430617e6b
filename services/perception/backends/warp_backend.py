"""The Warp backend: the grid lives on a Warp device ("cpu" or "cuda"); perception/kernels update it."""

from __future__ import annotations

import numpy as np
import warp as wp

from services.perception.backends.base import Exclusion, GridBackend, ScanStats, clearing_test
from services.perception.config import OccupancyConfig
from services.perception.kernels.grid import N_STATS, DeviceGrid
from services.perception.kernels.projection import Lidar, Pinhole, Rigid, SeeThrough
from services.perception.kernels.self_filter import exclude_returns
from services.perception.kernels.update import mark_hits, update_cells
from services.perception.projection import inverse_transform, wrapped_columns
from services.perception.sensor_frames import DepthFrame, LidarFrame, LidarLayout

_STAT_NAMES = (
    "invalid",
    "no_return",
    "beyond_range",
    "excluded_self",
    "outside",
    "excluded_target",
    "kept",
    "hit_voxels",
    "cleared_voxels",
)


def _vec3(v: np.ndarray) -> wp.vec3:
    return wp.vec3(*np.asarray(v, dtype=np.float32).tolist())


def _rigid(R: np.ndarray, t: np.ndarray) -> Rigid:
    """x' = R x + t as float32."""
    T = Rigid()
    T.rot = wp.mat33(*np.asarray(R, dtype=np.float32).ravel().tolist())
    T.trans = _vec3(t)
    return T


def _pinhole(K: np.ndarray) -> Pinhole:
    camera = Pinhole()
    camera.fx, camera.fy, camera.cx, camera.cy = (float(v) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    return camera


def _device_grid(config: OccupancyConfig, device: wp.Device) -> DeviceGrid:
    """An empty grid of `config` on `device` (log-odds 0, nothing kept free)."""
    grid = DeviceGrid()
    grid.min_corner, grid.res = _vec3(np.asarray(config.min_corner_m)), float(config.resolution_m)
    grid.nx, grid.ny, grid.nz = config.shape
    n = int(np.prod(config.shape))
    grid.log_odds = wp.zeros(n, dtype=wp.float32, device=device)
    grid.keep_free = wp.zeros(n, dtype=wp.uint8, device=device)
    grid.hit = wp.zeros(n, dtype=wp.uint8, device=device)
    grid.stats = wp.zeros(N_STATS, dtype=wp.int32, device=device)
    grid.hit_delta, grid.miss_delta = float(config.hit_log_odds), float(config.miss_log_odds)
    grid.lo, grid.hi = float(config.min_log_odds), float(config.max_log_odds)
    return grid


class WarpBackend(GridBackend):
    """Kernels of services/perception/kernels on `config.device`.

    Per frame: upload the image (and the samples), three launches, one
    read-back of the counters (the only synchronisation).
    """

    def __init__(self, config: OccupancyConfig) -> None:
        super().__init__(config)
        wp.config.quiet = True  # no banner, no per-module load lines
        wp.init()
        self.device = wp.get_device(config.device)
        self._grid = _device_grid(config, self.device)
        test = clearing_test(config)
        self._test = SeeThrough()
        self._test.margin, self._test.radius, self._test.max_px = test.margin_m, test.radius_m, test.max_px
        self._lidars: dict[tuple[int, int, float, float], Lidar] = {}

    def _array(self, values: np.ndarray, dtype: object) -> wp.array:
        return wp.array(np.ascontiguousarray(values), dtype=dtype, device=self.device)

    def _lidar(self, layout: LidarLayout) -> Lidar:
        """The layout as a Lidar struct (its beam directions uploaded once per layout)."""
        key = (layout.n_elevation, layout.n_azimuth, layout.min_elevation_rad, layout.max_elevation_rad)
        if key not in self._lidars:
            lidar = Lidar()
            lidar.n_el, lidar.n_az = layout.shape
            lidar.el0 = float(layout.min_elevation_rad)
            lidar.d_el, lidar.d_az = float(layout.elevation_step_rad), float(layout.azimuth_step_rad)
            lidar.directions = self._array(layout.directions.astype(np.float32), wp.vec3)
            self._lidars[key] = lidar
        return self._lidars[key]

    def _samples(self, exclusion: Exclusion | None) -> wp.array | None:
        if exclusion is None or len(exclusion.samples_world) == 0:
            return None
        return self._array(np.asarray(exclusion.samples_world, dtype=np.float32), wp.vec3)

    def _launch(self, kernel: wp.Kernel, dim: int | tuple[int, ...], *inputs: object) -> None:
        wp.launch(kernel, dim=dim, inputs=list(inputs), device=self.device)

    def integrate_depth(self, frame: DepthFrame, exclusion: Exclusion | None) -> ScanStats:
        return self._integrate(frame, frame.world_T_camera, _pinhole(frame.K), frame.clearing, exclusion)

    def integrate_lidar(self, frame: LidarFrame, exclusion: Exclusion | None) -> ScanStats:
        pad = min(self.config.max_footprint_px, frame.layout.n_azimuth)
        clearing = wrapped_columns(frame.clearing, pad)
        return self._integrate(frame, frame.world_T_sensor, self._lidar(frame.layout), clearing, exclusion)

    def _integrate(
        self,
        frame: DepthFrame | LidarFrame,
        world_T_sensor: np.ndarray,
        sensor: Pinhole | Lidar,
        clearing: np.ndarray,
        exclusion: Exclusion | None,
    ) -> ScanStats:
        """The exclusion, the hits, then the cell update of one frame; `clearing` is what the update reads."""
        returns = self._array(frame.returns, wp.float32)
        excluded = wp.zeros(returns.shape, dtype=wp.uint8, device=self.device)
        max_range = float(frame.max_range_m)
        to_sensor = _rigid(*inverse_transform(world_T_sensor))
        samples = self._samples(exclusion)
        if samples is not None and exclusion is not None:
            radius, range_axis = float(exclusion.radius_m), float(exclusion.range_semi_axis_m)
            args = (to_sensor, returns, max_range, sensor, radius, range_axis, excluded)
            self._launch(exclude_returns, len(samples), samples, *args)
        self._grid.stats.zero_()
        to_world = _rigid(world_T_sensor[:3, :3], world_T_sensor[:3, 3])
        self._launch(mark_hits, returns.shape, returns, excluded, sensor, max_range, to_world, self._grid)
        update = (self._array(clearing, wp.float32), sensor, to_sensor, self._test, self._grid)
        self._launch(update_cells, self._grid.log_odds.size, *update)
        counts = dict(zip(_STAT_NAMES, self._grid.stats.numpy().tolist(), strict=True))
        return ScanStats(points=returns.size, **counts)

    def read(self) -> tuple[np.ndarray, np.ndarray]:
        shape, grid = self.config.shape, self._grid
        return grid.log_odds.numpy().reshape(shape), grid.keep_free.numpy().reshape(shape).astype(bool)

    def write(self, log_odds: np.ndarray, keep_free: np.ndarray) -> None:
        self._grid.log_odds.assign(np.ascontiguousarray(log_odds, dtype=np.float32).ravel())
        self._grid.keep_free.assign(np.ascontiguousarray(keep_free, dtype=np.uint8).ravel())
