"""PositionVelocityLimit: datasheet and URDF parameters, the libfranka curve, at and far from the limits."""

from __future__ import annotations

import numpy as np
import pytest

from services.filter.constraints.base import N_QD, FilterState
from services.filter.constraints.position_velocity_limit import (
    PositionVelocityLimit,
    PositionVelocityParams,
    position_velocity_bounds,
)
from vlpsa import fr3


@pytest.fixture(scope="module")
def params() -> PositionVelocityParams:
    return PositionVelocityParams.from_urdf()


def test_reads_franky_sim_urdf(params: PositionVelocityParams) -> None:
    # fr3_joint1 and fr3_joint7 of franky-sim's fr3.urdf
    assert params.deceleration[0] == 6.0 and params.velocity_offset[0] == 0.652
    assert params.deceleration[6] == 17.0 and params.velocity_offset[6] == 0.4592
    assert params.q_upper[5] == pytest.approx(4.6216) and params.q_lower[3] == pytest.approx(-3.077)
    np.testing.assert_array_equal(params.qd_max, fr3.QD_MAX)


def test_far_from_limits_equals_qd_max(params: PositionVelocityParams) -> None:
    middle = 0.5 * (params.q_lower + params.q_upper)
    lower, upper = position_velocity_bounds(middle, params)
    np.testing.assert_allclose(upper, fr3.QD_MAX)
    np.testing.assert_allclose(lower, -fr3.QD_MAX)


def test_zero_at_position_limits(params: PositionVelocityParams) -> None:
    lower_at_upper, upper_at_upper = position_velocity_bounds(params.q_upper, params)
    np.testing.assert_array_equal(upper_at_upper, 0.0)
    assert np.all(lower_at_upper < -1.0)  # moving back out stays allowed
    lower_at_lower, upper_at_lower = position_velocity_bounds(params.q_lower, params)
    np.testing.assert_array_equal(lower_at_lower, 0.0)
    assert np.all(upper_at_lower > 1.0)
    # zero already offset^2 / (2 decel) before the limit, and beyond it
    inside = params.q_upper - 0.99 * params.velocity_offset**2 / (2 * params.deceleration)
    np.testing.assert_array_equal(position_velocity_bounds(inside, params)[1], 0.0)
    np.testing.assert_array_equal(position_velocity_bounds(params.q_upper + 0.1, params)[1], 0.0)


def test_curve_matches_formula_and_shrinks_monotonically(params: PositionVelocityParams) -> None:
    for i in range(N_QD):
        qs = np.linspace(params.q_lower[i] - 0.05, params.q_upper[i] + 0.05, 400)
        ups, los = [], []
        for value in qs:
            q = 0.5 * (params.q_lower + params.q_upper)
            q[i] = value
            lo, up = position_velocity_bounds(q, params)
            d, off, qmax = params.deceleration[i], params.velocity_offset[i], fr3.QD_MAX[i]
            expect_up = min(qmax, max(0.0, -off + np.sqrt(max(0.0, 2 * d * (params.q_upper[i] - value)))))
            expect_lo = max(-qmax, min(0.0, off - np.sqrt(max(0.0, 2 * d * (value - params.q_lower[i])))))
            assert up[i] == pytest.approx(expect_up) and lo[i] == pytest.approx(expect_lo)
            ups.append(up[i])
            los.append(lo[i])
        assert np.all(np.diff(ups) <= 1e-12) and np.all(np.diff(los) <= 1e-12)


def test_block_rows_are_the_joint_box(params: PositionVelocityParams) -> None:
    block = PositionVelocityLimit(params=params, tolerance_rad_s=0.01)
    q = params.q_upper - 0.02
    rows = block.compute_qp_inequalities(FilterState(time_s=0.0, q=q, qd_prev=np.zeros(N_QD)), 0.001)
    lower, upper = block.bounds(q)
    np.testing.assert_allclose(rows.h, np.concatenate([upper, -lower]))
    assert np.all(upper >= 0.0) and np.all(lower <= 0.0)
    assert np.all(rows.G[:N_QD, :N_QD] == np.eye(N_QD))


def _libfranka_fr3(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """libfranka's FR3 computeLower/UpperLimitsJointVelocity, transcribed constant by constant."""

    def sq(x: float) -> float:
        return float(np.sqrt(max(0.0, x)))

    upper = [
        min(2.62, max(0.0, -0.30 + sq(12.0 * (2.75010 - q[0])))),
        min(2.62, max(0.0, -0.20 + sq(5.17 * (1.79180 - q[1])))),
        min(2.62, max(0.0, -0.20 + sq(7.00 * (2.90650 - q[2])))),
        min(2.62, max(0.0, -0.30 + sq(8.00 * (-0.1458 - q[3])))),
        min(5.26, max(0.0, -0.35 + sq(34.0 * (2.81010 - q[4])))),
        min(4.18, max(0.0, -0.35 + sq(11.0 * (4.52050 - q[5])))),
        min(5.26, max(0.0, -0.35 + sq(34.0 * (3.01960 - q[6])))),
    ]
    lower = [
        max(-2.62, min(0.0, 0.30 - sq(12.0 * (2.75010 + q[0])))),
        max(-2.62, min(0.0, 0.20 - sq(5.17 * (1.79180 + q[1])))),
        max(-2.62, min(0.0, 0.20 - sq(7.00 * (2.90650 + q[2])))),
        max(-2.62, min(0.0, 0.30 - sq(8.00 * (3.04810 + q[3])))),
        max(-5.26, min(0.0, 0.35 - sq(34.0 * (2.81010 + q[4])))),
        max(-4.18, min(0.0, 0.35 - sq(11.0 * (-0.54092 + q[5])))),
        max(-5.26, min(0.0, 0.35 - sq(34.0 * (3.01960 + q[6])))),
    ]
    return np.array(lower), np.array(upper)


def test_datasheet_params_are_libfranka_fr3_rate_limiter() -> None:
    params = PositionVelocityParams.datasheet()
    rng = np.random.default_rng(5)
    for q in rng.uniform(fr3.Q_MIN - 0.1, fr3.Q_MAX + 0.1, size=(300, N_QD)):
        lower, upper = position_velocity_bounds(q, params)
        expect_lower, expect_upper = _libfranka_fr3(q)
        np.testing.assert_allclose(lower, expect_lower, rtol=0.0, atol=1e-12)
        np.testing.assert_allclose(upper, expect_upper, rtol=0.0, atol=1e-12)
    # the curve pairs with the datasheet position limits: open 0.05 rad inside them, (almost) shut at them
    assert np.all(position_velocity_bounds(fr3.Q_MAX - 0.05, params)[1] > 0.1)
    assert np.all(position_velocity_bounds(fr3.Q_MIN + 0.05, params)[0] < -0.1)
    assert np.all(position_velocity_bounds(fr3.Q_MAX, params)[1] < 0.005)
    assert np.all(position_velocity_bounds(fr3.Q_MIN, params)[0] > -0.005)


def test_default_block_is_the_datasheet_curve_less_libfranka_eps() -> None:
    block = PositionVelocityLimit()
    datasheet = PositionVelocityParams.datasheet()
    for field in ("deceleration", "velocity_offset", "q_lower", "q_upper", "qd_max"):
        np.testing.assert_array_equal(getattr(block.params, field), getattr(datasheet, field))
    middle = 0.5 * (fr3.Q_MIN + fr3.Q_MAX)
    lower, upper = block.bounds(middle)
    np.testing.assert_allclose(upper, fr3.QD_MAX - 1e-3)
    np.testing.assert_allclose(lower, -fr3.QD_MAX + 1e-3)
    with pytest.raises(ValueError, match="tolerance_rad_s"):
        PositionVelocityLimit(tolerance_rad_s=-1e-3)


def test_missing_attribute_is_an_error(tmp_path) -> None:
    urdf = tmp_path / "bad.urdf"
    urdf.write_text('<robot name="r"><joint name="fr3_joint1"><limit lower="-1" upper="1"/></joint></robot>')
    with pytest.raises(ValueError, match="fr3_joint1"):
        PositionVelocityParams.from_urdf(urdf)
