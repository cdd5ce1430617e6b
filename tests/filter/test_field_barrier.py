"""FieldBarrier + SafetyFilter: the full-body CBF rows keep every surface sample out of a wall.

Oracle: the analytic distance x_wall - x of every sample to the plane, not the
field the filter reads.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
import warp as wp

from services.filter.config import BarrierConfig, FilterConfig, SurfaceSamplesConfig
from services.filter.constraints.base import FilterState
from services.filter.field_barrier import FieldBarrier
from services.filter.safety_filter import FilterStatus, SafetyFilter
from services.filter.surface_samples import SurfaceSampleSet
from services.poisson.queries import GridField
from vlpsa import fr3
from vlpsa.errors import ConfigError
from vlpsa.kinematics import FR3Kinematics
from vlpsa.types import ActionChunk

DT = 0.001
ALPHA = 5.0
SPACING = 0.05
ORIGIN = np.array([-0.6, -0.6, -0.3])
UPPER = np.array([1.2, 0.6, 1.3])
WALL_CLEARANCE = 0.05  # m, wall in front of the foremost sample at Q_HOME


@pytest.fixture(scope="module")
def kin() -> FR3Kinematics:
    return FR3Kinematics()


@pytest.fixture(scope="module")
def samples_config(tmp_path_factory: pytest.TempPathFactory) -> SurfaceSamplesConfig:
    return SurfaceSamplesConfig(epsilon_m=0.05, dense_radius_m=0.004, cache_dir=tmp_path_factory.mktemp("s"))


@pytest.fixture(scope="module")
def samples(samples_config: SurfaceSamplesConfig, kin: FR3Kinematics) -> SurfaceSampleSet:
    return SurfaceSampleSet.from_config(samples_config, kin)


@pytest.fixture(scope="module")
def x_wall(samples: SurfaceSampleSet) -> float:
    return float(samples.points_world(fr3.Q_HOME)[:, 0].max()) + WALL_CLEARANCE


def _plane_field(x_wall: float, origin: np.ndarray = ORIGIN, upper: np.ndarray = UPPER) -> GridField:
    """h = x_wall - x on a CPU grid (grad h = -e_x, dh/dt = 0)."""
    shape = tuple(int(n) for n in np.round((upper - origin) / SPACING) + 1)
    x = origin[0] + SPACING * np.arange(shape[0])
    h = np.broadcast_to((x_wall - x)[:, None, None], shape).astype(np.float32)
    return GridField(
        h=wp.array(np.ascontiguousarray(h), dtype=wp.float32, device="cpu"),
        dh_dt=wp.zeros(shape, dtype=wp.float32, device="cpu"),
        origin_m=origin.copy(),
        spacing_m=SPACING,
    )


def _chunk_through_wall(kin: FR3Kinematics, q: np.ndarray, push_m: float = 0.25) -> ActionChunk:
    position, rotation = kin.tcp_pose(q)
    quat = pin.Quaternion(rotation)
    n, duration = 11, 1.0
    rows = np.zeros((n, 8))
    for k in range(n):
        rows[k, :3] = position + (k / (n - 1)) * np.array([push_m, 0.0, 0.0])
        rows[k, 3:7] = [quat.w, quat.x, quat.y, quat.z]
    return ActionChunk(start_time_s=0.0, dt_s=duration / (n - 1), actions=rows)


def _barrier_config(samples_config: SurfaceSamplesConfig, **overrides: object) -> BarrierConfig:
    return BarrierConfig(enabled=True, alpha_per_s=ALPHA, samples=samples_config, **overrides)


def _run(filt: SafetyFilter, samples: SurfaceSampleSet, chunk: ActionChunk, x_wall: float) -> dict:
    """Closed loop q += qd dt at 1 kHz; the analytic min distance of every sample to the wall, per tick."""
    q, qd = fr3.Q_HOME.copy(), np.zeros(7)
    min_distance, statuses, costs = [], [], []
    for i in range(1500):
        t = i * DT
        out = filt.step(t, q, qd, chunk, t)
        statuses.append(out.diagnostics.status)
        costs.append(out.diagnostics.barrier_update_ms + out.diagnostics.solve_ms)
        qd = out.qd_cmd
        q = q + qd * DT
        min_distance.append(float(np.min(x_wall - samples.points_world(q)[:, 0])))
    return {"min_distance": np.array(min_distance), "statuses": statuses, "cost_ms": np.array(costs)}


@pytest.mark.parametrize("prune_rows", [64, None])
def test_barrier_keeps_every_sample_out_of_the_wall(
    kin: FR3Kinematics,
    samples: SurfaceSampleSet,
    samples_config: SurfaceSamplesConfig,
    x_wall: float,
    prune_rows: int | None,
) -> None:
    chunk = _chunk_through_wall(kin, fr3.Q_HOME)
    barrier = FieldBarrier(_barrier_config(samples_config, prune_rows=prune_rows), samples=samples)
    config = FilterConfig(barrier=_barrier_config(samples_config, prune_rows=prune_rows))
    filt = SafetyFilter(config, kin, barriers=[barrier])
    assert filt.field_barrier is barrier and filt.barriers == [barrier]
    barrier.set_field([_plane_field(x_wall)])
    run = _run(filt, samples, chunk, x_wall)
    # h = x_wall - x: the samples settle where alpha (h - clearance) = the stale margin's rate r (the rows
    # keep h - margin >= 0 as if the field aged; this one is fresh every tick), r / alpha from the wall
    standoff = barrier.config.stale_margin_per_s / ALPHA
    assert run["min_distance"].min() > standoff
    assert run["min_distance"].min() < standoff + 0.01  # it was pushed up to that, not stopped far away
    ok = sum(s is FilterStatus.OK for s in run["statuses"])
    assert ok == len(run["statuses"]), set(run["statuses"])
    cost = run["cost_ms"]
    print(
        f"barrier update + QP per tick: median {np.median(cost):.3f} ms, p99 {np.percentile(cost, 99):.3f} ms"
        f" ({samples.count} samples, prune_rows={prune_rows})"
    )


def test_same_chunk_without_barrier_crosses_the_wall(
    kin: FR3Kinematics, samples: SurfaceSampleSet, x_wall: float
) -> None:
    filt = SafetyFilter(FilterConfig(), kin)
    assert filt.field_barrier is None
    run = _run(filt, samples, _chunk_through_wall(kin, fr3.Q_HOME), x_wall)
    assert run["min_distance"].min() < -0.1


def test_enabled_barrier_without_field_brakes(
    kin: FR3Kinematics, samples: SurfaceSampleSet, samples_config: SurfaceSamplesConfig
) -> None:
    barrier = FieldBarrier(_barrier_config(samples_config), samples=samples)
    filt = SafetyFilter(FilterConfig(barrier=_barrier_config(samples_config)), kin, barriers=[barrier])
    chunk = _chunk_through_wall(kin, fr3.Q_HOME)
    qd = np.full(7, 0.3)
    out = filt.step(0.0, fr3.Q_HOME, qd, chunk, 0.0)
    assert out.diagnostics.status is FilterStatus.FIELD_STALE and not out.diagnostics.healthy
    assert "no decoded safety field" in out.diagnostics.detail
    assert np.all(np.abs(out.qd_cmd) < np.abs(qd))
    assert barrier.compute_qp_inequalities(FilterState(time_s=0.0, q=fr3.Q_HOME, qd_prev=qd), DT) is None


def test_dual_level_rows_follow_the_or_composition(
    samples: SurfaceSampleSet, samples_config: SurfaceSamplesConfig, x_wall: float
) -> None:
    """Two levels: 2N rows; each level's row is grad h_i^T J qd >= -alpha (h + Delta_i), h = max(h_c, h_f)."""
    barrier = FieldBarrier(_barrier_config(samples_config), samples=samples)
    coarse = _plane_field(x_wall)
    fine = _plane_field(x_wall + 0.02, origin=np.array([-0.1, -0.3, 0.0]), upper=np.array([0.7, 0.3, 1.0]))
    barrier.set_field([coarse, fine], gaps=[0.02, 0.0])
    update = barrier.update(fr3.Q_HOME, gripper_width_m=0.04)
    moving = samples.point_joint > 0
    n, m = samples.count, int(moving.sum())
    assert update is not None and update.n_points == n and update.n_row_points == m < n
    assert update.n_levels == 2
    rows = barrier.compute_qp_inequalities(FilterState(time_s=0.0, q=fr3.Q_HOME, qd_prev=np.zeros(7)), DT)
    assert rows is not None and rows.n_rows == 2 * m and barrier.point_barrier.shape == (2, m)
    points = samples.points_world(fr3.Q_HOME)[moving]
    inside = np.all((points >= [-0.1, -0.3, 0.0]) & (points <= [0.7, 0.3, 1.0]), axis=1)
    h_c, h_f = x_wall - points[:, 0], np.where(inside, x_wall + 0.02 - points[:, 0], 0.0)
    h = np.maximum(h_c, h_f)
    clearance = barrier.config.clearance_margin  # at rest: no drift, no braking margin
    rate = barrier.config.stale_margin_per_s  # the stale margin's growth, in every row's drift
    np.testing.assert_allclose(rows.h[:m], ALPHA * (h + (h - h_c) - clearance) - rate, atol=1e-4)
    np.testing.assert_allclose(rows.h[m:], ALPHA * (h + (h - h_f) - clearance) - rate, atol=1e-4)
    # the fine level's rows are the composed CBF (no gap) wherever the fine window holds the sample
    jac_x = samples.jacobians(fr3.Q_HOME)[moving, 0, :]
    np.testing.assert_allclose(rows.G[m:, :7][inside], jac_x[inside], atol=1e-5)


def test_barrier_config_validation() -> None:
    assert FilterConfig().barrier.enabled is False
    with pytest.raises(ConfigError):
        FilterConfig(barriers_enabled=False, barrier=BarrierConfig(enabled=True))
    with pytest.raises(ConfigError):
        BarrierConfig(alpha_per_s=0.0)
    with pytest.raises(ConfigError):
        BarrierConfig(prune_rows=0)
    assert BarrierConfig().interpolant == "tricubic"
    from services.poisson.queries import INTERPOLANTS

    for name in INTERPOLANTS:  # the config's list (it does not import warp) is the queries' one
        assert BarrierConfig(interpolant=name).interpolant == name
    for bad in (
        {"interpolant": "cubic"},
        {"clearance_margin": -1e-4},
        {"retreat_rad_s": float("nan")},
        {"braking_share": 0.0},
        {"braking_share": 1.5},
    ):
        with pytest.raises(ConfigError, match=next(iter(bad))):
            BarrierConfig(**bad)  # type: ignore[arg-type]


def test_node_decodes_a_safety_field_level_onto_the_cpu(x_wall: float) -> None:
    from services.filter.node import grid_field_from_level
    from services.poisson.codec import field_from_msg
    from services.poisson.queries import query_level
    from vlpsa.runtime.domain_codec import grid_to_msg
    from vlpsa.types import GridLevel
    from vlpsa.v1 import field_pb2

    reference = _plane_field(x_wall)
    msg = field_pb2.SafetyField()
    level = msg.levels.add(gap=0.0)
    grid = GridLevel(origin=ORIGIN, spacing_m=SPACING, values=reference.h.numpy().astype(np.float16))
    level.h = grid_to_msg(grid, 1.0, level.grid)
    decoded = grid_field_from_level(field_from_msg(msg)[0])
    assert decoded.device == "cpu" and decoded.shape == reference.shape
    points = np.array([[0.1, 0.0, 0.5], [x_wall, 0.1, 0.3]])
    sample = query_level(decoded, points)
    np.testing.assert_allclose(sample["h"], x_wall - points[:, 0], atol=2e-3)  # float16 on the wire
    np.testing.assert_allclose(sample["dh_dt"], 0.0)


def _smooth_field(seed: int, origin: np.ndarray, upper: np.ndarray, spacing: float) -> GridField:
    """A smooth random field (sums of sines) with a nonzero dh/dt, on the CPU."""
    rng = np.random.default_rng(seed)
    shape = tuple(int(n) for n in np.round((upper - origin) / spacing) + 1)
    x, y, z = (origin[a] + spacing * np.arange(shape[a]) for a in range(3))
    grid = np.meshgrid(x, y, z, indexing="ij")
    h = 0.05 + sum(0.02 * rng.random() * np.sin(rng.uniform(2, 6) * g + rng.uniform(0, 6)) for g in grid)
    rate = 0.01 * np.cos(3.0 * grid[0]) * np.sin(2.0 * grid[2])
    return GridField(
        h=wp.array(h.astype(np.float32), dtype=wp.float32, device="cpu"),
        dh_dt=wp.array(rate.astype(np.float32), dtype=wp.float32, device="cpu"),
        origin_m=origin.copy(),
        spacing_m=spacing,
    )


def _dual_fields() -> tuple[GridField, GridField]:
    coarse = _smooth_field(1, ORIGIN, UPPER, SPACING)
    fine = _smooth_field(2, np.array([0.0, -0.3, 0.2]), np.array([0.6, 0.3, 0.8]), 0.02)
    return coarse, fine


def _reference_rows(
    samples: SurfaceSampleSet, levels: list[GridField], q: np.ndarray, qd_prev: np.ndarray, margin: float
):
    """The numpy path: motion, reference queries at y and y_p, discrete_barrier_rows (the kernels' oracle)."""
    from services.filter.constraints.point_barrier import DiscreteRowParams, discrete_barrier_rows
    from services.poisson.queries import query_dual

    moving = samples.point_joint > 0
    jac = samples.jacobians(q)[moving]
    points = samples.points_world(q)[moving]
    ahead_points = points + np.einsum("nkj,j->nk", jac, qd_prev) * DT
    fine = levels[1] if len(levels) > 1 else None
    here = query_dual(levels[0], fine, points, "tricubic")
    ahead = query_dual(levels[0], fine, ahead_points, "tricubic")
    keys = "cf"[: len(levels)]

    def stack(data: dict, name: str) -> np.ndarray:
        return np.stack([data[f"{name}_{k}"] for k in keys]).astype(np.float64)

    h = np.broadcast_to(here["h"].astype(np.float64), (len(levels), len(points)))
    config = BarrierConfig()
    params = DiscreteRowParams(
        alpha_per_s=ALPHA,
        dt_s=DT,
        margin=margin + config.clearance_margin,
        retreat_rad_s=config.retreat_rad_s,
        braking_share=config.braking_share,
        qdd_max=fr3.QDD_MAX,
        stale_rate_per_s=config.stale_margin_per_s,
    )
    rows = discrete_barrier_rows(
        h=h,
        level_h=stack(here, "h"),
        ahead_h=stack(ahead, "h"),
        ahead_grad=stack(ahead, "grad"),
        ahead_dh_dt=stack(ahead, "dh_dt"),
        jacobians=jac,
        qd_prev=qd_prev,
        params=params,
    )
    return rows, here["h"].astype(np.float64) - margin


STATE_AT_HOME = FilterState(time_s=0.0, q=fr3.Q_HOME, qd_prev=np.zeros(7))


@pytest.mark.parametrize("n_levels", [1, 2])
def test_kernel_rows_equal_the_numpy_reference(
    kin: FR3Kinematics, samples_config: SurfaceSamplesConfig, n_levels: int
) -> None:
    """The two launches (points and levels; rows) against motion + sample_dual + discrete_barrier_rows."""
    from services.filter.surface_samples import epsilon_cover_of_box

    own = SurfaceSampleSet.from_config(samples_config, kin)  # a held object is added: not the shared fixture
    levels = list(_dual_fields())[:n_levels]
    barrier = FieldBarrier(_barrier_config(samples_config), samples=own)
    barrier.set_field(levels)
    rng = np.random.default_rng(4)
    q = np.clip(fr3.Q_HOME + rng.uniform(-0.4, 0.4, 7), fr3.Q_MIN, fr3.Q_MAX)
    qd_prev = rng.uniform(-0.8, 0.8, 7)
    state = FilterState(time_s=0.0, q=q, qd_prev=qd_prev)
    for width, held in ((0.06, False), (0.02, True)):  # layout changes: finger width, then a held box
        if held:
            own.add_held_object(epsilon_cover_of_box(np.array([0.03, 0.02, 0.05]), 0.02), "box", 0.02)
        update = barrier.update(q, gripper_width_m=width, field_age_s=0.05)
        moving = own.point_joint > 0
        m = int(moving.sum())
        assert update is not None and update.n_points == own.count and update.n_levels == n_levels
        assert update.n_row_points == m < own.count  # fr3_link0's samples have no rows
        rows = barrier.compute_qp_inequalities(state, DT)
        assert barrier.compute_qp_inequalities(state, DT) is rows  # built once per (update, qd_prev, dt)
        margin = barrier.config.stale_margin_per_s * 0.05
        ref, h = _reference_rows(own, levels, q, qd_prev, margin)
        assert rows.G.shape == ref.G.shape == (n_levels * m, 8)
        np.testing.assert_allclose(rows.G, ref.G, rtol=0, atol=5e-5 * np.abs(ref.G).max())  # float32 sums
        np.testing.assert_allclose(rows.h, ref.h, rtol=0, atol=2e-4 * np.abs(ref.h).max())
        assert update.min_h == pytest.approx(h.min(), abs=1e-6)
        index = own.link_index[moving]
        names = own.group_names
        for i, name in enumerate(names[1:], start=1):
            assert update.min_h_per_group[name] == pytest.approx(h[index == i].min(), abs=1e-6), name
        assert names[0] == "fr3_link0" and "fr3_link0" in update.min_h_per_group  # reported, no rows
        assert not rows.G[:, 7].any() and update.rows_ms is not None
    assert "box" in update.min_h_per_group
    assert update.active_rows is None
    at_rest = barrier.compute_qp_inequalities(STATE_AT_HOME, DT)  # another previous command: rebuilt
    assert not np.array_equal(at_rest.h, rows.h)
    barrier._rows_kernel._on_host = False  # the device branch (upload, launch, download) on the CPU arrays
    barrier.update(q, gripper_width_m=0.02, field_age_s=0.05)
    copied = barrier.compute_qp_inequalities(state, DT)
    np.testing.assert_array_equal(copied.G, rows.G)
    np.testing.assert_array_equal(copied.h, rows.h)
    barrier.record_active_rows(12)
    assert barrier.last_update.active_rows == 12


def test_bound_rows_are_built_in_place_with_the_same_numbers(
    samples: SurfaceSampleSet, samples_config: SurfaceSamplesConfig
) -> None:
    """bind_rows: the kernel writes into the given arrays (a QP slot), the same rows as unbound."""
    barrier = FieldBarrier(_barrier_config(samples_config), samples=samples)
    barrier.set_field(list(_dual_fields()))
    state = FilterState(time_s=0.0, q=fr3.Q_HOME, qd_prev=np.linspace(-0.5, 0.5, 7))
    barrier.update(fr3.Q_HOME, field_age_s=0.02)
    fresh = barrier.compute_qp_inequalities(state, DT)
    n = fresh.n_rows
    G, h = np.full((n + 3, 8), 7.0), np.full(n + 3, 7.0)  # the slot is rows 2 .. n + 1
    assert not barrier.bind_rows(G[2:], h[2:])  # another shape: not bound, rows as before
    assert barrier.bind_rows(G[2 : n + 2], h[2 : n + 2])
    rows = barrier.compute_qp_inequalities(state, DT)  # rebuilt into the slot
    assert rows.G.base is G and rows.h.base is h and rows is not fresh
    np.testing.assert_array_equal(G[2 : n + 2], fresh.G)
    np.testing.assert_array_equal(h[2 : n + 2], fresh.h)
    assert (G[:2] == 7.0).all() and (G[n + 2 :] == 7.0).all() and (h[[0, 1, n + 2]] == 7.0).all()
    barrier.update(fr3.Q_HOME, field_age_s=0.02)  # a new update is rebuilt in place too
    assert barrier.compute_qp_inequalities(state, DT).G.base is G
    assert barrier.bind_rows(None, None) is False
    unbound = barrier.compute_qp_inequalities(state, DT)
    assert unbound.G.base is not G
    np.testing.assert_array_equal(unbound.G, fresh.G)


def test_stale_margin_lowers_h_in_every_row(
    samples: SurfaceSampleSet, samples_config: SurfaceSamplesConfig
) -> None:
    rate = 0.08
    barrier = FieldBarrier(_barrier_config(samples_config, stale_margin_per_s=rate), samples=samples)
    barrier.set_field(list(_dual_fields()))
    fresh = barrier.update(fr3.Q_HOME, field_age_s=0.0)
    rows_fresh = barrier.compute_qp_inequalities(STATE_AT_HOME, DT)
    old = barrier.update(fr3.Q_HOME, field_age_s=0.15)
    rows_old = barrier.compute_qp_inequalities(STATE_AT_HOME, DT)
    np.testing.assert_array_equal(rows_old.G, rows_fresh.G)
    # every row the margin does not push below 0 (where a cap may bind) drops by exactly alpha * margin
    plain = rows_old.h > 0.0
    assert plain.mean() > 0.9
    np.testing.assert_allclose(rows_fresh.h[plain] - rows_old.h[plain], ALPHA * rate * 0.15, atol=1e-12)
    assert np.all(rows_old.h <= rows_fresh.h)
    assert old.stale_margin == pytest.approx(rate * 0.15) and old.field_age_s == 0.15
    assert fresh.min_h - old.min_h == pytest.approx(rate * 0.15, abs=1e-12)
    for name, value in fresh.min_h_per_group.items():
        assert value - old.min_h_per_group[name] == pytest.approx(rate * 0.15, abs=1e-12)
    skewed = barrier.update(fr3.Q_HOME, field_age_s=-0.01)  # a stamp from the future counts as age 0
    assert skewed.stale_margin == 0.0 and skewed.min_h == fresh.min_h
    with pytest.raises(ValueError, match="field_age_s"):
        barrier.update(fr3.Q_HOME, field_age_s=float("nan"))
    with pytest.raises(ConfigError, match="stale_margin_per_s"):
        BarrierConfig(stale_margin_per_s=-1.0)
    assert BarrierConfig().stale_margin_per_s > 0.0


def test_non_finite_field_is_rejected_and_the_rows_are_kept(
    samples: SurfaceSampleSet, samples_config: SurfaceSamplesConfig, x_wall: float
) -> None:
    barrier = FieldBarrier(_barrier_config(samples_config), samples=samples)
    barrier.set_field([_plane_field(x_wall)])
    barrier.update(fr3.Q_HOME)
    before = barrier.compute_qp_inequalities(STATE_AT_HOME, DT)
    bad = _plane_field(x_wall)
    values = bad.h.numpy()
    values[...] = np.nan
    barrier.set_field([bad])
    with pytest.raises(ValueError, match="non-finite"):
        barrier.update(fr3.Q_HOME)
    assert barrier.compute_qp_inequalities(STATE_AT_HOME, DT) is None  # no rows from a bad field
    # NaN only where the previous command leads (not at the samples): one row no command meets
    ahead = _plane_field(x_wall)
    values = ahead.h.numpy()
    values[int(np.round((x_wall + 0.1 - ORIGIN[0]) / SPACING)) :] = np.nan  # past the samples' stencils
    barrier.set_field([ahead])
    barrier.update(fr3.Q_HOME)
    forward = FilterState(time_s=0.0, q=fr3.Q_HOME, qd_prev=np.array([0.0, 0.5, 0.0, 0.5, 0.0, 0.0, 0.0]))
    assert barrier.compute_qp_inequalities(forward, DT).n_rows == before.n_rows
    blocked = barrier.compute_qp_inequalities(forward, 1.0)  # a 1 s "tick" leads into the NaN nodes
    assert blocked.n_rows == 1 and not blocked.G.any() and blocked.h[0] < 0.0
    barrier.set_field([_plane_field(x_wall)])
    with pytest.raises(ValueError, match="levels"):
        barrier.set_field([])
    assert barrier.has_field
    barrier.clear_field()
    assert not barrier.has_field and barrier.update(fr3.Q_HOME) is None
    assert before.n_rows == int((samples.point_joint > 0).sum())


def _table_field(z0: float) -> GridField:
    """h = max(0, z - z0): a table top at z0 (its buffer), the base's samples below it at h <= 0."""
    shape = tuple(int(n) for n in np.round((UPPER - ORIGIN) / SPACING) + 1)
    z = ORIGIN[2] + SPACING * np.arange(shape[2])
    h = np.broadcast_to(np.maximum(z - z0, 0.0)[None, None, :], shape).astype(np.float32)
    return GridField(
        h=wp.array(np.ascontiguousarray(h), dtype=wp.float32, device="cpu"),
        dh_dt=wp.zeros(shape, dtype=wp.float32, device="cpu"),
        origin_m=ORIGIN.copy(),
        spacing_m=SPACING,
    )


def test_samples_that_cannot_move_never_make_a_stale_field_infeasible(
    kin: FR3Kinematics, samples: SurfaceSampleSet, samples_config: SurfaceSamplesConfig
) -> None:
    """fr3_link0 sits in the table's buffer (h <= 0) and no command moves it; the field is 80 ms old.

    Its old row, 0 >= alpha * stale margin, was infeasible for every command; now the base has no rows,
    link 1's rows (moved by joint 1 only, along the table) are inert, and the filter tracks a chunk
    that lowers the hand towards the table, every tick.
    """
    barrier = FieldBarrier(_barrier_config(samples_config), samples=samples)
    filt = SafetyFilter(FilterConfig(barrier=_barrier_config(samples_config)), kin, barriers=[barrier])
    barrier.set_field([_table_field(0.1)])
    position, rotation = kin.tcp_pose(fr3.Q_HOME)
    quat = pin.Quaternion(rotation)
    rows = np.tile(np.concatenate([position, [quat.w, quat.x, quat.y, quat.z], [0.0]]), (11, 1))
    rows[:, 2] -= np.linspace(0.0, 0.45, 11)  # the TCP 6 cm below the buffered table top
    chunk = ActionChunk(start_time_s=0.0, dt_s=0.1, actions=rows)
    q, qd, statuses, min_h, hand_z = fr3.Q_HOME.copy(), np.zeros(7), [], [], []
    for i in range(1500):
        t = i * DT
        out = filt.step(t, q, qd, chunk, t - 0.08)
        statuses.append(out.diagnostics.status)
        min_h.append(barrier.last_update.min_h)
        qd = out.qd_cmd
        q = q + qd * DT
        hand_z.append(float(samples.points_world(q)[samples.point_joint == 7][:, 2].min()))
    update = barrier.last_update
    margin = barrier.config.stale_margin_per_s * 0.08
    assert update.min_h_per_group["fr3_link0"] < 0.0 < margin  # its old row could never be met
    assert update.n_row_points < update.n_points
    assert statuses == [FilterStatus.OK] * 1500, set(statuses)
    assert min(min_h) > -margin  # every row sample stayed above the table (h - margin > -margin)
    standoff = barrier.config.stale_margin_per_s / ALPHA  # the rows' allowance for a margin that grows
    assert 0.1 < min(hand_z) < 0.12 + standoff  # lowered towards the table's buffer, held off it


def _slab_field() -> GridField:
    """The buffered Poisson field (2 cm cells) of a 4 x 20 x 16 cm slab 5 cm in front of the hand."""
    from services.poisson.config import PoissonConfig
    from services.poisson.dual_grid import DualGridSolver
    from vlpsa.types import GridLevel

    origin = np.array([-0.3, -0.6, -0.1])
    occ = np.zeros((60, 60, 56), dtype=bool)
    occ[38:40, 25:35, 25:33] = True  # x 0.46-0.50, y -0.1-0.1, z 0.40-0.56
    solver = DualGridSolver(
        poisson=PoissonConfig(epsilon_m=0.03), grid=None, solver="multigrid", device="cpu"
    )
    level = GridLevel(origin=origin, spacing_m=0.02, values=(255 * occ).astype(np.uint8))
    return solver.solve(level, stamp_s=0.0).coarse


def test_no_sample_h_falls_faster_than_one_minus_alpha_dt_per_tick(
    kin: FR3Kinematics, samples: SurfaceSampleSet, samples_config: SurfaceSamplesConfig
) -> None:
    """The discrete-time property in closed loop (ideal integrator, static Poisson field with edges).

    The hand is driven into the slab and along it past its edge. Every tick, every row sample's h (the
    barrier's own tricubic h) keeps h(next) >= (1 - alpha dt) h unless its row asked for more than one
    tick of acceleration and was capped there (rounding the edge, the slab's gradient turns a sliding
    sample's motion into an approach faster than the arm can brake); none reaches h = 0.
    """
    from services.poisson.queries import query_level

    field = _slab_field()
    barrier = FieldBarrier(_barrier_config(samples_config), samples=samples)
    filt = SafetyFilter(FilterConfig(barrier=_barrier_config(samples_config)), kin, barriers=[barrier])
    barrier.set_field([field])
    position, rotation = kin.tcp_pose(fr3.Q_HOME)
    quat = pin.Quaternion(rotation)
    rows = np.tile(np.concatenate([position, [quat.w, quat.x, quat.y, quat.z], [0.0]]), (11, 1))
    rows[:, 0] += np.linspace(0.0, 0.3, 11)
    rows[:, 1] += np.linspace(0.0, 0.2, 11)  # into the slab and along it, past its edge at y = 0.1
    chunk = ActionChunk(start_time_s=0.0, dt_s=0.1, actions=rows)
    moving = samples.point_joint > 0
    share = barrier.config.braking_share * fr3.QDD_MAX * DT
    q, qd, statuses = fr3.Q_HOME.copy(), np.zeros(7), []
    h = query_level(field, samples.points_world(q)[moving], "tricubic")["h"].astype(np.float64)
    worst_kept, worst, capped_ticks, min_h = np.inf, np.inf, 0, np.inf
    for i in range(1500):
        t = i * DT
        out = filt.step(t, q, qd, chunk, t)
        statuses.append(out.diagnostics.status)
        block = barrier.compute_qp_inequalities(FilterState(time_s=t, q=q, qd_prev=qd), DT)  # the tick's
        s = -block.G[:, :7]
        capped = np.isclose(block.h, -(s @ qd) - np.abs(s) @ share, rtol=0, atol=1e-12) & (block.h > 0)
        qd = out.qd_cmd
        q = q + qd * DT
        h_next = query_level(field, samples.points_world(q)[moving], "tricubic")["h"].astype(np.float64)
        fall = h_next - (1.0 - ALPHA * DT) * h
        worst = min(worst, float(fall.min()))
        worst_kept = min(worst_kept, float(fall[~capped].min()))
        capped_ticks += bool(capped.any())
        min_h = min(min_h, float(h_next.min()))
        h = h_next
    print(
        f"min h {min_h:.3g}; h(next) - (1 - alpha dt) h: worst {worst:.3g}, over uncapped rows"
        f" {worst_kept:.3g}; ticks with a capped row {capped_ticks}"
    )
    assert statuses == [FilterStatus.OK] * 1500, set(statuses)
    assert worst_kept >= -1e-7  # float32 field values
    assert capped_ticks < 50
    standoff = barrier.config.stale_margin_per_s / ALPHA  # the rows' allowance for a margin that grows
    assert standoff < min_h < standoff + 2e-3  # held off, but pushed up to that standoff from the slab


def test_cpu_launches_replay_through_the_entry_point_with_warps_numbers(
    samples: SurfaceSampleSet, x_wall: float
) -> None:
    """HostLaunch (the packed struct, the kernel's entry point) writes what warp's own launch writes,
    also after a parameter is set and for margins that change every call."""
    from services.filter.barrier_rows import BarrierRowKernel, HostLaunch, RowScalars

    kernel = BarrierRowKernel(list(_dual_fields()), "tricubic")
    kernel.set_samples(samples.local_points, samples.point_joint)
    sample_launch, rows_launch = kernel.launches
    assert isinstance(sample_launch, HostLaunch) and isinstance(rows_launch, HostLaunch)
    rng = np.random.default_rng(7)
    config = BarrierConfig()
    for dt in (1e-3, 2e-3):  # a new dt sets the rows launch's parameters: the struct is packed again
        scalars = RowScalars(
            alpha_per_s=ALPHA,
            dt_s=dt,
            margin=2e-3,
            retreat_rad_s=config.retreat_rad_s,
            braking_share=config.braking_share,
            qdd_max=tuple(fr3.QDD_MAX),
            stale_rate_per_s=0.05,
        )
        for tick in range(3):
            q = fr3.Q_HOME + rng.uniform(-0.3, 0.3, 7)
            qd_prev = rng.uniform(-0.5, 0.5, 7)
            poses, spatial = samples.kinematics.joint_frames(q)
            sampled = kernel.sample(poses, 1e-3 * tick)
            h = sampled.h.copy()
            rows = kernel.rows(spatial, qd_prev, scalars)
            G, rhs = rows.G.copy(), rows.rhs.copy()
            assert sample_launch.direct and rows_launch.direct  # after the first launch of each setting
            sample_launch.recorded.launch()  # warp's own path, same inputs
            np.testing.assert_array_equal(sampled.h, h)
            rows_launch.recorded.launch()
            np.testing.assert_array_equal(rows.G, G)
            np.testing.assert_array_equal(rows.rhs, rhs)
            assert np.isfinite(rhs).all() and np.ptp(h) > 0.0
