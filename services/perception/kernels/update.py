"""Warp kernels of a frame's hits and cell update (backends/numpy_backend.py), generic in the sensor.

Each kernel has one overload per sensor struct: `Pinhole` (a depth image) and
`Lidar` (a range image).
"""

from __future__ import annotations

from typing import Any

import warp as wp

from services.perception.kernels.grid import (
    STAT_CLEARED,
    STAT_HIT_VOXELS,
    STAT_KEPT,
    STAT_OUTSIDE,
    STAT_SELF,
    STAT_TARGET,
    DeviceGrid,
    add_clamped,
    cell_centre,
    cell_of,
    count,
    return_kind,
)
from services.perception.kernels.projection import (
    Lidar,
    Pinhole,
    Rigid,
    SeeThrough,
    apply_rigid,
    sees_through,
    sensor_point,
)


@wp.kernel
def mark_hits(
    returns: wp.array2d(dtype=wp.float32),
    excluded: wp.array2d(dtype=wp.uint8),
    sensor: Any,
    max_range: float,
    to_world: Rigid,
    grid: DeviceGrid,
):
    """Count each return in `grid.stats` and flag the cell of each kept one in `grid.hit` (1).

    Launch dim = (rows, columns) of the image. returns: raw depth or ranges, read.
    excluded: uint8 self-filter mask, read. sensor: Pinhole or Lidar. to_world: sensor frame -> world.
    """
    r, c = wp.tid()
    d = returns[r, c]
    kind = return_kind(d, max_range)
    if kind >= 0:
        count(grid, kind)
        return
    if excluded[r, c] != wp.uint8(0):
        count(grid, STAT_SELF)
        return
    cell = cell_of(grid, apply_rigid(to_world, sensor_point(sensor, r, c, d)))
    if cell < 0:
        count(grid, STAT_OUTSIDE)
        return
    if grid.keep_free[cell] != wp.uint8(0):
        count(grid, STAT_TARGET)
        return
    count(grid, STAT_KEPT)
    grid.hit[cell] = wp.uint8(1)


@wp.kernel
def update_cells(
    clearing: wp.array2d(dtype=wp.float32),
    sensor: Any,
    to_sensor: Rigid,
    test: SeeThrough,
    grid: DeviceGrid,
):
    """Hit increment on flagged cells (and unflag them), else miss increment where the sensor sees through.

    Launch dim = V. clearing: the clearing image `sees_through` reads for this sensor.
    sensor: Pinhole or Lidar. to_sensor: world -> sensor frame.
    """
    index = wp.tid()
    if grid.hit[index] != wp.uint8(0):
        add_clamped(grid, index, grid.hit_delta)
        grid.hit[index] = wp.uint8(0)
        count(grid, STAT_HIT_VOXELS)
        return
    if sees_through(apply_rigid(to_sensor, cell_centre(grid, index)), clearing, sensor, test):
        add_clamped(grid, index, grid.miss_delta)
        count(grid, STAT_CLEARED)


for _sensor in (Pinhole, Lidar):
    wp.overload(mark_hits, {"sensor": _sensor})
    wp.overload(update_cells, {"sensor": _sensor})
