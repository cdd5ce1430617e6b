"""The filter QP: min 0.5 z^T P z + q^T z s.t. G z <= h on z = [qd (7), slack], stacked from named blocks.

`build_filter_qp` stacks blocks into fresh arrays (for inspection and
tests). `QPWorkspace` is the per-tick form: G and h are allocated once per
row layout (the blocks' names and sizes) and each tick's blocks are written
into views of them, so the tick does no stacking and the layout (row slices,
prunable split, constant joint-limit rows) is computed once. A block may
build its rows straight into its slot (`QPWorkspace.slot_arrays`; the field
barrier's kernel does): `write` then copies nothing for it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from services.filter.constraints.base import N_QD, N_VARS, SLACK_INDEX, Inequality
from services.filter.finite import all_finite
from services.filter.joint_limit_rows import JointLimitRows
from services.filter.pruning import PrunableRows

CLF_ROWS = 2  # the scaled CLF row, then slack >= 0


@dataclass(frozen=True, kw_only=True)
class FilterQP:
    """The QP of one tick: min 0.5 z^T P z + q^T z s.t. G z <= h, z = [qd (7), slack].

    Attributes:
        P: (8, 8).
        q: (8,).
        G: (m, 8).
        h: (m,).
        rows: block name -> slice of its rows in G / h.
    """

    P: np.ndarray
    q: np.ndarray
    G: np.ndarray
    h: np.ndarray
    rows: dict[str, slice]


def objective_matrix(joint_velocity_weight: float, slack_weight: float) -> np.ndarray:
    """(8, 8) P = diag(w, ..., w, p)."""
    P = np.zeros((N_VARS, N_VARS))
    P[np.arange(N_QD), np.arange(N_QD)] = joint_velocity_weight
    P[SLACK_INDEX, SLACK_INDEX] = slack_weight
    return P


def build_filter_qp(
    blocks: Sequence[tuple[str, Inequality | None]],
    *,
    joint_velocity_weight: float,
    slack_weight: float,
    nominal_qd: np.ndarray | None = None,
) -> FilterQP:
    """Stack named inequality blocks under the filter objective.

    Args:
        blocks: (name, rows or None) in order; None blocks are skipped.
        joint_velocity_weight: w in 0.5 * w * |qd - nominal_qd|^2.
        slack_weight: p.
        nominal_qd: (7,) rad/s the objective pulls towards (zero if None).
    """
    rows: dict[str, slice] = {}
    Gs, hs, start = [], [], 0
    for name, block in blocks:
        if block is None or block.n_rows == 0:
            continue
        rows[name] = slice(start, start + block.n_rows)
        start += block.n_rows
        Gs.append(block.G)
        hs.append(block.h)
    G = np.vstack(Gs) if Gs else np.zeros((0, N_VARS))
    h = np.concatenate(hs) if hs else np.zeros(0)
    q = np.zeros(N_VARS)
    if nominal_qd is not None:
        q[:N_QD] = -joint_velocity_weight * np.asarray(nominal_qd, dtype=float)
    return FilterQP(P=objective_matrix(joint_velocity_weight, slack_weight), q=q, G=G, h=h, rows=rows)


@dataclass(frozen=True)
class BarrierSlot:
    """Where one barrier block's rows go in the workspace.

    Attributes:
        name: block name in `FilterQP.rows` (e.g. "field_barrier[0]").
        rows: its slice of G / h.
        checked: its rows are already known finite (validated where they were built).
    """

    name: str
    rows: slice
    checked: bool


class QPWorkspace:
    """The stacked QP of one row layout: [CLF (2); joint limits (56); barrier blocks], written in place.

    `qp` is one FilterQP whose arrays are overwritten by every `write`; copy
    them to keep a tick's problem.
    """

    def __init__(
        self,
        limits: JointLimitRows,
        barriers: Sequence[tuple[str, int, bool]],
        *,
        joint_velocity_weight: float,
        slack_weight: float,
    ) -> None:
        """Args:
        limits: the joint limit rows (their G is written once here).
        barriers: (name, rows, checked) per non-empty barrier block, in order.
        joint_velocity_weight: w.
        slack_weight: p.
        """
        self._limits = limits
        self._weight = float(joint_velocity_weight)
        self.n_fixed = CLF_ROWS + limits.n_rows
        rows = {"clf": slice(0, CLF_ROWS)}
        start = CLF_ROWS
        for name in limits.names:
            rows[name] = slice(start, start + 2 * N_QD)
            start += 2 * N_QD
        slots = []
        for name, n_rows, checked in barriers:
            rows[name] = slice(start, start + n_rows)
            slots.append(BarrierSlot(name=name, rows=rows[name], checked=checked))
            start += n_rows
        self.slots: tuple[BarrierSlot, ...] = tuple(slots)
        self.layout: tuple[tuple[str, int, bool], ...] = tuple(barriers)
        G = np.zeros((start, N_VARS))
        G[CLF_ROWS : self.n_fixed] = limits.matrix
        self.qp = FilterQP(
            P=objective_matrix(joint_velocity_weight, slack_weight),
            q=np.zeros(N_VARS),
            G=G,
            h=np.zeros(start),
            rows=rows,
        )
        # (G, h) views of each slot, made once: a block that returns these very arrays is not copied
        self._slot_views = tuple((G[slot.rows], self.qp.h[slot.rows]) for slot in slots)
        mask = np.zeros(start, dtype=bool)
        mask[self.n_fixed :] = True
        self.prunable = PrunableRows.from_mask(mask)
        self._limit_h = self.qp.h[CLF_ROWS : self.n_fixed]
        self._block_names = tuple(rows)
        self._block_starts = np.array([block.start for block in rows.values()], dtype=np.intp)

    @property
    def n_rows(self) -> int:
        return int(self.qp.h.shape[0])

    def slot_arrays(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """(G, h) of slot `index`: C-contiguous views a block may build its rows into.

        `write` skips the copy of a block whose rows are these arrays.
        """
        return self._slot_views[index]

    def write(
        self,
        clf: Inequality,
        nominal_qd: np.ndarray,
        q: np.ndarray,
        qd_prev: np.ndarray,
        dt_s: float,
        barriers: Sequence[Inequality],
    ) -> FilterQP:
        """This tick's QP: the CLF rows, the limits at (q, qd_prev), the barrier blocks (one per slot).

        Args:
            clf: the 2 CLF rows.
            nominal_qd: (7,) rad/s the objective pulls towards.
            q: (7,) rad.
            qd_prev: (7,) rad/s, the last command.
            dt_s: control period (s).
            barriers: each slot's rows, in slot order, with the slot's row count.
        """
        qp = self.qp
        qp.G[:CLF_ROWS] = clf.G
        qp.h[:CLF_ROWS] = clf.h
        np.multiply(nominal_qd, -self._weight, out=qp.q[:N_QD])
        self._limits.write_h(q, qd_prev, dt_s, self._limit_h)
        for (G, h), block in zip(self._slot_views, barriers, strict=True):
            if block.G is not G:
                G[...] = block.G
            if block.h is not h:
                h[...] = block.h
        return qp

    def non_finite_block(self) -> str:
        """Name of the first block with a non-finite entry, "" when all are.

        The CLF and limit rows are checked every tick; a barrier slot marked
        `checked` is skipped (its rows were validated where they were built).
        """
        qp, fixed = self.qp, self.n_fixed
        if not (all_finite(qp.G[:CLF_ROWS]) and all_finite(qp.h[:fixed])):
            for name, rows in qp.rows.items():
                if not (np.isfinite(qp.G[rows]).all() and np.isfinite(qp.h[rows]).all()):
                    return name
        for slot in self.slots:
            if slot.checked:
                continue
            if not (np.isfinite(qp.G[slot.rows]).all() and np.isfinite(qp.h[slot.rows]).all()):
                return slot.name
        return ""

    def active_counts(self, violation: np.ndarray, active_tol: float) -> dict[str, int]:
        """Block name -> its rows with h - G z <= active_tol, for blocks with some, from G z - h (m,).

        The CLF block counts its CLF row only (not slack >= 0).
        """
        active = violation >= -active_tol
        counts = np.add.reduceat(active, self._block_starts, dtype=np.intp).tolist()
        counts[0] -= bool(active[1])  # the slack >= 0 row
        return {name: n for name, n in zip(self._block_names, counts, strict=True) if n}
