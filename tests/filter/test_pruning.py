"""PrunedSolver on random feasible filter-shaped QPs: meets every row, equals the full solve."""

from __future__ import annotations

import numpy as np
import pytest

from services.filter.constraints.base import N_QD, N_VARS, Inequality, joint_box
from services.filter.pruning import PrunableRows, PrunedSolver, prunable_mask
from services.filter.qp.base import QPStatus
from services.filter.qp.registry import known_backends, make_backend
from services.filter.safety_filter import FilterQP, build_filter_qp

N_BARRIER_ROWS = 1400


def random_filter_qp(seed: int, n_rows: int = N_BARRIER_ROWS) -> FilterQP:
    """A CLF row, a joint box and n_rows barrier-like rows; z = 0 strictly feasible, nominal far outside."""
    rng = np.random.default_rng(seed)
    clf_G = np.zeros((1, N_VARS))
    clf_G[0, :N_QD] = rng.normal(size=N_QD)
    clf_G[0, -1] = -1.0
    barrier_G = np.zeros((n_rows, N_VARS))
    barrier_G[:, :N_QD] = rng.normal(size=(n_rows, N_QD)) * rng.uniform(0.1, 2.0, size=(n_rows, 1))
    barrier_h = rng.uniform(0.05, 3.0, size=n_rows)
    blocks = [
        ("clf", Inequality(G=clf_G, h=np.array([-0.5]))),
        ("velocity_limit", joint_box(-np.full(N_QD, 2.0), np.full(N_QD, 2.0))),
        ("point_barrier[0]", Inequality(G=barrier_G, h=barrier_h)),
    ]
    nominal = rng.normal(size=N_QD) * 3.0
    return build_filter_qp(blocks, joint_velocity_weight=1.0, slack_weight=10.0, nominal_qd=nominal)


@pytest.mark.parametrize("backend_name", known_backends())
@pytest.mark.parametrize("seed", range(8))
def test_pruned_equals_full_and_meets_every_row(backend_name: str, seed: int) -> None:
    qp = random_filter_qp(seed)
    full = make_backend(backend_name).solve(qp.P, qp.q, qp.G, qp.h)
    assert full.ok
    solver = PrunedSolver(make_backend(backend_name), max_rows=16, max_rounds=10)
    mask = prunable_mask(qp, ["point_barrier[0]"])
    assert mask.sum() == N_BARRIER_ROWS
    for z_ref in (None, full.x + 0.05):
        pruned = solver.solve(qp, mask, z_ref)
        assert pruned.result.ok, pruned.result.detail
        assert np.max(qp.G @ pruned.result.x - qp.h) <= 1e-7
        np.testing.assert_allclose(pruned.result.x, full.x, atol=1e-6)
        np.testing.assert_allclose(pruned.violation, qp.G @ pruned.result.x - qp.h, atol=1e-15)
        assert pruned.rows_used.size < qp.h.size  # it did prune
        assert np.all(np.isin(np.flatnonzero(~mask), pruned.rows_used))  # fixed rows always kept


@pytest.mark.parametrize("backend_name", known_backends())
def test_never_returns_a_violating_answer(backend_name: str) -> None:
    """One round with k = 1: rows stay violated, so the result is not solved (the caller brakes)."""
    qp = random_filter_qp(3)
    pruned = PrunedSolver(make_backend(backend_name), max_rows=1, max_rounds=1).solve(
        qp, prunable_mask(qp, ["point_barrier[0]"])
    )
    assert not pruned.result.ok
    assert pruned.result.status == QPStatus.MAX_ITER
    assert np.all(np.isnan(pruned.result.x)) and pruned.max_violation > 0


@pytest.mark.parametrize("backend_name", known_backends())
def test_infeasible_subset_is_reported(backend_name: str) -> None:
    qp = random_filter_qp(4, n_rows=50)
    G = np.vstack([qp.G, qp.G[-1:], -qp.G[-1:]])
    h = np.concatenate([qp.h, [-1.0, -1.0]])  # a z . g <= -1 and -a z . g <= -1: empty
    bad = FilterQP(P=qp.P, q=qp.q, G=G, h=h, rows={})
    mask = np.zeros(h.size, dtype=bool)
    mask[16:] = True
    pruned = PrunedSolver(make_backend(backend_name), max_rows=8).solve(bad, mask)
    assert not pruned.result.ok


def test_first_round_takes_the_k_rows_of_least_slack_at_the_reference() -> None:
    qp = random_filter_qp(5, n_rows=300)
    mask = prunable_mask(qp, ["point_barrier[0]"])
    z_ref = np.random.default_rng(6).normal(size=N_VARS) * 0.3
    chosen = PrunedSolver(make_backend("daqp"), max_rows=20).initial_rows(qp, mask, z_ref)
    slack = qp.h - qp.G @ z_ref
    assert np.all(chosen[~mask])  # the fixed rows, always
    picked = np.flatnonzero(chosen & mask)
    assert picked.size == 20
    assert slack[picked].max() <= np.sort(slack[mask])[19]  # exactly the 20 smallest slacks
    without_ref = PrunedSolver(make_backend("daqp"), max_rows=20).initial_rows(qp, mask)
    assert qp.h[without_ref & mask].max() <= np.sort(qp.h[mask])[19]  # z = 0: the smallest h


@pytest.mark.parametrize("backend_name", known_backends())
def test_rows_missed_by_the_first_round_are_added_until_all_hold(backend_name: str) -> None:
    """z_ref far from the optimum: round 1 misses active rows, later rounds add them (= full solve)."""
    qp = random_filter_qp(2)
    full = make_backend(backend_name).solve(qp.P, qp.q, qp.G, qp.h)
    mask = prunable_mask(qp, ["point_barrier[0]"])
    pruned = PrunedSolver(make_backend(backend_name), max_rows=4, max_rounds=10).solve(qp, mask, -full.x)
    assert pruned.result.ok and pruned.rounds > 1
    assert np.max(qp.G @ pruned.result.x - qp.h) <= 1e-7
    np.testing.assert_allclose(pruned.result.x, full.x, atol=1e-6)


def test_a_precomputed_split_gives_the_same_solve_as_the_mask() -> None:
    qp = random_filter_qp(7)
    mask = prunable_mask(qp, ["point_barrier[0]"])
    split = PrunableRows.from_mask(mask)
    assert split.span == (15, qp.h.size)  # CLF + 14 box rows, then the barrier block
    np.testing.assert_array_equal(split.fixed, np.arange(15))
    assert not (split.mask.flags.writeable or split.fixed.flags.writeable or split.candidates.flags.writeable)
    z_ref = np.random.default_rng(8).normal(size=N_VARS) * 0.2
    by_mask = PrunedSolver(make_backend("daqp"), max_rows=16, max_rounds=10).solve(qp, mask, z_ref)
    by_split = PrunedSolver(make_backend("daqp"), max_rows=16, max_rounds=10).solve(qp, split, z_ref)
    np.testing.assert_array_equal(by_mask.rows_used, by_split.rows_used)
    np.testing.assert_array_equal(by_mask.result.x, by_split.result.x)
    assert by_split.result.ok and np.all(np.diff(by_split.rows_used) > 0)  # sorted, no repeats


def test_prunable_rows_need_not_be_contiguous() -> None:
    """Two barrier blocks around a fixed one: the split has no span, the k rows are still the least slack."""
    qp = random_filter_qp(9, n_rows=200)
    mask = prunable_mask(qp, ["point_barrier[0]"])
    mask[100:110] = False  # rows 100..109 of the barrier block always kept
    split = PrunableRows.from_mask(mask)
    assert split.span is None and split.fixed.size == 15 + 10
    chosen = PrunedSolver(make_backend("daqp"), max_rows=12).initial_rows(qp, split)
    assert np.all(chosen[~mask]) and np.count_nonzero(chosen & mask) == 12
    assert qp.h[chosen & mask].max() <= np.sort(qp.h[mask])[11]
    with pytest.raises(ValueError, match="does not match"):
        PrunedSolver(make_backend("daqp"), max_rows=12).solve(qp, mask[:-1])


def test_a_nan_row_fails_at_once() -> None:
    """A row that is NaN at every answer (bad data nobody caught) ends the solve in round 1, unsolved."""
    qp = random_filter_qp(10, n_rows=100)
    h = qp.h.copy()
    h[-1] = np.nan
    bad = FilterQP(P=qp.P, q=qp.q, G=qp.G, h=h, rows=qp.rows)
    pruned = PrunedSolver(make_backend("daqp"), max_rows=8, max_rounds=4).solve(
        bad, prunable_mask(bad, ["point_barrier[0]"])
    )
    assert not pruned.result.ok and pruned.rounds == 1 and np.isnan(pruned.max_violation)
