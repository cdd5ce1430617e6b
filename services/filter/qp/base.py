"""The QP backend interface: minimize 0.5 x^T P x + q^T x subject to G x <= h."""

from __future__ import annotations

import abc
import enum
from dataclasses import dataclass

import numpy as np

from services.filter.finite import all_finite


class QPStatus(enum.StrEnum):
    """Outcome of one solve, common to every backend."""

    SOLVED = "solved"
    INFEASIBLE = "infeasible"
    MAX_ITER = "max_iter"
    FAILED = "failed"


@dataclass(frozen=True, kw_only=True)
class QPResult:
    """A backend's answer.

    Attributes:
        x: (n,) solution; all NaN unless status is SOLVED.
        status: common outcome.
        solve_ms: wall time of the solve call (ms), including setup/update.
        detail: the backend's own status text.
    """

    x: np.ndarray
    status: QPStatus
    solve_ms: float
    detail: str = ""

    @property
    def ok(self) -> bool:
        return self.status == QPStatus.SOLVED and all_finite(np.asarray(self.x, dtype=float))


class QPBackend(abc.ABC):
    """A dense convex QP solver.

    Contract: `solve` takes P (n, n) symmetric positive definite, q (n,),
    G (m, n) and h (m,) (m may be 0), may keep workspace between calls (and
    reuse it while n and m are unchanged), and never raises for finite data:
    failures come back as a non-SOLVED status with x all NaN.
    """

    name: str = "qp"

    @abc.abstractmethod
    def solve(self, P: np.ndarray, q: np.ndarray, G: np.ndarray, h: np.ndarray) -> QPResult:
        """Solve min 0.5 x^T P x + q^T x s.t. G x <= h."""

    @staticmethod
    def failed(n: int, status: QPStatus, solve_ms: float, detail: str) -> QPResult:
        """A non-solved result with x all NaN."""
        return QPResult(x=np.full(n, np.nan), status=status, solve_ms=solve_ms, detail=detail)
