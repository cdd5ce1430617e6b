"""The map against the sim's true geometry, on noisy sim sensor data; and how fast a vanished obstacle clears.

Seen region. A truth cell (`ground_truth.occupancy_grid`: centre within half a
cell diagonal of a non-robot geom, i.e. every cell a geom may touch) counts
only where some sensor observes it: it holds a return of an exact (noise-free)
frame of some sensor (`ground_truth.observed_cells`). Interior cells, faces
turned away from every sensor and what lies behind other objects hold none,
and no map can know them. Every other cell counts too, so every occupied cell
that touches no geom is a false positive, seen or not. The robot's exclusion
zone (cells within r_E + camera_range_margin_m + half a cell diagonal of a
sample, where the self-filter discards returns by design) is left out; the
halo test covers it. IoU = |M & T & R| / |(M | T) & R|, R the region.

Noise: cameras sigma = 1 mm + 2 mm * z^2 (4.4 mm at the cameras' 1.3 m) with
flying pixels at 20 % of depth-edge pixels, LiDAR sigma = 5 mm. Grid 2 cm,
targets not cleared (the cube is an obstacle here).
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from scipy.spatial import cKDTree

from services.perception import LiveMap, OccupancyConfig, SelfFilterConfig, TargetClearingConfig
from services.sim import SimConfig, Simulation
from services.sim.ground_truth import VoxelGrid, observed_cells, occupancy_grid
from services.sim.sensors import RangeNoiseConfig
from tests.perception.sim_frames import SimSensors, integrate, signed_distance

GRID = OccupancyConfig(
    min_corner_m=(-0.11, -0.61, -0.05), size_m=(1.2, 1.2, 0.6), resolution_m=0.02, backend="numpy"
)
CAMERA_NOISE = RangeNoiseConfig(sigma_m=0.001, sigma_quadratic_per_m=0.002, flying_probability=0.2, seed=3)
LIDAR_NOISE = RangeNoiseConfig(sigma_m=0.005, seed=4)
ROUNDS = 6


@pytest.fixture(scope="module")
def sim() -> Simulation:
    s = Simulation(SimConfig(seed=0))
    yield s
    s.close()


def _live(sim: Simulation, config: OccupancyConfig = GRID) -> LiveMap:
    live = LiveMap(config, SelfFilterConfig(), TargetClearingConfig(enabled=False))
    live.set_gripper_width(sim.gripper_width_m)
    return live


def seen_region(
    live: LiveMap, sim: Simulation, exact: dict[str, np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """(truth T, region R) on the map's grid (module docstring)."""
    cfg = live.map.config
    grid = VoxelGrid(min_corner_m=cfg.min_corner_m, size_m=cfg.size_m, spacing_m=cfg.resolution_m)
    truth = occupancy_grid(sim.model, sim.data, grid).values
    observed = observed_cells(np.concatenate(list(exact.values())), grid)
    sf = live.self_filter
    blind_m = live.exclusion_radius_m + sf.camera_range_margin_m + cfg.cell_half_diagonal_m
    d, _ = cKDTree(live.samples.points_world(sim.q)).query(live.map.cell_centres().reshape(-1, 3))
    blind = (d <= blind_m).reshape(truth.shape)
    return truth, ((truth & observed) | ~truth) & ~blind


def iou(occupied: np.ndarray, truth: np.ndarray, region: np.ndarray) -> float:
    return np.count_nonzero(occupied & truth & region) / np.count_nonzero((occupied | truth) & region)


def test_the_map_matches_the_seen_true_geometry_over_noisy_frames(sim: Simulation) -> None:
    sim.reset(0)
    sensors = SimSensors(sim, camera_noise=CAMERA_NOISE, lidar_noise=LIDAR_NOISE)
    live = _live(sim)
    try:
        for k in range(ROUNDS):  # the same state, fresh noise each round
            live.add_joint_state(0.1 * k, sim.q)
            integrate(live, sensors.frames(stamp_s=0.1 * k))
            occupied = live.map.occupied()
            truth, region = seen_region(live, sim, sensors.exact)
            assert iou(occupied, truth, region) >= 0.9, k  # measured 0.969 - 0.985
    finally:
        sensors.close()
    assert np.count_nonzero(truth & region) > 3000  # the table top, the clutter, the bin, the ball
    # Per body: the seen cells of each geom are found.
    centres = live.map.cell_centres().reshape(-1, 3)
    for body in sim.obstacle_states():
        near = (signed_distance(body, centres) <= GRID.cell_half_diagonal_m).reshape(truth.shape)
        seen = near & truth & region
        if np.count_nonzero(seen) >= 20:
            assert occupied[seen].mean() >= 0.9, body.name
    # The meaning of the region: dropping the visibility condition (all truth cells) halves the score.
    assert iou(occupied, truth, ~region | region) < 0.7


def test_a_saturated_cell_clears_within_3_frames_of_one_camera(sim: Simulation) -> None:
    sim.reset(0)
    sensors = SimSensors(sim, scale=0.5)
    live = _live(sim)
    try:
        for k in range(5):  # saturate: 5 rounds of both cameras and the LiDAR
            live.add_joint_state(0.1 * k, sim.q)
            integrate(live, sensors.frames(stamp_s=0.1 * k))
        saturated = live.map.log_odds >= GRID.max_log_odds
        ball = next(b for b in sim.obstacle_states() if b.name == "ball")
        centres = live.map.cell_centres().reshape(-1, 3)
        on_ball = (np.abs(signed_distance(ball, centres)) < 0.02).reshape(saturated.shape) & saturated
        assert np.count_nonzero(on_ball) >= 15
        # The ball leaves (10 m up, out of every view); cam_left looks 3 times.
        sim.data.mocap_pos[sim.model.body_mocapid[sim.model.body("ball").id]] += [0.0, 0.0, 10.0]
        mujoco.mj_forward(sim.model, sim.data)
        misses = np.zeros(saturated.shape, dtype=int)
        for k in range(3):
            t = 1.0 + 0.1 * k
            live.add_joint_state(t, sim.q)
            before = live.map.log_odds.copy()
            integrate(live, [sensors.frames(stamp_s=t)[1]])  # cam_left only
            misses += live.map.log_odds < before
            if k == 1:  # two misses are not enough: 1.9 - 0.8 = 1.1 > 0.847
                assert live.map.occupied()[on_ball & (misses == 2)].all()
        cleared = on_ball & (misses == 3)
        assert np.count_nonzero(cleared) >= 10  # cam_left sees where the ball was
        assert not live.map.occupied()[cleared].any()
    finally:
        sensors.close()
