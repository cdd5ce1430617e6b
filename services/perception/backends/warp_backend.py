"""The Warp backend: the grid lives on a Warp device ("cpu" or "cuda") and kernels.py updates it."""

from __future__ import annotations

import numpy as np
import warp as wp

from services.perception import kernels
from services.perception.backends.base import Exclusion, GridBackend, ScanStats
from services.perception.config import OccupancyConfig
from services.perception.projection import inverse_transform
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


def _mat33(R: np.ndarray) -> wp.mat33:
    return wp.mat33(*np.asarray(R, dtype=np.float32).ravel().tolist())


def _vec3(v: np.ndarray) -> wp.vec3:
    return wp.vec3(*np.asarray(v, dtype=np.float32).tolist())


class WarpBackend(GridBackend):
    """Kernels of services/perception/kernels.py on `config.device`.

    Per frame: upload the image (and the samples), three launches, one
    read-back of the counters (the only synchronisation).
    """

    def __init__(self, config: OccupancyConfig) -> None:
        super().__init__(config)
        wp.config.quiet = True  # no banner, no per-module load lines
        wp.init()
        self.device = wp.get_device(config.device)
        n = int(np.prod(config.shape))
        self._log_odds = wp.zeros(n, dtype=wp.float32, device=self.device)
        self._keep_free = wp.zeros(n, dtype=wp.uint8, device=self.device)
        self._hit = wp.zeros(n, dtype=wp.uint8, device=self.device)
        self._stats = wp.zeros(kernels.N_STATS, dtype=wp.int32, device=self.device)
        self._directions: dict[tuple[int, int, float, float], wp.array] = {}
        self._grid_args = (_vec3(np.asarray(config.min_corner_m)), float(config.resolution_m))

    def _array(self, values: np.ndarray, dtype: object) -> wp.array:
        return wp.array(np.ascontiguousarray(values), dtype=dtype, device=self.device)

    def _layout_directions(self, layout: LidarLayout) -> wp.array:
        key = (layout.n_elevation, layout.n_azimuth, layout.min_elevation_rad, layout.max_elevation_rad)
        if key not in self._directions:
            dirs = layout.directions.astype(np.float32)
            self._directions[key] = self._array(dirs, wp.vec3)
        return self._directions[key]

    def _samples(self, exclusion: Exclusion | None) -> wp.array | None:
        if exclusion is None or len(exclusion.samples_world) == 0:
            return None
        return self._array(np.asarray(exclusion.samples_world, dtype=np.float32), wp.vec3)

    def _update_constants(self) -> tuple[float, float, float, float, wp.array]:
        cfg = self.config
        return (
            float(cfg.hit_log_odds),
            float(cfg.miss_log_odds),
            float(cfg.min_log_odds),
            float(cfg.max_log_odds),
            self._stats,
        )

    def integrate_depth(self, frame: DepthFrame, exclusion: Exclusion | None) -> ScanStats:
        cfg, (nx, ny, nz) = self.config, self.config.shape
        fx, fy, cx, cy = (float(v) for v in (frame.K[0, 0], frame.K[1, 1], frame.K[0, 2], frame.K[1, 2]))
        depth = self._array(frame.depth, wp.float32)
        excluded = wp.zeros(frame.shape, dtype=wp.uint8, device=self.device)
        R_cw, t_cw = inverse_transform(frame.world_T_camera)
        samples = self._samples(exclusion)
        if samples is not None and exclusion is not None:
            wp.launch(
                kernels.camera_exclusion,
                dim=len(samples),
                inputs=[
                    samples,
                    _mat33(R_cw),
                    _vec3(t_cw),
                    depth,
                    float(frame.max_range_m),
                    fx,
                    fy,
                    cx,
                    cy,
                    float(exclusion.radius_m),
                    float(exclusion.range_semi_axis_m),
                    excluded,
                ],
                device=self.device,
            )
        self._stats.zero_()
        T = frame.world_T_camera
        wp.launch(
            kernels.depth_hits,
            dim=frame.shape,
            inputs=[
                depth,
                excluded,
                fx,
                fy,
                cx,
                cy,
                float(frame.max_range_m),
                _mat33(T[:3, :3]),
                _vec3(T[:3, 3]),
                *self._grid_args,
                nx,
                ny,
                nz,
                self._keep_free,
                self._hit,
                self._stats,
            ],
            device=self.device,
        )
        wp.launch(
            kernels.camera_update,
            dim=nx * ny * nz,
            inputs=[
                self._log_odds,
                self._hit,
                self._array(frame.clearing_depth, wp.float32),
                _mat33(R_cw),
                _vec3(t_cw),
                fx,
                fy,
                cx,
                cy,
                *self._grid_args,
                ny,
                nz,
                float(cfg.clear_margin_m),
                float(cfg.cell_half_diagonal_m),
                int(cfg.max_footprint_px),
                *self._update_constants(),
            ],
            device=self.device,
        )
        return self._read_stats(frame.depth.size)

    def integrate_lidar(self, frame: LidarFrame, exclusion: Exclusion | None) -> ScanStats:
        cfg, (nx, ny, nz) = self.config, self.config.shape
        layout = frame.layout
        ranges = self._array(frame.ranges, wp.float32)
        directions = self._layout_directions(layout)
        excluded = wp.zeros(layout.shape, dtype=wp.uint8, device=self.device)
        R_sw, t_sw = inverse_transform(frame.world_T_sensor)
        el0, d_el, d_az = (
            float(layout.min_elevation_rad),
            float(layout.elevation_step_rad),
            float(layout.azimuth_step_rad),
        )
        samples = self._samples(exclusion)
        if samples is not None and exclusion is not None:
            wp.launch(
                kernels.lidar_exclusion,
                dim=len(samples),
                inputs=[
                    samples,
                    _mat33(R_sw),
                    _vec3(t_sw),
                    ranges,
                    directions,
                    float(frame.max_range_m),
                    el0,
                    d_el,
                    d_az,
                    float(exclusion.radius_m),
                    excluded,
                ],
                device=self.device,
            )
        self._stats.zero_()
        T = frame.world_T_sensor
        wp.launch(
            kernels.lidar_hits,
            dim=layout.shape,
            inputs=[
                ranges,
                excluded,
                directions,
                float(frame.max_range_m),
                _mat33(T[:3, :3]),
                _vec3(T[:3, 3]),
                *self._grid_args,
                nx,
                ny,
                nz,
                self._keep_free,
                self._hit,
                self._stats,
            ],
            device=self.device,
        )
        pad = min(cfg.max_footprint_px, layout.n_azimuth)
        clearing = frame.clearing_ranges
        extended = np.concatenate([clearing, clearing[:, :pad]], axis=1)
        wp.launch(
            kernels.lidar_update,
            dim=nx * ny * nz,
            inputs=[
                self._log_odds,
                self._hit,
                self._array(extended, wp.float32),
                int(layout.n_azimuth),
                el0,
                d_el,
                d_az,
                _mat33(R_sw),
                _vec3(t_sw),
                *self._grid_args,
                ny,
                nz,
                float(cfg.clear_margin_m),
                float(cfg.cell_half_diagonal_m),
                int(cfg.max_footprint_px),
                *self._update_constants(),
            ],
            device=self.device,
        )
        return self._read_stats(frame.ranges.size)

    def _read_stats(self, points: int) -> ScanStats:
        counts = self._stats.numpy()
        return ScanStats(points=points, **{name: int(v) for name, v in zip(_STAT_NAMES, counts, strict=True)})

    def read(self) -> tuple[np.ndarray, np.ndarray]:
        shape = self.config.shape
        return self._log_odds.numpy().reshape(shape), self._keep_free.numpy().reshape(shape).astype(bool)

    def write(self, log_odds: np.ndarray, keep_free: np.ndarray) -> None:
        self._log_odds.assign(np.ascontiguousarray(log_odds, dtype=np.float32).ravel())
        self._keep_free.assign(np.ascontiguousarray(keep_free, dtype=np.uint8).ravel())
