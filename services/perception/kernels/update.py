"""Warp kernels of a frame's hits and cell update (backends/numpy_backend.py), generic in the sensor.

Each kernel has one overload per sensor struct: `Pinhole` (a depth image) and
`Lidar` (a range image). Two ways to run the update after `mark_hits`:

- whole grid: `update_cells` over every cell (hit increment on flagged cells,
  else the see-through test);
- culled: `update_blocks` over the blocks backends/block_culling.py lists
  (miss increment on unflagged cells that pass, or all of a BLOCK_ALL block's),
  then `apply_hits` per return (the hit increment, once per flagged cell).

Both give the same grid and counts.
"""

from __future__ import annotations

from typing import Any

import warp as wp

from services.perception.kernels.footprints import Footprints, sees_through_cached
from services.perception.kernels.grid import (
    BLOCK_ALL,
    BLOCK_CELLS,
    BLOCK_EDGE,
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
    centre_of,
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
    sees_through_table,
    sensor_point,
)


@wp.func
def mark_return(
    r: int,
    c: int,
    returns: wp.array2d(dtype=wp.float32),
    excluded: wp.array2d(dtype=wp.uint8),
    sensor: Any,
    max_range: float,
    to_world: Rigid,
    grid: DeviceGrid,
    cells: wp.array2d(dtype=wp.int32),
) -> int:
    """The counter (STAT_*) of return (r, c); when kept, flag its cell in `grid.hit`, note it in `cells`."""
    cells[r, c] = -1
    d = returns[r, c]
    kind = return_kind(d, max_range)
    if kind >= 0:
        return kind
    if excluded[r, c] != wp.uint8(0):
        return STAT_SELF
    cell = cell_of(grid, apply_rigid(to_world, sensor_point(sensor, r, c, d)))
    if cell < 0:
        return STAT_OUTSIDE
    if grid.keep_free[cell] != wp.uint8(0):
        return STAT_TARGET
    grid.hit[cell] = 1
    cells[r, c] = cell
    return STAT_KEPT


@wp.kernel
def mark_hits(
    returns: wp.array2d(dtype=wp.float32),
    excluded: wp.array2d(dtype=wp.uint8),
    sensor: Any,
    max_range: float,
    to_world: Rigid,
    grid: DeviceGrid,
    cells: wp.array2d(dtype=wp.int32),
    first_row: int,
    columns_per_thread: int,
):
    """Count each return in `grid.stats` and flag the cell of each kept one in `grid.hit` (1).

    Launch dim = (rows from first_row, ceil(columns / columns_per_thread)). returns: raw depth or
    ranges, read. excluded: uint8 self-filter mask, read. sensor: Pinhole or Lidar.
    to_world: sensor frame -> world. cells: like returns, written: the flat cell of each kept
    return, -1 for the others. A thread adds its counts to `grid.stats` once each.
    """
    row, part = wp.tid()
    r = first_row + row
    first = part * columns_per_thread
    counts = wp.vector(0, 0, 0, 0, 0, 0, 0, dtype=wp.int32)  # the return counts, STAT_INVALID .. STAT_KEPT
    for c in range(first, wp.min(first + columns_per_thread, returns.shape[1])):
        kind = mark_return(r, c, returns, excluded, sensor, max_range, to_world, grid, cells)
        counts[kind] = counts[kind] + 1
    for kind in range(STAT_KEPT + 1):
        if counts[kind] != 0:
            wp.atomic_add(grid.stats, kind, counts[kind])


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
    if grid.hit[index] != 0:
        add_clamped(grid, index, grid.hit_delta)
        grid.hit[index] = 0
        count(grid, STAT_HIT_VOXELS)
        return
    if sees_through(apply_rigid(to_sensor, cell_centre(grid, index)), clearing, sensor, test):
        add_clamped(grid, index, grid.miss_delta)
        count(grid, STAT_CLEARED)


@wp.func
def cell_free(
    index: int,
    centre: wp.vec3,
    table: wp.array3d(dtype=wp.float32),
    sensor: Pinhole,
    to_sensor: Rigid,
    test: SeeThrough,
) -> bool:
    """`update_blocks`' test of the cell `index` centred at `centre` (world): the see-through test."""
    return sees_through_table(apply_rigid(to_sensor, centre), table, sensor, test)


@wp.func
def cell_free(  # noqa: F811 (an overload)
    index: int,
    centre: wp.vec3,
    table: wp.array3d(dtype=wp.float32),
    sensor: Lidar,
    to_sensor: Rigid,
    test: SeeThrough,
) -> bool:
    return sees_through_table(apply_rigid(to_sensor, centre), table, sensor, test)


@wp.func
def cell_free(  # noqa: F811 (an overload)
    index: int,
    centre: wp.vec3,
    table: wp.array3d(dtype=wp.float32),
    sensor: Footprints,
    to_sensor: Rigid,
    test: SeeThrough,
) -> bool:
    """A sensor that has not moved: the cell's footprint read from the table built for its pose."""
    return sees_through_cached(index, table, sensor)


@wp.kernel
def update_blocks(
    origins: wp.array(dtype=wp.vec3i),
    modes: wp.array(dtype=wp.int32),
    cells_per_thread: int,
    table: wp.array3d(dtype=wp.float32),
    sensor: Any,
    to_sensor: Rigid,
    test: SeeThrough,
    grid: DeviceGrid,
):
    """Miss increment on the unflagged cells of the listed blocks that the sensor sees through.

    sensor: Pinhole, Lidar, or the `Footprints` of a sensor that has not moved since they were built
    (kernels/footprints.py: the same test, its geometry read rather than computed).

    Launch dim = M * BLOCK_CELLS / cells_per_thread (a divisor of BLOCK_CELLS). origins: (M,)
    first cell (i, j, k) of each block of BLOCK_EDGE^3 cells, read. modes: (M,) BLOCK_ALL
    (every cell passes: no test) or BLOCK_TEST, read. table: the square-minimum table of the
    clearing image that `sees_through` reads for this sensor (`table_beyond`), read. Flagged
    (hit) cells are left to `apply_hits`. A thread adds its count to `grid.stats` once.
    """
    first = wp.tid() * cells_per_thread
    n = first // BLOCK_CELLS
    origin = origins[n]
    every = modes[n] == BLOCK_ALL
    cleared = wp.int32(0)
    for q in range(cells_per_thread):
        local = first - n * BLOCK_CELLS + q
        i = origin[0] + local // (BLOCK_EDGE * BLOCK_EDGE)
        j = origin[1] + (local // BLOCK_EDGE) % BLOCK_EDGE
        k = origin[2] + local % BLOCK_EDGE
        if i < grid.nx and j < grid.ny and k < grid.nz:
            index = (i * grid.ny + j) * grid.nz + k
            if grid.hit[index] == 0:
                free = every
                if not free:
                    free = cell_free(index, centre_of(grid, i, j, k), table, sensor, to_sensor, test)
                if free:
                    add_clamped(grid, index, grid.miss_delta)
                    cleared = cleared + 1
    if cleared != 0:
        wp.atomic_add(grid.stats, STAT_CLEARED, cleared)


@wp.kernel
def apply_hits(cells: wp.array2d(dtype=wp.int32), first_row: int, columns_per_thread: int, grid: DeviceGrid):
    """Hit increment, once per flagged cell, and unflag it (the atomic unflag picks the one return
    that applies it, so launches sharing the rows may run at once).

    Launch dim = (rows from first_row, ceil(columns / columns_per_thread)) of the image.
    cells: `mark_hits`' flat cell per return (-1: none), read.
    """
    row, part = wp.tid()
    r = first_row + row
    first = part * columns_per_thread
    applied = wp.int32(0)
    for c in range(first, wp.min(first + columns_per_thread, cells.shape[1])):
        cell = cells[r, c]
        if cell >= 0 and wp.atomic_exch(grid.hit, cell, 0) != 0:
            add_clamped(grid, cell, grid.hit_delta)
            applied = applied + 1
    if applied != 0:
        wp.atomic_add(grid.stats, STAT_HIT_VOXELS, applied)


for _sensor in (Pinhole, Lidar):
    wp.overload(mark_hits, {"sensor": _sensor})
    wp.overload(update_cells, {"sensor": _sensor})
    wp.overload(update_blocks, {"sensor": _sensor})
wp.overload(update_blocks, {"sensor": Footprints})
