"""The Warp backend: the grid lives on a Warp device ("cpu" or "cuda"); perception/kernels update it."""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor, wait
from functools import partial
from typing import Any

import numpy as np
import warp as wp

from services.perception.backends.base import Exclusion, GridBackend, ScanStats, clearing_test
from services.perception.backends.block_culling import (
    ANGLE_SLACK_RAD,
    BLOCK_ALL,
    BLOCK_TEST,
    DEPTH_SLACK_M,
    FINE,
    MIN_BLOCK_DEPTH_M,
    SQUARE_LEVELS,
    TILE,
    Boxes,
    GridBlocks,
    TileBounds,
    frame_tiles,
    square_minima,
    update_clearing,
)
from services.perception.backends.fixed_sensors import FixedSensors
from services.perception.backends.shared_work import Phase, even_chunks, run_phases
from services.perception.config import OccupancyConfig
from services.perception.kernels.culling import BLOCK_SKIP, CullFrame, TileTables, classify_blocks
from services.perception.kernels.depth_image import prepare_depth, tile_bounds
from services.perception.kernels.footprints import Footprints
from services.perception.kernels.grid import BLOCK_CELLS, BLOCK_EDGE, N_STATS, DeviceGrid
from services.perception.kernels.projection import Lidar, Pinhole, Rigid, SeeThrough
from services.perception.kernels.self_filter import exclude_returns, mark_silhouette_rim
from services.perception.kernels.update import apply_hits, mark_hits, update_blocks, update_cells
from services.perception.projection import inverse_transform
from services.perception.sensor_frames import DepthFrame, LidarFrame, LidarLayout, drop_flying_pixels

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


ROW_CHUNKS = 8
"""With two threads, an image's row launches (rim, hits, apply) in this many chunks they share."""
UPDATE_CHUNKS = 8
"""... and the culled update's blocks in this many chunks of about equal work."""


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
    grid.hit = wp.zeros(n, dtype=wp.int32, device=device)
    grid.stats = wp.zeros(N_STATS, dtype=wp.int32, device=device)
    grid.hit_delta, grid.miss_delta = float(config.hit_log_odds), float(config.miss_log_odds)
    grid.lo, grid.hi = float(config.min_log_odds), float(config.max_log_odds)
    return grid


def _chunks(modes: np.ndarray, n: int) -> list[tuple[int, int]]:
    """(start, stop) of up to n runs of a block list of about equal work (a tested block costs some
    all-free ones)."""
    work = np.cumsum(np.where(modes == BLOCK_ALL, 1, 6))
    cuts = np.searchsorted(work, work[-1] * np.arange(1, n) / n) + 1
    edges = np.unique(np.concatenate([[0], np.minimum(cuts, len(modes)), [len(modes)]]))
    return [(int(a), int(b)) for a, b in itertools.pairwise(edges)]


def _sharing(grid: DeviceGrid) -> DeviceGrid:
    """A DeviceGrid on the same cells as `grid` with counters of its own."""
    other = DeviceGrid()
    for name in ("min_corner", "res", "nx", "ny", "nz", "log_odds", "keep_free", "hit"):
        setattr(other, name, getattr(grid, name))
    for name in ("hit_delta", "miss_delta", "lo", "hi"):
        setattr(other, name, getattr(grid, name))
    other.stats = wp.zeros_like(grid.stats)
    return other


class WarpBackend(GridBackend):
    """Kernels of services/perception/kernels on `config.device`.

    Per frame: upload the image (and the samples), the exclusion and hit
    launches, the update, one read-back of the counters (the only
    synchronisation). The update is culled (`update_blocks` over the blocks
    backends/block_culling.py lists, classed by the `classify_blocks` kernel,
    then `apply_hits`) unless `culling` is False (`update_cells` over the
    whole grid); both give the same grid.

    Warp runs a CPU launch on one thread (and lets go of the GIL), so on the
    CPU a second thread (`cpu_threads` = 2) lists the blocks while the first
    runs the exclusion (then both take the exclusion's chunks left); the two
    share the rows of the rim, hit and apply launches and take
    the update's chunks of blocks in turn (disjoint cells or order-free
    writes, counters of their own): the grid is the same.
    """

    def __init__(
        self,
        config: OccupancyConfig,
        *,
        culling: bool | None = None,
        cpu_threads: int = 2,
        threads_per_sample: int | None = None,
        device_images: bool | None = None,
        fixed_sensors: bool | None = None,
    ) -> None:
        """culling: None culls on the CPU only (on a GPU the whole-grid update is not host-bound).

        threads_per_sample: threads that share one sample's exclusion window; None: 1 on the CPU,
        32 on a GPU. device_images: a depth image's flying pixels, clearing image and tile bounds
        computed on the device (kernels/depth_image.py) rather than on the host; None: on a GPU
        without culling (the culled update plans on the host, which needs them there).

        fixed_sensors: the culled update reads each cell's footprint in a LiDAR that has not moved
        from a table built once (backends/fixed_sensors.py; 16 bytes a cell a LiDAR) rather than
        computing it (its angles: on this CPU 14 ms of CPU an update instead of 21); None: with
        culling on the CPU. Cameras compute theirs (their test is cheaper than reading a table).
        The grid is the same either way.
        """
        super().__init__(config)
        wp.config.quiet = True  # no banner, no per-module load lines
        wp.init()
        self.device = wp.get_device(config.device)
        self.culling = self.device.is_cpu if culling is None else culling
        if device_images is None:
            device_images = not self.device.is_cpu and not self.culling
        if device_images and self.culling:
            raise ValueError("device_images needs the whole-grid update (culling=False)")
        self._device_images = bool(device_images)
        if threads_per_sample is None:
            threads_per_sample = 1 if self.device.is_cpu else 32
        if threads_per_sample < 1:
            raise ValueError(f"threads_per_sample must be >= 1, got {threads_per_sample}")
        self._threads_per_sample = int(threads_per_sample)
        # Warp runs a CPU launch's threads one after another: fewer, longer threads cost less there.
        self._cells_per_thread = BLOCK_CELLS if self.device.is_cpu else 1
        self._grid = _device_grid(config, self.device)
        if fixed_sensors is None:
            fixed_sensors = self.culling and self.device.is_cpu
        self._fixed = FixedSensors(self._grid, self.device) if fixed_sensors and self.culling else None
        threads = cpu_threads if self.device.is_cpu and self.culling else 1
        self._pool = ThreadPoolExecutor(max_workers=1) if threads > 1 else None
        self._side_grid = _sharing(self._grid) if self._pool is not None else None
        self._clearing_test = clearing_test(config)
        test = self._clearing_test
        self._test = SeeThrough()
        self._test.margin, self._test.radius, self._test.max_px = test.margin_m, test.radius_m, test.max_px
        self._lidars: dict[tuple[int, int, float, float], Lidar] = {}
        if FINE != BLOCK_EDGE:
            raise RuntimeError(f"block_culling.FINE ({FINE}) != kernels.grid.BLOCK_EDGE ({BLOCK_EDGE})")
        self._blocks = GridBlocks(config)
        # The blocks' box centres on the device, and every coarse block listed, for `classify_blocks`.
        self._boxes = {
            id(boxes): self._array(boxes.centre, wp.vec3d)
            for boxes in (self._blocks.coarse, self._blocks.fine)
        }
        self._all_coarse = self._array(np.arange(len(self._blocks.coarse.centre), dtype=np.int32), wp.int32)
        self._scratch: dict[tuple[int, int], tuple[wp.array, wp.array, wp.array]] = {}
        self._depth_scratch: dict[tuple[int, int], tuple[wp.array, wp.array, wp.array]] = {}
        self._squares: dict[tuple[int, int], np.ndarray] = {}  # square-minimum tables, one per image shape

    def _array(self, values: np.ndarray, dtype: object) -> wp.array:
        return wp.array(np.ascontiguousarray(values), dtype=dtype, device=self.device)

    def _buffers(self, returns: np.ndarray, upload: bool = True) -> tuple[wp.array, wp.array, wp.array]:
        """(returns, excluded, cells) device images of this shape, reused from frame to frame.

        upload: False leaves the device's returns image to the caller (`_prepare_depth`)."""
        shape = returns.shape
        if shape not in self._scratch:
            self._scratch[shape] = (
                wp.empty(shape, dtype=wp.float32, device=self.device),
                wp.empty(shape, dtype=wp.uint8, device=self.device),
                wp.empty(shape, dtype=wp.int32, device=self.device),
            )
        device_returns, excluded, cells = self._scratch[shape]
        if upload and self.device.is_cpu:  # the frame's own image, no copy (it outlives the launches)
            device_returns = self._host_array(np.asarray(returns, dtype=np.float32), wp.float32)
        elif upload:
            device_returns.assign(np.ascontiguousarray(returns, dtype=np.float32))
        excluded.zero_()
        return device_returns, excluded, cells

    def _prepare_depth(self, frame: DepthFrame, returns: wp.array) -> tuple[wp.array, wp.array]:
        """The depth image uploaded raw and prepared on the device: `returns` (flying pixels NaN)
        written; (clearing image, tile bounds (2, th, tw)) returned, device arrays reused per shape."""
        shape = frame.depth.shape
        if shape not in self._depth_scratch:
            tiles = (-(-shape[0] // TILE), -(-shape[1] // TILE))
            self._depth_scratch[shape] = (
                wp.empty(shape, dtype=wp.float32, device=self.device),
                wp.empty(shape, dtype=wp.float32, device=self.device),
                wp.empty((2, *tiles), dtype=wp.float32, device=self.device),
            )
        raw, clearing, bounds = self._depth_scratch[shape]
        raw.assign(np.ascontiguousarray(frame.depth, dtype=np.float32))
        jump = float(self.config.flying_pixel_jump_m)
        self._launch(prepare_depth, shape, raw, jump, float(frame.max_range_m), returns, clearing)
        self._launch(tile_bounds, bounds.shape[1:], clearing, TILE, bounds)
        return clearing, bounds

    def _lidar(self, layout: LidarLayout) -> Lidar:
        """The layout as a Lidar struct (its beam directions uploaded once per layout)."""
        key = (layout.n_elevation, layout.n_azimuth, layout.min_elevation_rad, layout.max_elevation_rad)
        if key not in self._lidars:
            lidar = Lidar()
            lidar.n_el, lidar.n_az = layout.shape
            lidar.el0 = float(layout.min_elevation_rad)
            lidar.d_el, lidar.d_az = float(layout.elevation_step_rad), float(layout.azimuth_step_rad)
            lidar.directions = self._array(layout.directions.astype(np.float32), wp.vec3)
            # Below centre_range a cone holds the beam nearest its axis (kernels.projection.Lidar).
            step = 0.52 * max(layout.elevation_step_rad, layout.azimuth_step_rad)
            lidar.centre_range = float(self._test.radius / math.sin(step)) if step < 0.5 * math.pi else 0.0
            self._lidars[key] = lidar
        return self._lidars[key]

    def _samples(self, exclusion: Exclusion | None) -> wp.array | None:
        if exclusion is None or len(exclusion.samples_world) == 0:
            return None
        return self._array(np.asarray(exclusion.samples_world, dtype=np.float32), wp.vec3)

    def _launch(self, kernel: wp.Kernel, dim: int | tuple[int, ...], *inputs: object) -> None:
        wp.launch(kernel, dim=dim, inputs=list(inputs), device=self.device)

    def _launch_for(self, launch: tuple[Any, ...], grid: DeviceGrid) -> None:
        """A launch (kernel, dim, inputs...) that uses no grid, as a task of a phase."""
        self._launch(*launch)

    def _by_rows(
        self,
        kernel: wp.Kernel,
        inputs: Callable[[DeviceGrid, int, int], tuple[Any, ...]],
        columns: int,
        first_row: int,
        rows: int,
        grid: DeviceGrid,
    ) -> None:
        """`kernel` over rows first_row .. first_row + rows - 1 of an image of `columns` columns, its
        inputs(grid, first row, columns a thread): all the columns a thread on the CPU, one on a GPU."""
        per_thread = columns if self.device.is_cpu else 1
        self._launch(kernel, (rows, -(-columns // per_thread)), *inputs(grid, first_row, per_thread))

    def integrate_depth(self, frame: DepthFrame, exclusion: Exclusion | None) -> ScanStats:
        if not self._device_images:
            frame = drop_flying_pixels(frame, self.config.flying_pixel_jump_m)
        return self._integrate(frame, frame.world_T_camera, _pinhole(frame.K), exclusion)

    def integrate_lidar(self, frame: LidarFrame, exclusion: Exclusion | None) -> ScanStats:
        return self._integrate(frame, frame.world_T_sensor, self._lidar(frame.layout), exclusion)

    def _host_array(self, values: np.ndarray, dtype: object) -> wp.array:
        """`values` on the device; without a copy on the CPU (the array must outlive the launches)."""
        values = np.ascontiguousarray(values)
        return wp.array(values, dtype=dtype, device=self.device, copy=not self.device.is_cpu)

    def _integrate(
        self,
        frame: DepthFrame | LidarFrame,
        world_T_sensor: np.ndarray,
        sensor: Pinhole | Lidar,
        exclusion: Exclusion | None,
    ) -> ScanStats:
        """The exclusion, the hits, then the cell update of one frame."""
        max_range = float(frame.max_range_m)
        clearing, tiles, depth_tiles = None, None, None
        if self._device_images and isinstance(frame, DepthFrame):
            returns, excluded, cells = self._buffers(frame.returns, upload=False)
            clearing, depth_tiles = self._prepare_depth(frame, returns)
        else:
            returns, excluded, cells = self._buffers(frame.returns)
            if isinstance(frame, DepthFrame):
                tiles = frame_tiles(frame)
                depth_tiles = self._host_array(np.stack([tiles.low, tiles.high]), wp.float32)
        to_sensor = _rigid(*inverse_transform(world_T_sensor))
        grid, side_grid = self._grid, self._side_grid
        grid.stats.zero_()
        if side_grid is not None:
            side_grid.stats.zero_()
        launches = self._exclusion_chunks(frame, exclusion, depth_tiles, to_sensor, sensor, returns, excluded)
        phases: list[Phase[DeviceGrid]] = [Phase(partial(self._launch_for, a) for a in launches)]
        rows, columns = returns.shape
        row_chunks = even_chunks(rows, ROW_CHUNKS if side_grid is not None else 1)

        def by_rows(kernel: wp.Kernel, inputs: Callable[[DeviceGrid, int, int], tuple[Any, ...]]) -> Phase:
            return Phase(partial(self._by_rows, kernel, inputs, columns, *chunk) for chunk in row_chunks)

        rim = exclusion.camera_rim_px if exclusion is not None and isinstance(frame, DepthFrame) else 0
        if rim > 0 and len(exclusion.samples_world):
            marks = (returns, max_range, int(rim), excluded)
            phases.append(by_rows(mark_silhouette_rim, lambda g, *at: (*marks, *at)))
        to_world = _rigid(world_T_sensor[:3, :3], world_T_sensor[:3, 3])
        hits = (returns, excluded, sensor, max_range, to_world)
        phases.append(by_rows(mark_hits, lambda g, *at: (*hits, g, cells, *at)))
        if not self.culling:
            run_phases(phases, grid)
            if clearing is None:
                clearing = self._array(update_clearing(frame, self._clearing_test), wp.float32)
            update = (clearing, sensor, to_sensor, self._test, grid)
            self._launch(update_cells, grid.log_odds.size, *update)
            return self._stats(returns.size, grid)
        update = Phase[DeviceGrid]()  # its tasks come from the plan
        phases += [
            update,
            by_rows(apply_hits, lambda g, *at: (cells, *at, g)),
        ]

        def plan_then_join() -> None:
            """Plan the culled update (filling its phase), then, as the second thread, share the phases."""
            try:
                origins, modes, squares = self._plan(frame, tiles)
            except BaseException as err:
                update.fail(err)
                raise
            if len(origins):
                table = self._host_array(squares, wp.float32)
                tested = self._fixed_footprints(frame, world_T_sensor, sensor, to_sensor, squares.shape[1:])
                chunks = _chunks(modes, UPDATE_CHUNKS if side_grid is not None else 1)
                listed = ((origins[a:b], modes[a:b], table, tested, to_sensor, self._test) for a, b in chunks)
                update.fill(partial(self._update, *inputs) for inputs in listed)
            else:
                update.fill([])
            if side_grid is not None:
                run_phases(phases, side_grid, from_front=False)

        side = self._pool.submit(plan_then_join) if self._pool is not None else None
        if side is None:
            plan_then_join()
        try:
            run_phases(phases, grid)
        except BaseException:
            if side is not None:
                wait([side])
            raise
        if side is not None:
            side.result()
        return self._stats(returns.size, grid, side_grid)

    def _exclusion_chunks(
        self,
        frame: DepthFrame | LidarFrame,
        exclusion: Exclusion | None,
        depth_tiles: wp.array | None,
        to_sensor: Rigid,
        sensor: Pinhole | Lidar,
        returns: wp.array,
        excluded: wp.array,
    ) -> list[tuple[Any, ...]]:
        """The exclusion's launches (kernel, dim, inputs...), a chunk of samples each: the threads
        share them."""
        samples = self._samples(exclusion)
        if samples is None or exclusion is None:
            return []
        radius, range_axis = float(exclusion.radius_m), float(exclusion.range_semi_axis_m)
        tile = TILE
        if depth_tiles is None:  # a LiDAR: no depth tiles
            depth_tiles, tile = wp.zeros((2, 1, 1), dtype=wp.float32, device=self.device), 1
        args = (
            to_sensor,
            returns,
            float(frame.max_range_m),
            sensor,
            radius,
            range_axis,
            depth_tiles,
            tile,
            excluded,
            self._threads_per_sample,
        )
        n, parts = len(samples), self._threads_per_sample
        step = n if self._pool is None else max(1, -(-n // 12))
        return [
            (exclude_returns, (min(step, n - a), parts), samples[a : min(a + step, n)], *args)
            for a in range(0, n, step)
        ]

    def _fixed_footprints(
        self,
        frame: DepthFrame | LidarFrame,
        world_T_sensor: np.ndarray,
        sensor: Pinhole | Lidar,
        to_sensor: Rigid,
        table_shape: tuple[int, ...],
    ) -> Pinhole | Lidar | Footprints:
        """What the culled update tests cells with: a LiDAR's footprint table when it has one (it has
        not moved), else the sensor itself."""
        if self._fixed is None or isinstance(frame, DepthFrame):
            return sensor  # a camera's cell test costs less than reading its table (16 bytes a cell)
        layout = frame.layout
        model = np.array([*layout.shape, layout.min_elevation_rad, layout.max_elevation_rad])
        rows, columns = table_shape
        found = self._fixed.footprints(
            frame.sensor, world_T_sensor, model, sensor, to_sensor, self._test, (rows, columns)
        )
        return sensor if found is None else found

    def _plan(self, frame: DepthFrame | LidarFrame, tiles: TileBounds | None) -> tuple[np.ndarray, ...]:
        """(origins, modes, square-minimum table) of the culled update of the frame."""
        tiles = tiles if tiles is not None else frame_tiles(frame)
        origins, modes = self._frame_blocks(frame, tiles)
        image = update_clearing(frame, self._clearing_test)
        squares = square_minima(image, SQUARE_LEVELS, self._squares.get(image.shape))
        self._squares[image.shape] = squares
        return origins, modes, squares

    def _cull_frame(self, frame: DepthFrame | LidarFrame) -> CullFrame:
        """The frame's pose, sensor and the see-through test for `classify_blocks`."""
        cull = CullFrame()
        R, t = inverse_transform(
            frame.world_T_camera if isinstance(frame, DepthFrame) else frame.world_T_sensor
        )
        cull.rot, cull.trans = wp.mat33d(*np.asarray(R, dtype=float).ravel().tolist()), wp.vec3d(*t.tolist())
        if isinstance(frame, DepthFrame):
            K = frame.K
            cull.fx, cull.fy, cull.cx, cull.cy = (float(v) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
            cull.rows, cull.columns = frame.shape
        else:
            layout = frame.layout
            cull.n_el, cull.n_az = layout.shape
            cull.el0 = float(layout.min_elevation_rad)
            cull.d_el, cull.d_az = float(layout.elevation_step_rad), float(layout.azimuth_step_rad)
        test = self._clearing_test
        cull.margin, cull.radius, cull.max_px = float(test.margin_m), float(test.radius_m), int(test.max_px)
        cull.depth_slack, cull.angle_slack = DEPTH_SLACK_M, ANGLE_SLACK_RAD
        cull.min_depth = MIN_BLOCK_DEPTH_M
        return cull

    def _tile_tables(self, tiles: TileBounds) -> TileTables:
        tables = TileTables()
        tables.low = self._host_array(tiles.table("min"), wp.float32)
        tables.high = self._host_array(tiles.table("max"), wp.float32)
        tables.rows, tables.columns = tiles.low.shape
        tables.tile, tables.levels, tables.most = tiles.tile, TileBounds._LEVELS, TileBounds.MAX_TILES - 1
        return tables

    def _classes(
        self, boxes: Boxes, listed: wp.array, camera: bool, cull: CullFrame, tables: TileTables
    ) -> np.ndarray:
        """(N,) int32 class (kernels.culling) of the boxes `listed` (indices into `boxes`)."""
        classes = wp.empty(listed.shape[0], dtype=wp.int32, device=self.device)
        if listed.shape[0]:
            half = wp.vec3d(*np.asarray(boxes.half_extent, dtype=float).tolist())
            inputs = (self._boxes[id(boxes)], listed, half, int(camera), cull, tables, classes)
            self._launch(classify_blocks, listed.shape[0], *inputs)
        return classes.numpy()

    def _frame_blocks(
        self, frame: DepthFrame | LidarFrame, tiles: TileBounds
    ) -> tuple[np.ndarray, np.ndarray]:
        """`block_culling.frame_blocks` by the `classify_blocks` kernel: (origins (M, 3), modes (M,))."""
        blocks, camera = self._blocks, isinstance(frame, DepthFrame)
        cull, tables = self._cull_frame(frame), self._tile_tables(tiles)
        coarse = self._classes(blocks.coarse, self._all_coarse, camera, cull, tables)
        all_fine = blocks.children_of(np.flatnonzero(coarse == BLOCK_ALL))
        candidates = blocks.children_of(np.flatnonzero(coarse == BLOCK_TEST)).astype(np.int32)
        fine = self._classes(blocks.fine, self._array(candidates, wp.int32), camera, cull, tables)
        every = np.zeros(len(blocks.fine_origins), dtype=np.int32)  # the mode of each fine block, 0: none
        every[candidates] = np.where(fine == BLOCK_SKIP, 0, fine)
        every[all_fine] = BLOCK_ALL
        listed = np.flatnonzero(every)  # in memory order of the grid's cells (a little faster)
        return blocks.fine_origins[listed], every[listed]

    def _update(
        self,
        origins: np.ndarray,
        modes: np.ndarray,
        table: wp.array,
        sensor: Pinhole | Lidar | Footprints,
        to_sensor: Rigid,
        test: SeeThrough,
        grid: DeviceGrid,
    ) -> None:
        listed = (self._host_array(origins, wp.vec3i), self._host_array(modes, wp.int32))
        per_thread = self._cells_per_thread
        update = (*listed, per_thread, table, sensor, to_sensor, test, grid)
        self._launch(update_blocks, len(origins) * BLOCK_CELLS // per_thread, *update)

    def _stats(self, points: int, *grids: DeviceGrid | None) -> ScanStats:
        """The frame's counts, summed over the grids' counters (one synchronisation)."""
        total = sum(g.stats.numpy() for g in grids if g is not None)
        counts = dict(zip(_STAT_NAMES, np.asarray(total).tolist(), strict=True))
        return ScanStats(points=points, **counts)

    def read(self) -> tuple[np.ndarray, np.ndarray]:
        shape, grid = self.config.shape, self._grid
        return grid.log_odds.numpy().reshape(shape), grid.keep_free.numpy().reshape(shape).astype(bool)

    def write(self, log_odds: np.ndarray, keep_free: np.ndarray) -> None:
        self._grid.log_odds.assign(np.ascontiguousarray(log_odds, dtype=np.float32).ravel())
        self._grid.keep_free.assign(np.ascontiguousarray(keep_free, dtype=np.uint8).ravel())
