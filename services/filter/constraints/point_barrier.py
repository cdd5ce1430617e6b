"""Point barrier: the paper's (MC-)CBF-QP rows, one per (grid level, sample point).

For every level l and sample point n on the robot (or a grasped object),

    dh/dt_total = grad_h[l, n]^T J[n] qd + dh_dt[l, n] >= -alpha (h[l, n] + gap[l, n]),

the CBF condition with the OR-composition relaxation of Sec. III-C (eq. CBF-QP):
gap = Delta_i = |h - h_i| is zero on the level that currently defines the
composed barrier (the nominal CBF condition) and slackens the other level in
proportion to its disagreement. As rows G z <= h on z = [qd (7), slack]:

    G row = [-(grad_h^T J), 0],   h row = alpha (h + gap) + dh_dt.

The Poisson field is queried elsewhere (services.poisson.queries); this block
only takes the tick's arrays through `update`. The point Jacobians come
either dense, (N, 3, 7), or as `ChainPointJacobians` (the arm's spatial
Jacobian and a joint mask), whose rows cost one matmul for every point.
"""

from __future__ import annotations

import numpy as np

from services.filter.constraints.base import N_QD, N_VARS, Constraint, FilterState, Inequality
from services.filter.point_jacobians import ChainPointJacobians


def _as_finite(name: str, value: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    array = np.asarray(value, dtype=float)
    if array.shape != shape:
        raise ValueError(f"PointBarrier.update: {name} has shape {array.shape}, expected {shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"PointBarrier.update: {name} has non-finite entries")
    return array


class PointBarrier(Constraint):
    """CBF rows for N sample points over L field levels (row index = l * N + n).

    Units: h and gap in the field's unit (m for a distance-like Poisson safety
    function), grad_h in that unit per m (world frame), dh_dt in that unit per
    s (the field's own time change at a fixed point), J in m/rad (world
    linear velocity of the point per joint rate), alpha in 1/s. Rows are in
    the field's unit per s.

    Until `update` has been called (or after `clear`) the block is inactive
    and returns None. The block does not check the data's age; the filter's
    field-staleness check does.
    """

    name = "point_barrier"

    def __init__(self, *, alpha_per_s: float) -> None:
        """Args:
        alpha_per_s: class-K gain alpha (1/s), > 0.
        """
        if not (np.isfinite(alpha_per_s) and alpha_per_s > 0.0):
            raise ValueError(f"PointBarrier: alpha_per_s must be finite and > 0, got {alpha_per_s!r}")
        self._alpha = float(alpha_per_s)
        self._rows: Inequality | None = None
        self._shape: tuple[int, int] = (0, 0)

    @property
    def alpha_per_s(self) -> float:
        return self._alpha

    @property
    def shape(self) -> tuple[int, int]:
        """(L levels, N points) of the stored data; (0, 0) when empty."""
        return self._shape

    @property
    def n_rows(self) -> int:
        return 0 if self._rows is None else self._rows.n_rows

    def clear(self) -> None:
        """Drop the stored data; the block is inactive until the next `update`."""
        self._rows, self._shape = None, (0, 0)

    def update(
        self,
        h: np.ndarray,
        grad: np.ndarray,
        dh_dt: np.ndarray,
        gap: np.ndarray | None,
        jacobians: np.ndarray | ChainPointJacobians,
    ) -> None:
        """Store one tick's field samples and point Jacobians, building the rows.

        Args:
            h: (L, N) barrier value per level and point.
            grad: (L, N, 3) world gradient of h.
            dh_dt: (L, N) partial time derivative of h (moving obstacles), per s.
            gap: (L, N) OR-composition gap Delta >= 0; None means zeros (no relaxation).
            jacobians: (N, 3, 7) world linear-velocity Jacobians of the points, m/rad,
                or the same as `ChainPointJacobians` of N points.

        Raises:
            ValueError: wrong shape, non-finite entry or negative gap (the stored
                data is then left as it was).
        """
        h_arr = np.asarray(h, dtype=float)
        if h_arr.ndim != 2:
            raise ValueError(f"PointBarrier.update: h has shape {h_arr.shape}, expected (L, N)")
        L, N = h_arr.shape
        h_arr = _as_finite("h", h_arr, (L, N))
        grad_arr = _as_finite("grad", grad, (L, N, 3))
        dh_dt_arr = _as_finite("dh_dt", dh_dt, (L, N))
        gap_arr = np.zeros((L, N)) if gap is None else _as_finite("gap", gap, (L, N))
        if np.any(gap_arr < 0.0):
            raise ValueError("PointBarrier.update: gap has negative entries (Delta = |h - h_i| >= 0)")
        # d h_ln / d qd = grad_ln^T J_n : (L, N, 7)
        if isinstance(jacobians, ChainPointJacobians):
            _as_finite("jacobians.points", jacobians.points, (N, 3))
            _as_finite("jacobians.spatial", jacobians.spatial, (6, N_QD))
            _as_finite("jacobians.mask", jacobians.mask, (N, N_QD))
            dh_dqd = jacobians.project(grad_arr)
        else:
            jac_arr = _as_finite("jacobians", jacobians, (N, 3, N_QD))
            dh_dqd = np.einsum("lnk,nkj->lnj", grad_arr, jac_arr)
        G = np.empty((L * N, N_VARS))
        np.negative(dh_dqd.reshape(L * N, N_QD), out=G[:, :N_QD])
        G[:, N_QD:] = 0.0
        rhs = (self._alpha * (h_arr + gap_arr) + dh_dt_arr).reshape(L * N)
        self._rows, self._shape = Inequality(G=G, h=rhs), (L, N)

    def set_rows(self, G: np.ndarray, h: np.ndarray, shape: tuple[int, int]) -> None:
        """Store rows built elsewhere by the same formula (the field barrier's kernel).

        Args:
            G: (L * N, 8) rows, row l * N + n for level l and point n (taken, not copied).
            h: (L * N,) right-hand sides.
            shape: (L, N).

        Raises:
            ValueError: wrong shape or a non-finite entry (the stored rows are then kept).
        """
        levels, points = (int(v) for v in shape)
        n_rows = levels * points
        if G.shape != (n_rows, N_VARS) or h.shape != (n_rows,):
            raise ValueError(f"PointBarrier.set_rows: G {G.shape} and h {h.shape} for shape {shape}")
        if not (np.isfinite(G).all() and np.isfinite(h).all()):
            raise ValueError("PointBarrier.set_rows: rows have non-finite entries")
        self._rows, self._shape = Inequality(G=G, h=h), (levels, points)

    def compute_qp_inequalities(self, state: FilterState, dt_s: float) -> Inequality | None:
        """The stored rows (independent of state and dt), None when empty."""
        if self._rows is None or self._rows.n_rows == 0:
            return None
        return self._rows
