"""Bad chunks in the real SafetyFilter (and filter node): rejected with a reason, never executed.

With a last good chunk the filter tracks it, command for command as if the bad
chunk had never come, until it ends (then CHUNK_STALE brake); without one it brakes.
"""

from __future__ import annotations

import dataclasses
import re
import time

import numpy as np
import pinocchio as pin
import pytest

from services.filter.config import FilterConfig, FilterNodeConfig
from services.filter.node import FilterService
from services.filter.safety_filter import FilterStatus, SafetyFilter, brake_command
from vlpsa import fr3
from vlpsa.kinematics import FR3Kinematics
from vlpsa.runtime import topics
from vlpsa.runtime.bus import InMemoryBus, InMemoryHub
from vlpsa.runtime.clock import ClockConfig
from vlpsa.runtime.codec import stamp_from_s
from vlpsa.runtime.domain_codec import chunk_to_msg
from vlpsa.runtime.node import Node
from vlpsa.stack import StackConfig
from vlpsa.types import ActionChunk, ActionSpace
from vlpsa.v1 import filter_pb2, robot_pb2

DT = 0.001


@pytest.fixture(scope="module")
def kin() -> FR3Kinematics:
    return FR3Kinematics()


def _good(kin: FR3Kinematics, start_s: float = 0.0) -> ActionChunk:
    """16 waypoints over 0.6 s moving the TCP 6 cm along y from its pose at Q_HOME."""
    position, rotation = kin.tcp_pose(fr3.Q_HOME)
    quat = pin.Quaternion(rotation)
    rows = np.tile([*position, quat.w, quat.x, quat.y, quat.z, 0.0], (16, 1))
    rows[:, 1] += np.linspace(0.0, 0.06, 16)
    return ActionChunk(start_time_s=start_s, dt_s=0.04, actions=rows, inference_ms=35.0)


def _nan(kin: FR3Kinematics) -> ActionChunk:
    chunk = _good(kin, 0.05)
    chunk.actions[5, 2] = np.nan
    return chunk


BAD = {
    "nan": (_nan, "non-finite values"),
    "wrong_dimension": (
        lambda kin: dataclasses.replace(_good(kin, 0.05), actions=_good(kin).actions[:, :7]),
        r"expected shape \(T>=1, 8\), got \(16, 7\)",
    ),
    "unknown_space": (
        lambda kin: dataclasses.replace(_good(kin, 0.05), space="ee_pose_rpy"),
        "unknown action space 'ee_pose_rpy'",
    ),
    "delta_without_reference": (
        lambda kin: ActionChunk(
            start_time_s=0.05, dt_s=0.1, actions=np.full((4, 7), 0.001), space=ActionSpace.EE_POSE_DELTA
        ),
        "ee_pose_delta chunk has no reference_tcp",
    ),
}


def _filter(kin: FR3Kinematics) -> SafetyFilter:
    return SafetyFilter(FilterConfig(), kin)


@pytest.mark.parametrize("kind", list(BAD))
def test_a_bad_chunk_is_rejected_and_the_last_good_one_tracked(kin: FR3Kinematics, kind: str) -> None:
    make_bad, reason = BAD[kind]
    good, bad = _good(kin), make_bad(kin)
    hit, twin = _filter(kin), _filter(kin)  # twin never sees the bad chunk
    q, qd = fr3.Q_HOME.copy(), np.zeros(7)
    for i in range(100, 400):
        t = i * DT
        offered = good if t < 0.12 else bad
        out, ref = hit.step(t, q, qd, offered, t), twin.step(t, q, qd, good, t)
        np.testing.assert_array_equal(out.qd_cmd, ref.qd_cmd)  # the bad chunk changes nothing
        diag = out.diagnostics
        assert diag.status == FilterStatus.OK
        np.testing.assert_array_equal(diag.desired_position, ref.diagnostics.desired_position)
        assert diag.chunk_age_s == pytest.approx(t) and diag.chunk_inference_ms == 35.0  # the good chunk's
        q, qd = q + DT * out.qd_cmd, out.qd_cmd
    assert np.linalg.norm(qd) > 0.01  # it was moving along the good chunk
    assert hit.chunks_rejected == 1 and diag.chunks_rejected == 1  # once, not per tick
    assert diag.chunk_rejection.startswith("unusable chunk: ")
    assert diag.input_errors == 0 and hit.input_error_counts["chunk"] == 0
    assert re.search(reason, diag.chunk_rejection), diag.chunk_rejection


@pytest.mark.parametrize("kind", list(BAD))
def test_the_last_good_chunk_runs_out_then_the_filter_brakes(kin: FR3Kinematics, kind: str) -> None:
    filt = _filter(kin)
    good, bad = _good(kin), BAD[kind][0](kin)
    filt.step(0.1, fr3.Q_HOME, np.zeros(7), good, 0.1)
    end = good.end_time_s + filt.config.chunk_grace_s
    q_off = fr3.Q_HOME + 0.05  # away from the held last waypoint: the command is not zero
    within = filt.step(end - 0.01, q_off, np.zeros(7), bad, end - 0.01)
    assert within.diagnostics.status == FilterStatus.OK and np.abs(within.qd_cmd).max() > 0.01
    stale = filt.step(end + 0.01, q_off, within.qd_cmd, bad, end + 0.01)
    assert stale.diagnostics.status == FilterStatus.CHUNK_STALE and stale.gripper_closed is None
    np.testing.assert_allclose(stale.qd_cmd, brake_command(within.qd_cmd, DT), atol=1e-15)
    assert stale.diagnostics.chunks_rejected == 1 and stale.diagnostics.chunk_rejection


@pytest.mark.parametrize("kind", list(BAD))
def test_a_bad_first_chunk_brakes_every_tick(kin: FR3Kinematics, kind: str) -> None:
    make_bad, reason = BAD[kind]
    filt, bad = _filter(kin), make_bad(kin)
    qd = np.array([0.3, -0.2, 0.1, 0.0, 0.05, 0.0, -0.4])
    expected = qd
    for tick in range(1, 4):
        out = filt.step(0.1 + tick * DT, fr3.Q_HOME, qd, bad, 0.1)
        expected = brake_command(expected, DT)
        np.testing.assert_allclose(out.qd_cmd, expected, atol=1e-15)  # the brake, not the chunk
        assert out.diagnostics.status == FilterStatus.NO_CHUNK and out.gripper_closed is None
        assert out.diagnostics.input_errors == tick  # a braked tick on an unusable input
    assert (
        re.search(reason, out.diagnostics.detail)
        and out.diagnostics.chunk_rejection == out.diagnostics.detail
    )
    assert filt.chunks_rejected == 1


def test_a_good_chunk_after_a_bad_one_clears_the_reason_not_the_count(kin: FR3Kinematics) -> None:
    filt = _filter(kin)
    filt.step(0.1, fr3.Q_HOME, np.zeros(7), _good(kin), 0.1)
    assert filt.step(0.11, fr3.Q_HOME, np.zeros(7), _nan(kin), 0.11).diagnostics.chunk_rejection
    fresh = _good(kin, 0.1)
    diag = filt.step(0.12, fr3.Q_HOME, np.zeros(7), fresh, 0.12).diagnostics
    assert diag.chunk_rejection == "" and diag.chunks_rejected == 1
    assert diag.chunk_age_s == pytest.approx(0.02)


def test_the_node_reports_undecodable_chunks_and_keeps_the_good_one() -> None:
    hub = InMemoryHub()
    clock = ClockConfig(mode="realtime")
    stack = StackConfig(clock=clock, filter=FilterNodeConfig(core=FilterConfig(field_max_age_s=None)))
    service = FilterService(stack, InMemoryBus("filter", hub))
    service.node.start()
    sim = Node("sim", InMemoryBus("sim", hub), robot=stack.robot, clock=clock, participant=False)
    got: list[filter_pb2.FilterDiagnostics] = []
    sim.subscribe(topics.FILTER_DIAGNOSTICS, got.append)
    sim.start()
    now = time.time()  # realtime: the state's age is checked on the wall clock
    good = _good(service.filter._kinematics, now - 0.2)
    wrong = dataclasses.replace(good, space=ActionSpace.JOINT_VELOCITY, actions=good.actions[:, :7])
    nan = dataclasses.replace(good, actions=good.actions.copy())
    nan.actions[3, 3] = np.nan
    for chunk in (good, wrong, nan):
        sim.publish(topics.ACTION_CHUNK, chunk_to_msg(chunk, now - 0.1))
    state = robot_pb2.JointState(position=fr3.Q_HOME.tolist(), velocity=[0.0] * 7)
    state.header.stamp.CopyFrom(stamp_from_s(now))
    sim.publish(topics.JOINT_STATE, state)
    while service.node.pump(0.0) or sim.pump(0.0):
        pass
    assert service.chunk is not None and service.chunk.space is ActionSpace.EE_POSE_ABS
    assert service.node.counters["rejected/action_chunk"] == 2  # the NaN one at the bus codec
    (msg,) = got
    assert msg.status == filter_pb2.FilterDiagnostics.STATUS_OK
    assert msg.chunks_rejected == 1 and msg.rejected_messages == 2
    assert (
        msg.chunk_rejection
        == "undecodable chunk: action chunk: joint_velocity needs 8 values per action, got 7"
    )
    # wall-clock stamps (~1.8e9 s) hold a float64 difference to 2.4e-7 s, past approx's 2e-7
    assert msg.chunk_age_s == pytest.approx(0.2, abs=1e-6) and msg.chunk_inference_ms == 35.0
    assert msg.chunk_blend_weight == 1.0
