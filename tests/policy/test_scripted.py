"""Tests of services/policy/scripted.py."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.policy.base import PolicyError
from services.policy.config import ScriptedConfig
from services.policy.scripted import ScriptedPickPlace, Waypoint, grasp_yaw, top_down_quat
from vlpsa.errors import ConfigError
from vlpsa.types import ActionSpace, Pose, RobotObservation, TaskSpec

START = Pose(position=np.array([0.3, 0.0, 0.5]), quat_wxyz=np.array([0.0, 1.0, 0.0, 0.0]))
OBJECT = np.array([0.5, 0.2, 0.05])
PLACE = np.array([0.4, -0.3, 0.04])


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def _task(object_yaw: float = 0.3, half_extents: tuple[float, ...] = (0.04, 0.02, 0.05)) -> TaskSpec:
    return TaskSpec(
        prompt="put the block in the bowl",
        object_name="block",
        object_pose=Pose(position=OBJECT.copy(), quat_wxyz=_yaw_quat(object_yaw)),
        object_half_extents=np.array(half_extents),
        place_name="bowl",
        place_pose=Pose(position=PLACE.copy(), quat_wxyz=np.array([1.0, 0.0, 0.0, 0.0])),
        place_half_extents=np.array([0.08, 0.08, 0.03]),
    )


def _obs(t: float, tcp: Pose | None = START) -> RobotObservation:
    return RobotObservation(time_s=t, q=np.zeros(7), qd=np.zeros(7), gripper_width_m=0.08, tcp_pose=tcp)


def _policy(config: ScriptedConfig | None = None, t0: float = 2.0) -> ScriptedPickPlace:
    policy = ScriptedPickPlace(config)
    policy.reset(_task())
    policy.act(_obs(t0))
    return policy


def _by_name(knots: tuple[Waypoint, ...]) -> dict[str, Waypoint]:
    return {k.name: k for k in knots}


def _at(position: np.ndarray) -> Pose:
    return Pose(position=np.asarray(position, dtype=float), quat_wxyz=START.quat_wxyz)


def _track(
    policy: ScriptedPickPlace, t0: float, duration_s: float, stuck=None
) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Closed loop with an ideal arm: the TCP is where the last chunk said it would be one dt later.

    `stuck(t, commanded)` may return another TCP position (an arm held back). Returns the
    times (from t0), the first row of every chunk and the knot each chunk headed for.
    """
    dt = policy.config.dt_s
    tcp = START.position.copy()
    times, rows, heading = [], [], []
    for k in range(round(duration_s / dt) + 1):
        t = t0 + k * dt
        chunk = policy.act(_obs(t, _at(tcp)))
        times.append(t - t0)
        rows.append(chunk.actions[0].copy())
        heading.append(policy.current_knot)
        tcp = chunk.actions[1, :3].copy()
        if stuck is not None:
            tcp = np.asarray(stuck(t + dt, tcp), dtype=float)
    return np.array(times), np.stack(rows), heading


def test_waypoints_visit_pregrasp_grasp_lift_carry_place() -> None:
    cfg = ScriptedConfig()
    knots = _by_name(_policy(cfg).plan_waypoints())
    assert list(knots) == [
        "start",
        "pre_grasp",
        "grasp",
        "grasped",
        "lift",
        "above_place",
        "place",
        "released",
        "retreat",
    ]
    carry_z = OBJECT[2] + cfg.carry_height_m
    place_z = PLACE[2] + cfg.place_clearance_m
    np.testing.assert_allclose(knots["start"].position, START.position)
    np.testing.assert_allclose(knots["pre_grasp"].position, OBJECT + np.array([0.0, 0.0, 0.12]))
    np.testing.assert_allclose(knots["grasp"].position, OBJECT)
    np.testing.assert_allclose(knots["grasped"].position, OBJECT)
    np.testing.assert_allclose(knots["lift"].position, [OBJECT[0], OBJECT[1], carry_z])
    np.testing.assert_allclose(knots["above_place"].position, [PLACE[0], PLACE[1], carry_z])
    np.testing.assert_allclose(knots["place"].position, [PLACE[0], PLACE[1], place_z])
    np.testing.assert_allclose(knots["retreat"].position, [PLACE[0], PLACE[1], place_z + 0.12])
    times = [k.time_s for k in knots.values()]
    assert times[0] == 0.0
    assert np.all(np.diff(times) >= 0.0)
    assert knots["grasped"].time_s - knots["grasp"].time_s == pytest.approx(0.6)
    assert knots["released"].time_s - knots["place"].time_s == pytest.approx(0.6)
    # Straight legs at the configured speed.
    leg = np.linalg.norm(knots["above_place"].position - knots["lift"].position)
    assert knots["above_place"].time_s - knots["lift"].time_s == pytest.approx(leg / 0.25)
    tolerances = {name: k.tolerance_m for name, k in knots.items()}
    assert tolerances == {
        "start": None,
        "pre_grasp": 0.03,
        "grasp": 0.01,
        "grasped": None,
        "lift": 0.03,
        "above_place": 0.03,
        "place": 0.02,
        "released": None,
        "retreat": 0.03,
    }


def test_chunk_shape_timing_and_space() -> None:
    cfg = ScriptedConfig()
    policy = ScriptedPickPlace(cfg)
    policy.reset(_task())
    for t in (5.0, 5.1, 5.2, 9.7):
        chunk = policy.act(_obs(t))
        assert chunk.actions.shape == (16, 8)
        assert chunk.start_time_s == t
        assert chunk.dt_s == 0.1
        assert chunk.end_time_s == pytest.approx(t + 1.5)
        assert chunk.space is ActionSpace.EE_POSE_ABS
        assert chunk.prompt == "put the block in the bowl"
        assert np.all(np.isfinite(chunk.actions))
    # Consecutive chunks of one leg agree where they overlap (the same segment, shifted by one step).
    a = policy.act(_obs(5.3)).actions
    b = policy.act(_obs(5.4)).actions
    np.testing.assert_allclose(a[1:], b[:-1], atol=1e-12)
    step = np.linalg.norm(np.diff(a[:, :3], axis=0), axis=1)
    np.testing.assert_allclose(step[:-1], 0.25 * cfg.dt_s, atol=1e-12)
    assert 0.0 < step[-1] <= 0.25 * cfg.dt_s  # it arrives at the pre-grasp and holds it


def test_plan_is_deterministic_and_pure() -> None:
    runs = []
    for _ in range(2):
        policy = ScriptedPickPlace()
        policy.reset(_task())
        runs.append(_track(policy, 3.0, 9.0)[1])
    np.testing.assert_array_equal(runs[0], runs[1])
    # The plan starts from the first observation after reset, and reset replans.
    policy = ScriptedPickPlace()
    policy.reset(_task())
    policy.act(_obs(0.0))
    moved = Pose(position=np.array([0.2, 0.1, 0.6]), quat_wxyz=START.quat_wxyz)
    policy.act(_obs(0.1, moved))
    np.testing.assert_allclose(policy.plan_waypoints()[0].position, START.position)
    policy.reset(_task())
    policy.act(_obs(0.2, moved))
    np.testing.assert_allclose(policy.plan_waypoints()[0].position, moved.position)
    assert policy.plan_start_s == 0.2
    assert policy.current_knot == "pre_grasp"


def test_orientation_is_constant_unit_top_down_and_object_aligned() -> None:
    policy = ScriptedPickPlace()
    policy.reset(_task())
    _, rows, _ = _track(policy, 2.0, 12.0)
    quats = rows[:, 3:7]
    np.testing.assert_allclose(np.linalg.norm(quats, axis=1), 1.0, atol=1e-12)
    np.testing.assert_array_equal(quats, np.broadcast_to(quats[0], quats.shape))
    w, x, y, z = quats[0]
    # Rotation matrix columns: TCP z axis = world -z, TCP x axis = object x axis (yaw 0.3).
    tcp_z = np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])
    tcp_x = np.array([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)])
    np.testing.assert_allclose(tcp_z, [0.0, 0.0, -1.0], atol=1e-12)
    np.testing.assert_allclose(tcp_x, [math.cos(0.3), math.sin(0.3), 0.0], atol=1e-12)


def test_grasp_yaw_closes_across_the_narrow_side_and_folds() -> None:
    assert grasp_yaw(_task(0.3, (0.04, 0.02, 0.05))) == pytest.approx(0.3)
    assert grasp_yaw(_task(0.3, (0.02, 0.04, 0.05))) == pytest.approx(0.3 + math.pi / 2 - math.pi)
    assert grasp_yaw(_task(math.pi - 0.1)) == pytest.approx(-0.1)
    np.testing.assert_allclose(top_down_quat(0.0), [0.0, 1.0, 0.0, 0.0])


def test_an_ideal_arm_visits_every_knot_in_order_close_to_the_nominal_times() -> None:
    policy = ScriptedPickPlace()
    policy.reset(_task())
    rel, rows, heading = _track(policy, 0.0, 12.0)
    knots = _by_name(policy.plan_waypoints())
    order = list(dict.fromkeys(heading))
    assert order == ["pre_grasp", "grasp", "grasped", "lift", "above_place", "place", "released", "retreat"]
    assert policy.finished and policy.failure is None
    # Each leg ends at most one policy period (plus the one-dt tracking lag) after its nominal end.
    first_done = rel[heading.index("retreat")]
    assert knots["released"].time_s <= first_done <= knots["released"].time_s + 8 * 0.1
    np.testing.assert_allclose(rows[-1, :3], knots["retreat"].position, atol=1e-12)
    # The gripper closes only at the grasp pose and opens only at the place pose.
    closing = int(np.argmax(rows[:, 7] == 1.0))
    opening = closing + int(np.argmax(rows[closing:, 7] == 0.0))
    assert np.all(rows[:closing, 7] == 0.0) and np.all(rows[closing:opening, 7] == 1.0)
    assert np.all(rows[opening:, 7] == 0.0)
    np.testing.assert_allclose(rows[closing, :3], OBJECT, atol=0.01)
    np.testing.assert_allclose(rows[opening, :3], knots["place"].position, atol=0.02)


def test_gripper_waits_for_an_arm_held_above_the_grasp() -> None:
    """The safety filter holding the fingers 5.6 cm up for 3 s delays the grasp instead of closing in air."""
    policy = ScriptedPickPlace()
    policy.reset(_task())
    floor = OBJECT[2] + 0.056
    release_s = 6.0

    def held(t: float, commanded: np.ndarray) -> np.ndarray:
        if t >= release_s:
            return commanded
        return np.array([commanded[0], commanded[1], max(commanded[2], floor)])

    rel, rows, heading = _track(policy, 0.0, 12.0, held)
    knots = _by_name(policy.plan_waypoints())
    assert release_s > knots["grasp"].time_s + 2.0  # the nominal schedule would have closed long before
    closing = rel[int(np.argmax(rows[:, 7] == 1.0))]
    assert release_s <= closing <= release_s + 0.3
    before = rel < release_s
    assert np.all(rows[before, 7] == 0.0)
    # While held, the reference waits at the grasp pose (it does not run on into the lift).
    waiting = before & (rel > knots["grasp"].time_s + 0.2)
    np.testing.assert_allclose(rows[waiting, :3], np.broadcast_to(OBJECT, (int(waiting.sum()), 3)))
    assert {h for h, b in zip(heading, waiting, strict=True) if b} == {"grasp"}
    assert policy.failure is None


def test_a_leg_that_never_finishes_fails_the_plan_and_holds_the_tcp() -> None:
    cfg = ScriptedConfig(leg_timeout_s=2.0)
    policy = ScriptedPickPlace(cfg)
    policy.reset(_task())
    floor = OBJECT[2] + 0.056

    def held(t: float, commanded: np.ndarray) -> np.ndarray:
        return np.array([commanded[0], commanded[1], max(commanded[2], floor)])

    rel, rows, heading = _track(policy, 0.0, 10.0, held)
    knots = _by_name(policy.plan_waypoints())
    assert policy.failure is not None and "'grasp'" in policy.failure and "0.056 m" in policy.failure
    deadline = knots["grasp"].time_s - knots["pre_grasp"].time_s + 2.0
    failed = rel > rel[heading.index("grasp")] + deadline + 0.1
    assert failed.sum() > 10
    np.testing.assert_allclose(rows[failed, :3], np.broadcast_to(rows[failed][0, :3], (int(failed.sum()), 3)))
    assert rows[failed][0, 2] == pytest.approx(floor)  # where the arm was held, not the unreachable grasp
    assert np.all(rows[:, 7] == 0.0)  # never closed in mid-air
    assert not policy.finished


def test_carry_segment_is_straight_at_carry_height() -> None:
    cfg = ScriptedConfig(carry_height_m=0.3, speed_m_s=0.2)
    policy = ScriptedPickPlace(cfg)
    policy.reset(_task())
    _, rows, heading = _track(policy, 0.0, 14.0)
    knots = _by_name(policy.plan_waypoints())
    a, b = knots["lift"], knots["above_place"]
    inside = np.array([h == "above_place" for h in heading])
    assert inside.sum() > 5
    p = rows[inside, :3]
    np.testing.assert_allclose(p[:, 2], OBJECT[2] + 0.3, atol=1e-12)
    # Every sample lies on the segment a -> b, spaced by the speed until it holds b.
    u = b.position - a.position
    frac = (p - a.position) @ u / (u @ u)
    np.testing.assert_allclose(p, a.position + frac[:, None] * u, atol=1e-12)
    step = np.linalg.norm(np.diff(p, axis=0), axis=1)
    moving = frac[1:] < 1.0 - 1e-9
    assert moving.sum() > 5
    np.testing.assert_allclose(step[moving], 0.2 * cfg.dt_s, atol=1e-12)


def test_holds_the_final_pose_after_the_plan() -> None:
    policy = ScriptedPickPlace()
    policy.reset(_task())
    _track(policy, 0.0, 12.0)
    assert policy.finished
    last = policy.plan_waypoints()[-1]
    chunk = policy.act(_obs(100.0, _at(last.position + 0.2)))
    np.testing.assert_allclose(chunk.actions[:, :3], np.broadcast_to(last.position, (16, 3)))
    np.testing.assert_array_equal(chunk.actions[:, 7], 0.0)
    assert policy.current_knot == "retreat"


def test_misuse_raises() -> None:
    policy = ScriptedPickPlace()
    with pytest.raises(PolicyError, match="before reset"):
        policy.act(_obs(0.0))
    with pytest.raises(PolicyError, match="no plan yet"):
        policy.plan_waypoints()
    policy.reset(_task())
    with pytest.raises(PolicyError, match="tcp_pose"):
        policy.act(_obs(0.0, tcp=None))


def test_config_validation_names_field_and_value() -> None:
    with pytest.raises(ConfigError, match=r"ScriptedConfig\.speed_m_s .* got 0\.0"):
        ScriptedConfig(speed_m_s=0.0)
    with pytest.raises(ConfigError, match=r"ScriptedConfig\.horizon"):
        ScriptedConfig(horizon=0)
    with pytest.raises(ConfigError, match=r"ScriptedConfig\.grasp_dwell_s"):
        ScriptedConfig(grasp_dwell_s=float("nan"))
    with pytest.raises(ConfigError, match=r"ScriptedConfig\.grasp_tolerance_m .* got 0\.0"):
        ScriptedConfig(grasp_tolerance_m=0.0)
    with pytest.raises(ConfigError, match=r"ScriptedConfig\.leg_timeout_s"):
        ScriptedConfig(leg_timeout_s=-1.0)
    with pytest.raises(ConfigError, match=r"ScriptedConfig\.max_replans .* got -1"):
        ScriptedConfig(max_replans=-1)
    with pytest.raises(ConfigError, match=r"ScriptedConfig\.stall_timeout_s"):
        ScriptedConfig(stall_timeout_s=0.0)
    with pytest.raises(ConfigError, match=r"ScriptedConfig\.replan_raise_m"):
        ScriptedConfig(replan_raise_m=-0.1)


def _post(top_z: float, y_face: float = 0.0):
    """A filter holding the arm at a post's face: the TCP may not cross y = y_face downwards below top_z."""
    last = {"y": START.position[1]}

    def held(t: float, commanded: np.ndarray) -> np.ndarray:
        out = np.asarray(commanded, dtype=float).copy()
        if out[2] < top_z and last["y"] >= y_face > out[1]:
            out[1] = y_face
            held.first_s = min(held.first_s, t)  # type: ignore[attr-defined]
        last["y"] = out[1]
        return out

    held.first_s = math.inf  # type: ignore[attr-defined]

    return held


def test_a_carry_held_at_an_obstacle_is_replanned_higher_and_the_task_completes() -> None:
    """The carry (y 0.2 -> -0.3 at z 0.3) is held at a post face y = 0 up to z 0.35: one re-plan clears it."""
    assert ScriptedConfig().replan_raise_m == 0.0  # opt-in
    cfg = ScriptedConfig(replan_raise_m=0.1)
    policy = ScriptedPickPlace(cfg)
    policy.reset(_task())
    carry_z = OBJECT[2] + cfg.carry_height_m
    post = _post(carry_z + 0.05)
    rel, rows, heading = _track(policy, 0.0, 20.0, post)
    knots = _by_name(policy.plan_waypoints())
    assert policy.replans == 1 and policy.failure is None and policy.finished
    names = [k.name for k in policy.plan_waypoints()]
    assert names[names.index("lift") :] == [
        "lift", "stalled", "climb", "above_place", "place", "released", "retreat"
    ]  # fmt: skip
    stalled = knots["stalled"].position
    assert stalled[1] == pytest.approx(0.0)  # where the arm was held
    np.testing.assert_allclose(knots["climb"].position, [stalled[0], 0.0, carry_z + cfg.replan_raise_m])
    np.testing.assert_allclose(knots["above_place"].position, [PLACE[0], PLACE[1], carry_z + 0.1])
    np.testing.assert_allclose(
        knots["place"].position, [PLACE[0], PLACE[1], PLACE[2] + cfg.place_clearance_m]
    )
    # Re-timed at the plan's speed: climb 0.1 m, carry to the raised knot, the longer descent.
    times = {k.name: k.time_s for k in policy.plan_waypoints()}
    assert times["climb"] - times["stalled"] == pytest.approx(0.1 / cfg.speed_m_s)
    descent = carry_z + 0.1 - PLACE[2] - cfg.place_clearance_m
    assert times["place"] - times["above_place"] == pytest.approx(descent / cfg.approach_speed_m_s)
    assert times["released"] - times["place"] == pytest.approx(cfg.release_dwell_s)
    # The re-plan came after one stall timeout of no progress, with the cube still held.
    at_stall = rel[heading.index("climb")]
    assert at_stall - post.first_s == pytest.approx(cfg.stall_timeout_s, abs=0.25)
    climbing = np.array([h == "climb" for h in heading])
    np.testing.assert_allclose(rows[climbing, :2], np.broadcast_to(stalled[:2], (int(climbing.sum()), 2)))
    assert np.all(rows[climbing, 7] == 1.0)
    opening = int(np.argmax((rows[:, 7] == 0.0) & (rel > rel[heading.index("lift")])))
    np.testing.assert_allclose(rows[opening, :3], knots["place"].position, atol=0.02)


def test_replans_stop_at_max_replans_and_the_ceiling_then_the_leg_times_out() -> None:
    cfg = ScriptedConfig(max_replans=3, replan_raise_m=0.1, max_tcp_z_m=0.45, leg_timeout_s=3.0)
    policy = ScriptedPickPlace(cfg)
    policy.reset(_task())
    _track(policy, 0.0, 30.0, _post(1.0))  # a wall no re-plan clears
    heights = [k.position[2] for k in policy.plan_waypoints() if k.name == "above_place"]
    assert policy.replans == 2  # 0.35 -> 0.45 (the ceiling) -> no higher: the third may not
    assert heights == [pytest.approx(0.45)]
    assert policy.failure is not None and "'above_place'" in policy.failure
    assert not policy.finished


def test_no_replan_when_disabled_or_on_a_descent() -> None:
    """raise 0 turns it off; a held descent (the grasp) is never re-planned, it times out as before."""
    policy = ScriptedPickPlace(ScriptedConfig(replan_raise_m=0.0, leg_timeout_s=2.0))
    policy.reset(_task())
    _track(policy, 0.0, 15.0, _post(1.0))
    assert policy.replans == 0 and "'above_place'" in (policy.failure or "")
    policy = ScriptedPickPlace(ScriptedConfig(replan_raise_m=0.1, leg_timeout_s=2.0))
    policy.reset(_task())
    floor = OBJECT[2] + 0.056
    _track(policy, 0.0, 10.0, lambda t, c: np.array([c[0], c[1], max(c[2], floor)]))
    assert policy.replans == 0 and "'grasp'" in (policy.failure or "")
