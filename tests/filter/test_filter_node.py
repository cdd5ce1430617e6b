"""The filter node's FilterDiagnostics message: every core field reaches the wire."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from services.filter.config import FilterConfig
from services.filter.constraints.point_barrier import PointBarrier
from services.filter.node import diagnostics_pb, grid_field_from_level, predicted_h
from services.filter.safety_filter import FilterDiagnostics, FilterStatus, SafetyFilter
from vlpsa import fr3
from vlpsa.kinematics import FR3Kinematics
from vlpsa.runtime import codec, topics
from vlpsa.types import ActionChunk
from vlpsa.v1 import filter_pb2


def _roundtrip(msg: filter_pb2.FilterDiagnostics) -> filter_pb2.FilterDiagnostics:
    """Through the bus codec, which rejects any non-finite value."""
    return codec.decode(
        topics.FILTER_DIAGNOSTICS, msg.SerializeToString(), topics.FILTER_DIAGNOSTICS.encoding
    )


@pytest.mark.parametrize("status", list(FilterStatus))
def test_every_status_has_a_wire_value(status: FilterStatus) -> None:
    diag = FilterDiagnostics(
        status=status,
        healthy=status is FilterStatus.OK,
        detail="x",
        barrier_enabled=False,
        qd_cmd=np.zeros(7),
        qd_nominal=np.full(7, np.nan),
        desired_position=np.full(3, np.nan),
    )
    msg = _roundtrip(diagnostics_pb(diag, rejected=0))
    assert filter_pb2.FilterDiagnostics.Status.Name(msg.status) == f"STATUS_{status.name}"
    assert not msg.HasField("barrier_min_h")  # not computed: unset, never a misleading 0
    assert msg.intervention_norm == 0.0 and len(msg.min_h_per_group) == 0


def test_a_barrier_limited_tick_on_the_wire() -> None:
    kin = FR3Kinematics()
    q = fr3.Q_HOME
    position, rotation = kin.tcp_pose(q)
    quat = pin.Quaternion(rotation)
    rows = np.tile(np.concatenate([position, [quat.w, quat.x, quat.y, quat.z, 0.0]]), (5, 1))
    rows[:, 1] += np.linspace(0.0, 0.2, 5)
    chunk = ActionChunk(start_time_s=0.0, dt_s=0.25, actions=rows)
    barrier = PointBarrier(alpha_per_s=5.0)  # one point moving with joint 1 may not speed up: qd_0 <= 0.004
    jacobian = np.zeros((1, 3, 7))
    jacobian[0, 0, 0] = 1.0
    barrier.update(np.array([[0.0008]]), np.array([[[-1.0, 0.0, 0.0]]]), np.zeros((1, 1)), None, jacobian)
    filt = SafetyFilter(FilterConfig(), kin, barriers=[barrier])
    filt.step(0.1, q, np.full(6, 0.0), chunk, 0.1)  # a counted bad state first
    qd = np.array([0.003, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    out = filt.step(0.2, q, qd, chunk, 0.2)
    diag = out.diagnostics
    assert diag.status == FilterStatus.OK and diag.active_blocks["point_barrier[0]"] == 1
    assert out.qd_cmd[0] == pytest.approx(0.004, abs=1e-9)
    msg = _roundtrip(diagnostics_pb(diag, rejected=3))
    assert msg.status == filter_pb2.FilterDiagnostics.STATUS_OK and msg.healthy
    assert msg.rejected_messages == 3 and msg.input_errors == 1
    assert msg.n_constraints == 2 + 4 * 14 + 1
    assert msg.active_rows == diag.active_rows == sum(b.rows for b in msg.active_blocks)
    assert {b.name: b.rows for b in msg.active_blocks} == dict(diag.active_blocks)
    assert msg.intervention_norm == pytest.approx(diag.intervention_norm) and msg.intervention_norm > 0.0
    assert msg.solve_ms == pytest.approx(diag.solve_ms) and msg.solve_ms > 0.0
    np.testing.assert_allclose(msg.command_velocity, out.qd_cmd)
    np.testing.assert_allclose(msg.nominal_velocity, diag.qd_nominal)


def test_field_barrier_figures_on_the_wire() -> None:
    diag = FilterDiagnostics(
        status=FilterStatus.OK,
        healthy=True,
        detail="",
        barrier_enabled=True,
        qd_cmd=np.zeros(7),
        qd_nominal=np.zeros(7),
        desired_position=np.zeros(3),
        barrier_update_ms=0.8,
        barrier_min_h=0.012,
        barrier_min_h_per_group={"fr3_link7": 0.012, "cube": 0.05},
        barrier_rows_used=64,
    )
    msg = _roundtrip(diagnostics_pb(diag, rejected=0))
    assert msg.barrier_update_ms == pytest.approx(0.8) and msg.barrier_rows_used == 64
    assert msg.barrier_min_h == pytest.approx(0.012)
    assert {g.name: g.min_h for g in msg.min_h_per_group} == pytest.approx({"fr3_link7": 0.012, "cube": 0.05})


def test_predicted_h_lowers_only_where_the_field_falls() -> None:
    h = np.array([[[0.010, 0.020, 0.0]]], dtype=np.float32)
    dh_dt = np.array([[[-0.0875, 0.05, 0.0]]], dtype=np.float32)  # a 0.35 m/s approach at 0.25 m slope
    np.testing.assert_allclose(predicted_h(h, dh_dt, 0.1), [[[0.010 - 0.00875, 0.020, 0.0]]], rtol=1e-6)
    np.testing.assert_array_equal(predicted_h(h, None, 0.1), h)
    np.testing.assert_array_equal(predicted_h(h, dh_dt, 0.0), h)
    assert predicted_h(h, dh_dt, 0.1).dtype == np.float32
    h_before = h.copy()
    predicted_h(h, dh_dt, 0.2)
    np.testing.assert_array_equal(h, h_before)  # the decoded level is not modified


def test_grid_field_from_level_carries_the_prediction_and_the_rate() -> None:
    from services.poisson.codec import DecodedLevel
    from vlpsa.types import GridLevel

    values = np.full((3, 3, 3), 0.02, dtype=np.float32)
    rate = np.zeros_like(values)
    rate[1, 1, 1] = -0.1
    level = DecodedLevel(
        h=GridLevel(origin=np.zeros(3), spacing_m=0.02, values=values),
        dh_dt=rate,
        gap=0.0,
        iterations=1,
        relative_residual=0.0,
        solver="test",
    )
    field = grid_field_from_level(level, horizon_s=0.15)
    h = field.h.numpy()
    assert h[1, 1, 1] == pytest.approx(0.02 - 0.015, abs=1e-7)
    assert h[0, 0, 0] == pytest.approx(0.02)
    np.testing.assert_array_equal(field.dh_dt.numpy(), rate)
    assert field.spacing_m == 0.02
