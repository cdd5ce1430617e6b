"""Warp kernels of the occupancy update, the same maths as the numpy reference in float32.

- grid.py: the grid on the device (`DeviceGrid`), its cell index maths, counters and log-odds rule.
- projection.py: sensor models (`Rigid` poses, `Pinhole`, `Lidar`) and the forward-projection
  test of services/perception/projection.py (footprints, `sees_through`).
- self_filter.py: the exclusion kernels of services/perception/self_filter.py.
- update.py: the hit and update kernels of backends/numpy_backend.py, one for both sensors.

Conventions:

- The grid is flat, C-ordered: cell (i, j, k) of shape (nx, ny, nz) is index
  (i * ny + j) * nz + k, centred at min_corner + res * ((i, j, k) + 0.5).
- A `Rigid` maps a point between world and a sensor frame (x' = rot x + trans);
  which way is stated per kernel.
- `DeviceGrid.stats` is a (N_STATS,) int32 array of counters (atomic adds),
  indexed by the STAT_* constants; every return of a frame lands in exactly one
  of the first seven.
- A frame is integrated by three launches: the exclusion (per sample), the hits
  (per pixel or beam: `DeviceGrid.hit` flags), then the update (per cell: the hit
  increment where flagged, else the miss increment where the sensor sees through).
- `mark_hits` and `update_cells` are generic in the sensor (`Pinhole` or `Lidar`):
  Warp compiles one overload per sensor, and `sensor_point` / `sees_through` are
  overloaded on the sensor's type.
"""
