"""The pylibfranka loop against franky-sim's libfranka server (MuJoCo), in a loopback-only netns.

Each test runs one scenario in a child process (tests/robot_gateway/franky_server.py):
franky-sim serves an FR3 at Q_HOME, the gateway's FrankaLoop drives it with the real
SafeStopSupervisor, and a responder in the loop's own sample callback answers every
joint state with the next command of a velocity profile of robot time, as the filter
answers the joint-state stream (so a command is one cycle old). What franky-sim
received is its reported commanded velocity `dq_d`.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from franky_server import FrankyServer, run_isolated

from services.robot_gateway.config import GatewayCoreConfig
from services.robot_gateway.franka_loop import FrankaLoop, FrankaLoopConfig, LoopEvent, LoopSample
from services.robot_gateway.limits import QDD_MAX, QDDD_MAX, stop_time_bound_s, velocity_bounds
from services.robot_gateway.safe_stop import SafeStopSupervisor
from vlpsa import fr3

pytest.importorskip("pylibfranka")

Profile = Callable[[float], np.ndarray | None]  # robot time since resume (s) -> command or None (silent)


class _Responder:
    """Records every cycle and answers it with the profile's command (in the loop thread)."""

    def __init__(self, profile: Profile, actions: dict[str, float], server: FrankyServer) -> None:
        self.profile, self.actions, self.server = profile, dict(actions), server
        self.loop: FrankaLoop | None = None
        self.rows: list[tuple[Any, ...]] = []
        self.events: list[LoopEvent] = []
        self.t0: float | None = None

    def on_sample(self, s: LoopSample) -> None:
        sent = np.full(7, np.nan) if s.dq_sent is None else s.dq_sent
        self.rows.append(
            (
                s.robot_time_s,
                s.q.copy(),
                s.dq.copy(),
                sent.copy(),
                s.dq_desired.copy(),
                s.state,
                s.q_desired.copy(),
            )
        )
        if self.t0 is None and s.state == "running":
            self.t0 = s.robot_time_s
        if self.t0 is None or self.loop is None:
            return
        t = s.robot_time_s - self.t0
        for name, at in list(self.actions.items()):
            if t >= at:
                del self.actions[name]
                {"reflex": self.server.inject_reflex, "recover": self.loop.request_recover}.get(
                    name, self.loop.request_resume
                )()
        command = self.profile(t)
        if command is not None:
            self.loop.mailbox.put_command(command, s.tick)


def drive(
    host: str,
    profile: Profile,
    duration_s: float,
    core: GatewayCoreConfig | None = None,
    actions: dict[str, float] | None = None,
) -> dict[str, Any]:
    """Runs the loop against franky-sim for `duration_s` of robot time after the first resume."""
    core = core or GatewayCoreConfig()
    with FrankyServer(host, initial_q=fr3.Q_HOME) as server:
        responder = _Responder(profile, actions or {}, server)
        loop = FrankaLoop(
            FrankaLoopConfig(robot_ip=host, realtime="ignore"),
            SafeStopSupervisor(core),
            on_sample=responder.on_sample,
            on_event=responder.events.append,
        )
        responder.loop = loop
        loop.start()
        deadline = time.monotonic() + 20.0 + 3.0 * duration_s
        while not responder.rows and time.monotonic() < deadline:
            time.sleep(0.01)
        loop.request_resume()
        while time.monotonic() < deadline:
            t0 = responder.t0
            if t0 is not None and responder.rows[-1][0] - t0 >= duration_s:
                break
            time.sleep(0.01)
        stats = loop.stats()
        loop.stop()
    rows = responder.rows
    return {
        "t": np.array([r[0] for r in rows]) - (responder.t0 or 0.0),
        "q": np.array([r[1] for r in rows]),
        "dq": np.array([r[2] for r in rows]),
        "sent": np.array([r[3] for r in rows]),
        "received": np.array([r[4] for r in rows]),
        "state": np.array([r[5] for r in rows]),
        "q_d": np.array([r[6] for r in rows]),
        "events": [dataclasses.asdict(e) for e in responder.events],
        "stats": stats.as_dict(),
    }


# ------------------------------------------------------------------------ scenarios
SILENCE_S = 0.5
PEAK = np.array([0.4, -0.3, 0.3, 0.4, -0.5, 0.5, 0.6])  # rad/s, inside every FR3 bound near Q_HOME


def trapezoid(t: float) -> np.ndarray:
    """0.5 s ramps (2 rad/s^2 at most), 1 s cruise at PEAK, then zero."""
    if t < 0.0:
        return np.zeros(7)
    scale = min(t / 0.5, 1.0) if t < 1.5 else max(0.0, (2.0 - t) / 0.5)
    return scale * PEAK


def follow_profile(host: str) -> dict[str, Any]:
    return drive(host, trapezoid, 2.6)


def step_then_silence(host: str) -> dict[str, Any]:
    """A step far beyond the limits for 0.5 s, then no command at all.

    Joint 1 meets its 2.62 rad/s cap, joint 2 its position-dependent bound (it heads for its
    lower limit), joint 7 the acceleration limit (5 rad/s when the commands stop, far from its
    position limits).
    """
    big = np.array([5.0, -5.0, 0.0, 0.0, 0.0, 0.0, -8.0])
    return drive(host, lambda t: big if t < SILENCE_S else None, 1.2)


def reflex_and_recovery(host: str, auto_recover: bool) -> dict[str, Any]:
    core = GatewayCoreConfig(auto_recover=auto_recover)
    slow = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.3])
    actions = {"reflex": 0.4} if auto_recover else {"reflex": 0.4, "recover": 1.6}
    return drive(host, lambda t: slow, 2.4, core, actions)


def _isolated(fn: Callable[..., dict[str, Any]], *args: Any) -> dict[str, Any]:
    isolated, result = run_isolated(fn, *args, timeout_s=150.0)
    result["isolated"] = isolated
    return result


def received_mismatch(received: np.ndarray, sent: np.ndarray, max_lag: int = 3) -> np.ndarray:
    """Per cycle, rad/s: the least max-joint gap between what the robot reports as commanded
    and what the loop sent 1..max_lag cycles earlier (inf for the first cycles)."""
    gaps = np.full((max_lag, len(sent)), np.inf)
    for lag in range(1, max_lag + 1):
        gaps[lag - 1, lag:] = np.max(np.abs(received[lag:] - sent[:-lag]), axis=1)
    return np.min(gaps, axis=0)


def assert_at_rest(run: dict[str, Any], after_s: float) -> None:
    """The arm's position-difference speed after `after_s` stays under 0.03 rad/s per joint.

    franky-sim's reported dq alternates cycle to cycle (its damping-only velocity control rings
    at 500 Hz) and its wrist creeps a few 0.01 rad/s at a zero command: position over 20 ms says
    more than dq does.
    """
    t, q = run["t"], run["q"]
    i = int(np.searchsorted(t, after_s))
    assert len(t) - i > 40, "too few cycles after the stop"
    speed = np.abs(q[i + 20 :] - q[i:-20]) / (t[i + 20 :] - t[i:-20])[:, None]
    assert float(np.max(speed)) < 0.03, np.max(speed, axis=0)


def _integrated(run: dict[str, Any]) -> np.ndarray:
    """q0 + the sum of each cycle's sent velocity times the robot time it was applied for."""
    sent = np.nan_to_num(run["sent"][:-1])
    return run["q"][0] + np.sum(sent * np.diff(run["t"])[:, None], axis=0)


# -------------------------------------------------------------------------------- tests
def test_gateway_follows_a_velocity_profile_and_the_positions_match_its_integral() -> None:
    run = _isolated(follow_profile, "127.0.0.11")
    t, sent, received = run["t"], run["sent"], run["received"]
    moving = (t >= 0.01) & (t <= 2.5)
    assert run["stats"]["errors"] == 0 and not any(e["kind"] == "error" for e in run["events"])
    # Inside the limits the command is passed on unchanged: each cycle sends exactly what the
    # profile asked at the previous cycle (the responder answers each state)... except just
    # after robot cycles were lost (a robot-time gap: the profile jumped, and the shaper limits
    # the jump's acceleration and jerk as libfranka would); 10 cycles after each gap are skipped.
    asked = np.array([trapezoid(x) for x in t[:-1]])
    gaps = np.flatnonzero(np.diff(t) > 1.5e-3) + 1
    after_gap = np.zeros(len(t), dtype=bool)
    for i in gaps:
        after_gap[i : i + 10] = True
    steady = moving[1:] & ~after_gap[1:]
    assert np.array_equal(sent[1:][steady], asked[steady])
    assert np.count_nonzero(steady) > 0.8 * np.count_nonzero(moving)
    assert run["stats"]["clipped_ticks"] <= 10 * len(gaps)
    # ...and franky-sim's commanded velocity is always one the loop sent 1-3 cycles before
    # (its server applies the newest command that arrived before its own tick), to float32.
    assert float(np.max(received_mismatch(received, sent)[moving])) <= 2e-6
    # The arm ends where the integral of the sent velocity (over robot time) puts it. franky-sim's
    # velocity mode is a pure damping controller without position feedback (its tracking
    # oscillates cycle to cycle and loses 1-2 % of the speed here), so allow 4 % of each joint's
    # travel, plus 2 mrad for the gravity-compensation drift of a joint that does not move.
    travel = np.abs(_integrated(run) - run["q"][0])
    error = np.abs(run["q"][-1] - _integrated(run))
    assert np.all(travel > 0.3), travel  # every joint moved ~0.3-0.6 rad
    assert np.all(error <= 0.04 * travel + 2e-3), (error, travel)


def test_stale_commands_brake_within_the_limits_and_oversized_commands_never_reach_the_robot() -> None:
    run = _isolated(step_then_silence, "127.0.0.12")
    t, sent, received, state = run["t"], run["sent"], run["received"], run["state"]
    on = t >= 0.0
    # Every cycle's command keeps the position-dependent velocity bounds at that cycle's q
    # (joints 2 and 7 run into theirs), and franky-sim only ever received sent commands: the
    # 5 and 8 rad/s step never got through. Acceleration and jerk stay within libfranka's limits
    # (the float32 robot state adds ~1e-6 rad/s).
    # The bounds at the robot's q_d, where the loop (and libfranka's own check) takes them: the
    # measured q lags it under load and moves the steep part of the curve by ~1e-3 rad/s.
    bounds = np.array([velocity_bounds(q) for q in run["q_d"][on]])  # (n, 2, 7)
    outside = np.maximum(sent[on] - bounds[:, 1], bounds[:, 0] - sent[on]).clip(min=0.0)
    # a bound that tightens as q nears its limit is followed one cycle late (as libfranka does)
    moved = np.abs(np.diff(bounds, axis=0)).max(axis=1)
    slack = np.vstack([moved[:1], np.maximum(moved, np.vstack([moved[1:], moved[-1:]]))])
    # That holds cycle by cycle except for the 10 cycles after lost robot cycles (q_d jumps two or
    # more periods while the command brakes one period at a time), as in the profile test above:
    # there a cycle may be outside by what the bound moved across the gap (how much depends on how
    # many cycles the load cost, so the allowance is that jump, not a fixed figure).
    t_on = t[on]
    after_gap = np.zeros(len(t_on), dtype=bool)
    allowed = slack.copy()
    for i in np.flatnonzero(np.diff(t_on) > 1.5e-3) + 1:
        after_gap[i : i + 10] = True
        allowed[i : i + 10] = np.maximum(allowed[i : i + 10], slack[i])
    steady = ~after_gap[:, None]
    assert np.all((outside <= slack + 1e-5) | ~steady), float(np.max((outside - slack)[after_gap == 0]))
    assert np.all(outside <= allowed + 1e-5), float(np.max(outside - allowed))
    assert float(np.max(received_mismatch(received, sent)[t >= 0.01])) <= 2e-6
    # (franky-sim sometimes applies a command one cycle late, so its own dq_d may hold one
    # value for two cycles and then move two steps; the steps are the loop's, checked here.)
    acc = np.diff(sent[on], axis=0) / 1e-3
    assert np.all(np.abs(acc) <= QDD_MAX * (1.0 + 1e-9))
    jerk = np.diff(acc, axis=0) / 1e-3
    # (libfranka's rule closes in on a velocity bound halving the gap each cycle, which may
    # break the jerk limit there: services/robot_gateway/limits.py. Away from the bounds, never.)
    gap = np.minimum(bounds[:, 1] - sent[on], sent[on] - bounds[:, 0])
    away = (gap[2:] > 0.1) & (gap[1:-1] > 0.1) & (gap[:-2] > 0.1)
    assert np.all(np.abs(jerk[away]) <= QDDD_MAX.max() * (1.0 + 1e-9))
    assert np.count_nonzero(away) > 0.8 * away.size
    assert float(np.max(np.abs(received[on][:, 6]))) <= fr3.QD_MAX[6] + 1e-5
    # The arm really moved no faster than the bound (position differences over 10 ms).
    q, tt = run["q"][on], t[on]
    speed = np.abs(q[10:] - q[:-10]) / (tt[10:] - tt[:-10])[:, None]
    assert np.all(speed <= fr3.QD_MAX * 1.1), np.max(speed, axis=0)
    # Silence after 0.5 s: STOPPING once the last command is 20 ms old, then HELD at rest.
    stopping = [e for e in run["events"] if e["state"] == "stopping"]
    assert stopping and "command timeout" in stopping[0]["reason"]
    t_stop = float(t[np.argmax(state == "stopping")])
    assert SILENCE_S + 0.019 <= t_stop <= SILENCE_S + 0.025
    i = int(np.argmax(state == "stopping"))
    bound = stop_time_bound_s(sent[i - 1], (sent[i - 1] - sent[i - 2]) / 1e-3)
    t_held = float(t[np.argmax((state == "held") & (t > t_stop))])
    assert t_held - t_stop <= bound + 2e-3, (t_held - t_stop, bound)
    assert np.all(sent[(t >= t_held)] == 0.0) and np.all(received[t >= t_held + 0.002] == 0.0)
    assert_at_rest(run, t_held + 0.05)


@pytest.mark.parametrize("auto_recover", [False, True])
def test_an_injected_reflex_is_reported_with_its_reason_and_stops_motion(auto_recover: bool) -> None:
    run = _isolated(reflex_and_recovery, f"127.0.0.{13 + auto_recover}", auto_recover)
    t, state, events = run["t"], run["state"], run["events"]
    errors = [e for e in events if e["kind"] == "error"]
    assert len(errors) == 1, errors
    assert errors[0]["code"] == "collision" and "joint_reflex" in errors[0]["reason"]
    assert "ControlException" in errors[0]["reason"]
    t_fault = float(t[np.argmax(state == "fault")])
    assert 0.4 <= t_fault <= 0.45
    # Motion stopped: nothing is sent while in FAULT, and the arm comes to rest.
    fault = state == "fault"
    assert np.all(np.isnan(run["sent"][fault]))
    assert_at_rest({"t": t[fault], "q": run["q"][fault]}, t_fault + 0.1)
    recovered = [e for e in events if e["kind"] == "recovered"]
    if auto_recover:  # after recovery_delay_s (1 s), then HELD: the arm waits for resume()
        assert len(recovered) == 1 and "automatic recovery from collision" in recovered[0]["reason"]
    else:  # no recovery until asked at 1.6 s
        assert len(recovered) == 1 and "explicit recovery" in recovered[0]["reason"]
        assert float(np.min(t[state == "held"][t[state == "held"] > t_fault])) >= 1.6
    after = t > t_fault
    assert "running" not in set(state[after])  # no resume was asked after the fault
    assert np.all(np.nan_to_num(run["sent"][after]) == 0.0)
