"""CommandWatchdog: freshness, braking within QDD_MAX, hold, resume, fault latch."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.robot_gateway.watchdog import CommandWatchdog, StateTimes, WatchdogConfig, brake_step
from vlpsa import fr3

DT = 0.001


def _run_until_rest(wd: CommandWatchdog, qd0: np.ndarray, t0: float, n: int) -> list[np.ndarray]:
    out, qd, t = [], qd0.copy(), t0
    for _ in range(n):
        res = wd.update(t, qd0, qd, DT)
        assert res.braking
        out.append(res.qd)
        qd, t = res.qd, t + DT
    return out


def test_fresh_command_passes_through() -> None:
    wd = CommandWatchdog()
    wd.on_command(1.0)
    cmd = np.linspace(-1.0, 1.0, 7)
    for t in (1.0, 1.01, 1.02):
        res = wd.update(t, cmd, np.zeros(7), DT)
        assert not res.braking and res.reason == ""
        np.testing.assert_array_equal(res.qd, cmd)


def test_no_command_yet_brakes() -> None:
    res = CommandWatchdog().update(0.0, np.ones(7), np.zeros(7), DT)
    assert res.braking and "no command" in res.reason
    np.testing.assert_array_equal(res.qd, np.zeros(7))


def test_timeout_brakes_within_qdd_max_and_holds_zero() -> None:
    wd = CommandWatchdog(WatchdogConfig(timeout_s=0.02))
    wd.on_command(0.0)
    qd0 = np.array([2.0, -1.5, 0.7, -2.6, 5.0, 0.0, -0.05])
    assert not wd.update(0.02, qd0, qd0, DT).braking
    res = wd.update(0.0201, qd0, qd0, DT)
    assert res.braking and "timeout" in res.reason
    seq = [qd0, *_run_until_rest(wd, qd0, 0.0201, 700)]
    steps = np.diff(np.array(seq), axis=0)
    assert np.all(np.abs(steps) <= fr3.QDD_MAX * DT + 1e-12)
    arr = np.array(seq)
    # Never overshoots zero: signs never flip.
    assert np.all(arr * np.sign(qd0) >= -1e-15)
    for j in range(7):
        n_needed = int(np.ceil(abs(qd0[j]) / (fr3.QDD_MAX[j] * DT) - 1e-9))
        stop_time = n_needed * DT
        assert stop_time <= abs(qd0[j]) / fr3.QDD_MAX[j] + DT
        assert np.all(arr[n_needed:, j] == 0.0), j
        if n_needed > 1:
            assert arr[n_needed - 1, j] != 0.0, j  # not faster than QDD_MAX either


def test_fresh_command_after_brake_resumes() -> None:
    wd = CommandWatchdog()
    wd.on_command(0.0)
    assert wd.update(0.5, np.ones(7), np.ones(7), DT).braking
    wd.on_command(0.5)
    res = wd.update(0.5005, np.ones(7), np.zeros(7), DT)
    assert not res.braking


def test_fault_latches_until_reset() -> None:
    wd = CommandWatchdog()
    wd.fault("estop pressed")
    wd.on_command(0.0)
    res = wd.update(0.0, np.ones(7), np.ones(7), DT)
    assert res.braking and "estop pressed" in res.reason
    wd.reset()
    wd.on_command(0.0)
    assert not wd.update(0.0, np.ones(7), np.ones(7), DT).braking


def test_brake_step_and_config_validation() -> None:
    np.testing.assert_allclose(brake_step(np.array([0.005, -0.005]), np.array([10.0, 10.0]), DT), [0.0, 0.0])
    np.testing.assert_allclose(brake_step(np.array([1.0, -1.0]), np.array([10.0, 10.0]), DT), [0.99, -0.99])
    with pytest.raises(ValueError, match="timeout_s"):
        WatchdogConfig(timeout_s=0.0)
    with pytest.raises(ValueError, match="qdd_max"):
        WatchdogConfig(qdd_max=np.array([1.0, -1.0]))


def test_state_times_date_a_command_by_the_state_it_answers() -> None:
    times = StateTimes(size=8)
    assert times.time_of(1) is None  # nothing recorded yet: unknown (counted from arrival)
    for seq in range(1, 21):
        times.record(seq, 0.001 * seq)
    assert times.time_of(20) == pytest.approx(0.020)
    assert times.time_of(13) == pytest.approx(0.013)  # the oldest the ring still holds
    assert times.time_of(12) == -math.inf  # overwritten: older than the ring, stale for sure
    assert times.time_of(0) is None and times.time_of(-3) is None and times.time_of(21) is None
    with pytest.raises(ValueError, match="size"):
        StateTimes(size=0)
