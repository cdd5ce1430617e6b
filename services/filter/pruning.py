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

if TYPE_CHECKING:  # filter_qp does not import this module; the annotation only needs the name
    from services.filter.filter_qp import FilterQP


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


@dataclass(frozen=True)
class PrunableRows:
    """A split of the m rows of a QP into fixed (always solved) and prunable ones, as index arrays.

    Build it once per row layout (`from_mask`) and pass it to `PrunedSolver.solve`
    instead of the mask to skip the per-call split.

    Attributes:
        mask: (m,) bool, True on prunable rows (read-only).
        fixed: indices of the fixed rows, ascending (read-only).
        candidates: indices of the prunable rows, ascending (read-only).
        span: (start, stop) when the candidates are one contiguous range, else None.
        fixed_first: the candidates are one range after every fixed row (the filter's
            layout: CLF and limits, then the barrier blocks), so the sorted rows of a
            round are the fixed rows followed by the sorted picks.
    """

    mask: np.ndarray
    fixed: np.ndarray
    candidates: np.ndarray
    span: tuple[int, int] | None
    fixed_first: bool = False

    @classmethod
    def from_mask(cls, mask: np.ndarray) -> PrunableRows:
        """The split of a (m,) bool mask (True = prunable)."""
        mask = np.array(mask, dtype=bool)
        if mask.ndim != 1:
            raise ValueError(f"PrunableRows: mask must be 1-D, got shape {mask.shape}")
        fixed, candidates = np.flatnonzero(~mask), np.flatnonzero(mask)
        span = None
        if candidates.size and candidates[-1] - candidates[0] + 1 == candidates.size:
            span = (int(candidates[0]), int(candidates[-1]) + 1)
        for array in (mask, fixed, candidates):
            array.setflags(write=False)
        fixed_first = span is not None and (fixed.size == 0 or int(fixed[-1]) < span[0])
        return cls(mask=mask, fixed=fixed, candidates=candidates, span=span, fixed_first=fixed_first)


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

    @property
    def max_rows(self) -> int:
        return self._k

    def initial_rows(
        self, qp: FilterQP, prunable: np.ndarray | PrunableRows, z_ref: np.ndarray | None = None
    ) -> np.ndarray:
        """(m,) bool: every non-prunable row and the k prunable rows of least slack at z_ref (0 if None)."""
        split = self._split(qp, prunable)
        chosen = np.zeros(qp.h.shape[0], dtype=bool)
        chosen[self._first_rows(split, qp.h if z_ref is None else qp.h - qp.G @ z_ref)] = True
        return chosen

    @staticmethod
    def _split(qp: FilterQP, prunable: np.ndarray | PrunableRows) -> PrunableRows:
        split = prunable if isinstance(prunable, PrunableRows) else PrunableRows.from_mask(prunable)
        if split.mask.shape != qp.h.shape:
            raise ValueError(f"PrunedSolver.solve: mask {split.mask.shape} does not match h {qp.h.shape}")
        return split

    def _first_rows(self, split: PrunableRows, slack: np.ndarray) -> np.ndarray:
        """Sorted indices of the first round's rows, from the slack (m,) of every row at the reference."""
        candidates = split.candidates
        if candidates.size <= self._k:
            return np.arange(split.mask.shape[0])
        if split.span is not None:
            start, stop = split.span
            picked = np.argpartition(slack[start:stop], self._k - 1)[: self._k]
            picked += start
            if split.fixed_first:  # every fixed row comes before every pick: sort the picks only
                picked.sort()
                return np.concatenate([split.fixed, picked])
        else:
            picked = candidates[np.argpartition(slack[candidates], self._k - 1)[: self._k]]
        rows = np.concatenate([split.fixed, picked])
        rows.sort()
        return rows

    def solve(
        self, qp: FilterQP, prunable: np.ndarray | PrunableRows, z_ref: np.ndarray | None = None
    ) -> PrunedSolve:
        """Solve `qp` pruning the rows where `prunable` is True.

        Every row is formed (the caller built the full QP) and every row is
        checked at each round's answer; only the chosen rows reach the backend.

        Args:
            qp: the full QP.
            prunable: (m,) bool mask of rows that may be left out (see `prunable_mask`),
                or its `PrunableRows` split.
            z_ref: (n,) point to rank rows by slack at, e.g. the last solution; z = 0 if None.

        Raises:
            ValueError: the mask does not match the QP's rows.
        """
        split = self._split(qp, prunable)
        n, G, h = qp.q.shape[0], qp.G, qp.h
        if z_ref is None:
            slack = h
        else:
            slack = G.dot(z_ref)  # ndarray.dot: the BLAS call of `@`, less overhead
            np.subtract(h, slack, out=slack)
        rows = self._first_rows(split, slack)
        total_ms = 0.0
        worst = np.nan
        violation: np.ndarray | None = None
        for round_index in range(1, self._max_rounds + 1):
            backend = self._backend if round_index == 1 else self._refine
            result = backend.solve(qp.P, qp.q, G.take(rows, axis=0), h.take(rows))
            total_ms += result.solve_ms
            if not result.ok:
                failed = QPBackend.failed(n, result.status, total_ms, f"round {round_index}: {result.detail}")
                return PrunedSolve(result=failed, rows_used=rows, rounds=round_index, max_violation=np.nan)
            violation = G.dot(result.x)
            violation -= h
            worst = float(violation.max(initial=-np.inf))
            if worst <= self._tol:
                if round_index > 1:  # a first round's result already says all of this
                    result = QPResult(
                        x=result.x, status=QPStatus.SOLVED, solve_ms=total_ms, detail=result.detail
                    )
                return PrunedSolve(
                    result=result,
                    rows_used=rows,
                    rounds=round_index,
                    max_violation=worst,
                    violation=violation,
                )
            violated = np.flatnonzero(violation > self._tol)
            # the backend missed a row it was given, or some row is NaN at the answer: more rounds cannot help
            if np.isnan(worst) or np.any(violation[rows] > self._tol):
                detail = f"round {round_index}: solver left a row violated by {worst:.3g}"
                failed = QPBackend.failed(n, QPStatus.FAILED, total_ms, detail)
                return PrunedSolve(
                    result=failed,
                    rows_used=rows,
                    rounds=round_index,
                    max_violation=worst,
                    violation=violation,
                )
            if round_index < self._max_rounds:
                rows = np.union1d(rows, violated)
        detail = f"pruning: rows still violated by {worst:.3g} after {self._max_rounds} rounds"
        failed = QPBackend.failed(n, QPStatus.MAX_ITER, total_ms, detail)
        return PrunedSolve(
            result=failed, rows_used=rows, rounds=self._max_rounds, max_violation=worst, violation=violation
        )
