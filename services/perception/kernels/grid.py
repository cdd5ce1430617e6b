"""The occupancy grid on a Warp device: cell index maths, the frame's counters, the log-odds rule."""

from __future__ import annotations

import warp as wp

STAT_INVALID = wp.constant(0)
STAT_NO_RETURN = wp.constant(1)
STAT_BEYOND = wp.constant(2)
STAT_SELF = wp.constant(3)
STAT_OUTSIDE = wp.constant(4)
STAT_TARGET = wp.constant(5)
STAT_KEPT = wp.constant(6)
STAT_HIT_VOXELS = wp.constant(7)
STAT_CLEARED = wp.constant(8)
N_STATS = 9
# The culled update (backends/block_culling.py): blocks of BLOCK_EDGE^3 cells (its FINE blocks),
# each BLOCK_ALL (every cell passes) or BLOCK_TEST (each cell is tested).
BLOCK_EDGE = wp.constant(4)
BLOCK_CELLS = wp.constant(64)
BLOCK_ALL = wp.constant(1)
BLOCK_TEST = wp.constant(2)


@wp.struct
class DeviceGrid:
    """A grid of V = nx * ny * nz cells, flat and C-ordered, with its state and update rule.

    min_corner (m), res (m), nx, ny, nz: the layout.
    log_odds: (V,) float32, read and written. keep_free: (V,) uint8, read.
    hit: (V,) int32, the cells the frame's kept returns fall in (1; set by the hits, reset to 0 by
        the update that applies them).
    stats: (N_STATS,) int32 counters of the frame, atomic adds.
    hit_delta, miss_delta: the increments. lo, hi: the clamp.
    """

    min_corner: wp.vec3
    res: float
    nx: int
    ny: int
    nz: int
    log_odds: wp.array(dtype=wp.float32)
    keep_free: wp.array(dtype=wp.uint8)
    hit: wp.array(dtype=wp.int32)
    stats: wp.array(dtype=wp.int32)
    hit_delta: float
    miss_delta: float
    lo: float
    hi: float


@wp.func
def return_kind(value: float, max_range: float) -> int:
    """STAT_INVALID / STAT_NO_RETURN / STAT_BEYOND of a depth or range value, -1 when it is a valid return."""
    if not wp.isfinite(value) or value < 0.0:
        return STAT_INVALID
    if value == 0.0:
        return STAT_NO_RETURN
    if value > max_range:
        return STAT_BEYOND
    return -1


@wp.func
def cell_of(grid: DeviceGrid, p: wp.vec3) -> int:
    """Flat index of the cell holding world point p (m), -1 outside the grid."""
    g = (p - grid.min_corner) / grid.res
    if g[0] < 0.0 or g[1] < 0.0 or g[2] < 0.0:
        return -1
    if g[0] >= float(grid.nx) or g[1] >= float(grid.ny) or g[2] >= float(grid.nz):
        return -1
    return (int(wp.floor(g[0])) * grid.ny + int(wp.floor(g[1]))) * grid.nz + int(wp.floor(g[2]))


@wp.func
def centre_of(grid: DeviceGrid, i: int, j: int, k: int) -> wp.vec3:
    """World centre (m) of cell (i, j, k)."""
    return grid.min_corner + grid.res * wp.vec3(float(i) + 0.5, float(j) + 0.5, float(k) + 0.5)


@wp.func
def cell_centre(grid: DeviceGrid, index: int) -> wp.vec3:
    """World centre (m) of the cell with flat index `index`."""
    i = index // (grid.ny * grid.nz)
    j = (index // grid.nz) % grid.ny
    k = index % grid.nz
    return centre_of(grid, i, j, k)


@wp.func
def count(grid: DeviceGrid, stat: int):
    """One more of counter `stat` (a STAT_* index)."""
    wp.atomic_add(grid.stats, stat, 1)


@wp.func
def add_clamped(grid: DeviceGrid, index: int, delta: float):
    """log_odds[index] += delta, clamped to [lo, hi]."""
    grid.log_odds[index] = wp.clamp(grid.log_odds[index] + delta, grid.lo, grid.hi)
