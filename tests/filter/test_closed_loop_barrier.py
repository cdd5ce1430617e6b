"""Closed loop, real sim + real filter: the field barrier keeps the robot (and a held box) off obstacles.

Each case drives the TCP straight through an obstacle with a hand-made chunk
(1 s of motion, 0.5 s holding the target) on the ground-truth Poisson field
of the scene (2 cm cells, buffer = sample epsilon = 3 cm). Oracle: the sim's
ground-truth collision monitor (contact onsets, clearance), never the field
the filter reads; the same chunk without the barrier must collide, so each
case is known to be a real test. Beyond "no contact", every moving sample
keeps h > 0 on every tick (the discrete-time rows). A ball moving into the
hand (a mocap track, fields re-solved at 20 Hz) checks dh/dt.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import yaml

import services.sim
from services.filter.config import TrackingConfig
from services.poisson.config import DualGridConfig
from services.sim.ground_truth import VoxelGrid
from services.sim.simulation import Simulation
from tests.filter.closed_loop import ClosedLoopRun, robot_samples, run_scene, samples_cache_dir
from vlpsa.kinematics import FR3Kinematics

END_EFFECTOR = {"fr3_link7", "hand", "left_finger", "right_finger"}
# case: scene, TCP displacement (m, world), whether the object starts in the hand, bodies expected to hit
CASES = {
    "hand_to_wall": ("barrier_wall", (0.3, 0.0, 0.0), False, END_EFFECTOR),
    "hand_to_sphere": ("barrier_sphere", (0.0, 0.35, 0.0), False, END_EFFECTOR),
    "forearm_to_slab": ("barrier_forearm", (0.0, 0.0, 0.25), False, {"fr3_link5"}),
    "held_box_to_wall": ("barrier_wall", (0.3, 0.0, 0.0), True, {"long_box"}),
}


Runs = dict[tuple[str, bool], tuple[Simulation, ClosedLoopRun]]


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> Runs:
    """Lazily computed (case, barrier) -> (sim, run), shared by the tests of this module."""
    kin = FR3Kinematics()
    cache = samples_cache_dir(tmp_path_factory.getbasetemp())
    robot_samples(kin, cache)  # build the cache once

    class LazyRuns(dict):
        def __missing__(self, key: tuple[str, bool]) -> tuple[Simulation, ClosedLoopRun]:
            scene, delta, held, _ = CASES[key[0]]
            self[key] = run_scene(scene, delta, kin, Path(cache), barrier=key[1], held=held)
            return self[key]

    return LazyRuns()


@pytest.mark.parametrize("case", sorted(CASES))
def test_barrier_keeps_min_h_nonnegative_and_the_monitor_sees_no_contact(case: str, runs: Runs) -> None:
    _, run = runs[case, True]
    print(f"{case} with barrier: {run.summary()}")
    assert len(run.min_h) == 1500
    assert all(not math.isnan(h) and h >= 0.0 for h in run.min_h), "min h over the samples, every tick"
    assert run.collisions == [], run.summary()
    assert 0.0 < run.min_clearance_m < 0.05, run.summary()  # clear, but pushed up to the obstacle
    assert run.ok_fraction >= 0.98, run.summary()  # the filter tracked; it did not just brake
    if CASES[case][2]:
        assert [e.grasped for e in run.grasp_events] == [True], run.summary()  # injected, never released
        assert run.object_drift_m < 0.02, run.summary()  # the box stayed in the hand


@pytest.mark.parametrize("case", sorted(CASES))
def test_same_chunk_without_barrier_collides(case: str, runs: Runs) -> None:
    _, run = runs[case, False]
    print(f"{case} without barrier: {run.summary()}")
    expected = CASES[case][3]
    assert run.contact_bodies & expected, run.summary()
    if case == "forearm_to_slab":
        assert not run.contact_bodies & END_EFFECTOR, run.summary()  # the forearm, not the hand, hits
    if case == "held_box_to_wall":
        first = run.collisions[0]
        assert "long_box" in (first.body_a, first.body_b), run.summary()  # the box reaches the wall first


@pytest.mark.parametrize("case", sorted(CASES))
def test_moving_samples_stay_strictly_inside_the_free_set(case: str, runs: Runs) -> None:
    """Every tick, every sample that moves keeps h > 0 (the discrete-time rows, tricubic field)."""
    _, run = runs[case, True]
    assert min(run.min_h_moving) > 0.0, run.summary()


def test_chatter_at_the_wall_comes_from_the_clf_slack_weight(runs: Runs, tmp_path_factory) -> None:
    """Pushed against the wall, the default CLF (slack weight 1e4) swings the joints at the acceleration
    limit while the TCP stays put; with slack weight 1 the same barrier rows hold the hand still."""
    _, default = runs["hand_to_wall", True]
    kin = FR3Kinematics()
    cache = samples_cache_dir(tmp_path_factory.getbasetemp())
    soft = TrackingConfig(slack_weight=1.0)
    _, calm = run_scene("barrier_wall", (0.3, 0.0, 0.0), kin, Path(cache), barrier=True, tracking=soft)
    figures = {"default": default.chatter(), "slack_weight=1": calm.chatter()}
    print(f"last 0.5 s at the wall: {figures}")
    assert calm.collisions == [] and min(calm.min_h_moving) > 0.0, calm.summary()
    assert figures["slack_weight=1"]["mean_step"] < 1e-3 < figures["default"]["mean_step"]


def _moving_ball_scene(path: Path) -> Path:
    """barrier_sphere's ball on a mocap track: from 0.1 m off the hand's side to 2 cm into it at 1.5 s."""
    scene = yaml.safe_load(
        (Path(services.sim.__file__).parent / "scenes" / "barrier_sphere.yaml").read_text()
    )
    ball = scene["bodies"].pop(0)
    assert ball["name"] == "ball"
    scene["name"] = "barrier_moving_ball"
    scene["dynamic"] = [
        {
            "name": "ball",
            "shape": "sphere",
            "radius": 0.05,
            "centre": [0.31, 0.215, 0.5],  # y from 0.30 (t = 0) to 0.13 (t = 1.5 s), peak speed 0.18 m/s
            "axis": [0.0, 1.0, 0.0],
            "amplitude_m": 0.085,
            "period_s": 3.0,
            "phase_deg": 90.0,
            "rgba": ball["rgba"],
        }
    ]
    path.write_text(yaml.safe_dump(scene))
    return path


# The moving ball's field: 1 cm cells (the 2 cm ones move the rasterised ball in 2 cm steps, which drop
# h at the hand by up to 8e-3 m^2 from one field to the next, more than any margin), as the paper's
# dual level: a 2 cm coarse level over the arm's reach and a 1 cm window around hand and ball.
MOVING_GRID = VoxelGrid(
    min_corner_m=(-0.35, -0.4, -0.1), size_m=(1.1, 0.8, 1.1), spacing_m=0.01
)  # the elbow: x -0.23
MOVING_WINDOW = DualGridConfig(
    coarsen_factor=2, fine_min_corner_m=(0.1, -0.25, 0.3), fine_size_m=(0.4, 0.6, 0.35)
)


@pytest.mark.parametrize("barrier", [True, False])
def test_a_ball_moving_into_the_hand(barrier: bool, tmp_path_factory: pytest.TempPathFactory) -> None:
    """dh/dt from successive fields (20 Hz): with the barrier the hand backs away, h > 0 every tick."""
    kin = FR3Kinematics()
    cache = samples_cache_dir(tmp_path_factory.getbasetemp())
    scene = _moving_ball_scene(tmp_path_factory.mktemp("scene") / "moving_ball.yaml")
    field = {"grid": MOVING_GRID, "dual": MOVING_WINDOW} if barrier else {}  # without: only contacts count
    _, run = run_scene(str(scene), (0.0, 0.0, 0.0), kin, Path(cache), barrier=barrier, **field)
    print(f"moving ball {'with' if barrier else 'without'} barrier: {run.summary()}")
    assert run.solves == 30  # a field every 50 ms
    if barrier:
        assert min(run.min_h_moving) > 0.0 and run.collisions == [], run.summary()
        assert run.ok_fraction >= 0.98, run.summary()
    else:
        assert "ball" in run.contact_bodies, run.summary()
