"""LiveMap on the real sim (MuJoCo, depth rendered offscreen): self-filtering, clearing, targets, stamps.

The test grid is 2 cm with cell faces at odd centimetres, so the scene's faces
(at even centimetres) cross cell centres and a face's cells are the one layer
with |signed distance of the centre| < 1 cm. Recall of a body = the fraction
of those cells marked; faces no sensor sees (bottoms, the sides turned to the
robot) count too, so 1.0 is out of reach.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial import cKDTree

from services.perception import LiveMap, OccupancyConfig, SelfFilterConfig, TargetClearingConfig
from services.perception.live_map import REJECT_OUT_OF_ORDER, REJECT_STALE
from services.sim import SimConfig, Simulation
from tests.perception.sim_frames import all_frames, depth_frame, set_arm, signed_distance
from vlpsa import fr3

GRID = OccupancyConfig(
    min_corner_m=(-0.11, -0.61, -0.05), size_m=(1.2, 1.2, 0.6), resolution_m=0.02, backend="numpy"
)
HALF_DIAGONAL = GRID.cell_half_diagonal_m
# The hand over the bin, the forearm across the cameras' view of the clutter.
REACH = np.array([0.35, 0.6, 0.0, -1.9, 0.0, 2.5, 0.8])
CLUTTER_RECALL = {"table": 0.8, "post": 0.35, "can": 0.35, "crate": 0.35, "block": 0.35}


@pytest.fixture(scope="module")
def sim() -> Simulation:
    s = Simulation(SimConfig(seed=0))
    yield s
    s.close()


def _live(sim: Simulation, *, self_filter: bool = True, targets: bool = False) -> LiveMap:
    live = LiveMap(GRID, SelfFilterConfig(enabled=self_filter), TargetClearingConfig(enabled=targets))
    live.set_gripper_width(sim.gripper_width_m)
    return live


def _integrate(live: LiveMap, sim: Simulation) -> None:
    live.add_joint_state(sim.time_s, sim.q)
    for frame in all_frames(sim):
        report = live.integrate_depth(frame) if hasattr(frame, "depth") else live.integrate_lidar(frame)
        assert report.accepted, report.detail


def _band(live: LiveMap, body: object) -> np.ndarray:
    centres = live.map.cell_centres().reshape(-1, 3)
    return (np.abs(signed_distance(body, centres)) < 0.5 * GRID.resolution_m).reshape(live.map.shape)


def _near_scene(live: LiveMap, sim: Simulation, distance_m: float) -> np.ndarray:
    centres = live.map.cell_centres().reshape(-1, 3)
    near = np.zeros(len(centres), dtype=bool)
    for body in sim.obstacle_states():
        near |= signed_distance(body, centres) <= distance_m
    return near.reshape(live.map.shape)


def test_arm_in_view_marks_no_cell_near_the_robot_and_marks_the_clutter(sim: Simulation) -> None:
    sim.reset(0)
    set_arm(sim, REACH)
    unfiltered, live = _live(sim, self_filter=False), _live(sim)
    _integrate(unfiltered, sim)
    _integrate(live, sim)
    samples = cKDTree(live.samples.points_world(sim.q))
    centres = live.map.cell_centres()
    d_unfiltered, _ = samples.query(centres[unfiltered.map.occupied()])
    assert np.count_nonzero(d_unfiltered < 0.02) > 300  # without the filter the arm is an obstacle
    # A hit within r_E = 4 cm of a sample is dropped, so no cell centre lies within
    # r_E - half a cell diagonal (2.27 cm) of one.
    occupied = live.map.occupied()
    d, _ = samples.query(centres[occupied])
    assert live.exclusion_radius_m == pytest.approx(0.04, abs=1e-4)
    assert d.min() > live.exclusion_radius_m - HALF_DIAGONAL
    # Everything marked is scene geometry (within two half diagonals of a geom) ...
    assert np.all(_near_scene(live, sim, 2 * HALF_DIAGONAL)[occupied])
    # ... and each clutter body is found.
    bodies = {b.name: b for b in sim.obstacle_states()}
    for name, least in CLUTTER_RECALL.items():
        band = _band(live, bodies[name])
        assert occupied[band].mean() >= least, name
    excluded = {sensor: t.excluded_self for sensor, t in live.totals.items()}
    assert excluded["cam_front"] > 1000 and excluded["cam_left"] > 1000 and excluded["lidar"] > 50


def test_a_cell_the_moving_ball_left_is_cleared_by_forward_projection(sim: Simulation) -> None:
    sim.reset(0)
    live = _live(sim)
    _integrate(live, sim)
    ball = next(b for b in sim.obstacle_states() if b.name == "ball")
    was_ball = _band(live, ball) & live.map.occupied()
    assert np.count_nonzero(was_ball) >= 15
    start = ball.position.copy()
    for _ in range(1500):  # let it move at least 15 cm (the arm holds at home)
        sim.command(np.zeros(fr3.N_JOINTS))
        sim.step()
        moved = next(b for b in sim.obstacle_states() if b.name == "ball")
        if np.linalg.norm(moved.position - start) > 0.15:
            break
    assert np.linalg.norm(moved.position - start) > 0.15
    left = was_ball & ~_near_scene(live, sim, 2 * HALF_DIAGONAL)
    assert np.count_nonzero(left) >= 10
    before = live.map.log_odds[left].copy()
    _integrate(live, sim)
    assert np.all(live.map.log_odds[left] < before)  # every one seen through at least once
    # Three hits (both cameras, the LiDAR) saturate at L = 1.9, which three misses of 0.4 take
    # below logit(0.7) = 0.847, and only cam_left sees where the ball was: it moved along
    # cam_front's line of sight. So three rounds clear it (the first one above).
    for _ in range(2):
        _integrate(live, sim)
    assert not live.map.occupied()[left].any()
    assert live.map.occupied()[_band(live, moved)].mean() > 0.3  # and the ball is seen where it is now


def test_target_clearing_leaves_the_cube_and_its_support_free(sim: Simulation) -> None:
    task = sim.reset(0)
    plain, live = _live(sim), _live(sim, targets=True)
    live.set_task(task)
    _integrate(plain, sim)
    _integrate(live, sim)
    centres = live.map.cell_centres().reshape(-1, 3)
    cube = np.all(np.abs(centres - task.object_pose.position) <= task.object_half_extents + 0.01, axis=1)
    cube = cube.reshape(live.map.shape)
    assert np.count_nonzero(plain.map.occupied() & cube) >= 5  # the cube is seen ...
    assert not live.map.occupied()[cube].any()  # ... and kept free
    under = np.abs(centres[:, :2] - task.object_pose.position[:2]) <= task.object_half_extents[:2] + 0.02
    support = (np.all(under, axis=1) & (np.abs(centres[:, 2]) < 0.01)).reshape(live.map.shape)
    assert np.count_nonzero(plain.map.occupied() & support) >= 4 and not live.map.occupied()[support].any()
    assert live.totals["cam_front"].excluded_target > 100
    # The bin's walls outside the place box and its margin stay obstacles.
    place = live.targets[1]
    outside_place = ~place.contains(centres).reshape(live.map.shape)
    walls = np.zeros(live.map.shape, dtype=bool)
    for body in sim.obstacle_states():
        if body.name.startswith("bin_wall"):
            walls |= _band(live, body)
    assert np.count_nonzero(live.map.occupied() & walls & outside_place) >= 20


def test_stale_and_out_of_order_frames_are_rejected_and_counted(sim: Simulation) -> None:
    sim.reset(0)
    live = _live(sim)
    frame = depth_frame(sim, "cam_front")
    assert live.integrate_depth(frame).reason == REJECT_STALE  # no joint state yet
    live.add_joint_state(0.0, sim.q)
    live.add_joint_state(0.5, sim.q)
    late = live.integrate_depth(dataclasses.replace(frame, stamp_s=0.6))  # 0.1 s past the newest state
    assert not late.accepted and late.reason == REJECT_STALE and "after the newest joint state" in late.detail
    assert not live.map.log_odds.any()
    assert live.integrate_depth(dataclasses.replace(frame, stamp_s=0.3)).accepted
    older = live.integrate_depth(dataclasses.replace(frame, stamp_s=0.2))
    assert older.reason == REJECT_OUT_OF_ORDER
    totals = live.totals["cam_front"]
    assert totals.frames == 1 and totals.rejected == {REJECT_STALE: 2, REJECT_OUT_OF_ORDER: 1}
    with pytest.raises(ValueError, match="before the newest"):
        live.add_joint_state(0.1, sim.q)
    np.testing.assert_allclose(live.history.at(0.25), sim.q)
