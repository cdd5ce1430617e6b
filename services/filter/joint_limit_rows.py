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
        self._velocity_rows = np.stack([velocity.limit, velocity.limit])  # (2, 7): upper; -lower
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
        self._G = _box_g(len(self._blocks))
        # write_h evaluates both q-dependent blocks in one (4, 7) pass: distances, max(., 0), then the
        # square roots of [2 decel d (position-velocity); 2 braking decel d (position)]. As
        # max(c d, 0) = c max(d, 0) for c > 0 (PositionVelocityParams checks decel > 0), these are the
        # numbers of `_position_velocity` and `_position`, bit for bit.
        self._sign4 = np.array([[-1.0], [1.0], [-1.0], [1.0]])  # upper side: -q + offset, lower: q + offset
        self._offset4 = np.concatenate([self._pv_offset, self._pos_offset])
        brake2 = self._pos_brake2 if self._pos_brake2 is not None else np.zeros(N_QD)
        self._scale4 = np.stack([self._pv_decel2, self._pv_decel2, brake2, brake2])
        self._work4 = np.empty((4, N_QD))
        self._step: tuple[float, np.ndarray] | None = None
        self._checked_out: np.ndarray | None = None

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
        if out is not self._checked_out:  # the filter passes the same view every tick
            if out.shape != (self.n_rows,) or not out.flags.c_contiguous:
                raise ValueError(
                    f"JointLimitRows.write_h: out must be C-contiguous ({self.n_rows},), got {out.shape}"
                )
            self._checked_out = out
        rows = out.reshape(len(self._blocks), 2, N_QD)  # block, side (upper; -lower), joint
        rows[0] = self._velocity_rows
        step = self._step
        if step is None or step[0] != dt_s:
            step = self._step = (dt_s, self._qdd_max * dt_s)
        np.add(qd_prev, step[1], out=rows[2, 0])
        np.subtract(step[1], qd_prev, out=rows[2, 1])
        # the position-velocity (rows[1]) and position (rows[3]) blocks together, as `__init__` says
        work = self._work4
        np.multiply(self._sign4, q, out=work)
        work += self._offset4
        np.maximum(work, 0.0, out=work)
        position = rows[3]
        np.divide(work[2:], dt_s, out=position)
        work *= self._scale4
        np.sqrt(work, out=work)
        velocity = rows[1]
        np.subtract(work[:2], self._pv_velocity_offset, out=velocity)
        np.maximum(velocity, self._pv_tolerance, out=velocity)
        np.minimum(velocity, self._pv_qd_max, out=velocity)
        velocity -= self._pv_tolerance
        if self._pos_brake2 is not None:
            np.minimum(position, work[2:], out=position)
