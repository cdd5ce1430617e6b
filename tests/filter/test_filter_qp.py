"""QPWorkspace: the per-tick stacked QP equals the reference build, counts active rows, finds bad blocks."""

from __future__ import annotations

import numpy as np
import pytest

from services.filter.config import FilterConfig
from services.filter.constraints.base import N_QD, N_VARS, FilterState, Inequality
from services.filter.constraints.point_barrier import PointBarrier
from services.filter.filter_qp import QPWorkspace, build_filter_qp
from services.filter.joint_limit_rows import JointLimitRows
from services.filter.safety_filter import SafetyFilter
from services.filter.tracking import ClfTracking
from services.filter.trajectory import DesiredState
from vlpsa import fr3
from vlpsa.kinematics import FR3Kinematics

DT = 0.001


@pytest.fixture(scope="module")
def kin() -> FR3Kinematics:
    return FR3Kinematics()


def _random_barrier(rng: np.random.Generator, levels: int, points: int) -> PointBarrier:
    barrier = PointBarrier(alpha_per_s=5.0)
    barrier.update(
        rng.uniform(0.0, 0.5, (levels, points)),
        rng.normal(size=(levels, points, 3)),
        rng.normal(size=(levels, points)) * 0.1,
        rng.uniform(0.0, 0.1, (levels, points)),
        rng.normal(size=(points, 3, N_QD)) * 0.3,
    )
    return barrier


def _workspace(filt: SafetyFilter, state: FilterState, config: FilterConfig) -> tuple[QPWorkspace, list]:
    rows = [b.compute_qp_inequalities(state, DT) for b in filt.barriers]
    layout = [
        (f"{b.name}[{i}]", r.n_rows, False) for i, (b, r) in enumerate(zip(filt.barriers, rows, strict=True))
    ]
    workspace = QPWorkspace(
        JointLimitRows(config),
        layout,
        joint_velocity_weight=config.tracking.joint_velocity_weight,
        slack_weight=config.tracking.slack_weight,
    )
    return workspace, rows


def test_workspace_writes_the_reference_qp(kin: FR3Kinematics) -> None:
    """Tick after tick (other states, other barrier data), the written QP is `SafetyFilter.build_qp`'s."""
    config = FilterConfig()
    rng = np.random.default_rng(1)
    barriers = [_random_barrier(rng, 2, 40), _random_barrier(rng, 1, 7)]
    filt = SafetyFilter(config, kin, barriers=barriers)
    tracking = ClfTracking(config.tracking)
    state = FilterState(time_s=0.0, q=fr3.Q_HOME, qd_prev=np.zeros(N_QD))
    workspace, _ = _workspace(filt, state, config)
    for tick in range(5):
        q = fr3.Q_HOME + rng.normal(size=N_QD) * 0.3
        state = FilterState(time_s=tick * DT, q=q, qd_prev=rng.normal(size=N_QD) * 0.2)
        for barrier in barriers:  # new barrier data, same sizes
            levels, points = barrier.shape
            barrier_new = _random_barrier(rng, levels, points)
            rows = barrier_new.compute_qp_inequalities(state, DT)
            barrier.set_rows(rows.G.copy(), rows.h.copy(), barrier_new.shape)
        position, rotation = kin.tcp_pose(q)
        desired = DesiredState(
            position=position + rng.normal(size=3) * 0.02,
            rotation=rotation,
            linear_velocity=rng.normal(size=3) * 0.05,
            angular_velocity=np.zeros(3),
            gripper=0.0,
        )
        clf = tracking.compute(position, rotation, kin.tcp_jacobian(q), desired)
        reference = filt.build_qp(state, clf)
        blocks = [b.compute_qp_inequalities(state, DT) for b in barriers]
        qp = workspace.write(clf.inequality, clf.nominal_qd, q, state.qd_prev, DT, blocks)
        np.testing.assert_array_equal(qp.G, reference.G)
        np.testing.assert_array_equal(qp.h, reference.h)
        np.testing.assert_array_equal(qp.q, reference.q)
        np.testing.assert_array_equal(qp.P, reference.P)
        assert qp.rows == reference.rows
        assert workspace.n_rows == reference.h.size == 58 + 80 + 7
        np.testing.assert_array_equal(workspace.prunable.candidates, np.arange(58, workspace.n_rows))
        assert workspace.non_finite_block() == ""


def test_active_counts_per_block() -> None:
    """h - G z <= tol per block; the CLF block counts its CLF row, not slack >= 0."""
    workspace = QPWorkspace(
        JointLimitRows(FilterConfig()), [("b[0]", 5, False)], joint_velocity_weight=1.0, slack_weight=1.0
    )
    violation = np.full(workspace.n_rows, -1.0)
    violation[1] = 0.0  # slack >= 0 active: not counted
    violation[2 + 14 + 3] = -1e-7  # a position-velocity row, within active_tol
    violation[-2:] = [0.0, 1e-9]
    assert workspace.active_counts(violation, 1e-6) == {"position_velocity_limit": 1, "b[0]": 2}
    violation[0] = -5e-7
    assert workspace.active_counts(violation, 1e-6)["clf"] == 1
    assert workspace.layout == (("b[0]", 5, False),)


def test_non_finite_blocks_are_named_unless_checked_where_built() -> None:
    limits = JointLimitRows(FilterConfig())
    clf = Inequality(G=np.zeros((2, N_VARS)), h=np.zeros(2))
    bad = Inequality(G=np.zeros((3, N_VARS)), h=np.array([0.0, np.inf, 0.0]))
    good = Inequality(G=np.ones((2, N_VARS)), h=np.ones(2))
    args = (np.zeros(N_QD), fr3.Q_HOME, np.zeros(N_QD), DT)
    layout = [("good[0]", 2, False), ("bad[1]", 3, False)]
    workspace = QPWorkspace(limits, layout, joint_velocity_weight=1.0, slack_weight=1.0)
    workspace.write(clf, *args, [good, bad])
    assert workspace.non_finite_block() == "bad[1]"
    nan_clf = Inequality(G=np.full((2, N_VARS), np.nan), h=np.zeros(2))
    workspace.write(nan_clf, *args, [good, Inequality(G=np.zeros((3, N_VARS)), h=np.zeros(3))])
    assert workspace.non_finite_block() == "clf"
    # a slot marked checked (FieldBarrier: validated by its update) is not looked at again
    trusted = QPWorkspace(
        limits, [("good[0]", 2, False), ("bad[1]", 3, True)], joint_velocity_weight=1.0, slack_weight=1.0
    )
    trusted.write(clf, *args, [good, bad])
    assert trusted.non_finite_block() == ""
    with pytest.raises(ValueError):
        workspace.write(clf, *args, [good])  # one block per slot


def test_build_filter_qp_skips_empty_blocks() -> None:
    box = Inequality(G=np.eye(N_VARS)[:2], h=np.ones(2))
    qp = build_filter_qp(
        [
            ("a", box),
            ("none", None),
            ("empty", Inequality(G=np.zeros((0, N_VARS)), h=np.zeros(0))),
            ("b", box),
        ],
        joint_velocity_weight=2.0,
        slack_weight=3.0,
        nominal_qd=np.ones(N_QD),
    )
    assert qp.rows == {"a": slice(0, 2), "b": slice(2, 4)}
    np.testing.assert_array_equal(np.diag(qp.P), [2.0] * N_QD + [3.0])
    np.testing.assert_array_equal(qp.q, [-2.0] * N_QD + [0.0])
