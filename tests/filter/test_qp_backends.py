"""QP backends: registry, contract over every entry, agreement, infeasibility, workspace reuse."""

from __future__ import annotations

import numpy as np
import pytest

from services.filter.config import FilterConfig, QPConfig
from services.filter.constraints.base import FilterState
from services.filter.qp.base import QPBackend, QPStatus
from services.filter.qp.registry import backend_class, known_backends, make_backend
from services.filter.safety_filter import SafetyFilter
from services.filter.tracking import ClfTracking
from services.filter.trajectory import DesiredState
from vlpsa import fr3
from vlpsa.errors import ConfigError
from vlpsa.kinematics import FR3Kinematics

BACKENDS = known_backends()


def _random_qp(seed: int, n: int = 8, m: int = 30) -> tuple[np.ndarray, ...]:
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n))
    P = A @ A.T + 0.1 * np.eye(n)
    q = rng.normal(size=n)
    G = rng.normal(size=(m, n))
    h = rng.uniform(0.1, 1.0, size=m)  # x = 0 is strictly feasible
    return P, q, G, h


def _filter_qp() -> tuple[np.ndarray, ...]:
    """The filter's QP at home, with a TCP target 3 cm away and a moving reference."""
    kin = FR3Kinematics()
    config = FilterConfig()
    filt = SafetyFilter(config, kin)
    q = fr3.Q_HOME + 0.1
    position, rotation = kin.tcp_pose(q)
    desired = DesiredState(
        position=position + np.array([0.03, -0.01, 0.02]),
        rotation=rotation,
        linear_velocity=np.array([0.0, 0.1, 0.0]),
        angular_velocity=np.zeros(3),
        gripper=0.0,
    )
    clf = ClfTracking(config.tracking).compute(position, rotation, kin.tcp_jacobian(q), desired)
    qp = filt.build_qp(FilterState(time_s=0.0, q=q, qd_prev=np.full(7, 0.05)), clf)
    return qp.P, qp.q, qp.G, qp.h


def test_registry_lists_both_backends() -> None:
    assert set(BACKENDS) == {"piqp", "daqp"}


def test_unknown_backend_lists_known_names() -> None:
    with pytest.raises(ConfigError, match=r"unknown backend 'osqp'; known backends: daqp, piqp"):
        backend_class("osqp")


@pytest.mark.parametrize("name", BACKENDS)
def test_contract_shapes_and_finiteness(name: str) -> None:
    backend = make_backend(name)
    assert isinstance(backend, QPBackend)
    assert backend.name == name
    P, q, G, h = _random_qp(0)
    result = backend.solve(P, q, G, h)
    assert result.ok and result.status == QPStatus.SOLVED
    assert result.x.shape == (8,)
    assert np.all(np.isfinite(result.x))
    assert result.solve_ms >= 0.0
    assert np.all(G @ result.x <= h + 1e-7)


@pytest.mark.parametrize("name", BACKENDS)
def test_no_constraints(name: str) -> None:
    P, q, _, _ = _random_qp(1)
    result = make_backend(name).solve(P, q, np.zeros((0, 8)), np.zeros(0))
    np.testing.assert_allclose(result.x, np.linalg.solve(P, -q), atol=1e-6)


@pytest.mark.parametrize("problem", [_random_qp(2), _random_qp(3), _filter_qp()])
def test_backends_agree(problem: tuple[np.ndarray, ...]) -> None:
    solutions = [make_backend(name).solve(*problem) for name in BACKENDS]
    assert all(result.ok for result in solutions)
    np.testing.assert_allclose(solutions[0].x, solutions[1].x, atol=1e-5)


@pytest.mark.parametrize("name", BACKENDS)
def test_infeasible_problem_is_reported_and_workspace_recovers(name: str) -> None:
    backend = make_backend(name)
    P, q, G, h = _random_qp(4)
    first = backend.solve(P, q, G, h)
    G_bad, h_bad = G.copy(), h.copy()
    G_bad[1] = -G_bad[0]
    h_bad[0] = h_bad[1] = -1.0  # g.x <= -1 and -g.x <= -1 cannot both hold
    bad = backend.solve(P, q, G_bad, h_bad)
    assert not bad.ok
    assert bad.status == QPStatus.INFEASIBLE
    assert np.all(np.isnan(bad.x))
    again = backend.solve(P, q, G, h)
    assert again.ok
    np.testing.assert_allclose(again.x, first.x, atol=1e-7)


@pytest.mark.parametrize("name", BACKENDS)
def test_updates_match_fresh_solves(name: str) -> None:
    reused = make_backend(name)
    for seed in range(5, 10):
        problem = _random_qp(seed)
        np.testing.assert_allclose(reused.solve(*problem).x, make_backend(name).solve(*problem).x, atol=1e-7)
    # A size change sets the workspace up again.
    problem = _random_qp(11, m=12)
    np.testing.assert_allclose(reused.solve(*problem).x, make_backend(name).solve(*problem).x, atol=1e-7)


def test_daqp_is_the_default_and_piqp_stays_selectable() -> None:
    kin = FR3Kinematics()
    assert QPConfig().backend == "daqp"
    assert SafetyFilter(FilterConfig(), kin).backend.name == "daqp"
    assert SafetyFilter(FilterConfig(qp=QPConfig(backend="piqp")), kin).backend.name == "piqp"


@pytest.mark.parametrize("name", BACKENDS)
@pytest.mark.parametrize("row_norm", [1e-3, 1e-6, 1e-8])
def test_short_rows_with_room_are_solved(name: str, row_norm: float) -> None:
    """A row of norm 1e-8 asking for a 0.005 rad/s step along it, inside a 0.01 box: feasible, and solved
    (DAQP's setup called it infeasible before short rows were rescaled); rows hold to 1e-9 absolute."""
    P = np.diag([1.0] * 7 + [1e4])
    box = np.hstack([np.vstack([np.eye(7), -np.eye(7)]), np.zeros((14, 1))])
    row = np.zeros((1, 8))
    row[0, :7] = row_norm / np.sqrt(7)
    G = np.vstack([box, row])
    h = np.concatenate([np.full(14, 0.01), [-0.005 * row_norm]])
    result = make_backend(name).solve(P, np.zeros(8), G, h)
    assert result.ok, result.detail
    assert np.all(G @ result.x <= h + 1e-9)
    if row_norm >= 1e-3:  # 0.1 along the row is outside the box, by far more than the tolerance
        h[-1] = -0.1 * row_norm
        assert not make_backend(name).solve(P, np.zeros(8), G, h).ok  # PIQP may say max_iter
