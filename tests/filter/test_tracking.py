"""The tracking CLF: pose error, exact dV/dt, row scaling, the nominal rate and the CLF-only command."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from services.filter.config import TrackingConfig
from services.filter.constraints.base import N_QD, SLACK_INDEX
from services.filter.qp.registry import known_backends, make_backend
from services.filter.tracking import ClfTracking
from services.filter.trajectory import DesiredState
from vlpsa import fr3
from vlpsa.kinematics import FR3Kinematics


@pytest.fixture(scope="module")
def kin() -> FR3Kinematics:
    return FR3Kinematics()


def _desired(position: np.ndarray, rotation: np.ndarray, twist: np.ndarray | None = None) -> DesiredState:
    twist = np.zeros(6) if twist is None else twist
    return DesiredState(
        position=position,
        rotation=rotation,
        linear_velocity=twist[:3],
        angular_velocity=twist[3:],
        gripper=0.0,
    )


def test_pose_error_numbers() -> None:
    desired = _desired(np.array([1.0, 2.0, 3.0]), pin.rpy.rpyToMatrix(0.0, 0.0, 0.3))
    error = ClfTracking.pose_error(np.array([1.0, 1.5, 3.5]), np.eye(3), desired)
    np.testing.assert_allclose(error, [0.0, 0.5, -0.5, 0.0, 0.0, 0.3], atol=1e-12)


def test_value_and_weights() -> None:
    tracking = ClfTracking(TrackingConfig(position_weight=2.0, rotation_weight=0.5))
    np.testing.assert_allclose(tracking.weights, [2, 2, 2, 0.5, 0.5, 0.5])
    desired = _desired(np.array([0.1, 0.0, 0.0]), pin.rpy.rpyToMatrix(0.2, 0.0, 0.0))
    rows = tracking.compute(np.zeros(3), np.eye(3), np.ones((6, 7)), desired)
    assert rows.value == pytest.approx(0.5 * (2.0 * 0.01 + 0.5 * 0.04))
    assert rows.position_error_m == pytest.approx(0.1)
    assert rows.rotation_error_rad == pytest.approx(0.2)


def test_clf_row_is_the_exact_time_derivative_of_v(kin: FR3Kinematics) -> None:
    """dV/dt from the row equals a finite difference of V along q + qd t and a moving target."""
    rng = np.random.default_rng(0)
    config = TrackingConfig(position_weight=1.0, rotation_weight=0.3, clf_rate=8.0)
    tracking = ClfTracking(config)
    for _ in range(5):
        q = rng.uniform(fr3.Q_MIN + 0.3, fr3.Q_MAX - 0.3)
        qd = rng.normal(size=7)
        p_d = kin.tcp_pose(q)[0] + rng.normal(scale=0.05, size=3)
        R_d = pin.exp3(rng.normal(scale=0.8, size=3)) @ kin.tcp_pose(q)[1]  # large rotation errors too
        twist_d = rng.normal(size=6)

        def value_at(t: float, q=q, qd=qd, p_d=p_d, R_d=R_d, twist_d=twist_d) -> float:
            desired = _desired(p_d + t * twist_d[:3], pin.exp3(t * twist_d[3:]) @ R_d)
            e = ClfTracking.pose_error(*kin.tcp_pose(q + t * qd), desired)
            return 0.5 * float(e @ (tracking.weights * e))

        step = 1e-6
        numeric = (value_at(step) - value_at(-step)) / (2 * step)
        position, rotation = kin.tcp_pose(q)
        rows = tracking.compute(position, rotation, kin.tcp_jacobian(q), _desired(p_d, R_d, twist_d))
        g, h = rows.inequality.G[0], rows.inequality.h[0]
        # Row g . [qd, s] <= h has g_qd = -a / c and h = -(gamma V + k_e . v) / c,
        # so dV/dt = c (g_qd . qd - h) - gamma V.
        v_dot = rows.row_scale * (g[:N_QD] @ qd - h) - config.clf_rate * rows.value
        assert g[SLACK_INDEX] == -1.0
        assert v_dot == pytest.approx(numeric, rel=1e-5, abs=1e-8)


def test_row_is_unit_scaled_and_slack_is_nonnegative(kin: FR3Kinematics) -> None:
    tracking = ClfTracking(TrackingConfig())
    q = fr3.Q_HOME
    position, rotation = kin.tcp_pose(q)
    rows = tracking.compute(position, rotation, kin.tcp_jacobian(q), _desired(position + 0.01, rotation))
    assert np.linalg.norm(rows.inequality.G[0, :N_QD]) == pytest.approx(1.0)
    np.testing.assert_array_equal(rows.inequality.G[1], [0.0] * N_QD + [-1.0])
    assert rows.inequality.h[1] == 0.0


def test_nominal_meets_the_clf_rate(kin: FR3Kinematics) -> None:
    config = TrackingConfig()
    tracking = ClfTracking(config)
    q = fr3.Q_HOME
    position, rotation = kin.tcp_pose(q)
    jac = kin.tcp_jacobian(q)
    twist = np.array([0.1, 0.0, 0.0, 0.0, 0.0, 0.2])
    desired = _desired(position + np.array([0.0, 0.02, 0.0]), rotation, twist)
    rows = tracking.compute(position, rotation, jac, desired)
    e = rows.error
    v_dot = float((tracking.weights * e) @ (twist - jac @ rows.nominal_qd))
    # J qd_nom = xdot_d + k e (up to the damping), so dV/dt = -2 k V <= -gamma V.
    assert v_dot == pytest.approx(-2.0 * config.nominal_gain * rows.value, rel=2e-2)
    assert v_dot <= -config.clf_rate * rows.value


def test_at_the_target_and_at_rest_nothing_moves(kin: FR3Kinematics) -> None:
    tracking = ClfTracking(TrackingConfig())
    position, rotation = kin.tcp_pose(fr3.Q_HOME)
    rows = tracking.compute(position, rotation, kin.tcp_jacobian(fr3.Q_HOME), _desired(position, rotation))
    assert rows.value == pytest.approx(0.0, abs=1e-20)
    np.testing.assert_allclose(rows.nominal_qd, 0.0, atol=1e-12)
    assert rows.inequality.h[0] == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("backend", known_backends())
def test_tracking_command_is_the_clf_only_qp_optimum(kin: FR3Kinematics, backend: str) -> None:
    """The closed form equals a real solve of the filter objective under the CLF rows alone."""
    rng = np.random.default_rng(3)
    config = TrackingConfig()
    tracking = ClfTracking(config)
    solver = make_backend(backend)
    binding = 0
    for _ in range(12):
        q = rng.uniform(fr3.Q_MIN + 0.3, fr3.Q_MAX - 0.3)
        position, rotation = kin.tcp_pose(q)
        # small errors with a fast target: the damped nominal then misses the CLF row by a little
        scale = rng.choice([1e-5, 1e-3, 0.05])
        desired = _desired(
            position + rng.normal(scale=scale, size=3),
            pin.exp3(rng.normal(scale=scale, size=3)) @ rotation,
            rng.normal(scale=0.3, size=6),
        )
        rows = tracking.compute(position, rotation, kin.tcp_jacobian(q), desired)
        qd, slack = rows.tracking_command(config.joint_velocity_weight, config.slack_weight)
        P = np.diag([config.joint_velocity_weight] * N_QD + [config.slack_weight])
        c = np.append(-config.joint_velocity_weight * rows.nominal_qd, 0.0)
        result = solver.solve(P, c, rows.inequality.G, rows.inequality.h)
        assert result.ok
        np.testing.assert_allclose(qd, result.x[:N_QD], atol=1e-7)
        assert slack == pytest.approx(result.x[SLACK_INDEX], abs=1e-7)
        assert rows.inequality.G[0] @ np.append(qd, slack) <= rows.inequality.h[0] + 1e-12
        binding += slack > 0.0
    assert 0 < binding < 12  # both branches of the closed form were exercised
