"""DAQP (dual active set) dense backend."""

from __future__ import annotations

import time

import daqp
import numpy as np

from services.filter.qp.base import QPBackend, QPResult, QPStatus

# DAQP exit flags (https://darnstrom.github.io/daqp/parameters).
_STATUS = {
    1: QPStatus.SOLVED,
    2: QPStatus.SOLVED,  # soft optimal
    -1: QPStatus.INFEASIBLE,
    -4: QPStatus.MAX_ITER,
}
# Rows shorter than this are suspects when DAQP reports infeasibility: its setup takes a row of
# norm <= 1e-6 with a negative right-hand side for 0 <= h < 0, whatever room the row leaves.
MIN_ROW_NORM = 1e-4


class DaqpBackend(QPBackend):
    """daqp.Model, set up once per problem size and then `update`d (warm active set).

    DAQP does not equilibrate the rows: a barrier row of a sample whose
    gradient is ~1e-7 made it report a feasible problem infeasible. So an
    "infeasible" verdict on rows of which some are shorter than MIN_ROW_NORM is
    checked once more with every nonzero row divided by its norm (the same
    feasible set); that answer stands. Well-scaled problems pay nothing.
    """

    name = "daqp"

    def __init__(self, *, primal_tol: float = 1e-9, iter_limit: int = 1000) -> None:
        """Args:
        primal_tol: primal feasibility tolerance.
        iter_limit: iteration cap.
        """
        self._settings = {"primal_tol": primal_tol, "iter_limit": iter_limit}
        self._model: daqp.Model | None = None
        self._shape: tuple[int, int] | None = None

    def solve(self, P: np.ndarray, q: np.ndarray, G: np.ndarray, h: np.ndarray) -> QPResult:
        n, m = q.shape[0], h.shape[0]
        P_c = np.ascontiguousarray(P, dtype=float)
        q_c = np.ascontiguousarray(q, dtype=float)
        G_c = np.ascontiguousarray(G, dtype=float).reshape(m, n)
        h_c = np.ascontiguousarray(h, dtype=float)
        start = time.perf_counter()
        result = self._solve(P_c, q_c, G_c, h_c, start)
        if result.status == QPStatus.INFEASIBLE:
            unit = _unit_rows_if_short(G_c, h_c)
            if unit is not None:
                result = self._solve(P_c, q_c, *unit, start)
        return result

    def _solve(self, P: np.ndarray, q: np.ndarray, G: np.ndarray, h: np.ndarray, start: float) -> QPResult:
        n, m = q.shape[0], h.shape[0]
        try:
            if self._model is None or self._shape != (n, m):
                self._model = daqp.Model()
                flag, _ = self._model.setup(P, q, G, h)
                if flag < 0:
                    raise _SetupError(flag, "setup")
                self._model.settings = self._settings
                self._shape = (n, m)
            else:
                flag = self._model.update(H=P, f=q, A=G, bupper=h)
                if flag < 0:
                    raise _SetupError(flag, "update")
            x, _, exitflag, _ = self._model.solve()
        except (RuntimeError, ValueError) as exc:
            self._model, self._shape = None, None
            status = QPStatus.INFEASIBLE if getattr(exc, "flag", None) == -1 else QPStatus.FAILED
            return self.failed(n, status, (time.perf_counter() - start) * 1e3, f"daqp: {exc}")
        solve_ms = (time.perf_counter() - start) * 1e3
        common = _STATUS.get(int(exitflag), QPStatus.FAILED)
        if common != QPStatus.SOLVED:
            self._model, self._shape = None, None  # drop the warm start after a failure
            return self.failed(n, common, solve_ms, f"daqp: exit flag {exitflag}")
        # x is a fresh float64 array of the model's (it copies its buffer), so it is not copied again
        return QPResult(
            x=np.asarray(x, dtype=float), status=common, solve_ms=solve_ms, detail=f"exit flag {exitflag}"
        )


class _SetupError(RuntimeError):
    """DAQP's setup or update refused the data (flag -1: it found the rows infeasible)."""

    def __init__(self, flag: int, step: str) -> None:
        super().__init__(f"{step} exit flag {flag}")
        self.flag = flag


def _unit_rows_if_short(G: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """(G, h) with every nonzero row divided by its norm, or None when no nonzero row is short."""
    norms = np.einsum("ij,ij->i", G, G)
    short = norms < MIN_ROW_NORM**2
    if not short.any() or not norms[short].any():  # none short, or only exact zero rows
        return None
    np.sqrt(norms, out=norms)
    norms[norms == 0.0] = 1.0
    return G / norms[:, None], h / norms  # DAQP takes +-inf right-hand sides
