"""DesiredTrajectory: interpolation, slerp, twist, clamping, gripper, validation."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from services.filter.trajectory import DesiredTrajectory, TrajectoryError
from vlpsa.rotations import quat_wxyz_to_rotation
from vlpsa.types import ActionChunk, ActionSpace


def _quat_z(angle: float) -> np.ndarray:
    return np.array([np.cos(angle / 2), 0.0, 0.0, np.sin(angle / 2)])


def _chunk(rows: list[list[float]], *, start: float = 1.0, dt: float = 0.1, **kwargs: object) -> ActionChunk:
    return ActionChunk(start_time_s=start, dt_s=dt, actions=np.array(rows, dtype=float), **kwargs)


def _row(position: list[float], quat: np.ndarray, gripper: float) -> list[float]:
    return [*position, *quat, gripper]


@pytest.fixture
def trajectory() -> DesiredTrajectory:
    return DesiredTrajectory.from_chunk(
        _chunk(
            [
                _row([0.0, 0.0, 0.0], _quat_z(0.0), 0.0),
                _row([0.1, 0.0, 0.0], _quat_z(np.pi / 2), 1.0),
                _row([0.1, 0.2, 0.0], _quat_z(np.pi / 2), 1.0),
            ]
        )
    )


def test_times(trajectory: DesiredTrajectory) -> None:
    assert trajectory.start_time_s == pytest.approx(1.0)
    assert trajectory.end_time_s == pytest.approx(1.2)
    assert trajectory.n_waypoints == 3


def test_midpoint_of_first_segment(trajectory: DesiredTrajectory) -> None:
    sample = trajectory.sample(1.05)
    np.testing.assert_allclose(sample.position, [0.05, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(sample.rotation, quat_wxyz_to_rotation(_quat_z(np.pi / 4)), atol=1e-12)
    np.testing.assert_allclose(sample.linear_velocity, [1.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(sample.angular_velocity, [0.0, 0.0, (np.pi / 2) / 0.1], atol=1e-9)
    assert sample.gripper == pytest.approx(0.5)
    np.testing.assert_allclose(sample.twist, [1.0, 0.0, 0.0, 0.0, 0.0, 5 * np.pi])


def test_quarter_of_second_segment(trajectory: DesiredTrajectory) -> None:
    sample = trajectory.sample(1.125)
    np.testing.assert_allclose(sample.position, [0.1, 0.05, 0.0], atol=1e-12)
    np.testing.assert_allclose(sample.linear_velocity, [0.0, 2.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(sample.angular_velocity, 0.0, atol=1e-12)


def test_waypoint_starts_the_next_segment(trajectory: DesiredTrajectory) -> None:
    sample = trajectory.sample(1.1)
    np.testing.assert_allclose(sample.position, [0.1, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(sample.linear_velocity, [0.0, 2.0, 0.0], atol=1e-12)


def test_clamped_before_start_and_after_end(trajectory: DesiredTrajectory) -> None:
    before = trajectory.sample(0.5)
    np.testing.assert_allclose(before.position, 0.0)
    np.testing.assert_allclose(before.twist, 0.0)
    assert before.gripper == 0.0
    for t in (1.2, 1.7):
        after = trajectory.sample(t)
        np.testing.assert_allclose(after.position, [0.1, 0.2, 0.0])
        np.testing.assert_allclose(after.rotation, quat_wxyz_to_rotation(_quat_z(np.pi / 2)), atol=1e-12)
        np.testing.assert_allclose(after.twist, 0.0)
        assert after.gripper == 1.0


def test_position_is_continuous_and_integrates_the_twist(trajectory: DesiredTrajectory) -> None:
    dt = 1e-4
    times = np.arange(0.99, 1.21, dt)
    positions = np.array([trajectory.sample(t).position for t in times])
    velocities = np.array([trajectory.sample(t).linear_velocity for t in times])
    np.testing.assert_allclose(positions[1:] - positions[:-1], velocities[:-1] * dt, atol=3e-4)


def test_slerp_takes_the_short_way_across_the_quaternion_sign() -> None:
    q = _quat_z(0.3)
    traj = DesiredTrajectory.from_chunk(_chunk([_row([0, 0, 0], q, 0), _row([0, 0, 0], -q, 0)]))
    np.testing.assert_allclose(traj.sample(1.05).angular_velocity, 0.0, atol=1e-12)


def test_slerp_about_a_general_axis_has_constant_rate() -> None:
    R0 = pin.rpy.rpyToMatrix(0.3, -0.2, 0.1)
    R1 = pin.rpy.rpyToMatrix(-0.4, 0.5, 1.0)
    quats = [pin.Quaternion(R) for R in (R0, R1)]
    rows = [[0, 0, 0, qt.w, qt.x, qt.y, qt.z, 0] for qt in quats]
    traj = DesiredTrajectory.from_chunk(_chunk(rows, dt=0.5))
    omega = pin.log3(R1 @ R0.T) / 0.5
    for s in (0.0, 0.3, 0.77):
        sample = traj.sample(1.0 + 0.5 * s)
        np.testing.assert_allclose(sample.rotation, pin.exp3(s * 0.5 * omega) @ R0, atol=1e-12)
        np.testing.assert_allclose(sample.angular_velocity, omega, atol=1e-12)


def test_single_waypoint_chunk_holds_still() -> None:
    traj = DesiredTrajectory.from_chunk(_chunk([_row([1, 2, 3], _quat_z(0.1), 1)], dt=0.0))
    assert traj.end_time_s == traj.start_time_s
    sample = traj.sample(1.3)
    np.testing.assert_allclose(sample.position, [1, 2, 3])
    np.testing.assert_allclose(sample.twist, 0.0)


def test_unnormalised_quaternions_are_normalised() -> None:
    traj = DesiredTrajectory.from_chunk(_chunk([_row([0, 0, 0], 3.0 * _quat_z(0.2), 0)]))
    np.testing.assert_allclose(traj.sample(1.0).rotation, quat_wxyz_to_rotation(_quat_z(0.2)), atol=1e-12)


@pytest.mark.parametrize(
    ("chunk", "message"),
    [
        (_chunk([[0.0] * 7]), "expected shape"),
        (_chunk([_row([np.nan, 0, 0], _quat_z(0), 0)]), "non-finite"),
        (_chunk([_row([0, 0, 0], np.zeros(4), 0)]), "zero quaternion"),
        (_chunk([_row([0, 0, 0], _quat_z(0), 0)] * 2, dt=0.0), "dt_s"),
        (_chunk([_row([0, 0, 0], _quat_z(0), 0)], space=ActionSpace.JOINT_POSITION), "not supported"),
        (_chunk([_row([0, 0, 0], _quat_z(0), 0)], frame_id="fr3_link0"), "not 'world'"),
    ],
)
def test_bad_chunks_are_rejected(chunk: ActionChunk, message: str) -> None:
    with pytest.raises(TrajectoryError, match=message):
        DesiredTrajectory.from_chunk(chunk)
