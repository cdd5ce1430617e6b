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
    assert run["min_distance"].min() >= -1e-4
    assert run["min_distance"].min() < 0.01  # it was pushed up to the wall, not stopped far away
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
    n = samples.count
    assert update is not None and update.n_points == n and update.n_levels == 2
    assert barrier.point_barrier.shape == (2, n)
    rows = barrier.compute_qp_inequalities(FilterState(time_s=0.0, q=fr3.Q_HOME, qd_prev=np.zeros(7)), DT)
    assert rows is not None and rows.n_rows == 2 * n
    points = samples.points_world(fr3.Q_HOME)
    inside = np.all((points >= [-0.1, -0.3, 0.0]) & (points <= [0.7, 0.3, 1.0]), axis=1)
    h_c, h_f = x_wall - points[:, 0], np.where(inside, x_wall + 0.02 - points[:, 0], 0.0)
    h = np.maximum(h_c, h_f)
    np.testing.assert_allclose(rows.h[:n], ALPHA * (h + (h - h_c)), atol=1e-4)
    np.testing.assert_allclose(rows.h[n:], ALPHA * (h + (h - h_f)), atol=1e-4)
    # the fine level's rows are the composed CBF (no gap) wherever the fine window holds the sample
    jac_x = samples.jacobians(fr3.Q_HOME)[:, 0, :]
    np.testing.assert_allclose(rows.G[n:, :7][inside], jac_x[inside], atol=1e-5)


def test_barrier_config_validation() -> None:
    assert FilterConfig().barrier.enabled is False
    with pytest.raises(ConfigError):
        FilterConfig(barriers_enabled=False, barrier=BarrierConfig(enabled=True))
    with pytest.raises(ConfigError):
        BarrierConfig(alpha_per_s=0.0)
    with pytest.raises(ConfigError):
        BarrierConfig(prune_rows=0)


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


def _reference_rows(samples: SurfaceSampleSet, levels: list[GridField], q: np.ndarray, margin: float):
    """The numpy path: motion + warp reference queries + PointBarrier.update (the kernel's oracle)."""
    from services.filter.constraints.point_barrier import PointBarrier
    from services.poisson.queries import query_dual

    points = samples.points_world(q)
    ref = query_dual(levels[0], levels[1] if len(levels) > 1 else None, points)
    keys = "cf"[: len(levels)]
    grad = np.stack([ref[f"grad_{k}"] for k in keys]) if len(levels) > 1 else ref["grad_c"][None]
    dh_dt = np.stack([ref[f"dh_dt_{k}"] for k in keys]) if len(levels) > 1 else ref["dh_dt_c"][None]
    gap = np.stack([ref[f"gap_{k}"] for k in keys]) if len(levels) > 1 else np.zeros((1, len(points)))
    h = ref["h"].astype(np.float64) - margin
    block = PointBarrier(alpha_per_s=ALPHA)
    block.update(np.broadcast_to(h, gap.shape), grad, dh_dt, np.maximum(gap, 0.0), samples.jacobians(q))
    return block.compute_qp_inequalities(STATE_AT_HOME, DT), h


STATE_AT_HOME = FilterState(time_s=0.0, q=fr3.Q_HOME, qd_prev=np.zeros(7))


@pytest.mark.parametrize("n_levels", [1, 2])
def test_kernel_rows_equal_the_numpy_reference(
    kin: FR3Kinematics, samples_config: SurfaceSamplesConfig, n_levels: int
) -> None:
    """One launch (points, both levels, rows) against motion + sample_dual + PointBarrier.update."""
    from services.filter.surface_samples import epsilon_cover_of_box

    own = SurfaceSampleSet.from_config(samples_config, kin)  # a held object is added: not the shared fixture
    levels = list(_dual_fields())[:n_levels]
    barrier = FieldBarrier(_barrier_config(samples_config), samples=own)
    barrier.set_field(levels)
    q = np.clip(fr3.Q_HOME + np.random.default_rng(4).uniform(-0.4, 0.4, 7), fr3.Q_MIN, fr3.Q_MAX)
    for width, held in ((0.06, False), (0.02, True)):  # layout changes: finger width, then a held box
        if held:
            own.add_held_object(epsilon_cover_of_box(np.array([0.03, 0.02, 0.05]), 0.02), "box", 0.02)
        update = barrier.update(q, gripper_width_m=width, field_age_s=0.05)
        assert update is not None and update.n_points == own.count and update.n_levels == n_levels
        rows = barrier.compute_qp_inequalities(STATE_AT_HOME, DT)
        margin = barrier.config.stale_margin_per_s * 0.05
        ref, h = _reference_rows(own, levels, q, margin)
        assert rows.G.shape == ref.G.shape == (n_levels * own.count, 8)
        np.testing.assert_allclose(rows.G, ref.G, rtol=0, atol=1e-5 * np.abs(ref.G).max())
        np.testing.assert_allclose(rows.h, ref.h, rtol=0, atol=1e-5)
        assert update.min_h == pytest.approx(h.min(), abs=1e-6)
        index = own.link_index
        for i, name in enumerate(own.group_names):
            assert update.min_h_per_group[name] == pytest.approx(h[index == i].min(), abs=1e-6), name
        base_rows = np.tile(index == 0, n_levels)
        assert not rows.G[:, 7].any() and not rows.G[base_rows].any()  # no slack; the base does not move
    assert "box" in update.min_h_per_group
    assert update.active_rows is None
    barrier._rows_kernel._on_host = False  # the device branch (upload, launch, download) on the CPU arrays
    barrier.update(q, gripper_width_m=0.02, field_age_s=0.05)
    copied = barrier.compute_qp_inequalities(STATE_AT_HOME, DT)
    np.testing.assert_array_equal(copied.G, rows.G)
    np.testing.assert_array_equal(copied.h, rows.h)
    barrier.record_active_rows(12)
    assert barrier.last_update.active_rows == 12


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
    np.testing.assert_allclose(rows_fresh.h - rows_old.h, ALPHA * rate * 0.15, atol=1e-12)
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
    barrier.set_field([_plane_field(x_wall)])
    with pytest.raises(ValueError, match="levels"):
        barrier.set_field([])
    assert barrier.has_field
    barrier.clear_field()
    assert not barrier.has_field and barrier.update(fr3.Q_HOME) is None
    assert before.n_rows == samples.count
