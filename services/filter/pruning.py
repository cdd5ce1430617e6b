"""Constraint pruning: solve the filter QP with the most critical barrier rows only, verified against all.

The barrier blocks give one row per (level, sample point), about a thousand
or more, of which only a handful are active at the solution. `PrunedSolver`
keeps every non-prunable row (CLF, joint limits), picks the k most critical
prunable rows (smallest slack h_row - G_row z_ref at a reference point, the
previous solution or z = 0), solves, checks every row at the answer, adds the
violated ones and solves again, a bounded number of rounds.

Dropping rows relaxes the QP; when the relaxed optimum meets every row it is
the optimum of the full (strictly convex) QP, so the answer equals the full
solve. If the relaxed QP is infeasible so is the full one. If rows are still
violated after the last round the solve is reported as not solved (the
caller brakes): an answer violating a row is never returned as solved.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from services.filter.qp.base import QPBackend, QPResult, QPStatus

if TYPE_CHECKING:  # safety_filter may import this module when it wires pruning in
    from services.filter.safety_filter import FilterQP


@dataclass(frozen=True, kw_only=True)
class PrunedSolve:
    """Outcome of a pruned solve.

    Attributes:
        result: the answer; `result.solve_ms` sums every round's backend time (ms).
            Not SOLVED (x all NaN) when a round failed or rows stayed violated.
        rows_used: indices of the rows of `qp.G` in the last solve, sorted.
        rounds: backend solves made.
        max_violation: max over all rows of G x - h at the last round's answer
            (NaN when that round had no answer).
        violation: (m,) G x - h over every row at the last round's answer (None
            when that round had no answer); callers can reuse it for their own
            final check and active-row counts instead of another pass over G.
    """

    result: QPResult
    rows_used: np.ndarray
    rounds: int
    max_violation: float
    violation: np.ndarray | None = None


def prunable_mask(qp: FilterQP, names: Sequence[str]) -> np.ndarray:
    """(m,) bool: True on the rows of the named blocks of `qp` (unknown names are skipped)."""
    mask = np.zeros(qp.h.shape[0], dtype=bool)
    for name in names:
        rows = qp.rows.get(name)
        if rows is not None:
            mask[rows] = True
    return mask


class PrunedSolver:
    """Active-row pruning around a QPBackend.

    The first round always has (non-prunable rows + min(k, prunable rows)) rows,
    so a backend that keeps its workspace while the size is unchanged reuses it
    from tick to tick; the later rounds use `refine_backend` (a second instance)
    so they do not throw that workspace away.
    """

    def __init__(
        self,
        backend: QPBackend,
        *,
        max_rows: int,
        max_rounds: int = 4,
        tol: float = 1e-7,
        refine_backend: QPBackend | None = None,
    ) -> None:
        """Args:
        backend: solver of the first round.
        max_rows: k, prunable rows in the first round (>= 1).
        max_rounds: backend solves at most (>= 1).
        tol: a row with G_row x - h_row > tol counts as violated.
        refine_backend: solver of rounds 2.. (the first round's if None).
        """
        if max_rows < 1 or max_rounds < 1 or not tol > 0.0:
            raise ValueError(
                f"PrunedSolver: need max_rows, max_rounds >= 1 and tol > 0, got "
                f"{max_rows}, {max_rounds}, {tol}"
            )
        self._backend = backend
        self._refine = refine_backend if refine_backend is not None else backend
        self._k = int(max_rows)
        self._max_rounds = int(max_rounds)
        self._tol = float(tol)

    def initial_rows(self, qp: FilterQP, prunable: np.ndarray, z_ref: np.ndarray | None = None) -> np.ndarray:
        """(m,) bool: every non-prunable row and the k prunable rows of least slack at z_ref (0 if None)."""
        return self._first_rows(
            np.asarray(prunable, dtype=bool), qp.h if z_ref is None else qp.h - qp.G @ z_ref
        )

    def _first_rows(self, prunable: np.ndarray, slack: np.ndarray) -> np.ndarray:
        """(m,) bool of the first round's rows, from the slack (m,) of every row at the reference point."""
        chosen = ~prunable
        candidates = np.flatnonzero(prunable)
        if candidates.size <= self._k:
            chosen[candidates] = True
            return chosen
        chosen[candidates[np.argpartition(slack[candidates], self._k - 1)[: self._k]]] = True
        return chosen

    def solve(self, qp: FilterQP, prunable: np.ndarray, z_ref: np.ndarray | None = None) -> PrunedSolve:
        """Solve `qp` pruning the rows where `prunable` ((m,) bool) is True.

        Every row is formed (the caller built the full QP) and every row is
        checked at each round's answer; only the chosen rows reach the backend.

        Args:
            qp: the full QP.
            prunable: (m,) bool mask of rows that may be left out (see `prunable_mask`).
            z_ref: (n,) point to rank rows by slack at, e.g. the last solution; z = 0 if None.
        """
        prunable = np.asarray(prunable, dtype=bool)
        if prunable.shape != qp.h.shape:
            raise ValueError(f"PrunedSolver.solve: mask {prunable.shape} does not match h {qp.h.shape}")
        n = qp.q.shape[0]
        chosen = self._first_rows(prunable, qp.h if z_ref is None else qp.h - qp.G @ z_ref)
        total_ms = 0.0
        worst = np.nan
        rows = np.flatnonzero(chosen)
        violation: np.ndarray | None = None
        for round_index in range(1, self._max_rounds + 1):
            rows = np.flatnonzero(chosen)
            backend = self._backend if round_index == 1 else self._refine
            result = backend.solve(qp.P, qp.q, qp.G[rows], qp.h[rows])
            total_ms += result.solve_ms
            if not result.ok:
                failed = QPBackend.failed(n, result.status, total_ms, f"round {round_index}: {result.detail}")
                return PrunedSolve(result=failed, rows_used=rows, rounds=round_index, max_violation=np.nan)
            violation = qp.G @ result.x - qp.h
            worst = float(violation.max(initial=-np.inf))
            if worst <= self._tol:
                solved = QPResult(x=result.x, status=QPStatus.SOLVED, solve_ms=total_ms, detail=result.detail)
                return PrunedSolve(
                    result=solved,
                    rows_used=rows,
                    rounds=round_index,
                    max_violation=worst,
                    violation=violation,
                )
            violated = violation > self._tol
            if np.any(violated[rows]):  # the backend missed a row it was given: more rows cannot help
                detail = f"round {round_index}: solver left a row violated by {worst:.3g}"
                failed = QPBackend.failed(n, QPStatus.FAILED, total_ms, detail)
                return PrunedSolve(
                    result=failed,
                    rows_used=rows,
                    rounds=round_index,
                    max_violation=worst,
                    violation=violation,
                )
            chosen |= violated
        detail = f"pruning: rows still violated by {worst:.3g} after {self._max_rounds} rounds"
        failed = QPBackend.failed(n, QPStatus.MAX_ITER, total_ms, detail)
        return PrunedSolve(
            result=failed, rows_used=rows, rounds=self._max_rounds, max_violation=worst, violation=violation
        )
