"""PointBarrier: rows equal the CBF formula, OR relaxation, forward-simulated safety, input checks."""

from __future__ import annotations

import numpy as np
import pytest

from services.filter.constraints.base import N_QD, N_VARS, SLACK_INDEX, FilterState, joint_box
from services.filter.constraints.point_barrier import DiscreteRowParams, PointBarrier, discrete_barrier_rows
from services.filter.filter_qp import build_filter_qp
from services.filter.point_jacobians import ChainPointJacobians
from services.filter.qp.piqp import PiqpBackend

STATE = FilterState(time_s=0.0, q=np.zeros(N_QD), qd_prev=np.zeros(N_QD))
DT_S = 0.01


def _toy_jacobian(n_points: int) -> np.ndarray:
    """(N, 3, 7): each point moves with qd[0:3] (an identity-like slice)."""
    jac = np.zeros((n_points, 3, N_QD))
    jac[:, :, :3] = np.eye(3)
    return jac


def _random_data(rng: np.random.Generator, L: int, N: int) -> tuple[np.ndarray, ...]:
    return (
        rng.normal(size=(L, N)),
        rng.normal(size=(L, N, 3)),
        rng.normal(size=(L, N)),
        rng.uniform(0.0, 1.0, size=(L, N)),
        rng.normal(size=(N, 3, N_QD)),
    )


def test_inactive_until_updated() -> None:
    block = PointBarrier(alpha_per_s=5.0)
    assert block.compute_qp_inequalities(STATE, DT_S) is None
    block.update(*_random_data(np.random.default_rng(0), 2, 3))
    assert block.compute_qp_inequalities(STATE, DT_S) is not None
    block.clear()
    assert block.compute_qp_inequalities(STATE, DT_S) is None


def test_rows_equal_formula() -> None:
    rng = np.random.default_rng(1)
    L, N, alpha = 2, 5, 3.0
    h, grad, dh_dt, gap, jac = _random_data(rng, L, N)
    block = PointBarrier(alpha_per_s=alpha)
    block.update(h, grad, dh_dt, gap, jac)
    rows = block.compute_qp_inequalities(STATE, DT_S)
    assert rows is not None and rows.G.shape == (L * N, N_VARS) and block.shape == (L, N)
    qd = rng.normal(size=N_QD)
    z = np.append(qd, 7.0)  # the slack must not enter
    for level in range(L):
        for point in range(N):
            r = level * N + point
            np.testing.assert_allclose(rows.G[r, :N_QD], -grad[level, point] @ jac[point], atol=1e-12)
            assert rows.G[r, SLACK_INDEX] == 0.0
            assert rows.h[r] == pytest.approx(
                alpha * (h[level, point] + gap[level, point]) + dh_dt[level, point]
            )
            # G z <= h  <=>  grad^T J qd + dh/dt >= -alpha (h + gap)
            hdot = grad[level, point] @ jac[point] @ qd + dh_dt[level, point]
            assert (rows.G[r] @ z <= rows.h[r]) == (hdot >= -alpha * (h[level, point] + gap[level, point]))


def _solve(block: PointBarrier, nominal: np.ndarray) -> np.ndarray:
    qp = build_filter_qp(
        [("barrier", block.compute_qp_inequalities(STATE, DT_S))],
        joint_velocity_weight=1.0,
        slack_weight=1.0,
        nominal_qd=nominal,
    )
    result = PiqpBackend().solve(qp.P, qp.q, qp.G, qp.h)
    assert result.ok
    assert np.max(qp.G @ result.x - qp.h) <= 1e-7
    return result.x[:N_QD]


@pytest.mark.parametrize("wall_speed", [0.0, -0.3])
def test_point_approaching_wall_stays_safe(wall_speed: float) -> None:
    """Two points, wall x = w(t) (moving towards them when wall_speed < 0), h = w - p_x, nominal pushes +x."""
    alpha, wall = 4.0, 0.5
    points = np.array([[0.0, 0.0, 0.0], [0.2, 0.1, 0.0]])
    jac = _toy_jacobian(2)
    nominal = np.zeros(N_QD)
    nominal[0] = 1.0
    grad = np.tile(np.array([-1.0, 0.0, 0.0]), (1, 2, 1))
    block = PointBarrier(alpha_per_s=alpha)
    nominal_points = points.copy()
    h_min, h_nominal_min = np.inf, np.inf
    for _ in range(200):
        h = (wall - points[:, 0])[None, :]
        block.update(h, grad, np.full((1, 2), wall_speed), None, jac)
        qd = _solve(block, nominal)
        points = points + (jac @ qd) * DT_S
        nominal_points = nominal_points + (jac @ nominal) * DT_S
        wall += wall_speed * DT_S
        h_min = min(h_min, float(np.min(wall - points[:, 0])))
        h_nominal_min = min(h_nominal_min, float(np.min(wall - nominal_points[:, 0])))
    assert h_nominal_min < -0.5  # unfiltered, the points cross the wall
    assert h_min >= -1e-9
    assert np.max(wall - points[:, 0]) < 0.5  # and the filter still let them approach


def test_or_relaxation_slackens_level_with_gap() -> None:
    """Coarse level says unsafe (h_c < 0) but its gap to the composed h is large: only the fine row binds."""
    alpha = 5.0
    jac = _toy_jacobian(1)
    grad = np.tile(np.array([-1.0, 0.0, 0.0]), (2, 1, 1))
    h_fine, h_coarse = 0.1, -0.2
    h = np.array([[h_fine], [h_coarse]])
    gap = np.array([[0.0], [1.0]])  # Delta_c large: coarse row relaxed by alpha * 1.0
    block = PointBarrier(alpha_per_s=alpha)
    block.update(h, grad, np.zeros((2, 1)), gap, jac)
    nominal = np.zeros(N_QD)
    nominal[0] = 10.0
    qd = _solve(block, nominal)
    rows = block.compute_qp_inequalities(STATE, DT_S)
    slack = rows.h - rows.G[:, :N_QD] @ qd
    assert slack[0] == pytest.approx(0.0, abs=1e-6)  # fine row active: qd_x = alpha h_f
    assert qd[0] == pytest.approx(alpha * h_fine, abs=1e-6)
    assert slack[1] == pytest.approx(alpha * (h_coarse + 1.0) - alpha * h_fine, abs=1e-6)
    assert slack[1] > 1.0
    # without the gap the coarse row would force the point away from the wall
    block.update(h, grad, np.zeros((2, 1)), None, jac)
    assert _solve(block, nominal)[0] == pytest.approx(alpha * h_coarse, abs=1e-6)


@pytest.mark.parametrize(
    ("field", "bad"),
    [
        ("h", np.zeros((2,))),
        ("grad", np.zeros((2, 3, 2))),
        ("dh_dt", np.zeros((3, 2))),
        ("gap", -np.ones((2, 3))),
        ("jacobians", np.zeros((3, 3, 6))),
        ("h", np.full((2, 3), np.nan)),
        ("grad", np.full((2, 3, 3), np.inf)),
        ("jacobians", np.full((3, 3, N_QD), np.nan)),
    ],
)
def test_update_rejects_bad_input(field: str, bad: np.ndarray) -> None:
    data = dict(
        zip(
            ("h", "grad", "dh_dt", "gap", "jacobians"),
            _random_data(np.random.default_rng(2), 2, 3),
            strict=True,
        )
    )
    block = PointBarrier(alpha_per_s=1.0)
    block.update(**data)
    before = block.compute_qp_inequalities(STATE, DT_S)
    data[field] = bad
    with pytest.raises(ValueError):
        block.update(**data)
    assert block.compute_qp_inequalities(STATE, DT_S) is before  # the old rows are kept


@pytest.mark.parametrize("alpha", [0.0, -1.0, np.nan])
def test_alpha_must_be_positive(alpha: float) -> None:
    with pytest.raises(ValueError):
        PointBarrier(alpha_per_s=alpha)


def _chain(rng: np.random.Generator, n: int) -> tuple[ChainPointJacobians, np.ndarray]:
    """Random points on a random 7-joint chain and their dense Jacobians built column by column."""
    points = rng.normal(size=(n, 3))
    spatial = rng.normal(size=(6, N_QD))
    joint = rng.integers(0, N_QD + 1, size=n)
    mask = (np.arange(N_QD)[None, :] < joint[:, None]).astype(float)
    dense = np.zeros((n, 3, N_QD))
    for i in range(n):
        for k in range(joint[i]):
            dense[i, :, k] = spatial[:3, k] + np.cross(spatial[3:, k], points[i])  # v0 + w x p
    return ChainPointJacobians(points=points, spatial=spatial, mask=mask), dense


def test_chain_jacobians_give_the_same_rows_as_dense_ones() -> None:
    rng = np.random.default_rng(7)
    L, N = 2, 40
    chain, dense = _chain(rng, N)
    np.testing.assert_allclose(chain.dense(), dense, atol=1e-12)
    h, grad, dh_dt, gap, _ = _random_data(rng, L, N)
    a, b = PointBarrier(alpha_per_s=2.0), PointBarrier(alpha_per_s=2.0)
    a.update(h, grad, dh_dt, gap, dense)
    b.update(h, grad, dh_dt, gap, chain)
    rows_a, rows_b = a.compute_qp_inequalities(STATE, DT_S), b.compute_qp_inequalities(STATE, DT_S)
    np.testing.assert_allclose(rows_b.G, rows_a.G, atol=1e-12)
    np.testing.assert_array_equal(rows_b.h, rows_a.h)
    bad = ChainPointJacobians(points=np.full((N, 3), np.nan), spatial=chain.spatial, mask=chain.mask)
    with pytest.raises(ValueError, match=r"jacobians\.points"):
        b.update(h, grad, dh_dt, gap, bad)


def test_set_rows_stores_checked_rows() -> None:
    block = PointBarrier(alpha_per_s=1.0)
    G, h = np.zeros((6, N_VARS)), np.ones(6)
    block.set_rows(G, h, (2, 3))
    assert block.shape == (2, 3) and block.compute_qp_inequalities(STATE, DT_S).G is G
    for bad_G, bad_h, shape in (
        (np.zeros((5, N_VARS)), np.ones(5), (2, 3)),
        (np.full((6, N_VARS), np.inf), np.ones(6), (2, 3)),
        (G, np.full(6, np.nan), (2, 3)),
    ):
        with pytest.raises(ValueError, match="set_rows"):
            block.set_rows(bad_G, bad_h, shape)
    assert block.compute_qp_inequalities(STATE, DT_S).G is G  # the checked rows are kept


# --- the discrete-time rows of the field barrier (discrete_barrier_rows) -----------------------------------

QDD = np.full(N_QD, 10.0)


def _params(**overrides: float) -> DiscreteRowParams:
    values = dict(
        alpha_per_s=5.0,
        dt_s=1e-3,
        margin=0.0,
        retreat_rad_s=0.05,
        braking_share=0.5,
        qdd_max=QDD,
    )
    values.update(overrides)
    return DiscreteRowParams(**values)  # type: ignore[arg-type]


def _rows(h, level_h, grad, dh_dt, jac, qd_prev, params, ahead_h=None):
    return discrete_barrier_rows(
        h=h,
        level_h=level_h,
        ahead_h=level_h if ahead_h is None else ahead_h,
        ahead_grad=grad,
        ahead_dh_dt=dh_dt,
        jacobians=jac,
        qd_prev=qd_prev,
        params=params,
    )


def test_discrete_rows_at_rest_without_margins_are_the_papers_rows() -> None:
    rng = np.random.default_rng(11)
    L, N = 2, 6
    level_h = rng.uniform(0.01, 0.05, (L, N))
    h = np.broadcast_to(level_h.max(axis=0), (L, N))
    grad, dh_dt, jac = (
        rng.normal(size=(L, N, 3)),
        rng.uniform(0.0, 0.1, (L, N)),
        rng.normal(size=(N, 3, N_QD)),
    )
    rows = _rows(h, level_h, grad, dh_dt, jac, np.zeros(N_QD), _params())
    paper = PointBarrier(alpha_per_s=5.0)
    paper.update(h, grad, dh_dt, h - level_h, jac)
    reference = paper.compute_qp_inequalities(STATE, DT_S)
    np.testing.assert_allclose(rows.G, reference.G, atol=1e-12)
    np.testing.assert_allclose(rows.h, reference.h, atol=1e-12)


def test_margins_are_capped_for_samples_that_can_hardly_move_and_inert_rows_never_bind() -> None:
    """Three samples inside a margin of 0.01: controllable, barely controllable, immovable."""
    h = np.array([[0.004, 0.004, 0.0]])
    grad = np.tile([[-0.25, 0.0, 0.0]], (1, 3, 1))
    jac = np.zeros((3, 3, N_QD))
    jac[0, 0, 0], jac[1, 0, 0] = 1.0, 1e-3  # |s| = 0.25 and 2.5e-4; the third sample does not move
    dh_dt = np.array([[0.0, 0.0, -0.01]])  # something closes in on the immovable one
    fast = np.full(N_QD, 1e4)  # so that the one-tick reach does not bind here
    params = _params(margin=0.01, qdd_max=fast)
    rows = _rows(h, h, grad, dh_dt, jac, np.zeros(N_QD), params)
    s = 0.25 * np.array([1.0, 1e-3])
    # alpha (h - m) = -0.03 would ask s . qd >= 0.03, 0.12 rad/s along s: beyond beta = 0.05 rad/s
    np.testing.assert_allclose(rows.h[:2], -params.retreat_rad_s * s)  # at most beta along s, whatever |s|
    assert not rows.G[2].any() and rows.h[2] >= 0.0  # inert: met by every command
    within = _rows(h, h, grad, dh_dt, jac, np.zeros(N_QD), _params(margin=0.005, qdd_max=fast))
    assert within.h[0] == pytest.approx(5.0 * (0.004 - 0.005))  # within the budget: the full margin
    # the row without margins is never relaxed: a sample below h = 0 is still asked back at alpha |h|
    approach = np.array([[-0.05]])
    below = _rows(
        np.array([[-0.001]]), np.array([[-0.001]]), grad[:, :1], approach, jac[:1], np.zeros(N_QD), params
    )
    assert below.h[0] == pytest.approx(5.0 * -0.001 - 0.05)  # = alpha h + dh/dt: s . qd >= 0.055
    # from rest, one tick of (half the) acceleration limit is all a row may ask for
    rest = _rows(h, h, grad, dh_dt, jac, np.zeros(N_QD), _params(margin=0.01))
    assert rest.h[0] == pytest.approx(-0.5 * 0.25 * 10.0 * 1e-3)


def test_every_row_alone_is_within_one_tick_of_acceleration() -> None:
    rng = np.random.default_rng(12)
    L, N = 2, 200
    level_h = rng.uniform(-0.002, 0.03, (L, N))
    h = np.broadcast_to(level_h.max(axis=0), (L, N))
    grad, jac = rng.normal(size=(L, N, 3)) * 0.3, rng.normal(size=(N, 3, N_QD)) * 0.5
    dh_dt = rng.uniform(-0.5, 0.1, (L, N))  # fast approaching obstacles too
    qd_prev = rng.uniform(-1.0, 1.0, N_QD)
    ahead = level_h + rng.normal(size=(L, N)) * 1e-5
    params = _params(margin=0.002)
    rows = _rows(h, level_h, grad, dh_dt, jac, qd_prev, params, ahead_h=ahead)
    s = -rows.G[:, :N_QD]
    best = s @ qd_prev + 0.5 * np.abs(s) @ (QDD * params.dt_s)  # the most s . qd one tick can reach (share)
    assert np.all(best >= -rows.h - 1e-12)
    capped = np.isclose(best, -rows.h, rtol=0, atol=1e-12)
    assert 10 < capped.sum() < len(capped)  # the fast approaches asked for more: each gets all one tick gives


def _ball_field(y: np.ndarray, radius: float) -> tuple[float, np.ndarray]:
    """h = R^2 - |y|^2 (free inside a ball: concave, so a straight step loses h at second order)."""
    return radius**2 - float(y @ y), -2.0 * y


@pytest.mark.parametrize("discrete", [True, False])
def test_discrete_rows_keep_h_from_falling_faster_than_one_minus_alpha_dt(discrete: bool) -> None:
    """A point pushed along and out of a ball at up to 1 m/s under the acceleration limit, ideal integrator.

    With the discrete rows h(next) >= (1 - alpha dt) h every tick and h stays > 0; the continuous
    paper row, linearised at y, lets the concave field's curvature eat into h.
    """
    alpha, dt, radius = 5.0, 1e-3, 0.3
    y, qd = np.array([0.0, 0.2, 0.0]), np.zeros(N_QD)
    jac = _toy_jacobian(1)
    nominal = np.zeros(N_QD)
    nominal[:3] = [1.0, 0.6, 0.0]  # out through the wall and along it
    params = _params(margin=1e-5, retreat_rad_s=0.05)
    block = PointBarrier(alpha_per_s=alpha)
    backend = PiqpBackend()
    worst, h_min = np.inf, np.inf
    for _ in range(800):
        h, _ = _ball_field(y, radius)
        if discrete:
            y_p = y + jac[0] @ qd * dt
            h_p, g_p = _ball_field(y_p, radius)
            rows = _rows(
                np.array([[h]]),
                np.array([[h]]),
                g_p[None, None],
                np.zeros((1, 1)),
                jac,
                qd,
                params,
                np.array([[h_p]]),
            )
            block.update_discrete(rows, (1, 1))
        else:
            block.update(np.array([[h]]), _ball_field(y, radius)[1][None, None], np.zeros((1, 1)), None, jac)
        box = joint_box(qd - QDD * dt, qd + QDD * dt)
        qp = build_filter_qp(
            [("barrier", block.compute_qp_inequalities(STATE, dt)), ("acceleration", box)],
            joint_velocity_weight=1.0,
            slack_weight=1.0,
            nominal_qd=nominal,
        )
        result = backend.solve(qp.P, qp.q, qp.G, qp.h)
        assert result.ok
        qd = result.x[:N_QD]
        y = y + jac[0] @ qd * dt
        h_next, _ = _ball_field(y, radius)
        worst = min(worst, h_next - (1.0 - alpha * dt) * h)
        h_min = min(h_min, h_next)
    name = "discrete" if discrete else "continuous"
    print(f"{name}: min h {h_min:.3g}, worst h(next) - (1 - alpha dt) h {worst:.3g}")
    if discrete:
        assert worst >= -1e-12 and h_min > 0.0
    else:
        assert worst < -1e-7  # the first-order row at y misses the curvature
