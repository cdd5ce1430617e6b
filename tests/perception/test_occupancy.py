"""OccupancyMap: grid layout, hits, forward-projection clearing, invalid input (numpy backend)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from services.perception import DepthFrame, LidarFrame, LidarLayout, OccupancyConfig, OccupancyMap
from vlpsa.errors import ConfigError

HIT, MISS = np.float32(0.85), np.float32(-0.4)
# The 1.2 x 1.2 x 1.0 m grid at 2 cm of the first version: x 0..1.2, y -0.6..0.6, z 0..1.
GRID = OccupancyConfig(
    min_corner_m=(0.0, -0.6, 0.0), size_m=(1.2, 1.2, 1.0), resolution_m=0.02, backend="numpy"
)

# A camera 0.5 m above a floor plane at z = 0.31 m, looking straight down, with
# intrinsics chosen so that each pixel's footprint on the plane is one 2 cm cell
# and each pixel centre lands on a cell centre.
W, H, F = 32, 24, 25.0
K = np.array([[F, 0.0, 16.0], [0.0, F, 12.0], [0.0, 0.0, 1.0]])
WORLD_T_CAMERA = np.array(
    [
        [1.0, 0.0, 0.0, 0.61],
        [0.0, -1.0, 0.0, 0.01],
        [0.0, 0.0, -1.0, 0.81],
        [0.0, 0.0, 0.0, 1.0],
    ]
)


def _plane(depth: np.ndarray | None = None, stamp_s: float = 1.25, max_range_m: float = 3.0) -> DepthFrame:
    if depth is None:
        depth = np.full((H, W), 0.5, dtype=np.float32)
    return DepthFrame(
        sensor="down",
        stamp_s=stamp_s,
        depth=depth,
        K=K,
        world_T_camera=WORLD_T_CAMERA,
        max_range_m=max_range_m,
    )


def test_default_grid_is_the_papers_cube_and_a_partial_cell_rounds_up() -> None:
    cfg = OccupancyConfig()
    assert cfg.shape == (150, 150, 150) and cfg.resolution_m == 0.01
    assert OccupancyConfig(resolution_m=0.04).shape == (38, 38, 38)  # 1.5 m -> 38 cells, 1.52 m
    grid = OccupancyMap(GRID)
    assert grid.shape == (60, 60, 50)
    centres = grid.cell_centres()
    np.testing.assert_allclose(centres[0, 0, 0], [0.01, -0.59, 0.01])
    np.testing.assert_allclose(centres[-1, -1, -1], [1.19, 0.59, 0.99])
    level = grid.as_grid_level()
    np.testing.assert_allclose(level.origin, [0.01, -0.59, 0.01])
    assert level.spacing_m == 0.02 and level.shape == (60, 60, 50) and level.values.dtype == np.uint8
    assert not grid.occupied().any()


def test_depth_plane_hits_its_cells_and_clears_the_space_in_front() -> None:
    grid = OccupancyMap(GRID)
    stats = grid.integrate_depth(_plane())
    assert (stats.points, stats.dropped, stats.outside, stats.kept, stats.hit_voxels) == (768, 0, 0, 768, 768)
    hit = np.zeros(grid.shape, dtype=bool)
    # x 0.29..0.91 -> i 14..45; y 0.25..-0.21 -> j 42..19; z 0.31 -> k 15.
    hit[14:46, 19:43, 15] = True
    np.testing.assert_array_equal(grid.occupied(), hit)
    np.testing.assert_array_equal(grid.log_odds[hit], HIT)
    # Under the camera, every cell from 2 cm above the plane's margin up to near the lens is cleared ...
    column = grid.log_odds[30, 30]
    assert np.all(column[17:38] == MISS)
    # ... the cell within epsilon_c = 2 cm in front of the plane, the plane's and those behind are not.
    assert column[16] == 0.0 and np.all(column[:15] == 0.0)
    assert stats.cleared_voxels == np.count_nonzero(grid.log_odds == MISS) > 4000  # the frustum: ~5600
    # Cleared cells lie inside the view frustum only: none beside the plane's footprint.
    assert not (grid.log_odds[:13] != 0).any() and not (grid.log_odds[47:] != 0).any()
    assert grid.last_stamp_s == 1.25


def test_a_hit_wins_over_a_clear_and_clears_undo_hits() -> None:
    grid = OccupancyMap(GRID)
    grid.integrate_depth(_plane(np.full((H, W), 0.3, dtype=np.float32)))  # a plane at z = 0.51
    assert grid.log_odds[30, 30, 25] == HIT
    grid.integrate_depth(_plane())  # the plane moved down to 0.31: 0.51 is now seen through
    assert grid.log_odds[30, 30, 25] == HIT + MISS and not grid.occupied()[30, 30, 25]
    assert grid.occupied()[30, 30, 15]


def test_depth_invalid_pixels_are_counted_and_block_clearing() -> None:
    grid = OccupancyMap(dataclasses.replace(GRID, flying_pixel_jump_m=0.0))  # (0, 4) would be a flying pixel
    depth = np.full((H, W), 0.5, dtype=np.float32)
    depth[0, 0] = np.nan
    depth[0, 1] = np.inf
    depth[0, 2] = -1.0
    depth[0, 3] = 0.0
    depth[0, 4] = 0.75  # beyond the 0.7 m cut-off below
    depth[12, 16] = np.nan  # under the image centre
    stats = grid.integrate_depth(_plane(depth, max_range_m=0.7))
    assert (stats.points, stats.invalid, stats.no_return, stats.beyond_range) == (768, 4, 1, 1)
    assert stats.kept == stats.hit_voxels == 762
    # Pixel (0, 5) -> x = 0.61 + 0.02 * (5 - 16), y = 0.01 + 0.02 * 12 -> cell (19, 42, 15).
    assert grid.occupied()[19, 42, 15] and not grid.occupied()[14:19, 42, 15].any()
    # The NaN pixel gives no hit and no clearing along its ray (cell (30, 30) is its column).
    assert not grid.occupied()[30, 30, 15] and np.all(grid.log_odds[30, 30, 17:30] == 0.0)
    assert grid.log_odds[31, 30, 20] == MISS


def test_hits_count_once_per_voxel_per_scan_and_clamp() -> None:
    grid = OccupancyMap(GRID)
    same_cell = np.array([[0.501, 0.001, 0.501], [0.519, 0.019, 0.519], [0.51, 0.01, 0.51]])
    stats = grid.integrate_points(np.repeat(same_cell, 10, axis=0), stamp_s=0.0)
    assert stats.hit_voxels == 1 and stats.kept == 30
    assert grid.log_odds[25, 30, 25] == HIT
    for scan in range(1, 6):
        grid.integrate_points(same_cell, stamp_s=0.1 * scan)
    assert grid.log_odds[25, 30, 25] == np.float32(1.9)  # 6 * 0.85 = 5.1, clamped
    assert np.count_nonzero(grid.log_odds) == 1


def test_points_outside_the_grid_and_non_finite_points_are_counted() -> None:
    grid = OccupancyMap(GRID)
    points = np.array(
        [
            [-0.001, 0.0, 0.5],  # just below x min
            [1.2, 0.0, 0.5],  # on the upper x face: outside (cells are half-open)
            [0.5, 0.6, 0.5],  # on the upper y face
            [0.5, -0.61, 0.5],
            [0.5, 0.0, 1.5],
            [0.5, 0.0, -0.01],
            [1.1999, 0.5999, 0.9999],  # the last cell
            [0.0, -0.6, 0.0],  # the first cell (min corner is inside)
            [np.nan, 0.0, 0.5],
            [0.5, np.inf, 0.5],
        ]
    )
    stats = grid.integrate_points(points, stamp_s=0.0)
    assert (stats.points, stats.invalid, stats.outside, stats.hit_voxels) == (10, 2, 6, 2)
    np.testing.assert_array_equal(np.argwhere(grid.occupied()), [[0, 0, 0], [59, 59, 49]])


def _wall_sweep(wall_x: float) -> LidarFrame:
    """A LiDAR at (0.1, 0, 0.5) sweeping +-45 deg; every beam hits the plane x = wall_x."""
    layout = LidarLayout(
        n_elevation=9,
        n_azimuth=360,
        min_elevation_rad=math.radians(-20.0),
        max_elevation_rad=math.radians(20.0),
    )
    d = layout.directions
    with np.errstate(divide="ignore"):
        ranges = np.where(d[..., 0] > 0.7, (wall_x - 0.1) / d[..., 0], 0.0)
    T = np.eye(4)
    T[:3, 3] = [0.1, 0.0, 0.5]
    return LidarFrame(
        sensor="lidar", stamp_s=0.0, ranges=ranges, layout=layout, world_T_sensor=T, max_range_m=4.0
    )


def test_lidar_marks_the_wall_and_clears_the_beams_path() -> None:
    grid = OccupancyMap(GRID)
    frame = _wall_sweep(0.905)
    stats = grid.integrate_lidar(frame)
    returns = np.count_nonzero(frame.ranges > 0)  # 9 elevations x 91 azimuths within 45 deg of +x
    assert stats.no_return == frame.ranges.size - returns
    assert stats.kept + stats.outside == returns and stats.kept > 600
    occupied = np.argwhere(grid.occupied())
    assert set(occupied[:, 0]) == {45}  # x = 0.905 is cell 45 ([0.90, 0.92))
    # Along the 0-elevation, 0-azimuth beam (y = 0.0 -> j 30, z = 0.5 -> k 25): cleared up to the wall.
    beam_row = grid.log_odds[:, 30, 25]
    assert np.all(beam_row[8:43] == MISS) and beam_row[45] == HIT and np.all(beam_row[46:] == 0.0)
    # Between two elevation rows (5 deg apart) a cell far out is touched by no beam: not cleared.
    assert grid.log_odds[40, 30, 29] == 0.0  # elevation 7.2 +- 1.4 deg: between the 5 and 10 deg beams


def test_lidar_footprint_wraps_around_azimuth_zero() -> None:
    grid = OccupancyMap(GRID)
    frame = _wall_sweep(0.905)
    grid.integrate_lidar(frame)
    # Cells on both sides of azimuth 0 (y = +-0.01 m, j 30 and 29) are cleared alike.
    np.testing.assert_array_equal(grid.log_odds[10:40, 29, 25], grid.log_odds[10:40, 30, 25])


def test_probabilities_and_threshold() -> None:
    grid = OccupancyMap(OccupancyConfig(occupied_probability=0.75, resolution_m=0.02))
    point = np.array([[0.51, 0.01, 0.51]])
    cell = tuple(np.floor((point[0] - np.array([-0.25, -0.75, -0.05])) / 0.02).astype(int))
    grid.integrate_points(point, stamp_s=0.0)
    assert not grid.occupied()[cell]  # p(0.85) = 0.7006 < 0.75
    grid.integrate_points(point, stamp_s=0.1)
    assert grid.occupied()[cell]  # p(1.7) = 0.8455
    u8 = grid.probabilities_u8()
    assert u8[cell] == round(255 / (1 + math.exp(-1.7)))  # 216
    assert u8[0, 0, 0] == 128  # p = 0.5 -> 127.5 rounds to even
    np.testing.assert_array_equal(grid.as_grid_level().values, u8)
    grid.clear()
    assert not grid.log_odds.any()
    with pytest.raises(ValueError, match="read-only"):
        grid.log_odds[0, 0, 0] = 1.0


def test_keep_free_cells_take_no_hits_and_drop_to_unknown() -> None:
    grid = OccupancyMap(GRID)
    grid.integrate_depth(_plane())
    mask = np.zeros(grid.shape, dtype=bool)
    mask[20:25, 20:25, 10:20] = True
    grid.set_keep_free(mask)
    assert not grid.occupied()[mask].any() and grid.log_odds[30, 30, 20] == MISS  # clears stay
    stats = grid.integrate_depth(_plane())
    assert stats.excluded_target == 25 and stats.hit_voxels == 768 - 25
    assert not grid.occupied()[mask].any() and grid.occupied()[30, 30, 15]
    with pytest.raises(ValueError, match="keep-free mask must have shape"):
        grid.set_keep_free(np.zeros((2, 2, 2), dtype=bool))


def test_bad_frames_raise_naming_the_field() -> None:
    depth = np.ones((2, 2), dtype=np.float32)
    with pytest.raises(ValueError, match="world_T_camera"):
        DepthFrame(sensor="c", stamp_s=0.0, depth=depth, K=K, world_T_camera=np.eye(3), max_range_m=1.0)
    with pytest.raises(ValueError, match=r"world_T_camera.*rotation"):
        DepthFrame(sensor="c", stamp_s=0.0, depth=depth, K=K, world_T_camera=2 * np.eye(4), max_range_m=1.0)
    with pytest.raises(ValueError, match=r"DepthFrame\.K"):
        DepthFrame(
            sensor="c", stamp_s=0.0, depth=depth, K=np.eye(2), world_T_camera=np.eye(4), max_range_m=1.0
        )
    with pytest.raises(ValueError, match=r"DepthFrame\.depth"):
        DepthFrame(sensor="c", stamp_s=0.0, depth=np.ones(4), K=K, world_T_camera=np.eye(4), max_range_m=1.0)
    with pytest.raises(ValueError, match=r"DepthFrame\.stamp_s"):
        DepthFrame(sensor="c", stamp_s=math.nan, depth=depth, K=K, world_T_camera=np.eye(4), max_range_m=1.0)
    layout = LidarLayout(n_elevation=2, n_azimuth=4, min_elevation_rad=-0.1, max_elevation_rad=0.1)
    with pytest.raises(ValueError, match=r"LidarFrame\.ranges must have shape \(2, 4\)"):
        LidarFrame(
            sensor="l",
            stamp_s=0.0,
            ranges=np.ones((4, 2)),
            layout=layout,
            world_T_sensor=np.eye(4),
            max_range_m=1.0,
        )
    with pytest.raises(ValueError, match="max_elevation_rad"):
        LidarLayout(n_elevation=2, n_azimuth=4, min_elevation_rad=0.1, max_elevation_rad=-0.1)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        OccupancyMap(GRID).integrate_points(np.zeros((4, 2)), stamp_s=0.0)


def test_config_validation_names_field_and_value() -> None:
    with pytest.raises(ConfigError, match=r"OccupancyConfig\.size_m .* got \(1\.2, -1\.0, 1\.0\)"):
        OccupancyConfig(size_m=(1.2, -1.0, 1.0))
    with pytest.raises(ConfigError, match=r"OccupancyConfig\.occupied_probability"):
        OccupancyConfig(occupied_probability=1.0)
    with pytest.raises(ConfigError, match=r"OccupancyConfig\.backend: unknown 'torch'; known: numpy, warp"):
        OccupancyConfig(backend="torch")
    with pytest.raises(ConfigError, match=r"OccupancyConfig\.clear_margin_m"):
        OccupancyConfig(clear_margin_m=-0.01)
    assert OccupancyConfig().occupied_log_odds == pytest.approx(math.log(0.7 / 0.3))
