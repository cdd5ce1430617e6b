"""Point barrier: the paper's (MC-)CBF-QP rows, one per (grid level, sample point).

For every level l and sample point n on the robot (or a grasped object),

    dh/dt_total = grad_h[l, n]^T J[n] qd + dh_dt[l, n] >= -alpha (h[l, n] + gap[l, n]),

the CBF condition with the OR-composition relaxation of Sec. III-C (eq. CBF-QP):
gap = Delta_i = |h - h_i| is zero on the level that currently defines the
composed barrier (the nominal CBF condition) and slackens the other level in
proportion to its disagreement. As rows G z <= h on z = [qd (7), slack]:

    G row = [-(grad_h^T J), 0],   h row = alpha (h + gap) + dh_dt.

That is `PointBarrier.update` (continuous time). The field barrier uses its
discrete-time form over one control period, `discrete_barrier_rows` (stored
by `update_discrete`), which its docstring states with the property it gives.

The Poisson field is queried elsewhere (services.poisson.queries); this block
only takes the tick's arrays. The point Jacobians come either dense,
(N, 3, 7), or as `ChainPointJacobians` (the arm's spatial Jacobian and a
joint mask), whose rows cost one matmul for every point.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.filter.constraints.base import N_QD, N_VARS, Constraint, FilterState, Inequality
from services.filter.point_jacobians import ChainPointJacobians

INERT_ROW = 1e-9  # |grad h^T J| (field units / rad) at or below which a row is inert


@dataclass(frozen=True, kw_only=True)
class DiscreteRowParams:
    """The scalars of `discrete_barrier_rows`.

    Attributes:
        alpha_per_s: alpha (1/s), > 0.
        dt_s: control period (s), > 0.
        margin: m, h held in reserve (stale + clearance margin, field units), >= 0.
        retreat_rad_s: beta, the most joint speed the margins may demand along a row (rad/s).
        braking_share: c in (0, 1], the share of qdd_max a row counts on.
        qdd_max: (7,) joint acceleration limits (rad/s^2).
        stale_rate_per_s: r >= 0, how fast the stale part of m grows as the field
            ages (field units / s; `BarrierConfig.stale_margin_per_s`).
    """

    alpha_per_s: float
    dt_s: float
    margin: float
    retreat_rad_s: float
    braking_share: float
    qdd_max: np.ndarray
    stale_rate_per_s: float = 0.0


def discrete_barrier_rows(
    *,
    h: np.ndarray,
    level_h: np.ndarray,
    ahead_h: np.ndarray,
    ahead_grad: np.ndarray,
    ahead_dh_dt: np.ndarray,
    jacobians: np.ndarray,
    qd_prev: np.ndarray,
    params: DiscreteRowParams,
) -> Inequality:
    """The field barrier's rows: the CBF condition over one tick, linearised about the previous command.

    Per level l and point n at y, with y_p = y + J qd_prev dt the point the
    previous command leads to and s = grad h_l(y_p)^T J (7,), the prediction
    h_l(y + J qd dt, t + dt) ~ h_l(y_p) + dh_l/dt(y_p) dt + s . (qd - qd_prev) dt
    is required to keep

        h_l(next) >= h_l(y) - alpha dt (x - m - b),     x = h(y) + Delta_l(y),

    i.e. the row -s . qd <= rhs with rhs = alpha (x - m - b) + drift - r, drift =
    (h_l(y_p) - h_l(y)) / dt + dh_l/dt(y_p) - s . qd_prev. As dt -> 0 with
    m = b = r = 0 it is the paper's row. The stale part of m grows at r while
    the field ages (m(t) = r age(t) + clearance), so the condition on h - m
    has dm/dt = r in its drift: without it, a sample held against a growing
    margin would lag it by r / alpha. The margins: m (stale + clearance) and b =
    max(-s . qd_prev, 0)^2 / (2 A), the h a sample approaching at rate
    -s . qd_prev uses up when braked at A = c sum_k |s_k| qdd_max_k. Then, in order:

    1. margin cap: rhs >= min(alpha x + drift, -beta |s|): the margins
       ask at most a joint speed beta along s (a sample that can hardly move,
       |s| ~ 0, is never made infeasible by a margin), and the row without
       margins (the paper's condition, which asks a sample below h = 0 to
       come back at alpha |x|) is never relaxed by it;
    2. one-tick reach: rhs >= -s . qd_prev - A dt: a row never asks s . qd to
       change by more than the share c of one tick's acceleration can;
    3. inert rows, |s| <= INERT_ROW: G = 0 and rhs >= 0 (no command moves that
       sample's h; such a row could only make the QP infeasible).

    Property (tested in closed loop): for a point whose row is met and not
    relaxed by 2 or 3, moving by J qd dt in a static field, with ell the
    linearisation error over |J (qd - qd_prev)| dt (the FR3's acceleration
    limit keeps that below ~1e-4 m per tick) and the path's curvature,
    h(next) >= (1 - alpha dt) h(y) + alpha dt (m + b) - ell (the active level
    has Delta = 0 and h >= h_l): with m >= ell / (alpha dt) no sample's h falls
    faster than (1 - alpha dt) per tick, so none that starts at h > 0 reaches
    0, and samples settle at h ~ m rather than 0. Measured
    (tests/filter/test_field_barrier.py, the hand slid along a Poisson slab
    and round its edge for 1500 ticks): the uncapped rows kept it with 5e-7
    m^2 to spare; on 24 ticks a row was capped by 2 (rounding the edge turns
    sliding into an approach faster than the arm can brake) and h fell by up
    to 3e-5 more, staying > 0.

    Args:
        h: (L, N) composed h at y (the same for every level, field units).
        level_h: (L, N) h_l at y.
        ahead_h, ahead_dh_dt: (L, N) h_l and dh_l/dt at y_p.
        ahead_grad: (L, N, 3) grad h_l at y_p (world).
        jacobians: (N, 3, 7) point Jacobians at q (m/rad).
        qd_prev: (7,) the previous command (rad/s).
        params: the scalars.

    Returns:
        (L N, 8) rows on z = [qd, slack], row l N + n.
    """
    alpha, dt = params.alpha_per_s, params.dt_s
    s = np.einsum("lnk,nkj->lnj", ahead_grad, jacobians)
    along = s @ qd_prev
    norm = np.linalg.norm(s, axis=-1)
    share = params.braking_share * (np.abs(s) @ np.asarray(params.qdd_max, dtype=float))
    approach = np.maximum(-along, 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        brake = np.where(share > 0.0, approach**2 / (2.0 * share), 0.0)
    x = 2.0 * h - level_h
    drift = (ahead_h - level_h) / dt + ahead_dh_dt - along
    full = alpha * (x - params.margin - brake) + drift - params.stale_rate_per_s
    plain = alpha * x + drift
    rhs = np.maximum(full, np.minimum(plain, -params.retreat_rad_s * norm))
    rhs = np.maximum(rhs, -along - share * dt)
    inert = norm <= INERT_ROW
    rhs = np.where(inert, np.maximum(rhs, 0.0), rhs)
    levels, points = h.shape
    G = np.zeros((levels * points, N_VARS))
    G[:, :N_QD] = np.where(inert[..., None], 0.0, -s).reshape(levels * points, N_QD)
    return Inequality(G=G, h=rhs.reshape(levels * points))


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
        self._last_rows: Inequality | None = None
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

    def update_discrete(self, rows: Inequality, shape: tuple[int, int]) -> None:
        """Store rows of `discrete_barrier_rows` for (L levels, N points) (checked as `set_rows`)."""
        self.set_rows(rows.G, rows.h, shape)

    def set_rows(
        self, G: np.ndarray, h: np.ndarray, shape: tuple[int, int], *, checked: bool = False
    ) -> None:
        """Store rows built elsewhere (the field barrier's kernel: `discrete_barrier_rows`).

        Args:
            G: (L * N, 8) rows, row l * N + n for level l and point n (taken, not copied).
            h: (L * N,) right-hand sides.
            shape: (L, N).
            checked: the caller has verified every entry finite (skip that check).

        Raises:
            ValueError: wrong shape or a non-finite entry (the stored rows are then kept).
        """
        levels, points = int(shape[0]), int(shape[1])
        n_rows = levels * points
        if G.shape != (n_rows, N_VARS) or h.shape != (n_rows,):
            raise ValueError(f"PointBarrier.set_rows: G {G.shape} and h {h.shape} for shape {shape}")
        if not checked and not (np.isfinite(G).all() and np.isfinite(h).all()):
            raise ValueError("PointBarrier.set_rows: rows have non-finite entries")
        last = self._last_rows  # rows rebuilt in the same arrays (the field barrier's bound slot) every tick
        rows = last if last is not None and last.G is G and last.h is h else Inequality(G=G, h=h)
        self._rows, self._shape, self._last_rows = rows, (levels, points), rows

    def compute_qp_inequalities(self, state: FilterState, dt_s: float) -> Inequality | None:
        """The stored rows (independent of state and dt), None when empty."""
        if self._rows is None or self._rows.n_rows == 0:
            return None
        return self._rows
