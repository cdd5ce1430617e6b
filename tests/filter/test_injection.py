"""Grasp-triggered sample injection (paper Sec. III-B) in closed loop: carrying a box past a low bar.

Scene carry_under_bar: the hand alone clears the bar, the tall box it holds
(hanging 12 cm below the fingertips) does not. The box's samples come from
the grasp event the sim node would publish (GraspWatcher: the inflated
bounding box in the hand frame, epsilon_O = 2 cm <= the filter's 3 cm).
With them the barrier keeps the box off the bar; without them (VLPSA-NI)
the filter protects only the robot and the box hits. Oracle: the sim's
ground-truth monitor (the held box is an actor).
"""

from __future__ import annotations

import math

import pytest

from tests.filter.closed_loop import ClosedLoopRun, robot_samples, run_scene, samples_cache_dir
from vlpsa.kinematics import FR3Kinematics

ROBOT = {"fr3_link7", "hand", "left_finger", "right_finger"}
CARRY = (0.343, 0.0, 0.0)  # TCP from x = 0.307 to 0.65 at the home height, past the bar at x = 0.45
OFFSET = (0.0, 0.0, 0.05)  # box centre 5 cm below the TCP (TCP z points down)


@pytest.fixture(scope="module")
def carries(tmp_path_factory: pytest.TempPathFactory) -> dict[bool, ClosedLoopRun]:
    kin = FR3Kinematics()
    cache = samples_cache_dir(tmp_path_factory.getbasetemp())
    robot_samples(kin, cache)
    out = {}
    for inject in (True, False):
        _, out[inject] = run_scene(
            "carry_under_bar",
            CARRY,
            kin,
            cache,
            barrier=True,
            held=True,
            inject=inject,
            grasp_offset_m=OFFSET,
        )
        print(f"carry {'with' if inject else 'without'} injection: {out[inject].summary()}")
    return out


def test_with_injection_the_held_box_never_touches_the_bar(carries: dict[bool, ClosedLoopRun]) -> None:
    run = carries[True]
    assert [e.grasped for e in run.grasp_events] == [True]  # injected on the first tick, never released
    assert len(run.grasp_events[0].points_in_hand_m) > 0
    assert all(not math.isnan(h) and h >= 0.0 for h in run.min_h)
    assert min(run.min_h_moving) > 0.0, run.summary()  # the box's samples too, every tick
    assert run.collisions == [], run.summary()
    assert run.min_clearance_m > 0.0, run.summary()
    assert run.object_drift_m < 0.02, run.summary()  # still held as at the grasp
    assert run.ok_fraction >= 0.98, run.summary()
    assert max(p[0] for p in run.tcp) < 0.45, run.summary()  # it did not carry the box through the bar


def test_without_injection_the_box_hits_the_bar_while_the_hand_clears_it(
    carries: dict[bool, ClosedLoopRun],
) -> None:
    run = carries[False]
    assert run.grasp_events == []  # VLPSA-NI: the filter never hears of the box
    assert ("bar", "tall_box") in run.contact_pairs, run.summary()
    assert not run.contact_bodies & ROBOT, run.summary()  # the hand alone would have cleared it
    assert run.ok_fraction >= 0.98, run.summary()
