"""Phases two threads share (backends/shared_work.py): every task once, phase order kept, failures raised."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import pytest

from services.perception.backends.shared_work import Phase, even_chunks, run_phases


def test_even_chunks_cover_the_range_once() -> None:
    assert even_chunks(480, 8) == [(60 * q, 60) for q in range(8)]
    assert even_chunks(5, 8) == [(q, 1) for q in range(5)]
    assert even_chunks(7, 3) == [(0, 2), (2, 2), (4, 3)]
    assert even_chunks(0, 4) == []


def test_two_threads_run_every_task_once_and_no_phase_starts_early() -> None:
    log: list[tuple[int, int, str]] = []
    lock = threading.Lock()

    def task(phase: int, n: int):
        def run(who: str) -> None:
            time.sleep(0.001 * (n % 3))
            with lock:
                log.append((phase, n, who))

        return run

    phases = [Phase(task(p, n) for n in range(7)) for p in range(3)]
    late = Phase[str]()  # filled by the second thread after its own first job, as the plan does
    phases.insert(2, late)

    def second() -> None:
        time.sleep(0.02)
        late.fill(task(9, n) for n in range(4))
        run_phases(phases, "side", from_front=False)

    with ThreadPoolExecutor(1) as pool:
        side = pool.submit(second)
        run_phases(phases, "main")
        side.result()
    order = [p for p, _, _ in log]
    assert sorted((p, n) for p, n, _ in log) == sorted(
        [(p, n) for p in (0, 1, 2) for n in range(7)] + [(9, n) for n in range(4)]
    )
    # phase boundaries: every task of a phase is logged before any of the next
    ranks = {0: 0, 1: 1, 9: 2, 2: 3}
    assert [ranks[p] for p in order] == sorted(ranks[p] for p in order)


def test_a_failed_task_fails_its_phase_and_the_later_ones_for_both_threads() -> None:
    def boom(_: str) -> None:
        raise ValueError("kernel failed")

    ran: list[str] = []
    phases = [Phase([boom, lambda who: time.sleep(0.05)]), Phase([lambda who: ran.append(who)])]
    with ThreadPoolExecutor(1) as pool:
        side = pool.submit(run_phases, phases, "side", False)
        with pytest.raises((ValueError, RuntimeError)):
            run_phases(phases, "main")
        with pytest.raises((ValueError, RuntimeError)):
            side.result(timeout=5)
    assert ran == []


def test_a_plan_that_fails_releases_the_thread_waiting_for_its_phase() -> None:
    later = Phase[str]()
    later.fail(RuntimeError("plan failed"))
    with pytest.raises(RuntimeError, match="failed"):
        run_phases([Phase([lambda who: None]), later], "main")
    with pytest.raises(RuntimeError, match="already filled"):
        later.fill([])
