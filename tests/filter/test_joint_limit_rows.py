"""JointLimitRows: the fused limit rows are the four Constraint blocks' rows, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from services.filter.config import FilterConfig, JointLimitsConfig, TrackingConfig
from services.filter.constraints.base import N_QD, N_VARS, FilterState
from services.filter.joint_limit_rows import JointLimitRows
from vlpsa import fr3

CONFIGS = [
    FilterConfig(),
    FilterConfig(
        tracking=TrackingConfig(velocity_limit_scale=0.5),
        limits=JointLimitsConfig(
            position_margin_rad=0.0, braking_fraction=0.0, position_velocity_tolerance_rad_s=0.0
        ),
    ),
    FilterConfig(control_dt_s=0.004, limits=JointLimitsConfig(braking_fraction=1.0, position_margin_rad=0.2)),
]


def _reference(rows: JointLimitRows, q: np.ndarray, qd_prev: np.ndarray, dt_s: float) -> tuple:
    state = FilterState(time_s=0.0, q=q, qd_prev=qd_prev)
    blocks = [block.compute_qp_inequalities(state, dt_s) for block in rows.blocks]
    return np.vstack([b.G for b in blocks]), np.concatenate([b.h for b in blocks])


@pytest.mark.parametrize("config", CONFIGS)
def test_rows_equal_the_constraint_blocks_everywhere(config: FilterConfig) -> None:
    """Random states inside, at and beyond the position limits, fast and slow previous commands."""
    rows = JointLimitRows(config)
    assert rows.names == (
        "velocity_limit",
        "position_velocity_limit",
        "acceleration_limit",
        "joint_position_limit",
    )
    rng = np.random.default_rng(0)
    out = np.empty(rows.n_rows)
    span = fr3.Q_MAX - fr3.Q_MIN
    for i in range(400):
        q = fr3.Q_MIN - 0.2 * span + rng.uniform(0.0, 1.4, N_QD) * span
        if i % 4 == 0:  # exactly on a limit or on the margin
            q = np.where(
                rng.uniform(size=N_QD) < 0.5, fr3.Q_MAX, fr3.Q_MIN + config.limits.position_margin_rad
            )
        qd_prev = rng.normal(size=N_QD) * fr3.QD_MAX * rng.choice([0.01, 0.5, 2.0])
        rows.write_h(q, qd_prev, config.control_dt_s, out)
        G, h = _reference(rows, q, qd_prev, config.control_dt_s)
        np.testing.assert_array_equal(out, h)
        np.testing.assert_array_equal(rows.matrix, G)


def test_rows_are_written_in_place_and_the_matrix_is_read_only() -> None:
    rows = JointLimitRows(FilterConfig())
    buffer = np.full(rows.n_rows + 4, -1.0)
    rows.write_h(fr3.Q_HOME, np.zeros(N_QD), 0.001, buffer[2:-2])
    assert np.all(buffer[:2] == -1.0) and np.all(buffer[-2:] == -1.0)
    assert np.all(buffer[2:-2] >= 0.0)  # at home, at rest: every bound leaves qd = 0 allowed
    assert rows.matrix.shape == (rows.n_rows, N_VARS) and not rows.matrix.flags.writeable
    with pytest.raises(ValueError, match="C-contiguous"):
        rows.write_h(fr3.Q_HOME, np.zeros(N_QD), 0.001, np.zeros(2 * rows.n_rows)[::2])
    with pytest.raises(ValueError, match="C-contiguous"):
        rows.write_h(fr3.Q_HOME, np.zeros(N_QD), 0.001, np.zeros(rows.n_rows - 1))
