"""The Warp kernels against the numpy reference on every device there is (cpu always, cuda where present).

A GPU box without MuJoCo runs the sim-frame cases from frames saved here:
`python -c "from tests.perception.test_kernels import save_arm_frames as s; s('frames.pkl')"`,
then `VLPSA_KERNEL_FRAMES=frames.pkl pytest -k cuda tests/perception/test_kernels.py` there.
"""

from __future__ import annotations

import dataclasses
import os
import pickle
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import warp as wp

from services.perception import DepthFrame, Exclusion, LidarFrame, OccupancyConfig, OccupancyMap
from services.perception.backends.block_culling import TILE, TileBounds
from services.perception.backends.warp_backend import WarpBackend
from services.perception.kernels.depth_image import prepare_depth, tile_bounds
from services.perception.sensor_frames import flying_pixels
from tests.perception.test_occupancy import _plane, _wall_sweep

DEVICES = ["cpu"] + (["cuda"] if wp.get_cuda_device_count() > 0 else [])


# The GPU's path (whole-grid update, depth images prepared on the device, several threads per
# sample's exclusion window) also runs on the CPU, so CI checks its kernels against numpy.
GPU_PATH = {"culling": False, "device_images": True, "threads_per_sample": 5}
VARIANTS = [("cpu", None), ("cpu", "gpu_path")] + [("cuda", None)] * (len(DEVICES) > 1)


def _pair(
    config: OccupancyConfig, device: str, variant: str | None = None
) -> tuple[OccupancyMap, OccupancyMap]:
    reference = OccupancyMap(dataclasses.replace(config, backend="numpy"))
    config = dataclasses.replace(config, backend="warp", device=device)
    backend = WarpBackend(config, **GPU_PATH) if variant == "gpu_path" else None
    return reference, OccupancyMap(config, backend=backend)


def _integrate(grid: OccupancyMap, frame: DepthFrame | LidarFrame, exclusion: Exclusion | None):
    if isinstance(frame, DepthFrame):
        return grid.integrate_depth(frame, exclusion)
    return grid.integrate_lidar(frame, exclusion)


@pytest.mark.parametrize(("device", "variant"), VARIANTS)
def test_synthetic_plane_and_wall_agree_exactly(device: str, variant: str | None) -> None:
    config = OccupancyConfig(min_corner_m=(0.0, -0.6, 0.0), size_m=(1.2, 1.2, 1.0), resolution_m=0.02)
    reference, kernels = _pair(config, device, variant)
    depth = np.full((24, 32), 0.5, dtype=np.float32)
    depth[3, 4], depth[5, 6], depth[7, 8] = np.nan, -1.0, 0.0
    for frame in (_plane(depth), _wall_sweep(0.905), _plane()):
        assert _integrate(kernels, frame, None) == _integrate(reference, frame, None)
    np.testing.assert_array_equal(kernels.log_odds, reference.log_odds)


def _sim_arm_frames() -> dict[str, Any]:
    """Every sensor's frame of the sim with the arm reaching into view, its samples and the test grid."""
    from services.filter.surface_samples import SurfaceSampleSet
    from services.sim import SimConfig, Simulation
    from tests.perception.sim_frames import all_frames, set_arm
    from tests.perception.test_live_map_sim import GRID, REACH

    sim = Simulation(SimConfig(seed=0))
    sim.reset(0)
    set_arm(sim, REACH)
    samples = SurfaceSampleSet.from_config()
    samples.set_gripper_width(sim.gripper_width_m)
    frames = all_frames(sim)
    sim.close()
    return {"frames": frames, "samples": samples.points_world(REACH), "grid": GRID}


def save_arm_frames(path: str) -> None:
    Path(path).write_bytes(pickle.dumps(_sim_arm_frames()))


@pytest.fixture(scope="module")
def arm_frames() -> dict[str, Any]:
    saved = os.environ.get("VLPSA_KERNEL_FRAMES")
    return pickle.loads(Path(saved).read_bytes()) if saved else _sim_arm_frames()


@pytest.mark.parametrize("rim_px", [0, 2])
@pytest.mark.parametrize(("device", "variant"), VARIANTS)
def test_sim_frames_with_the_arm_excluded_agree_with_numpy(
    device: str, variant: str | None, rim_px: int, arm_frames: dict[str, Any]
) -> None:
    frames, samples, grid = arm_frames["frames"], arm_frames["samples"], arm_frames["grid"]
    exclusion = Exclusion(samples_world=samples, radius_m=0.04, range_semi_axis_m=0.07, camera_rim_px=rim_px)
    reference, kernels = _pair(grid, device, variant)
    keep_free = np.zeros(grid.shape, dtype=bool)
    keep_free[25:35, 20:30, :5] = True  # some table cells
    reference.set_keep_free(keep_free)
    kernels.set_keep_free(keep_free)
    for frame in frames:
        want, got = _integrate(reference, frame, exclusion), _integrate(kernels, frame, exclusion)
        assert want.excluded_self > 0 and want.excluded_target > 0 and want.cleared_voxels > 0
        for name, value in dataclasses.asdict(want).items():
            # float32 rounding may move a return across a cell face or an ellipsoid's boundary
            assert abs(getattr(got, name) - value) <= max(3, 1e-3 * value), (frame.sensor, name)
    differ = np.count_nonzero(kernels.log_odds != reference.log_odds)
    assert differ <= 1e-3 * reference.log_odds.size
    occupied_differ = np.count_nonzero(kernels.occupied() != reference.occupied())
    assert occupied_differ <= 5e-3 * np.count_nonzero(reference.occupied())


@pytest.mark.parametrize("jump_m", [0.0, 0.03])
@pytest.mark.parametrize("device", DEVICES)
def test_depth_preparation_on_the_device_matches_the_host(device: str, jump_m: float) -> None:
    """prepare_depth / tile_bounds give exactly drop_flying_pixels, the clearing image, TileBounds."""
    rng = np.random.default_rng(3)
    depth = (1.0 + 0.01 * rng.standard_normal((37, 53))).astype(np.float32)  # 53 columns: a cut tile
    depth[10:20, 20:30] = 0.6  # a step: its edge pixels are no flying pixels (alike neighbours)
    spikes = rng.random(depth.shape) < 0.05
    depth[spikes] = rng.uniform(0.2, 3.0, np.count_nonzero(spikes))  # mostly flying pixels
    for value, where in ((np.nan, 0.02), (np.inf, 0.01), (0.0, 0.03), (-1.0, 0.01), (2.5, 0.02)):
        depth[rng.random(depth.shape) < where] = value  # 2.5 m: beyond the range below
    max_range = 2.0
    flying = flying_pixels(depth, jump_m) if jump_m > 0 else np.zeros(depth.shape, dtype=bool)
    assert jump_m == 0 or np.count_nonzero(flying) > 50
    want_returns = np.where(flying, np.float32(np.nan), depth)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(want_returns) & (want_returns > 0) & (want_returns <= max_range)
    want_clearing = np.where(valid, want_returns, np.float32(0.0)).astype(np.float32)
    want_tiles = TileBounds(want_clearing, TILE)

    raw = wp.array(depth, dtype=wp.float32, device=device)
    returns, clearing = (wp.empty(depth.shape, dtype=wp.float32, device=device) for _ in range(2))
    wp.launch(
        prepare_depth, dim=depth.shape, inputs=[raw, jump_m, max_range, returns, clearing], device=device
    )
    tiles = -(-depth.shape[0] // TILE), -(-depth.shape[1] // TILE)
    bounds = wp.empty((2, *tiles), dtype=wp.float32, device=device)
    wp.launch(tile_bounds, dim=tiles, inputs=[clearing, TILE, bounds], device=device)
    np.testing.assert_array_equal(returns.numpy(), want_returns)  # NaN where NaN, bit for bit elsewhere
    np.testing.assert_array_equal(clearing.numpy(), want_clearing)
    np.testing.assert_array_equal(bounds.numpy()[0], want_tiles.low)
    np.testing.assert_array_equal(bounds.numpy()[1], want_tiles.high)


def test_a_fixed_lidar_s_footprint_table_gives_the_grid_the_per_cell_test_gives(
    arm_frames: dict[str, Any],
) -> None:
    frames, samples, grid = arm_frames["frames"], arm_frames["samples"], arm_frames["grid"]
    lidar = next(f for f in frames if isinstance(f, LidarFrame))
    exclusion = Exclusion(samples_world=samples, radius_m=0.04, range_semi_axis_m=0.07)
    config = dataclasses.replace(grid, backend="warp", device="cpu")
    tabled = WarpBackend(config, fixed_sensors=True)
    direct = OccupancyMap(config, backend=WarpBackend(config, fixed_sensors=False))
    table_map = OccupancyMap(config, backend=tabled)
    wall = dataclasses.replace(_wall_sweep(0.905), sensor="wall")
    assert lidar.sensor != wall.sensor
    # the sim's LiDAR three times (the table is built the second time), the wall's sensor twice
    for frame in (lidar, lidar, wall, lidar, wall):
        want, got = direct.integrate_lidar(frame, exclusion), table_map.integrate_lidar(frame, exclusion)
        assert got == want
    assert tabled._fixed is not None and tabled._fixed.built == 2  # "lidar" of the sim, then the wall's
    np.testing.assert_array_equal(table_map.log_odds, direct.log_odds)
    # a LiDAR that moves every frame never builds one
    moving = WarpBackend(config, fixed_sensors=True)
    moved = OccupancyMap(config, backend=moving)
    for k in range(3):
        pose = lidar.world_T_sensor.copy()
        pose[0, 3] += 0.01 * k
        moved.integrate_lidar(dataclasses.replace(lidar, sensor="moving", world_T_sensor=pose), exclusion)
    assert moving._fixed.built == 0
