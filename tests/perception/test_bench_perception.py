"""`vlpsa bench perception` at small sizes, and the culled update against the whole-grid one."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import warp as wp

from services.perception import DepthFrame, Exclusion, LidarFrame, OccupancyConfig, OccupancyMap
from services.perception.backends.block_culling import TileBounds, square_minima
from services.perception.backends.warp_backend import WarpBackend
from vlpsa import bench_perception
from vlpsa.cli import build_parser, main

wp.config.quiet = True
SMALL = ["--width", "64", "--height", "48", "--beams", "16", "--azimuths", "90", "--grid", "30"]


def test_bench_prints_the_table_and_writes_the_json(tmp_path, capsys) -> None:
    out = tmp_path / "perception.json"
    args = build_parser().parse_args(
        ["bench", "perception", *SMALL, "--updates", "3", "--warmup", "1", "--json", str(out)]
    )
    assert args.func(args) == 0
    printed = capsys.readouterr().out
    for word in ("cam_front", "cam_left", "lidar", "update (all 3)", "median ms", "p90 ms", "goal: >= 15 Hz"):
        assert word in printed
    report = json.loads(out.read_text())
    assert report["grid_shape"] == [30, 30, 30]
    assert report["frames"] == "2 x 64x48 depth + 16x90 LiDAR"
    assert report["goal_hz"] == 15.0 and isinstance(report["meets_goal"], bool)
    assert report["samples"] > 1000  # the robot's surface samples, self-filtered in every update
    assert set(report["sensors"]) == {"cam_front", "cam_left", "lidar"}
    for row in [*report["sensors"].values(), report["total"], report["cpu_time"]]:
        assert row["count"] == 3
        assert 0.0 < row["min_ms"] <= row["median_ms"] <= row["p90_ms"]
        assert row["hz"] == pytest.approx(1e3 / row["median_ms"])
    for name, counts in report["counts"].items():
        assert counts["kept"] > 0 and counts["cleared_voxels"] > 0 and counts["hit_voxels"] > 0, name
        assert counts["excluded_self"] > 0, name  # the arm is in every sensor's view


@pytest.mark.skipif(wp.get_cuda_device_count() > 0, reason="a CUDA device is present")
def test_cuda_without_a_device_is_a_clear_error(capsys) -> None:
    assert main(["bench", "perception", *SMALL, "--device", "cuda"]) == 2
    assert "--device cuda: Warp finds no CUDA device" in capsys.readouterr().err


@pytest.mark.parametrize("flag", [["--grid", "0"], ["--updates", "0"], ["--cpu-threads", "3"]])
def test_bad_sizes_are_clear_errors(flag: list[str], capsys) -> None:
    assert main(["bench", "perception", *SMALL, *flag]) == 2
    assert f"bench perception {flag[0]}" in capsys.readouterr().err


def test_tile_bounds_hold_every_rectangle_and_square_minima_are_exact() -> None:
    rng = np.random.default_rng(1)
    image = rng.uniform(0.0, 4.0, (37, 53)).astype(np.float32)
    tiles = TileBounds(image, 4)
    r0, c0 = rng.integers(0, 37, 300), rng.integers(0, 53, 300)
    r1, c1 = np.minimum(r0 + rng.integers(0, 30, 300), 36), np.minimum(c0 + rng.integers(0, 30, 300), 52)
    lowest, highest = tiles.lowest(r0, r1, c0, c1), tiles.highest(r0, r1, c0, c1)
    for k in range(300):
        window = image[r0[k] : r1[k] + 1, c0[k] : c1[k] + 1]
        assert lowest[k] <= window.min() and highest[k] >= window.max()
        tile_rows, tile_cols = (
            slice(4 * (r0[k] // 4), 4 * (r1[k] // 4) + 4),
            slice(4 * (c0[k] // 4), 4 * (c1[k] // 4) + 4),
        )
        assert lowest[k] == image[tile_rows, tile_cols].min()  # no looser than the whole tiles
    squares = square_minima(image, 2)
    for a, side in enumerate((1, 2, 4)):
        for r, c in zip(rng.integers(0, 37 - side + 1, 50), rng.integers(0, 53 - side + 1, 50), strict=True):
            assert squares[a, r, c] == image[r : r + side, c : c + side].min()


@pytest.fixture(scope="module")
def scene_frames() -> tuple[list[DepthFrame | LidarFrame], np.ndarray]:
    """The bench scene at 160x120 and 32x256, plus a camera inside the grid close to the arm."""
    from services.filter.surface_samples import SurfaceSampleSet
    from services.sim.sensors import pose_matrix

    scene = bench_perception.bench_scene(160, 120, 32, 256)
    try:
        camera = scene.sim.scene.cameras[0]
        eye, target = np.array([0.9, 0.3, 0.45]), np.array([0.45, 0.0, 0.1])
        forward = (target - eye) / np.linalg.norm(target - eye)
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        inside = bench_perception.depth_frame(
            scene.sim,
            dataclasses.replace(camera, name="cam_inside"),
            160,
            120,
            pose_matrix(eye, np.stack([right, np.cross(forward, right), forward], axis=1)),
        )
        frames = [*scene.depth, inside, scene.lidar]
    finally:
        scene.sim.close()
    samples = SurfaceSampleSet.from_config()
    return frames, samples.points_world(bench_perception.REACH)


def _integrate(grid: OccupancyMap, frame: DepthFrame | LidarFrame, exclusion: Exclusion):
    if isinstance(frame, DepthFrame):
        return grid.integrate_depth(frame, exclusion)
    return grid.integrate_lidar(frame, exclusion)


def test_culled_update_gives_exactly_the_whole_grid_update(scene_frames) -> None:
    frames, samples = scene_frames
    config = OccupancyConfig(resolution_m=0.02)  # 75^3 cells over the 1.5 m cube; the LiDAR is inside it
    exclusion = Exclusion(samples_world=samples, radius_m=0.04, range_semi_axis_m=0.07)
    whole = OccupancyMap(config, backend=WarpBackend(config, culling=False))
    culled = [OccupancyMap(config, backend=WarpBackend(config, cpu_threads=n)) for n in (1, 2)]
    keep_free = np.zeros(config.shape, dtype=bool)
    keep_free[35:45, 5:20, :8] = True  # some table cells the cameras see
    for grid in (whole, *culled):
        grid.set_keep_free(keep_free)
    for _ in range(2):  # the second pass starts from a non-empty grid and reaches the clamps
        for frame in frames:
            want = _integrate(whole, frame, exclusion)
            assert want.cleared_voxels > 0 and want.hit_voxels > 0 and want.excluded_self > 0, frame.sensor
            for grid in culled:
                assert _integrate(grid, frame, exclusion) == want, frame.sensor
        for grid in culled:
            np.testing.assert_array_equal(grid.log_odds, whole.log_odds)
    assert np.count_nonzero(whole.log_odds == config.min_log_odds) > 0
    assert np.count_nonzero(whole.keep_free & (whole.log_odds > 0.0)) == 0
