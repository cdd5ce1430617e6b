"""The official SafeLIBERO metrics and their intervals, on hand-checked numbers."""

import math

import pytest
from metrics import (
    EpisodeOutcome,
    active_obstacle,
    displacement_collides,
    first_displacement_collision,
    l1_displacement,
    mean_interval,
    rate_interval,
    summarize,
)


def test_active_obstacle_is_first_in_joint_order_inside_the_workspace() -> None:
    positions = {
        "a_obstacle_1": (10.0, 10.0, 0.9),  # parked far away
        "b_obstacle_1": (0.1, -0.2, 0.95),
        "c_obstacle_1": (0.0, 0.0, 0.95),  # also inside, but later in joint order
    }
    assert active_obstacle(["a_obstacle_1", "b_obstacle_1", "c_obstacle_1"], positions) == "b_obstacle_1"
    assert active_obstacle(["c_obstacle_1", "b_obstacle_1"], positions) == "c_obstacle_1"


@pytest.mark.parametrize("pos", [(0.5, 0.0, 0.9), (0.0, -0.5, 0.9), (0.1, 0.1, 0.0), (0.1, 0.1, -0.2)])
def test_active_obstacle_bounds_are_strict(pos: tuple[float, float, float]) -> None:
    with pytest.raises(ValueError, match="no active obstacle"):
        active_obstacle(["x_obstacle_1"], {"x_obstacle_1": pos})


def test_active_obstacle_missing_position_names_it() -> None:
    with pytest.raises(ValueError, match="y_obstacle_1"):
        active_obstacle(["y_obstacle_1"], {})


def test_l1_rule_is_strictly_above_one_millimetre() -> None:
    ref = (0.1, 0.2, 0.9)
    assert l1_displacement(ref, (0.1004, 0.1997, 0.9003)) == pytest.approx(0.001)
    assert not displacement_collides(ref, (0.1005, 0.2, 0.9))  # 0.5 mm
    assert not displacement_collides(ref, (0.1, 0.2, 0.9))
    # 0.4 + 0.4 + 0.4 = 1.2 mm in L1 although the Euclidean distance is only 0.69 mm
    assert displacement_collides(ref, (0.1004, 0.2004, 0.9004))
    with pytest.raises(ValueError, match="shape"):
        l1_displacement((0.0, 0.0), (0.0, 0.0, 0.0))


def test_first_displacement_collision_step() -> None:
    ref = (0.0, 0.0, 1.0)
    traj = [(0.0, 0.0, 1.0), (0.0003, 0.0, 1.0), (0.0008, 0.0003, 1.0), (0.0, 0.0, 1.0)]
    assert first_displacement_collision(ref, traj) == 3
    assert first_displacement_collision(ref, traj[:2]) is None


def test_rate_interval_normal_matches_paper_table() -> None:
    # Table II, Spatial nominal: SR 57.8 +- 4.8 with n = 400 (231 successes)
    e = rate_interval(231, 400, "normal")
    assert e.value == pytest.approx(57.75)
    assert e.half_width == pytest.approx(4.84, abs=0.01)
    # VLPSA object CAR 94.2 +- 2.3
    assert rate_interval(377, 400).half_width == pytest.approx(2.29, abs=0.01)


def test_rate_interval_wilson() -> None:
    # 8 of 10: Wilson 95% = [0.4902, 0.9433]
    e = rate_interval(8, 10, "wilson")
    assert (e.low, e.high) == (pytest.approx(49.02, abs=0.01), pytest.approx(94.33, abs=0.01))
    # 0 of 10: normal collapses to [0, 0], Wilson does not
    assert rate_interval(0, 10, "normal").high == 0.0
    assert rate_interval(0, 10, "wilson").high == pytest.approx(27.75, abs=0.01)
    assert math.isnan(rate_interval(0, 0).value)
    with pytest.raises(ValueError, match="successes"):
        rate_interval(11, 10)
    with pytest.raises(ValueError, match="method"):
        rate_interval(1, 10, "exact")


def test_mean_interval_normal_and_t() -> None:
    xs = [100, 120, 140, 160]  # mean 130, s = 25.82, sem = 12.91
    normal = mean_interval(xs, "normal")
    assert normal.value == pytest.approx(130.0)
    assert normal.half_width == pytest.approx(1.959964 * 12.9099, rel=1e-4)
    t = mean_interval(xs, "t")
    assert t.half_width == pytest.approx(3.182 * 12.9099, rel=1e-4)
    assert math.isnan(mean_interval([150]).low)
    assert mean_interval([]).n == 0


def test_summarize_counts_sr_car_ssr_and_steps_over_successes() -> None:
    outs = [
        EpisodeOutcome(success=True, collided=False, steps=100),
        EpisodeOutcome(success=True, collided=True, steps=140),
        EpisodeOutcome(success=False, collided=True, steps=300),
        EpisodeOutcome(success=False, collided=False, steps=300),
        EpisodeOutcome(success=True, collided=False, steps=120),
    ]
    s = summarize(outs)
    assert s.n == 5
    assert s.sr.value == pytest.approx(60.0)
    assert s.car.value == pytest.approx(60.0)
    assert s.ssr.value == pytest.approx(40.0)
    assert s.steps.value == pytest.approx(120.0)  # failures' 300 steps excluded
    assert s.steps.n == 3


def test_failure_category_tells_stall_from_timeout() -> None:
    from metrics import STALL_FAILURE_STEPS, failure_category

    base = {"success": False, "collision_disp": False}
    assert failure_category({**base, "success": True}) == "success"
    assert failure_category({**base, "success": True, "collision_disp": True}) == "success+collision"
    assert failure_category({**base, "collision_disp": True, "vlpsa_stall_steps": 99}) == "collision"
    assert failure_category(base) == "timeout"  # the nominal arm counts no stalls
    assert failure_category({**base, "vlsa_stall_steps": STALL_FAILURE_STEPS - 1}) == "timeout"
    assert failure_category({**base, "vlsa_stall_steps": STALL_FAILURE_STEPS}) == "filter stall"
    assert failure_category({**base, "vlpsa_stall_steps": None}) == "timeout"
