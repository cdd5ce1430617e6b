"""FR3Kinematics (pinocchio, URDF) against MuJoCo forward kinematics of franky-sim's MJCF."""

from __future__ import annotations

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from vlpsa import fr3
from vlpsa.errors import ConfigError
from vlpsa.kinematics import HAND_FRAME, TCP_FRAME, FR3Kinematics
from vlpsa.types import Pose


@pytest.fixture(scope="module")
def kin() -> FR3Kinematics:
    return FR3Kinematics()


@pytest.fixture(scope="module")
def mj() -> tuple[mujoco.MjModel, mujoco.MjData]:
    spec = mujoco.MjSpec.from_file(str(fr3.mjcf_path()))
    spec.meshdir = str(
        fr3.mjcf_path().parent / "meshes"
    )  # the file's meshdir is relative to franky-sim's cwd
    model = spec.compile()
    return model, mujoco.MjData(model)


def _random_qs(n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(fr3.Q_MIN, fr3.Q_MAX, size=(n, fr3.N_JOINTS))


def _mujoco_hand(mj: tuple[mujoco.MjModel, mujoco.MjData], q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    model, data = mj
    data.qpos[:] = 0.0
    for name, value in zip(fr3.JOINT_NAMES, q, strict=True):
        data.qpos[model.joint(name).qposadr[0]] = value
    mujoco.mj_kinematics(model, data)
    body = model.body(fr3.HAND_BODY).id
    return data.xpos[body].copy(), data.xmat[body].reshape(3, 3).copy()


def _angle(R_a: np.ndarray, R_b: np.ndarray) -> float:
    return float(np.linalg.norm(pin.log3(R_a.T @ R_b)))


def test_reduced_model_has_the_seven_arm_joints(kin: FR3Kinematics) -> None:
    assert kin.model.nq == 7
    assert tuple(kin.model.names[1:]) == fr3.JOINT_NAMES
    assert TCP_FRAME in kin.frame_names


def test_mjcf_hand_is_link8_rotated_minus_45_deg_about_z(mj: tuple[mujoco.MjModel, mujoco.MjData]) -> None:
    model, _ = mj
    hand = model.body(fr3.HAND_BODY)
    assert model.body(hand.parentid[0]).name == "fr3_link7"
    expected = np.array([np.cos(-np.pi / 8), 0.0, 0.0, np.sin(-np.pi / 8)])
    np.testing.assert_allclose(hand.quat, expected, atol=1e-6)
    np.testing.assert_allclose(hand.pos, [0.0, 0.0, 0.107], atol=1e-12)


def test_tcp_matches_mujoco_hand_plus_offset(kin: FR3Kinematics, mj: tuple) -> None:
    for q in _random_qs(20):
        hand_pos, hand_rot = _mujoco_hand(mj, q)
        tcp_mj = hand_pos + fr3.TCP_OFFSET_M * hand_rot[:, 2]
        position, rotation = kin.tcp_pose(q)
        assert np.linalg.norm(position - tcp_mj) < 1e-4
        assert _angle(rotation, hand_rot) < 1e-6  # the TCP frame has the hand's orientation
        urdf_hand_pos, urdf_hand_rot = kin.frame_pose(q, HAND_FRAME)
        assert np.linalg.norm(urdf_hand_pos - hand_pos) < 1e-6
        assert _angle(urdf_hand_rot, hand_rot) < 1e-6


def test_urdf_hand_is_link8_rotated_minus_45_deg(kin: FR3Kinematics) -> None:
    q = _random_qs(1, seed=3)[0]
    _, link8 = kin.frame_pose(q, "fr3_link8")
    _, hand = kin.frame_pose(q, HAND_FRAME)
    np.testing.assert_allclose(link8.T @ hand, pin.rpy.rpyToMatrix(0.0, 0.0, -np.pi / 4), atol=1e-9)


def test_home_tcp_points_down(kin: FR3Kinematics) -> None:
    position, rotation = kin.tcp_pose(fr3.Q_HOME)
    np.testing.assert_allclose(position, [0.3069, 0.0, 0.4869], atol=1e-3)
    np.testing.assert_allclose(rotation[:, 2], [0.0, 0.0, -1.0], atol=1e-6)


@pytest.mark.parametrize("frame", [TCP_FRAME, "fr3_link4", "fr3_leftfinger"])
def test_jacobian_matches_finite_differences(kin: FR3Kinematics, frame: str) -> None:
    step = 1e-6
    for q in _random_qs(5, seed=1):
        jac = kin.frame_jacobian(q, frame)
        numeric = np.zeros((6, 7))
        for i in range(7):
            dq = np.zeros(7)
            dq[i] = step
            p_plus, R_plus = kin.frame_pose(q + dq, frame)
            p_minus, R_minus = kin.frame_pose(q - dq, frame)
            numeric[:3, i] = (p_plus - p_minus) / (2 * step)
            numeric[3:, i] = pin.log3(R_plus @ R_minus.T) / (2 * step)  # world angular velocity
        np.testing.assert_allclose(jac, numeric, atol=1e-6)


def test_base_pose_moves_every_frame(kin: FR3Kinematics) -> None:
    rotation = pin.rpy.rpyToMatrix(0.1, -0.2, 0.7)
    translation = np.array([0.4, -0.3, 0.8])
    base = np.eye(4)
    base[:3, :3], base[:3, 3] = rotation, translation
    moved = FR3Kinematics(base_pose=base)
    quat = pin.Quaternion(rotation)
    as_pose = FR3Kinematics(base_pose=Pose(position=translation, quat_wxyz=np.array([quat.w, *quat.vec()])))
    q = _random_qs(1, seed=2)[0]
    p, R = kin.tcp_pose(q)
    for other in (moved, as_pose):
        p_w, R_w = other.tcp_pose(q)
        np.testing.assert_allclose(p_w, rotation @ p + translation, atol=1e-12)
        np.testing.assert_allclose(R_w, rotation @ R, atol=1e-12)
        jac = kin.tcp_jacobian(q)
        np.testing.assert_allclose(other.tcp_jacobian(q), np.vstack([rotation @ jac[:3], rotation @ jac[3:]]))


def test_pose_of_link_quaternion_matches_rotation(kin: FR3Kinematics) -> None:
    q = _random_qs(1, seed=4)[0]
    pose = kin.pose_of_link(q, "fr3_link6")
    position, rotation = kin.frame_pose(q, "fr3_link6")
    w, x, y, z = pose.quat_wxyz
    np.testing.assert_allclose(pin.Quaternion(w, x, y, z).toRotationMatrix(), rotation, atol=1e-12)
    np.testing.assert_allclose(pose.position, position)


def test_results_are_copies_and_cache_tracks_q(kin: FR3Kinematics) -> None:
    q1, q2 = _random_qs(2, seed=5)
    p1, _ = kin.tcp_pose(q1)
    p1_again = p1.copy()
    p2, _ = kin.tcp_pose(q2)
    np.testing.assert_array_equal(p1, p1_again)
    assert np.linalg.norm(p1 - p2) > 1e-6


def test_results_are_copies_after_the_cache_moves_on(kin: FR3Kinematics) -> None:
    """tcp_pose / tcp_jacobian / joint_frames return arrays the next q's pass does not overwrite."""
    q1, q2 = _random_qs(2, seed=6)
    first = (*kin.tcp_pose(q1), kin.tcp_jacobian(q1), *kin.joint_frames(q1))
    kept = [a.copy() for a in first]
    kin.tcp_pose(q2), kin.tcp_jacobian(q2), kin.joint_frames(q2)
    for array, copy in zip(first, kept, strict=True):
        np.testing.assert_array_equal(array, copy)


@pytest.mark.parametrize("moved", [False, True])
def test_joint_frames_equal_the_samples_own_pass(
    kin: FR3Kinematics, moved: bool, tmp_path_factory: pytest.TempPathFactory
) -> None:
    """joint_frames (the cached pass) gives SurfaceSampleSet.joint_frames' numbers bit for bit."""
    from services.filter.config import SurfaceSamplesConfig
    from services.filter.surface_samples import SurfaceSampleSet

    config = SurfaceSamplesConfig(
        epsilon_m=0.08, dense_radius_m=0.006, cache_dir=tmp_path_factory.getbasetemp()
    )

    base = np.eye(4)
    if moved:
        base[:3, :3], base[:3, 3] = pin.rpy.rpyToMatrix(0.2, 0.1, -0.6), [0.3, -0.2, 0.5]
    other = FR3Kinematics(base_pose=base) if moved else kin
    samples = SurfaceSampleSet.from_config(config, other)
    for q in _random_qs(3, seed=7):
        other.tcp_pose(q)  # the filter's order: the TCP first, then the samples' frames from the cache
        poses, spatial = other.joint_frames(q)
        ref_poses, ref_spatial = samples.joint_frames(q)
        np.testing.assert_array_equal(poses, ref_poses)
        np.testing.assert_array_equal(spatial, ref_spatial)
        assert poses.shape == (8, 4, 4) and spatial.shape == (6, 7)
        np.testing.assert_allclose(poses[0], base)


def test_unknown_frame_lists_known_frames(kin: FR3Kinematics) -> None:
    with pytest.raises(ConfigError, match=r"unknown frame 'nope'.*fr3_hand_tcp"):
        kin.frame_pose(fr3.Q_HOME, "nope")


def test_bad_base_pose_is_rejected() -> None:
    with pytest.raises(ConfigError, match="base_pose"):
        FR3Kinematics(base_pose=np.eye(3))
