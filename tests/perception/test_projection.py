"""Forward projection: window minima, camera footprints at the image border, LiDAR cones at the pole."""

from __future__ import annotations

import numpy as np

from services.perception import DepthFrame, LidarFrame, LidarLayout
from services.perception.projection import SeeThroughTest, WindowMin, camera_free, lidar_free, lidar_windows


def test_window_min_matches_brute_force_on_every_rectangle_size() -> None:
    rng = np.random.default_rng(0)
    image = rng.uniform(0.0, 5.0, (23, 41)).astype(np.float32)
    table = WindowMin(image, max_size=16)
    r0 = rng.integers(0, 23, 500)
    c0 = rng.integers(0, 41, 500)
    r1 = np.minimum(r0 + rng.integers(0, 16, 500), 22)
    c1 = np.minimum(c0 + rng.integers(0, 16, 500), 40)
    expected = [image[a : b + 1, c : d + 1].min() for a, b, c, d in zip(r0, r1, c0, c1, strict=True)]
    np.testing.assert_array_equal(table.query(r0, r1, c0, c1), expected)
    # An image narrower than the largest level still answers.
    thin = WindowMin(image[:2], max_size=16)
    np.testing.assert_array_equal(
        thin.query(np.array([0]), np.array([1]), np.array([3]), np.array([9])), [image[:2, 3:10].min()]
    )


K = np.array([[100.0, 0.0, 15.5], [0.0, 100.0, 11.5], [0.0, 0.0, 1.0]])


def test_camera_sees_through_only_footprints_inside_the_image_and_beyond_the_margin() -> None:
    depth = np.full((24, 32), 1.0, dtype=np.float32)
    depth[5, 20] = 0.0  # one pixel without a return
    points = np.array(
        [
            [0.0, 0.0, 0.5],  # centre: free
            [0.0, 0.0, 0.975],  # 2.5 cm in front of the surface: free with margin 2 cm
            [0.0, 0.0, 0.985],  # 1.5 cm in front: not
            [0.0, 0.0, 1.2],  # behind the surface
            [0.079, 0.0, 0.5],  # u = 31.3: its footprint leaves the image
            [(20 - 15.5) * 0.5 / 100, (5 - 11.5) * 0.5 / 100, 0.5],  # on the no-return pixel
            [0.0, 0.0, -0.5],  # behind the camera
            [0.0, 0.0, 0.01],  # footprint wider than max_px
        ]
    )
    frame = DepthFrame(sensor="c", stamp_s=0.0, depth=depth, K=K, world_T_camera=np.eye(4), max_range_m=3.0)
    free = camera_free(points, frame, SeeThroughTest(margin_m=0.02, radius_m=0.005, max_px=8))
    np.testing.assert_array_equal(free, [True, True, False, False, False, False, False, False])


def test_lidar_cone_holding_a_pole_spans_every_azimuth() -> None:
    layout = LidarLayout(n_elevation=5, n_azimuth=36, min_elevation_rad=-0.2, max_elevation_rad=1.5)
    _, i1, k0, k1 = lidar_windows(
        np.array([1.45, 0.0], dtype=np.float32),
        np.array([0.3, 6.26], dtype=np.float32),
        np.array([0.2, 0.05], dtype=np.float32),
        layout,
    )
    assert (k0[0], k1[0]) == (0, 35)  # 1.45 + 0.2 rad > pi / 2: around the pole
    assert i1[0] == 4 and k1[1] >= 36  # the second wraps past azimuth 0 (k1 >= n)
    ranges = np.full(layout.shape, 2.0, dtype=np.float32)
    frame = LidarFrame(
        sensor="l", stamp_s=0.0, ranges=ranges, layout=layout, world_T_sensor=np.eye(4), max_range_m=3.0
    )
    up = np.array([[0.001, 0.0, 0.5]])
    assert not lidar_free(up, frame, SeeThroughTest(margin_m=0.02, radius_m=0.05, max_px=8))[0]
    assert lidar_free(up, frame, SeeThroughTest(margin_m=0.02, radius_m=0.05, max_px=64))[0]
