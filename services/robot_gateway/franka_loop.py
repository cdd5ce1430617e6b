"""The pylibfranka 1 kHz joint-velocity loop: robot state in, the supervisor's command out.

One thread owns the libfranka `Robot`. Each control cycle it reads the robot state
(`ActiveControlBase.readOnce`), gives the newest command from the node
(`CommandMailbox`: thread-safe, newest wins) to the pure `SafeStopSupervisor` on robot
time (watchdog, filter health, STOPPING / HELD / FAULT, the FR3 rate limiter), writes
its velocity (`writeOnce`) and then hands a `LoopSample` to `on_sample` (the node
publishes it as the joint state). Nothing here does maths.

A command's age is counted from the robot time of the joint state it answers
(`command_age="state"`, the command's `state_seq`), so a filter that falls behind the
1 kHz state stream is stale even while its commands keep coming; "arrival" counts from
when the loop first sees it.

A libfranka exception (`ControlException` for reflexes, `NetworkException`,
`CommandException`...) ends the motion: the supervisor latches FAULT with the error's
reason, `on_event` reports it, and the state is still read and published
(`Robot.read_once`). `Robot.automatic_error_recovery()` runs only when the supervisor
allows it (`GatewayCoreConfig.auto_recover`, a recoverable fault, the count) or on
`request_recover()`; either way the arm is then held until `request_resume()`.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from services.robot_gateway.safe_stop import GatewayState, SafeStopSupervisor, SupervisorOutput, Transition
from services.robot_gateway.watchdog import StateTimes
from vlpsa import fr3
from vlpsa.errors import ConfigError

log = logging.getLogger(__name__)

# libfranka's examples_common.cpp `setDefaultBehavior`: collision thresholds (N m, N) and
# the joint impedance (N m / rad) of its joint-space examples.
DEFAULT_TORQUE_THRESHOLDS_NM = (20.0, 20.0, 18.0, 18.0, 16.0, 14.0, 12.0)
DEFAULT_FORCE_THRESHOLDS_N = (20.0, 20.0, 20.0, 25.0, 25.0, 25.0)
DEFAULT_JOINT_IMPEDANCE = (3000.0, 3000.0, 3000.0, 2500.0, 2500.0, 2000.0, 2000.0)
STOP_REASON = "gateway stopping"  # the supervisor's stop reason when the loop is asked to stop


@dataclass(frozen=True, kw_only=True)
class FrankaLoopConfig:
    """How the gateway talks to the robot (or franky-sim).

    Attributes:
        robot_ip: the robot's FCI address; required when the gateway runs.
        realtime: "enforce" (libfranka refuses a non-RT kernel: the real robot) or
            "ignore" (franky-sim on a desktop kernel).
        controller: the robot's internal controller under the velocity motion.
        joint_impedance: (7,) N m / rad, for the joint-impedance controller.
        collision_torque_nm: (7,) joint torque above which the robot raises a reflex
            (set as its lower and upper threshold).
        collision_force_n: (6,) Cartesian force (N) / torque (N m) reflex threshold.
        command_age: "state" (from the joint state the command answers) or "arrival".
        recovery_delay_s: wait this long (wall) after an error before an automatic recovery.
        reconnect_period_s: retry a lost connection this often (s).
        stats_ticks: cycles kept for the loop-rate and jitter figures.
        rt_priority: SCHED_FIFO priority (1-99) of the loop thread; 0 leaves the scheduler
            alone. Needs CAP_SYS_NICE (or an rtprio limit); refused -> a warning, no change.
    """

    robot_ip: str = ""
    realtime: Literal["enforce", "ignore"] = "enforce"
    controller: Literal["joint_impedance", "cartesian_impedance"] = "joint_impedance"
    joint_impedance: tuple[float, ...] = DEFAULT_JOINT_IMPEDANCE
    collision_torque_nm: tuple[float, ...] = DEFAULT_TORQUE_THRESHOLDS_NM
    collision_force_n: tuple[float, ...] = DEFAULT_FORCE_THRESHOLDS_N
    command_age: Literal["state", "arrival"] = "state"
    recovery_delay_s: float = 1.0
    reconnect_period_s: float = 1.0
    stats_ticks: int = 20000
    rt_priority: int = 0

    def __post_init__(self) -> None:
        for name, n in (("joint_impedance", 7), ("collision_torque_nm", 7), ("collision_force_n", 6)):
            values = getattr(self, name)
            if len(values) != n or not all(math.isfinite(v) and v > 0.0 for v in values):
                raise ConfigError(f"{name}: expected {n} positive numbers, got {list(values)!r}")
        for name in ("recovery_delay_s", "reconnect_period_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ConfigError(f"{name}: expected a finite number >= 0, got {value!r}")
        if self.stats_ticks < 2:
            raise ConfigError(f"stats_ticks: expected >= 2, got {self.stats_ticks}")
        if not 0 <= self.rt_priority <= 99:
            raise ConfigError(f"rt_priority: expected 0 (off) or 1..99, got {self.rt_priority}")

    def checked_ip(self) -> str:
        """The robot address; ConfigError when none is set."""
        if not self.robot_ip.strip():
            raise ConfigError("robot_ip: empty; set the robot's (or franky-sim's) address")
        return self.robot_ip.strip()


# ---------------------------------------------------------------------- node handoff
class CommandMailbox:
    """Thread-safe newest-wins slots between the node (writer) and the loop (reader)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._seq = 0
        self._qd = np.zeros(fr3.N_JOINTS)
        self._state_seq = 0
        self._healthy = True
        self._health_detail = ""
        self._resume = 0
        self._recover = 0

    def put_command(self, qd: np.ndarray, state_seq: int = 0) -> None:
        """A new (7,) rad/s command answering joint state `state_seq` (0: unknown).

        Raises:
            ValueError: not 7 values. (Non-finite values pass: the shaper brakes on them.)
        """
        qd = np.array(qd, dtype=float)
        if qd.shape != (fr3.N_JOINTS,):
            raise ValueError(f"joint velocity command has {qd.size} values, expected {fr3.N_JOINTS}")
        with self._lock:
            self._seq += 1
            self._qd, self._state_seq = qd, int(state_seq)

    def put_filter_health(self, healthy: bool, detail: str = "") -> None:
        with self._lock:
            self._healthy, self._health_detail = bool(healthy), detail

    def request_resume(self) -> None:
        with self._lock:
            self._resume += 1

    def request_recover(self) -> None:
        with self._lock:
            self._recover += 1

    def read(self) -> tuple[int, np.ndarray, int, bool, str, int, int]:
        """(command seq, qd, state_seq, filter healthy, its detail, resume count, recover count)."""
        with self._lock:
            return (
                self._seq,
                self._qd,
                self._state_seq,
                self._healthy,
                self._health_detail,
                self._resume,
                self._recover,
            )


# ------------------------------------------------------------------------- what comes out
@dataclass(slots=True)
class LoopSample:
    """One control cycle, for publishing.

    Attributes:
        tick: states read since the loop started (1 for the first); the joint state's seq.
        robot_time_s: the robot state's time (s).
        wall_time_s: Unix time the state was read (s); the joint state's stamp.
        q, dq, tau: (7,) measured rad, rad/s, N m.
        dq_sent: (7,) rad/s written this cycle; None when no motion runs.
        dq_desired: (7,) rad/s the robot reports as commanded to it (`dq_d`).
        q_desired: (7,) rad the robot's desired position (`q_d`), where the bounds are taken.
        state, reason: the supervisor's.
    """

    tick: int
    robot_time_s: float
    wall_time_s: float
    q: np.ndarray
    dq: np.ndarray
    tau: np.ndarray
    dq_sent: np.ndarray | None
    dq_desired: np.ndarray
    q_desired: np.ndarray
    state: str
    reason: str


@dataclass(frozen=True, kw_only=True)
class LoopEvent:
    """Something to report: a state change, a libfranka error, a recovery, a connection."""

    kind: Literal["transition", "error", "recovered", "connected"]
    robot_time_s: float
    state: str
    reason: str
    code: str = ""


@dataclass(frozen=True, kw_only=True)
class LoopStats:
    """Loop figures over the last `stats_ticks` cycles (wall clock unless named robot).

    Periods are wall time between reads; `missed_cycles` counts robot cycles no command was
    written for. Command latency: robot time from a joint state to the arrival of the command
    answering it; command age: the same per cycle, until the next command (its max over the
    window); `late_cycles`: cycles whose command was older than the supervisor's timeout.
    """

    ticks: int
    rate_hz: float
    period_p50_ms: float
    period_p99_ms: float
    period_max_ms: float
    compute_p99_ms: float
    missed_cycles: int
    robot_time_s: float
    clipped_ticks: int
    errors: int
    last_error: str
    state: str
    command_latency_p50_ms: float
    command_latency_p99_ms: float
    command_age_max_ms: float
    late_cycles: int

    def as_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass
class _Ring:
    size: int
    values: np.ndarray = field(init=False)
    n: int = 0

    def __post_init__(self) -> None:
        self.values = np.zeros(self.size)

    def add(self, v: float) -> None:
        self.values[self.n % self.size] = v
        self.n += 1

    def window(self) -> np.ndarray:
        return self.values[: min(self.n, self.size)].copy()


def _percentiles_ms(values: np.ndarray) -> tuple[float, float, float]:
    if values.size == 0:
        return math.nan, math.nan, math.nan
    p50, p99 = np.percentile(values, [50, 99])
    return float(p50) * 1e3, float(p99) * 1e3, float(np.max(values)) * 1e3


# ------------------------------------------------------------------------------- the loop
class FrankaLoop:
    """Runs the control loop in its own thread (see the module docstring)."""

    def __init__(
        self,
        config: FrankaLoopConfig,
        supervisor: SafeStopSupervisor,
        *,
        on_sample: Callable[[LoopSample], None] | None = None,
        on_event: Callable[[LoopEvent], None] | None = None,
    ) -> None:
        self.config = config
        self.ip = config.checked_ip()
        self.supervisor = supervisor
        self.mailbox = CommandMailbox()
        self.on_sample = on_sample or (lambda _s: None)
        self.on_event = on_event or (lambda _e: None)
        self.robot: Any = None
        self.tick = 0
        self.robot_time_s = 0.0
        self.errors = 0
        self.last_error = ""
        self.clipped_ticks = 0
        self._pf: Any = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._session_started = False
        history = supervisor.transitions  # report only what happens from now on
        self._seen_transition: Transition | None = history[-1] if history else None
        self.late_cycles = 0
        self._command_seq = 0
        self._command_time_s: float | None = None
        self._command_qd = np.zeros(fr3.N_JOINTS)
        self._requests = (0, 0)
        self._error_wall_s = 0.0
        self._auto_attempts = 0
        self._state_times = StateTimes()  # robot time of each recent joint state, by seq
        self._periods = _Ring(config.stats_ticks)
        self._compute = _Ring(config.stats_ticks)
        self._latency = _Ring(config.stats_ticks)
        self._age = _Ring(config.stats_ticks)
        self._missed = 0
        self._last_read_s: float | None = None

    # ------------------------------------------------------------------- thread control
    def start(self) -> None:
        """Starts the loop thread (imports pylibfranka; connects from the thread)."""
        if self._thread is not None:
            return
        import pylibfranka

        self._pf = pylibfranka
        self._thread = threading.Thread(target=self._run, name="franka-loop", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Brakes the arm to rest within the limits, finishes the motion, lets go of the robot."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                log.error("franka loop: did not stop within %.1f s", timeout_s)

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def request_resume(self) -> None:
        """Ask for HELD -> RUNNING (applied on the next cycle)."""
        self.mailbox.request_resume()

    def request_recover(self) -> None:
        """Ask for the robot's error recovery and FAULT -> HELD (applied on the next cycle)."""
        self.mailbox.request_recover()

    @property
    def state(self) -> GatewayState:
        return self.supervisor.state

    def stats(self) -> LoopStats:
        with self._lock:
            periods, compute, latency = self._periods.window(), self._compute.window(), self._latency.window()
            age = self._age.window()
        p50, p99, pmax = _percentiles_ms(periods)
        l50, l99, _ = _percentiles_ms(latency)
        return LoopStats(
            ticks=self.tick,
            rate_hz=1.0 / float(np.mean(periods)) if periods.size else math.nan,
            period_p50_ms=p50,
            period_p99_ms=p99,
            period_max_ms=pmax,
            compute_p99_ms=_percentiles_ms(compute)[1],
            missed_cycles=self._missed,
            robot_time_s=self.robot_time_s,
            clipped_ticks=self.clipped_ticks,
            errors=self.errors,
            last_error=self.last_error,
            state=self.supervisor.state.value,
            command_latency_p50_ms=l50,
            command_latency_p99_ms=l99,
            command_age_max_ms=float(np.max(age)) * 1e3 if age.size else math.nan,
            late_cycles=self.late_cycles,
        )

    # -------------------------------------------------------------------------- thread
    def _franka_errors(self) -> tuple[type[BaseException], ...]:
        pf = self._pf
        return (
            pf.FrankaException,
            pf.ControlException,
            pf.NetworkException,
            pf.CommandException,
            pf.InvalidOperationException,
            pf.RealtimeException,
        )

    def _run(self) -> None:
        errors = self._franka_errors()
        if self.config.rt_priority:
            try:  # this thread only (pid 0 = the calling thread on Linux)
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.config.rt_priority))
            except (OSError, AttributeError) as err:
                log.warning("franka loop: cannot set SCHED_FIFO %d: %s", self.config.rt_priority, err)
        while not self._stop.is_set():
            if self.robot is None and not self._connect():
                continue
            try:
                if self.supervisor.state is GatewayState.FAULT:
                    self._idle_cycle()
                else:
                    self._run_motion()
            except errors as err:
                self._on_error(err)
        self.robot = None
        log.info("franka loop: stopped after %d cycles", self.tick)

    def _connect(self) -> bool:
        pf, cfg = self._pf, self.config
        realtime = pf.RealtimeConfig.kEnforce if cfg.realtime == "enforce" else pf.RealtimeConfig.kIgnore
        try:
            robot = pf.Robot(self.ip, realtime)
            robot.set_collision_behavior(
                list(cfg.collision_torque_nm),
                list(cfg.collision_torque_nm),
                list(cfg.collision_force_n),
                list(cfg.collision_force_n),
            )
            robot.set_joint_impedance(list(cfg.joint_impedance))
            state = robot.read_once()
        except self._franka_errors() as err:
            self._on_error(err)
            self._stop.wait(cfg.reconnect_period_s)
            return False
        self.robot = robot
        self.robot_time_s = state.time.to_sec()
        if not self._session_started:  # the first session: HELD (or RUNNING) per start_held
            self.supervisor.reset(self.robot_time_s)
            self._session_started = True
        log.info("franka loop: connected to %s (realtime %s)", self.ip, cfg.realtime)
        self._event("connected", "")
        return True

    def _controller_mode(self) -> Any:
        modes = self._pf.ControllerMode
        return (
            modes.JointImpedance if self.config.controller == "joint_impedance" else modes.CartesianImpedance
        )

    def _run_motion(self) -> None:
        """One velocity motion, until the loop stops (arm at rest) or libfranka raises."""
        pf = self._pf
        control = self.robot.start_joint_velocity_control(self._controller_mode())
        finishing, first = False, True
        try:
            while True:
                state, period = control.readOnce()
                t0 = time.perf_counter()
                if first:  # the motion starts at rest (dq_d = 0): so does the shaper
                    self.supervisor.begin_motion(state.time.to_sec())
                    first = False
                out = self._cycle(state)
                ending = finishing or out.state is GatewayState.FAULT  # FAULT: the robot reports errors
                if ending and out.state is not GatewayState.RUNNING and not np.any(out.dq):
                    done = pf.JointVelocities([0.0] * fr3.N_JOINTS)
                    done.motion_finished = True
                    control.writeOnce(done)
                    return
                control.writeOnce(pf.JointVelocities(out.dq.tolist()))
                self._account(t0, period.to_sec())
                self._publish(state, out, out.dq)
                if self._stop.is_set() and not finishing:
                    finishing = True
                    self.supervisor.stop(self.robot_time_s, STOP_REASON)
        finally:
            del control  # releases libfranka's control token, so a new motion can start

    def _idle_cycle(self) -> None:
        """No motion (FAULT): read and publish the state; recover when asked or allowed."""
        state = self.robot.read_once()
        out = self._cycle(state)
        self._publish(state, out, None)
        recover = self.mailbox.read()[-1]
        asked = recover != self._requests[1]
        self._requests = (self._requests[0], recover)
        allowed = self.supervisor.auto_recovery_allowed  # config, fault kind and count
        allowed = allowed and self._auto_attempts < self.supervisor.config.max_auto_recoveries
        waited = time.monotonic() - self._error_wall_s >= self.config.recovery_delay_s
        if self._stop.is_set() or not (asked or (allowed and waited)):
            return
        if not asked:
            self._auto_attempts += 1  # counted even when the robot's recovery raises
        self.robot.automatic_error_recovery()
        if self.supervisor.recover(self.robot_time_s, automatic=not asked):
            self._report_transitions()
            self._event("recovered", self.supervisor.reason)
            log.info("franka loop: %s", self.supervisor.reason)

    # --------------------------------------------------------------------- per cycle
    def _cycle(self, state: Any) -> SupervisorOutput:
        """Feeds the newest inputs and this state to the supervisor."""
        t = state.time.to_sec()
        self.robot_time_s = t
        self._state_times.record(self.tick + 1, t)  # this state's seq is tick + 1
        seq, qd, state_seq, healthy, detail, resume, _ = self.mailbox.read()
        if seq != self._command_seq:
            self._command_seq, self._command_qd = seq, qd
            self._command_time_s = self._command_time(t, state_seq)
            with self._lock:
                self._latency.add(max(t - self._command_time_s, 0.0) if state_seq else 0.0)
        if resume != self._requests[0]:
            self._requests = (resume, self._requests[1])
            if self.supervisor.resume(t):
                self._auto_attempts = 0
            else:
                log.warning(
                    "franka loop: resume refused in %s (%s)", self.supervisor.state, self.supervisor.reason
                )
        errors = state.current_errors
        out = self.supervisor.step(
            time_s=t,
            q=np.asarray(state.q_d),
            dq_cmd=self._command_qd,
            command_time_s=self._command_time_s,
            filter_healthy=healthy,
            filter_detail=detail,
            errors=str(errors) if errors else "",
        )
        if out.clipped:
            self.clipped_ticks += 1
        if self._command_time_s is not None:
            age = t - self._command_time_s
            with self._lock:
                self._age.add(age)
            if age > self.supervisor.config.command_timeout_s:
                self.late_cycles += 1
        self._report_transitions()
        return out

    def _report_transitions(self) -> None:
        """An event for each transition the supervisor made since the last call (oldest first)."""
        history = self.supervisor.transitions
        new: list[Transition] = []
        for transition in reversed(history):
            if transition is self._seen_transition:
                break
            new.append(transition)
        if not new:
            return
        self._seen_transition = history[-1]
        for tr in reversed(new):
            state = tr.target.value
            self.on_event(LoopEvent(kind="transition", robot_time_s=tr.time_s, state=state, reason=tr.reason))

    def _command_time(self, now_s: float, state_seq: int) -> float:
        """Robot time the command counts from (see `FrankaLoopConfig.command_age`)."""
        issued = self._state_times.time_of(state_seq) if self.config.command_age != "arrival" else None
        return now_s if issued is None else issued

    def _account(self, t0: float, robot_period_s: float) -> None:
        now = time.perf_counter()
        with self._lock:
            if self._last_read_s is not None:
                self._periods.add(t0 - self._last_read_s)
            self._compute.add(now - t0)
        self._last_read_s = t0
        if robot_period_s > 1.5e-3:
            self._missed += round(robot_period_s * 1e3) - 1

    def _publish(self, state: Any, out: SupervisorOutput, sent: np.ndarray | None) -> None:
        self.tick += 1
        self.on_sample(
            LoopSample(
                tick=self.tick,
                robot_time_s=self.robot_time_s,
                wall_time_s=time.time(),
                q=np.asarray(state.q),
                dq=np.asarray(state.dq),
                tau=np.asarray(state.tau_J),
                dq_sent=sent,
                dq_desired=np.asarray(state.dq_d),
                q_desired=np.asarray(state.q_d),
                state=out.state.value,
                reason=out.reason,
            )
        )

    def _event(self, kind: Literal["transition", "error", "recovered", "connected"], reason: str) -> None:
        fault = self.supervisor.fault
        code = fault.code if fault is not None and kind == "error" else ""
        state = self.supervisor.state.value
        self.on_event(
            LoopEvent(kind=kind, robot_time_s=self.robot_time_s, state=state, reason=reason, code=code)
        )

    # ------------------------------------------------------------------------ errors
    def _on_error(self, err: BaseException) -> None:
        fault = self.supervisor.report_fault(self.robot_time_s, str(err), type(err).__name__)
        reason = f"{fault.code}: {fault.message}"
        self.errors += 1
        self._error_wall_s = time.monotonic()
        self._last_read_s = None
        if isinstance(err, self._pf.NetworkException):
            self.robot = None  # reconnect (the fault stays until an explicit recover)
        if reason == self.last_error and self.supervisor.state is GatewayState.FAULT:
            log.debug("franka loop: again: %s", reason)  # e.g. each reconnect attempt
            return
        self.last_error = reason
        log.error("franka loop: %s; motion stopped", reason)
        self._report_transitions()
        self._event("error", self.last_error)
