"""Command watchdog: brake the arm when joint-velocity commands stop arriving.

The watchdog runs on robot time. A command is fresh when it arrived no more
than `timeout_s` ago. Without a fresh command the watchdog takes over and
decelerates each joint independently at exactly its acceleration limit, so
joint i reaches rest after |v_i| / qdd_max_i (rounded up to a control period),
never decelerating faster than qdd_max. It then holds zero until the next
fresh command arrives. A latched fault (see `fault`) brakes the same way but
is cleared only by `reset`.

API (used by services/sim and services/robot_gateway/safe_stop.py):
    WatchdogConfig(*, timeout_s=0.02, qdd_max=fr3.QDD_MAX), WatchdogOutput(qd, braking, reason)
    CommandWatchdog(config=None): on_command(time_s), is_fresh(time_s), fault(reason), reset(),
        update(time_s, commanded_qd, current_qd, dt_s) -> WatchdogOutput,
        .config, .last_command_time_s, .fault_reason
    command_staleness(time_s, last_command_time_s, timeout_s) -> str   ("" when fresh)
    brake_step(qd, qdd_max, dt_s) -> qd moved towards 0 by qdd_max * dt_s
    StateTimes(size=4096): record(seq, time_s), time_of(seq) -> time of joint state seq (None unknown)
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from vlpsa import fr3


@dataclass(frozen=True, kw_only=True)
class WatchdogConfig:
    """Watchdog settings.

    Attributes:
        timeout_s: Longest gap of robot time between fresh commands (s).
        qdd_max: (7,) rad/s^2 braking deceleration per joint.
    """

    timeout_s: float = 0.02
    qdd_max: np.ndarray = field(default_factory=lambda: fr3.QDD_MAX.copy())

    def __post_init__(self) -> None:
        if not (np.isfinite(self.timeout_s) and self.timeout_s > 0.0):
            raise ValueError(f"timeout_s must be positive, got {self.timeout_s!r}")
        qdd = np.asarray(self.qdd_max, dtype=float)
        if qdd.ndim != 1 or not np.all(np.isfinite(qdd)) or np.any(qdd <= 0.0):
            raise ValueError(f"qdd_max must be positive finite (n,), got {self.qdd_max!r}")


@dataclass(frozen=True, kw_only=True)
class WatchdogOutput:
    """What the watchdog lets through for one control period.

    Attributes:
        qd: (n,) rad/s joint velocity to apply.
        braking: True when the watchdog (or a fault) overrides the command.
        reason: Why it brakes ("" when not braking).
    """

    qd: np.ndarray
    braking: bool
    reason: str = ""


class CommandWatchdog:
    """Pure command watchdog: time of the last fresh command in, velocity out."""

    def __init__(self, config: WatchdogConfig | None = None) -> None:
        self._config = config or WatchdogConfig()
        self._qdd_max = np.asarray(self._config.qdd_max, dtype=float)
        self._last_command_time_s: float | None = None
        self._fault: str = ""

    @property
    def config(self) -> WatchdogConfig:
        return self._config

    @property
    def last_command_time_s(self) -> float | None:
        """Robot time (s) of the last fresh command, None before the first."""
        return self._last_command_time_s

    @property
    def fault_reason(self) -> str:
        """The latched fault ("" when none)."""
        return self._fault

    def reset(self) -> None:
        """Forget every command and clear a latched fault (starts braked)."""
        self._last_command_time_s = None
        self._fault = ""

    def on_command(self, time_s: float) -> None:
        """Record that a fresh command arrived at robot time `time_s` (s)."""
        self._last_command_time_s = float(time_s)

    def fault(self, reason: str) -> None:
        """Latch a fault: brake from now on, ignoring commands, until `reset`."""
        self._fault = reason or "fault"

    def is_fresh(self, time_s: float) -> bool:
        """Whether the last command is at most `timeout_s` old at `time_s`."""
        return not command_staleness(time_s, self._last_command_time_s, self._config.timeout_s)

    def update(
        self, time_s: float, commanded_qd: np.ndarray, current_qd: np.ndarray, dt_s: float
    ) -> WatchdogOutput:
        """The velocity to apply over the next `dt_s` of robot time.

        Args:
            time_s: Robot time now (s).
            commanded_qd: (n,) rad/s, the last command (already validated).
            current_qd: (n,) rad/s, the velocity applied in the previous period.
            dt_s: Control period (s), > 0.

        Returns:
            The command itself while it is fresh and no fault is latched;
            otherwise `current_qd` moved towards zero by at most
            qdd_max * dt_s per joint, with `braking` set and the reason.
        """
        if self._fault:
            reason = f"fault: {self._fault}"
        else:
            reason = command_staleness(time_s, self._last_command_time_s, self._config.timeout_s)
        if not reason:
            return WatchdogOutput(qd=np.array(commanded_qd, dtype=float), braking=False)
        return WatchdogOutput(qd=brake_step(current_qd, self._qdd_max, dt_s), braking=True, reason=reason)


def command_staleness(time_s: float, last_command_time_s: float | None, timeout_s: float) -> str:
    """Why the last command is stale at robot time `time_s` (s), or "" when it is fresh.

    Fresh means it arrived at most `timeout_s` before `time_s` (1e-12 s of float slack).
    """
    if last_command_time_s is None:
        return "no command yet"
    age_s = time_s - last_command_time_s
    if age_s <= timeout_s + 1e-12:
        return ""
    return f"command timeout: {age_s * 1e3:.1f} ms > {timeout_s * 1e3:.1f} ms"


def brake_step(qd: np.ndarray, qdd_max: np.ndarray, dt_s: float) -> np.ndarray:
    """Move each velocity towards zero by at most qdd_max * dt_s, never past it.

    Args:
        qd: (n,) rad/s current velocity.
        qdd_max: (n,) rad/s^2 deceleration limit.
        dt_s: Period (s).

    Returns:
        (n,) rad/s braked velocity.
    """
    qd = np.asarray(qd, dtype=float)
    dv = qdd_max * dt_s
    speed = np.abs(qd) - dv
    # Snap float residue of a last partial step to exactly zero.
    speed[speed <= 1e-9 * dv] = 0.0
    return np.sign(qd) * speed


class StateTimes:
    """The robot (or sim) time of the last `size` joint states by their seq: a command carries the
    seq of the state it answers (`state_seq`), so its age is counted from that state's time."""

    def __init__(self, size: int = 4096) -> None:
        if size < 1:
            raise ValueError(f"StateTimes: size must be >= 1, got {size}")
        self._times = np.full(size, -math.inf)
        self.latest = 0

    def record(self, seq: int, time_s: float) -> None:
        """State `seq` (consecutive from 1) was taken at time_s."""
        self._times[seq % len(self._times)] = time_s
        self.latest = max(self.latest, seq)

    def time_of(self, seq: int) -> float | None:
        """Time of state `seq`: None when unknown (<= 0 or not yet recorded), -inf when older than
        the last `size` (stale for sure)."""
        if seq <= 0 or seq > self.latest:
            return None
        if self.latest - seq >= len(self._times):
            return -math.inf
        return float(self._times[seq % len(self._times)])
