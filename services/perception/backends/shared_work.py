"""Phases of work that one or two threads share: each thread takes the next task left in a phase, and
no thread starts a phase's tasks before every task of the phase before it has finished.

The Warp backend on the CPU runs a frame's launches this way (Warp runs a CPU launch on one thread
and lets go of the GIL): the second thread first plans the culled update, then joins whatever phase
the first has reached, so neither waits while the other has work it could share.
"""

from __future__ import annotations

import itertools
import threading
from collections import deque
from collections.abc import Callable, Iterable

type Task[G] = Callable[[G], None]


class Phase[G]:
    """Tasks (each called with the taking thread's own state, e.g. its counters) and their completion.

    A phase made without tasks is filled later (`fill`): a thread that reaches it waits for that.
    """

    def __init__(self, tasks: Iterable[Task[G]] | None = None) -> None:
        self._cv = threading.Condition()
        self._tasks: deque[Task[G]] = deque()
        self._left = 0
        self._filled = False
        self._error: BaseException | None = None
        if tasks is not None:
            self.fill(tasks)

    def fill(self, tasks: Iterable[Task[G]]) -> None:
        """The phase's tasks (once)."""
        with self._cv:
            if self._filled:
                raise RuntimeError("phase already filled")
            self._tasks.extend(tasks)
            self._left, self._filled = len(self._tasks), True
            self._cv.notify_all()

    def fail(self, error: BaseException) -> None:
        """The phase cannot be filled or finished: threads waiting on it raise `error`."""
        with self._cv:
            self._error, self._filled = error, True
            self._tasks.clear()
            self._cv.notify_all()

    def run(self, state: G, from_front: bool = True) -> None:
        """Take and run tasks until none is left, then wait until every task taken has finished.

        from_front: take from the front (the first thread) or the back (the second), so the two
        work from either end of an ordered list.
        """
        with self._cv:
            self._cv.wait_for(lambda: self._filled)
        while True:
            with self._cv:
                self._raise()
                if not self._tasks:
                    break
                task = self._tasks.popleft() if from_front else self._tasks.pop()
            try:
                task(state)
            except BaseException as err:
                self.fail(err)
                raise
            with self._cv:
                self._left -= 1
                if self._left == 0:
                    self._cv.notify_all()
        with self._cv:
            self._cv.wait_for(lambda: self._left == 0 or self._error is not None)
            self._raise()

    def _raise(self) -> None:
        if self._error is not None:
            raise RuntimeError("a task of this phase failed") from self._error


def run_phases[G](phases: list[Phase[G]], state: G, from_front: bool = True) -> None:
    """Each phase in turn (`Phase.run`); a failed task fails the phases after it too."""
    for n, phase in enumerate(phases):
        try:
            phase.run(state, from_front)
        except BaseException as err:
            for later in phases[n + 1 :]:
                later.fail(err)
            raise


def even_chunks(n: int, parts: int) -> list[tuple[int, int]]:
    """(start, count) of up to `parts` runs of about equal length covering range(n)."""
    parts = max(1, min(parts, n))
    edges = [n * q // parts for q in range(parts + 1)]
    return [(a, b - a) for a, b in itertools.pairwise(edges) if b > a]
