"""Per-cell footprints of a LiDAR that does not move: the geometry of the culled update's
see-through test (`projection.sees_through_table`), computed once per sensor pose.

For a fixed LiDAR (a rig's) every cell's beam span, the beam read first and the range to beat are
the same from frame to frame; only the sweep changes. `build_footprints` writes them for every
cell of the grid; `update_blocks` (kernels/update.py) given these `Footprints` as its sensor then
tests a cell by reading them and the frame's square-minimum table, with the same comparisons in
the same order as `sees_through_table`, so it gives the same grid. (A camera's cell test costs
no more than reading such a table, so cameras have none.)

A `Footprints` of a V-cell grid holds 16 bytes a cell (54 MB for 150^3).
"""

from __future__ import annotations

import warp as wp

from services.perception.kernels.grid import DeviceGrid, cell_centre
from services.perception.kernels.projection import (
    Lidar,
    Rigid,
    SeeThrough,
    apply_rigid,
    azimuth,
    cone_footprint,
    elevation,
    table_beyond,
    wrap_index,
)

NEVER = wp.constant(-1)
"""`Footprints.first`: the cell is never seen through (within the footprint radius, no beam span, ...)."""
NO_FIRST = wp.constant(-2)
"""`Footprints.first`: no single pixel or beam is read before the footprint (a LiDAR cell far out)."""
vec4s = wp.vec4s  # Warp's built-in int16 vector


@wp.struct
class Footprints:
    """Per cell (flat index): first, the pixel or beam read first packed as row << 16 | column
    (or NEVER / NO_FIRST); span, the footprint's (r0, r1, c0, c1) in the table; limit, the depth
    or range every value read must exceed (span and limit unset where first is NEVER)."""

    first: wp.array(dtype=wp.int32)
    span: wp.array(dtype=vec4s)
    limit: wp.array(dtype=wp.float32)


@wp.func
def store(fp: Footprints, index: int, first: int, judged: bool, span: wp.vec4i, limit: float):
    """One cell's footprint; one not judged is never seen through, whatever the image (NEVER)."""
    if not judged:
        fp.first[index] = NEVER
        return
    fp.first[index] = first
    fp.limit[index] = limit
    fp.span[index] = vec4s(wp.int16(span[0]), wp.int16(span[1]), wp.int16(span[2]), wp.int16(span[3]))


@wp.func
def cell_footprint(
    p: wp.vec3, sensor: Lidar, test: SeeThrough, rows: int, columns: int, fp: Footprints, index: int
):
    """The LiDAR cell at sensor-frame point p: `sees_through_table`'s geometry."""
    rng = wp.length(p)
    if rng <= test.radius:
        store(fp, index, NEVER, False, wp.vec4i(0), 0.0)
        return
    el = elevation(p, rng)
    az = azimuth(p)
    first = NO_FIRST
    if rng < sensor.centre_range:
        i = wp.floor((el - sensor.el0) / sensor.d_el + 0.5)
        if i >= 0.0 and i <= float(sensor.n_el - 1):
            first = (int(i) << 16) | wrap_index(int(wp.floor(az / sensor.d_az + 0.5)), sensor.n_az)
    judged, span, limit = cone_footprint(p, rng, el, az, sensor, test)
    store(fp, index, first, judged, span, limit)


@wp.kernel
def build_footprints(
    to_sensor: Rigid,
    sensor: Lidar,
    test: SeeThrough,
    grid: DeviceGrid,
    rows: int,
    columns: int,
    fp: Footprints,
):
    """Write every cell's footprint in a table of rows x columns (the LiDAR's wrapped sweep).

    Launch dim = V. to_sensor: world -> sensor frame.
    """
    index = wp.tid()
    p = apply_rigid(to_sensor, cell_centre(grid, index))
    cell_footprint(p, sensor, test, rows, columns, fp, index)


@wp.func
def sees_through_cached(index: int, table: wp.array3d(dtype=wp.float32), fp: Footprints) -> bool:
    """`sees_through_table` of cell `index` from its stored footprint."""
    first = fp.first[index]
    if first == NEVER:
        return False
    limit = fp.limit[index]
    if first >= 0 and table[0, first >> 16, first & 65535] <= limit:
        return False
    s = fp.span[index]
    return table_beyond(table, int(s[0]), int(s[1]), int(s[2]), int(s[3]), limit)
