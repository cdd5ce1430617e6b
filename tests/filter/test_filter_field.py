"""SafetyFilter with the field barrier: bad fields brake and are counted, the field age reaches
the rows, stale fields brake before any update, and the per-group min h reaches the diagnostics.

Oracle: the plane field h = x_wall - x, whose value at every sample is known analytically.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pinocchio as pin
import pytest
import warp as wp

from services.filter.config import BarrierConfig, FilterConfig, SurfaceSamplesConfig
from services.filter.constraints.base import FilterState
from services.filter.field_barrier import FieldBarrier
from services.filter.qp.base import QPResult
from services.filter.qp.daqp import DaqpBackend
from services.filter.safety_filter import FilterStatus, SafetyFilter, brake_command
from services.filter.surface_samples import SurfaceSampleSet
from services.poisson.queries import GridField
from vlpsa import fr3
from vlpsa.kinematics import FR3Kinematics
from vlpsa.types import ActionChunk

DT = 0.001
ALPHA = 5.0
SPACING = 0.05
ORIGIN = np.array([-0.6, -0.6, -0.3])
UPPER = np.array([1.2, 0.6, 1.3])


@pytest.fixture(scope="module")
def kin() -> FR3Kinematics:
    return FR3Kinematics()


@pytest.fixture(scope="module")
def samples_config(tmp_path_factory: pytest.TempPathFactory) -> SurfaceSamplesConfig:
    return SurfaceSamplesConfig(epsilon_m=0.05, cache_dir=tmp_path_factory.mktemp("s"))


@pytest.fixture
def samples(samples_config: SurfaceSamplesConfig, kin: FR3Kinematics) -> SurfaceSampleSet:
    return SurfaceSampleSet.from_config(samples_config, kin)  # fresh per test: one adds a held object


@pytest.fixture
def x_wall(samples: SurfaceSampleSet) -> float:
    return float(samples.points_world(fr3.Q_HOME)[:, 0].max()) + 0.05


def _plane_field(x_wall: float, nan_from_x: float | None = None) -> GridField:
    """h = x_wall - x on a CPU grid; NaN at the nodes with x >= nan_from_x."""
    shape = tuple(int(n) for n in np.round((UPPER - ORIGIN) / SPACING) + 1)
    x = ORIGIN[0] + SPACING * np.arange(shape[0])
    h = np.broadcast_to((x_wall - x)[:, None, None], shape).astype(np.float32).copy()
    if nan_from_x is not None:
        h[x >= nan_from_x] = np.nan
    return GridField(
        h=wp.array(h, dtype=wp.float32, device="cpu"),
        dh_dt=wp.zeros(shape, dtype=wp.float32, device="cpu"),
        origin_m=ORIGIN.copy(),
        spacing_m=SPACING,
    )


def _hold_chunk(kin: FR3Kinematics, q: np.ndarray) -> ActionChunk:
    position, rotation = kin.tcp_pose(q)
    quat = pin.Quaternion(rotation)
    rows = np.tile(np.concatenate([position, [quat.w, quat.x, quat.y, quat.z], [0.0]]), (5, 1))
    rows[:, 0] += np.linspace(0.0, 0.1, 5)  # towards the wall
    return ActionChunk(start_time_s=0.0, dt_s=0.25, actions=rows)


def _filter(
    kin: FR3Kinematics, samples: SurfaceSampleSet, config: SurfaceSamplesConfig, **barrier: object
) -> tuple[SafetyFilter, FieldBarrier]:
    barrier_config = BarrierConfig(enabled=True, alpha_per_s=ALPHA, samples=config, **barrier)
    block = FieldBarrier(barrier_config, samples=samples)
    return SafetyFilter(FilterConfig(barrier=barrier_config), kin, barriers=[block]), block


def test_field_with_nan_values_brakes_and_is_counted(
    kin: FR3Kinematics, samples: SurfaceSampleSet, samples_config: SurfaceSamplesConfig, x_wall: float
) -> None:
    filt, barrier = _filter(kin, samples, samples_config)
    chunk = _hold_chunk(kin, fr3.Q_HOME)
    qd = np.array([0.2, -0.1, 0.0, 0.3, 0.0, -0.2, 0.1])
    barrier.set_field([_plane_field(x_wall, nan_from_x=0.0)])  # NaN over the arm's front half
    out = filt.step(0.1, fr3.Q_HOME, qd, chunk, 0.1)
    diag = out.diagnostics
    assert diag.status == FilterStatus.BAD_FIELD and not diag.healthy
    assert "field barrier rejected the field" in diag.detail and "non-finite" in diag.detail
    np.testing.assert_allclose(out.qd_cmd, brake_command(qd, DT))
    assert filt.input_error_counts == {"state": 0, "chunk": 0, "field": 1} and diag.input_errors == 1
    assert diag.barrier_update_ms > 0.0
    # it keeps braking (and counting) until a usable field arrives
    second = filt.step(0.101, fr3.Q_HOME, qd, chunk, 0.101)
    np.testing.assert_allclose(second.qd_cmd, brake_command(out.qd_cmd, DT))
    assert second.diagnostics.input_errors == 2
    barrier.set_field([_plane_field(x_wall)])
    third = filt.step(0.102, fr3.Q_HOME, qd, chunk, 0.102)
    assert third.diagnostics.status == FilterStatus.OK and third.diagnostics.input_errors == 2


def test_field_age_reaches_every_barrier_row(
    kin: FR3Kinematics, samples: SurfaceSampleSet, samples_config: SurfaceSamplesConfig, x_wall: float
) -> None:
    rate = 0.05  # field units per s (small enough that no row near the wall is capped, fresh or old)
    filt, barrier = _filter(kin, samples, samples_config, stale_margin_per_s=rate)
    barrier.set_field([_plane_field(x_wall)])
    chunk = _hold_chunk(kin, fr3.Q_HOME)
    state = FilterState(time_s=0.0, q=fr3.Q_HOME, qd_prev=np.zeros(7))
    fresh = filt.step(0.2, fr3.Q_HOME, np.zeros(7), chunk, 0.2)
    rows_fresh = barrier.compute_qp_inequalities(state, DT).h.copy()
    filt.reset()
    old = filt.step(0.2, fr3.Q_HOME, np.zeros(7), chunk, 0.2 - 0.08)
    rows_old = barrier.compute_qp_inequalities(state, DT).h
    assert fresh.diagnostics.status == old.diagnostics.status == FilterStatus.OK
    assert barrier.last_update is not None and barrier.last_update.field_age_s == pytest.approx(0.08)
    # every row uses h - rate * age: each is tighter for the older field (by how much is the row
    # formula's business, tests/filter/test_field_barrier.py), and the reported min h drops by it
    assert rows_old.shape == rows_fresh.shape and np.all(rows_fresh - rows_old > 1e-6)
    drop = fresh.diagnostics.barrier_min_h - old.diagnostics.barrier_min_h
    assert drop == pytest.approx(rate * 0.08, abs=1e-9)
    assert old.diagnostics.field_age_s == pytest.approx(0.08)


def test_field_older_than_max_age_brakes_before_any_update(
    kin: FR3Kinematics, samples: SurfaceSampleSet, samples_config: SurfaceSamplesConfig, x_wall: float
) -> None:
    filt, barrier = _filter(kin, samples, samples_config)
    barrier.set_field([_plane_field(x_wall)])
    qd = np.full(7, 0.05)
    out = filt.step(1.0, fr3.Q_HOME, qd, _hold_chunk(kin, fr3.Q_HOME), 1.0 - 0.12)
    assert out.diagnostics.status == FilterStatus.FIELD_STALE
    assert "0.120 s old (max 0.100 s)" in out.diagnostics.detail
    np.testing.assert_allclose(out.qd_cmd, brake_command(qd, DT))
    assert barrier.last_update is None  # the rows were never built from the stale field
    assert filt.input_error_counts["field"] == 0  # old is not malformed


def test_min_h_per_link_and_held_object_reach_the_diagnostics(
    kin: FR3Kinematics, samples: SurfaceSampleSet, samples_config: SurfaceSamplesConfig, x_wall: float
) -> None:
    cube = np.array([[x, y, z] for x in (-0.02, 0.02) for y in (-0.02, 0.02) for z in (0.11, 0.15)])
    samples.add_held_object(cube, "cube", cover_radius_m=0.02)
    filt, barrier = _filter(kin, samples, samples_config)
    barrier.set_field([_plane_field(x_wall)])
    out = filt.step(0.2, fr3.Q_HOME, np.zeros(7), _hold_chunk(kin, fr3.Q_HOME), 0.2)
    diag = out.diagnostics
    assert diag.status == FilterStatus.OK
    points, groups = samples.points_world(fr3.Q_HOME), samples.link_index
    expect = {
        name: float(np.min(x_wall - points[groups == i, 0])) for i, name in enumerate(samples.group_names)
    }
    assert set(diag.barrier_min_h_per_group) == set(samples.group_names) and "cube" in expect
    for name, value in expect.items():
        assert diag.barrier_min_h_per_group[name] == pytest.approx(value, abs=1e-5), name
    assert diag.barrier_min_h == pytest.approx(min(expect.values()), abs=1e-5)
    # from rest the acceleration rows bind, so the pruned solve ran with its k barrier rows
    assert diag.barrier_rows_used == barrier.config.prune_rows == 64 < samples.count
    assert barrier.last_update is not None and barrier.last_update.active_rows == 64


def test_non_finite_gripper_width_is_a_bad_state(
    kin: FR3Kinematics, samples: SurfaceSampleSet, samples_config: SurfaceSamplesConfig, x_wall: float
) -> None:
    filt, barrier = _filter(kin, samples, samples_config)
    barrier.set_field([_plane_field(x_wall)])
    out = filt.step(0.2, fr3.Q_HOME, np.zeros(7), _hold_chunk(kin, fr3.Q_HOME), 0.2, gripper_width_m=np.nan)
    assert out.diagnostics.status == FilterStatus.NO_STATE
    assert out.diagnostics.detail == "gripper_width_m is not a finite number"
    assert filt.input_error_counts["state"] == 1


class _OffsetDaqp(DaqpBackend):
    """DAQP whose answers are moved by a fixed offset: a solver that reports SOLVED for a wrong point."""

    def __init__(self, offset: float) -> None:
        super().__init__()
        self.offset = offset

    def solve(self, P: np.ndarray, q: np.ndarray, G: np.ndarray, h: np.ndarray) -> QPResult:
        result = super().solve(P, q, G, h)
        return dataclasses.replace(result, x=result.x + self.offset)


def test_a_pruned_answer_that_violates_a_row_brakes(
    kin: FR3Kinematics, samples: SurfaceSampleSet, samples_config: SurfaceSamplesConfig, x_wall: float
) -> None:
    """Through the pruned solve the check of every row at the answer still decides (rows bind from rest)."""
    barrier_config = BarrierConfig(enabled=True, alpha_per_s=ALPHA, samples=samples_config)
    for offset, ok in ((1e-3, False), (1e-9, True)):
        block = FieldBarrier(barrier_config, samples=samples)
        block.set_field([_plane_field(x_wall)])
        config = FilterConfig(barrier=barrier_config)
        filt = SafetyFilter(config, kin, barriers=[block], backend=_OffsetDaqp(offset))
        out = filt.step(0.2, fr3.Q_HOME, np.zeros(7), _hold_chunk(kin, fr3.Q_HOME), 0.2)
        assert (out.diagnostics.status == FilterStatus.OK) is ok, out.diagnostics.detail
        if not ok:
            assert "solver left a row violated by 0.001" in out.diagnostics.detail
            np.testing.assert_array_equal(out.qd_cmd, np.zeros(7))
        else:
            assert out.diagnostics.barrier_rows_used == barrier_config.prune_rows
