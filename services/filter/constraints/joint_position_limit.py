"""Joint position limit as a barrier: q + qd dt stays inside [Q_MIN + margin, Q_MAX - margin]."""

from __future__ import annotations

import numpy as np

from services.filter.constraints.base import Constraint, FilterState, Inequality, joint_box
from vlpsa import fr3


class JointPositionLimit(Constraint):
    """Keeps the next position inside the datasheet limits shrunk by a margin.

    A discrete-time barrier per joint and side: with the barriers
    d_up = max(Q_MAX - margin - q, 0) and d_lo = max(q - Q_MIN - margin, 0),
    d(t + dt) >= 0 after one tick, and the speed towards the limit stays below
    what can still be braked away:

        -min(d_lo / dt, v_brake(d_lo)) <= qd <= min(d_up / dt, v_brake(d_up)),
        v_brake(d) = sqrt(2 * braking_fraction * QDD_MAX * d),

    so the joint can still stop before the margin within a share of its
    acceleration limit. A joint already inside the margin may only move back
    out of it. braking_fraction = 0 drops v_brake (one-tick look-ahead only).
    """

    name = "joint_position_limit"

    def __init__(
        self,
        *,
        margin_rad: float,
        braking_fraction: float,
        q_min: np.ndarray = fr3.Q_MIN,
        q_max: np.ndarray = fr3.Q_MAX,
        qdd_max: np.ndarray = fr3.QDD_MAX,
    ) -> None:
        """Args:
        margin_rad: distance kept from the limits (rad).
        braking_fraction: share in [0, 1] of `qdd_max` assumed for stopping.
        q_min: (7,) rad.
        q_max: (7,) rad.
        qdd_max: (7,) rad/s^2.
        """
        self._lower = np.asarray(q_min, dtype=float) + margin_rad
        self._upper = np.asarray(q_max, dtype=float) - margin_rad
        self._brake_decel = braking_fraction * np.asarray(qdd_max, dtype=float)

    def _speed_bound(self, distance: np.ndarray, dt_s: float) -> np.ndarray:
        bound = distance / dt_s
        if np.any(self._brake_decel > 0.0):
            bound = np.minimum(bound, np.sqrt(2.0 * self._brake_decel * distance))
        return bound

    def compute_qp_inequalities(self, state: FilterState, dt_s: float) -> Inequality:
        d_up = np.maximum(self._upper - state.q, 0.0)
        d_lo = np.maximum(state.q - self._lower, 0.0)
        return joint_box(-self._speed_bound(d_lo, dt_s), self._speed_bound(d_up, dt_s))
