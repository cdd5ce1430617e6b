"""Closed loop, real sim + real filter: the field barrier keeps the robot (and a held box) off obstacles.

Each case drives the TCP straight through an obstacle with a hand-made chunk
(1 s of motion, 0.5 s holding the target) on the ground-truth Poisson field
of the scene (2 cm cells, buffer = sample epsilon = 3 cm). Oracle: the sim's
ground-truth collision monitor (contact onsets, clearance), never the field
the filter reads; the same chunk without the barrier must collide, so each
case is known to be a real test.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest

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


@pytest.mark.xfail(
    strict=True,
    reason="known filter/field behaviour: the moving samples reach h = 0 (slide into the buffered set) near"
    " obstacle edges, where the interpolated central-difference grad h under-predicts the fall of the"
    " trilinear h (measured 7x at the slab's edge), so the CBF row does not hold them back",
)
@pytest.mark.parametrize("case", sorted(CASES))
def test_moving_samples_stay_strictly_inside_the_free_set(case: str, runs: Runs) -> None:
    _, run = runs[case, True]
    assert min(run.min_h_moving) > 0.0, run.summary()
