"""ScriptedPickPlace: a deterministic pick-and-place stand-in for a VLA policy.

Like a VLA trained without obstacles, it ignores the scene: it flies straight
lines between a few task waypoints and emits EE_POSE_ABS chunks
`[x, y, z, qw, qx, qy, qz, gripper]` (gripper 1 = closed). Like a VLA, which
re-plans from each observation, it is closed-loop on progress: it moves on to
the next waypoint only once the measured TCP has reached the current one, so
a safety filter that slows or diverts the arm delays the plan instead of
making the gripper close in mid-air. When a transfer leg stalls (the filter
holds the arm in front of an obstacle it ignores), it re-plans that leg
higher, as a VLA would try another way round.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, replace

import numpy as np

from services.policy.base import PolicyBackend, PolicyError
from services.policy.config import ScriptedConfig
from vlpsa.types import ActionChunk, ActionSpace, Pose, RobotObservation, TaskSpec

logger = logging.getLogger(__name__)

GRIPPER_OPEN = 0.0
GRIPPER_CLOSED = 1.0
_TIME_SLACK_S = 1e-9
_LEVEL_TOLERANCE_M = 0.01  # a transfer leg may end this much lower than it starts


@dataclass(frozen=True, kw_only=True)
class Waypoint:
    """A plan knot: the TCP reaches `position` (3,) m at `time_s` after plan start (nominally).

    Position is linear in time between knots; `gripper` is a step, commanded
    once this knot is reached. `tolerance_m` is how close the measured TCP must
    come to `position` for the knot to count as reached; None for a dwell knot
    (and the start), which is reached when its time has passed. `speed_m_s` is
    the speed of the move into it (None for a dwell or the start), so a
    re-planned leg can be re-timed.
    """

    name: str
    time_s: float
    position: np.ndarray
    gripper: float
    tolerance_m: float | None = None
    speed_m_s: float | None = None


def top_down_quat(yaw_rad: float) -> np.ndarray:
    """Quaternion [w, x, y, z] of a TCP whose z axis points down (world -z).

    It is Rz(yaw) * Rx(pi): TCP x = (cos yaw, sin yaw, 0), TCP z = (0, 0, -1).
    """
    half = 0.5 * yaw_rad
    return np.array([0.0, math.cos(half), math.sin(half), 0.0])


def grasp_yaw(task: TaskSpec) -> float:
    """Yaw (rad, in [-pi/2, pi/2)) of a top-down grasp aligned with the object.

    The TCP x axis follows the object's x axis projected on the floor, turned
    by pi/2 when the object is wider along its y so that the fingers (which
    close along TCP y) close across the narrower side. A parallel gripper is
    symmetric under a half turn, so the yaw is folded into [-pi/2, pi/2).
    """
    w, x, y, z = np.asarray(task.object_pose.quat_wxyz, dtype=float)
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    half_extents = np.asarray(task.object_half_extents, dtype=float)
    if half_extents[1] > half_extents[0]:
        yaw += 0.5 * math.pi
    return (yaw + 0.5 * math.pi) % math.pi - 0.5 * math.pi


def build_plan(start: Pose, task: TaskSpec, config: ScriptedConfig) -> tuple[Waypoint, ...]:
    """The full pick-and-place plan, a pure function of its arguments.

    Knots, in order: start, pre_grasp (object centre + approach height),
    grasp (object centre; the gripper closes here), grasped (after the grasp
    dwell), lift (grasp z + carry height), above_place (place xy at carry
    height), place (place z + clearance; the gripper opens here), released
    (after the release dwell), retreat (straight up by the retreat height).

    Args:
        start: the TCP pose in world when the plan starts.
        task: the object and place poses (world).
        config: heights, speeds and dwell times.

    Returns:
        The knots, with non-decreasing `time_s` starting at 0.
    """
    obj = np.asarray(task.object_pose.position, dtype=float)
    place = np.asarray(task.place_pose.position, dtype=float)
    carry_z = obj[2] + config.carry_height_m
    place_z = place[2] + config.place_clearance_m
    fast, slow = config.speed_m_s, config.approach_speed_m_s
    via, grasp_tol, place_tol = config.via_tolerance_m, config.grasp_tolerance_m, config.place_tolerance_m
    above_obj = obj + np.array([0.0, 0.0, config.approach_height_m])
    place_at = np.array([place[0], place[1], place_z])
    # (name, position, speed of the move into it or None for a dwell, dwell s, gripper, tolerance)
    legs: list[tuple[str, np.ndarray, float | None, float, float, float | None]] = [
        ("pre_grasp", above_obj, fast, 0.0, GRIPPER_OPEN, via),
        ("grasp", obj.copy(), slow, 0.0, GRIPPER_CLOSED, grasp_tol),
        ("grasped", obj.copy(), None, config.grasp_dwell_s, GRIPPER_CLOSED, None),
        ("lift", np.array([obj[0], obj[1], carry_z]), fast, 0.0, GRIPPER_CLOSED, via),
        ("above_place", np.array([place[0], place[1], carry_z]), fast, 0.0, GRIPPER_CLOSED, via),
        ("place", place_at, slow, 0.0, GRIPPER_OPEN, place_tol),
        ("released", place_at.copy(), None, config.release_dwell_s, GRIPPER_OPEN, None),
        ("retreat", place_at + np.array([0.0, 0.0, config.retreat_height_m]), fast, 0.0, GRIPPER_OPEN, via),
    ]
    here = np.asarray(start.position, dtype=float).copy()
    t = 0.0
    knots = [Waypoint(name="start", time_s=0.0, position=here, gripper=GRIPPER_OPEN)]
    for name, target, speed, dwell_s, gripper, tolerance in legs:
        t += dwell_s if speed is None else float(np.linalg.norm(target - here)) / speed
        knots.append(
            Waypoint(
                name=name, time_s=t, position=target, gripper=gripper, tolerance_m=tolerance, speed_m_s=speed
            )
        )
        here = target
    return tuple(knots)


def is_transfer(start: np.ndarray, target: np.ndarray) -> bool:
    """A leg start -> target (3,) m that moves more horizontally than vertically and does not descend."""
    step = np.asarray(target, dtype=float) - np.asarray(start, dtype=float)
    return bool(np.linalg.norm(step[:2]) > abs(step[2]) and step[2] >= -_LEVEL_TOLERANCE_M)


def raise_leg(
    knots: tuple[Waypoint, ...], leg: int, tcp: np.ndarray, plan_t: float, raise_m: float, max_z_m: float
) -> tuple[Waypoint, ...] | None:
    """The plan with leg `leg` re-planned higher from the stalled TCP (3,), or None at the ceiling.

    Knots 0..leg-1 stay; then "stalled" (a dwell knot at `tcp`, at plan time
    `plan_t`), "climb" (straight up to the new height), knot `leg` raised to
    min(its z + raise_m, max_z_m), and the later knots unchanged in place,
    each re-timed: a move at its own speed over its new length, a dwell for
    its old duration.
    """
    target = knots[leg]
    z = min(float(target.position[2]) + raise_m, max_z_m)
    if target.speed_m_s is None or z <= float(target.position[2]) + 1e-6:
        return None
    here = np.asarray(tcp, dtype=float).copy()
    before = knots[leg - 1]
    stalled = Waypoint(name="stalled", time_s=plan_t, position=here, gripper=before.gripper)
    climb = replace(
        target, name="climb", position=np.array([here[0], here[1], max(here[2], z)]), gripper=before.gripper
    )
    raised = replace(target, position=np.array([target.position[0], target.position[1], z]))
    later = knots[leg + 1 :]
    dwells = [k.time_s - p.time_s for p, k in zip(knots[leg:-1], later, strict=True)]
    out = [*knots[:leg], stalled]
    for knot, dwell_s in zip((climb, raised, *later), (0.0, 0.0, *dwells), strict=True):
        prev = out[-1]
        if knot.speed_m_s is None:
            duration = dwell_s
        else:
            duration = float(np.linalg.norm(knot.position - prev.position)) / knot.speed_m_s
        out.append(replace(knot, time_s=prev.time_s + duration))
    return tuple(out)


def sample_plan(knots: tuple[Waypoint, ...], times_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions (N, 3) m and gripper commands (N,) of the plan at `times_s` (N,).

    Times before the first knot hold the start; times after the last hold the end.
    """
    knot_t = np.array([k.time_s for k in knots])
    knot_p = np.stack([k.position for k in knots])
    knot_g = np.array([k.gripper for k in knots])
    t = np.clip(np.asarray(times_s, dtype=float), knot_t[0], knot_t[-1])
    # Last knot at or before t (side="right" picks the latest of equal-time knots);
    # the nanosecond slack keeps a knot's own time on that knot despite clock rounding.
    i = np.clip(np.searchsorted(knot_t, t + _TIME_SLACK_S, side="right") - 1, 0, len(knots) - 1)
    j = np.minimum(i + 1, len(knots) - 1)
    span = knot_t[j] - knot_t[i]
    alpha = np.clip(np.divide(t - knot_t[i], span, out=np.zeros_like(t), where=span > 0.0), 0.0, 1.0)
    positions = knot_p[i] + alpha[:, None] * (knot_p[j] - knot_p[i])
    return positions, knot_g[i]


class ScriptedPickPlace(PolicyBackend):
    """Registry name "scripted": follows `build_plan()` leg by leg, closed-loop on progress.

    The plan is built at the first `act()` after `reset()`, from
    `obs.tcp_pose` and the task. Leg k runs from knot k-1 to knot k; its
    reference moves along the straight segment at the plan's speed from the
    observation at which the leg began, then holds knot k. Leg k ends at the
    first observation at which its nominal duration has passed and knot k is
    reached (`Waypoint.tolerance_m` of the measured TCP); the next leg starts
    there. The gripper command is that of the last knot reached, so it closes
    only once the TCP is at the grasp and opens only at the place.

    A leg not finished `leg_timeout_s` past its nominal duration fails the
    plan: `failure` says which knot and how far the TCP was, it is logged as
    an error, and every later chunk holds the TCP where it was at that moment
    with the gripper as it was (a held object is not dropped).

    Each chunk samples this reference at `obs.time_s + dt_s * (0..T-1)` with
    one constant top-down orientation (`grasp_yaw`), commanded from the first
    chunk on (it is not blended from the start pose).
    """

    def __init__(self, config: ScriptedConfig | None = None) -> None:
        self._config = config if config is not None else ScriptedConfig()
        self._task: TaskSpec | None = None
        self._plan: tuple[Waypoint, ...] | None = None
        self._plan_start_s = 0.0
        self._leg = 1
        self._leg_start_s = 0.0
        self._hold: np.ndarray | None = None
        self._failure: str | None = None
        self._quat = top_down_quat(0.0)
        self._replans = 0
        self._best_m = math.inf  # the current leg's closest approach to its target so far
        self._best_s = 0.0  # when it was last improved by stall_progress_m

    @property
    def config(self) -> ScriptedConfig:
        return self._config

    def reset(self, task: TaskSpec) -> None:
        """Start `task`; the plan is built at the next `act()`."""
        self._task = task
        self._plan = None
        self._hold, self._failure = None, None
        self._quat = top_down_quat(grasp_yaw(task))
        self._replans = 0

    def act(self, obs: RobotObservation) -> ActionChunk:
        """The next `horizon` actions of the current leg from `obs.time_s` (class docstring).

        Raises:
            PolicyError: before `reset()`, or when an observation has no `tcp_pose`
                (the first one is planned from, the later ones measure progress).
        """
        started = time.perf_counter()
        if self._task is None:
            raise PolicyError("ScriptedPickPlace.act() called before reset(task)")
        if obs.tcp_pose is None:
            raise PolicyError("ScriptedPickPlace needs RobotObservation.tcp_pose to plan from")
        now = float(obs.time_s)
        tcp = np.asarray(obs.tcp_pose.position, dtype=float)
        if self._plan is None:
            self._plan = build_plan(obs.tcp_pose, self._task, self._config)
            self._plan_start_s = now
            self._start_leg(1, now)
            logger.info(
                "scripted plan for %r: %d knots over %.2f s (nominal)",
                self._task.prompt,
                len(self._plan),
                self._plan[-1].time_s,
            )
        self._advance(now, tcp)
        positions, gripper = self._reference(now)
        cfg = self._config
        actions = np.empty((cfg.horizon, 8))
        actions[:, 0:3] = positions
        actions[:, 3:7] = self._quat
        actions[:, 7] = gripper
        return ActionChunk(
            start_time_s=now,
            dt_s=cfg.dt_s,
            actions=actions,
            space=ActionSpace.EE_POSE_ABS,
            prompt=self._task.prompt,
            inference_ms=1e3 * (time.perf_counter() - started),
        )

    def _advance(self, now: float, tcp: np.ndarray) -> None:
        """End every leg that is finished at `now` (several when legs take no time); detect a timeout."""
        knots = self._plan
        assert knots is not None
        while self._failure is None and self._leg < len(knots):
            start, target = knots[self._leg - 1], knots[self._leg]
            nominal_s = target.time_s - start.time_s
            elapsed = now - self._leg_start_s
            distance = float(np.linalg.norm(tcp - target.position))
            reached = target.tolerance_m is None or distance <= target.tolerance_m
            if elapsed + _TIME_SLACK_S >= nominal_s and reached:
                logger.info(
                    "reached %r at t=%.2f s, %.2f s after its leg began (nominal %.2f s), TCP %.3f m from it",
                    target.name,
                    now,
                    elapsed,
                    nominal_s,
                    distance,
                )
                self._start_leg(self._leg + 1, now)
                continue
            if self._stalled(now, distance) and self._replan(now, tcp):
                continue
            if elapsed > nominal_s + self._config.leg_timeout_s:
                self._failure = (
                    f"knot {target.name!r} not reached within {nominal_s + self._config.leg_timeout_s:.2f} s "
                    f"(TCP {distance:.3f} m from it, tolerance {target.tolerance_m} m)"
                )
                self._hold = tcp.copy()
                logger.error("scripted plan failed: %s; holding the TCP at %s", self._failure, tcp.round(3))
            break

    def _start_leg(self, leg: int, now: float) -> None:
        self._leg, self._leg_start_s = leg, now
        self._best_m, self._best_s = math.inf, now

    def _stalled(self, now: float, distance: float) -> bool:
        """Track the leg's progress; True once it made none (stall_progress_m) for stall_timeout_s."""
        cfg = self._config
        if distance < self._best_m - cfg.stall_progress_m:
            self._best_m, self._best_s = distance, now
        return now - self._best_s >= cfg.stall_timeout_s

    def _replan(self, now: float, tcp: np.ndarray) -> bool:
        """Re-plan a stalled transfer leg higher (`raise_leg`); False when it may not be."""
        knots, cfg = self._plan, self._config
        assert knots is not None
        start, target = knots[self._leg - 1], knots[self._leg]
        if cfg.replan_raise_m <= 0.0 or self._replans >= cfg.max_replans:
            return False
        if not is_transfer(start.position, target.position):
            return False
        plan_t = start.time_s + min(now - self._leg_start_s, target.time_s - start.time_s)
        plan = raise_leg(knots, self._leg, tcp, plan_t, cfg.replan_raise_m, cfg.max_tcp_z_m)
        if plan is None:
            return False
        self._plan, self._replans = plan, self._replans + 1
        z = float(plan[self._leg + 2].position[2])
        logger.warning(
            "stalled on the way to %r at t=%.2f s, TCP %s, %.3f m from it: re-plan %d climbs to z=%.3f m",
            target.name,
            now,
            tcp.round(3),
            float(np.linalg.norm(tcp - target.position)),
            self._replans,
            z,
        )
        self._start_leg(self._leg + 1, now)
        return True

    @property
    def replans(self) -> int:
        """How many times this episode's plan was re-planned after a stall."""
        return self._replans

    def _reference(self, now: float) -> tuple[np.ndarray, np.ndarray | float]:
        """Positions (T, 3) m and gripper command(s) of the chunk starting at `now`."""
        knots, cfg = self._plan, self._config
        assert knots is not None
        done = knots[min(self._leg, len(knots)) - 1]  # the last knot reached
        if self._hold is not None:
            return np.broadcast_to(self._hold, (cfg.horizon, 3)), done.gripper
        if self._leg >= len(knots):
            return np.broadcast_to(done.position, (cfg.horizon, 3)), done.gripper
        target = knots[self._leg]
        plan_t = done.time_s + (now - self._leg_start_s) + cfg.dt_s * np.arange(cfg.horizon)
        positions, _ = sample_plan(knots, np.minimum(plan_t, target.time_s))
        return positions, done.gripper

    @property
    def current_knot(self) -> str:
        """Name of the knot the plan is heading for; the last knot's once the plan is done.

        Raises:
            PolicyError: no plan yet.
        """
        knots = self.plan_waypoints()
        return knots[min(self._leg, len(knots) - 1)].name

    @property
    def finished(self) -> bool:
        """Every knot reached (False before the first `act()`)."""
        return self._plan is not None and self._leg >= len(self._plan)

    @property
    def failure(self) -> str | None:
        """Why the plan failed (a leg timed out), or None."""
        return self._failure

    def plan_waypoints(self) -> tuple[Waypoint, ...]:
        """The current episode's plan knots (nominal times relative to the plan start).

        Raises:
            PolicyError: no plan yet (before the first `act()` after `reset()`).
        """
        if self._plan is None:
            raise PolicyError("ScriptedPickPlace has no plan yet; call reset() then act()")
        return self._plan

    @property
    def plan_start_s(self) -> float:
        """`obs.time_s` of the observation the plan was built from."""
        return self._plan_start_s
