"""The filter's four joint limit blocks, built once and evaluated together each tick.

`JointLimitRows` owns the `Constraint` blocks (VelocityLimit,
PositionVelocityLimit, AccelerationLimit, JointPositionLimit, in QP row
order) and writes their right-hand sides straight into a slice of the
stacked QP's h: the four blocks are joint boxes lower <= qd <= upper, rows
[I 0; -I 0] with h = [upper; -lower], so G never changes and h costs a
dozen ufunc calls on (2, 7) arrays instead of four block evaluations.
`write_h` gives the same numbers, bit for bit, as stacking the blocks'
`compute_qp_inequalities` (the blocks stay the reference: `SafetyFilter.build_qp`
uses them, and the tests compare the two).
"""

from __future__ import annotations

import numpy as np

from services.filter.config import FilterConfig
from services.filter.constraints.acceleration_limit import AccelerationLimit
from services.filter.constraints.base import N_QD, N_VARS, Constraint
from services.filter.constraints.joint_position_limit import JointPositionLimit
from services.filter.constraints.position_velocity_limit import PositionVelocityLimit
from services.filter.constraints.velocity_limit import VelocityLimit
from vlpsa import fr3

_BOX_ROWS = 2 * N_QD
# [-q; q]: distances to the upper (row 0) and lower (row 1) side are sign * q + offset
_SIGN = np.array([[-1.0], [1.0]])


def _box_g(n_blocks: int) -> np.ndarray:
    box = np.zeros((_BOX_ROWS, N_VARS))
    box[:N_QD, :N_QD] = np.eye(N_QD)
    box[N_QD:, :N_QD] = -np.eye(N_QD)
    G = np.tile(box, (n_blocks, 1))
    G.setflags(write=False)
    return G


class JointLimitRows:
    """Velocity, position-velocity, acceleration and position limits as one (56, 8) row block."""

    def __init__(self, config: FilterConfig) -> None:
        """Builds the four blocks from `config` (tracking.velocity_limit_scale, limits) and fr3."""
        limits = config.limits
        velocity = VelocityLimit(scale=config.tracking.velocity_limit_scale)
        position_velocity = PositionVelocityLimit(tolerance_rad_s=limits.position_velocity_tolerance_rad_s)
        acceleration = AccelerationLimit()
        position = JointPositionLimit(
            margin_rad=limits.position_margin_rad, braking_fraction=limits.braking_fraction
        )
        self._blocks: tuple[Constraint, ...] = (velocity, position_velocity, acceleration, position)
        self._velocity_h = np.concatenate([velocity.limit, velocity.limit])
        params = position_velocity.params
        self._pv_offset = np.stack([params.q_upper, -params.q_lower])  # (2, 7)
        self._pv_decel2 = 2.0 * params.deceleration
        self._pv_velocity_offset = params.velocity_offset
        self._pv_qd_max = params.qd_max
        self._pv_tolerance = float(limits.position_velocity_tolerance_rad_s)
        if np.any(self._pv_qd_max <= self._pv_tolerance):
            raise ValueError("JointLimitRows: position-velocity qd_max must exceed the tolerance")
        lower = fr3.Q_MIN + limits.position_margin_rad
        upper = fr3.Q_MAX - limits.position_margin_rad
        self._pos_offset = np.stack([upper, -lower])  # (2, 7)
        brake_decel = limits.braking_fraction * fr3.QDD_MAX
        self._pos_brake2 = 2.0 * brake_decel if np.any(brake_decel > 0.0) else None
        self._qdd_max = fr3.QDD_MAX.copy()
        self._work = np.empty((2, N_QD))
        self._G = _box_g(len(self._blocks))

    @property
    def blocks(self) -> tuple[Constraint, ...]:
        """The four `Constraint` blocks, in row order."""
        return self._blocks

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(block.name for block in self._blocks)

    @property
    def n_rows(self) -> int:
        return len(self._blocks) * _BOX_ROWS

    @property
    def matrix(self) -> np.ndarray:
        """(56, 8) read-only G of the four blocks: [I 0; -I 0] each."""
        return self._G

    def write_h(self, q: np.ndarray, qd_prev: np.ndarray, dt_s: float, out: np.ndarray) -> None:
        """Write the 56 right-hand sides at joint positions q (7,) rad and last command qd_prev (7,) rad/s.

        Args:
            q: measured joint positions.
            qd_prev: the previous command (acceleration limit).
            dt_s: control period (s).
            out: (56,) C-contiguous float64, written in place (a view of the stacked h).

        Raises:
            ValueError: out is not a C-contiguous (56,) array (a reshape would copy it).
        """
        if out.shape != (self.n_rows,) or not out.flags.c_contiguous:
            raise ValueError(
                f"JointLimitRows.write_h: out must be C-contiguous ({self.n_rows},), got {out.shape}"
            )
        rows = out.reshape(len(self._blocks), 2, N_QD)  # block, side (upper; -lower), joint
        rows[0] = self._velocity_h.reshape(2, N_QD)
        self._position_velocity(q, rows[1])
        step = self._qdd_max * dt_s
        np.add(qd_prev, step, out=rows[2, 0])
        np.subtract(step, qd_prev, out=rows[2, 1])
        self._position(q, dt_s, rows[3])

    def _position_velocity(self, q: np.ndarray, out: np.ndarray) -> None:
        """Per side max(min(qd_max, max(0, sqrt(max(0, 2 decel d)) - offset)) - tol, 0), d away.

        Written as min(max(sqrt(...) - offset, tol), qd_max) - tol: the same numbers (qd_max > tol).
        """
        distance = out
        np.multiply(_SIGN, q, out=distance)
        distance += self._pv_offset
        distance *= self._pv_decel2
        np.maximum(distance, 0.0, out=distance)
        np.sqrt(distance, out=distance)
        distance -= self._pv_velocity_offset
        np.maximum(distance, self._pv_tolerance, out=distance)
        np.minimum(distance, self._pv_qd_max, out=distance)
        distance -= self._pv_tolerance

    def _position(self, q: np.ndarray, dt_s: float, out: np.ndarray) -> None:
        """min(d / dt, sqrt(2 braking decel d)) per side, d = max(distance to the margin, 0)."""
        distance = self._work
        np.multiply(_SIGN, q, out=distance)
        distance += self._pos_offset
        np.maximum(distance, 0.0, out=distance)
        np.divide(distance, dt_s, out=out)
        if self._pos_brake2 is not None:
            distance *= self._pos_brake2
            np.sqrt(distance, out=distance)
            np.minimum(out, distance, out=out)
