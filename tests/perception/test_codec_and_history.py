"""Perception's decoders (clear errors for bad messages), joint-state interpolation, target masks, configs."""

from __future__ import annotations

import numpy as np
import pytest

from services.perception import HeldObjectConfig, OccupancyConfig, SelfFilterConfig, TargetClearingConfig
from services.perception.codec import depth_from_msg, grasp_from_msg, joint_state_from_msg, lidar_from_msg
from services.perception.joint_history import JointStateHistory, StaleStampError
from services.perception.targets import TargetBox, keep_free_mask
from vlpsa import fr3
from vlpsa.errors import ConfigError, DecodeError
from vlpsa.v1 import filter_pb2, robot_pb2, sensors_pb2


def _depth_msg(w: int = 4, h: int = 3) -> sensors_pb2.DepthImage:
    msg = sensors_pb2.DepthImage(max_range_m=2.0)
    msg.image.frame_id, msg.image.width, msg.image.height = "cam_optical", w, h
    msg.image.encoding, msg.image.step = "32FC1", 4 * w
    msg.image.data = np.ones((h, w), dtype=np.float32).tobytes()
    msg.calibration.K.extend([10.0, 0.0, 1.5, 0.0, 10.0, 1.0, 0.0, 0.0, 1.0])
    msg.camera_pose.orientation.w = 1.0
    return msg


def test_depth_and_lidar_decoders_name_what_is_wrong() -> None:
    frame = depth_from_msg(_depth_msg(), default_max_range_m=3.0)
    assert frame.sensor == "cam" and frame.shape == (3, 4) and frame.max_range_m == 2.0
    bad = _depth_msg()
    bad.image.encoding = "16UC1"
    with pytest.raises(DecodeError, match="encoding '16UC1'"):
        depth_from_msg(bad, 3.0)
    bad = _depth_msg()
    bad.image.data = bad.image.data[:-4]
    with pytest.raises(DecodeError, match="44 bytes for 4x3"):
        depth_from_msg(bad, 3.0)
    bad = _depth_msg()
    bad.calibration.K[0] = -10.0
    with pytest.raises(DecodeError, match=r"DepthFrame\.K"):
        depth_from_msg(bad, 3.0)
    bad = _depth_msg()
    bad.camera_pose.orientation.w = 3.0
    with pytest.raises(DecodeError, match="not unit"):
        depth_from_msg(bad, 3.0)
    scan = sensors_pb2.LidarScan(n_azimuth=4, n_elevation=2, min_elevation_rad=-0.1, max_elevation_rad=0.1)
    scan.cloud.pose.orientation.w = 1.0
    scan.ranges.extend([1.0] * 8)
    assert lidar_from_msg(scan, 4.0).ranges.shape == (2, 4)
    del scan.ranges[-1]
    with pytest.raises(DecodeError, match="7 ranges for 2 x 4 beams"):
        lidar_from_msg(scan, 4.0)
    scan.ranges.append(1.0)
    scan.min_elevation_rad = 0.2
    with pytest.raises(DecodeError, match="min_elevation_rad <= max_elevation_rad"):
        lidar_from_msg(scan, 4.0)


def test_joint_state_and_grasp_decoders() -> None:
    msg = robot_pb2.JointState(name=fr3.JOINT_NAMES, position=list(fr3.Q_HOME))
    msg.header.stamp.seconds = 2
    t, q = joint_state_from_msg(msg)
    assert t == 2.0 and np.array_equal(q, fr3.Q_HOME)
    with pytest.raises(DecodeError, match="6 positions"):
        joint_state_from_msg(robot_pb2.JointState(position=[0.0] * 6))
    with pytest.raises(DecodeError, match="joints"):
        joint_state_from_msg(robot_pb2.JointState(name=["a"] * 7, position=[0.0] * 7))
    grasp = filter_pb2.GraspEvent(grasped=True, object_name="cube")
    grasp.samples.header.frame_id = "fr3_hand"
    grasp.samples.points.extend([0.0, 0.0, 0.1, 0.01, 0.0, 0.1])
    decoded = grasp_from_msg(grasp)
    assert decoded.points.shape == (2, 3) and not decoded.in_world
    grasp.samples.header.frame_id = "camera"
    with pytest.raises(DecodeError, match="frame 'camera'"):
        grasp_from_msg(grasp)
    grasp.samples.header.frame_id = "world"
    grasp.samples.points.append(1.0)
    with pytest.raises(DecodeError, match="7 sample values"):
        grasp_from_msg(grasp)
    assert not grasp_from_msg(filter_pb2.GraspEvent(grasped=False)).grasped


def test_joint_history_interpolates_and_refuses_stamps_it_cannot_answer() -> None:
    history = JointStateHistory(horizon_s=1.0, max_extrapolation_s=0.05)
    with pytest.raises(StaleStampError, match="no joint state yet"):
        history.at(0.0)
    for k in range(3000):  # 3 s at 1 kHz, a ramp on joint 0
        history.add(0.001 * k, np.full(7, 0.001 * k))
    assert len(history) <= 1258  # trimmed to the horizon (in batches of 256)
    np.testing.assert_allclose(history.at(2.5004), np.full(7, 2.5004), atol=1e-12)
    np.testing.assert_allclose(history.at(3.02), np.full(7, 2.999))  # held, within 50 ms
    with pytest.raises(StaleStampError, match="older than the joint history"):
        history.at(1.9)
    with pytest.raises(StaleStampError, match="after the newest"):
        history.at(3.1)
    with pytest.raises(ValueError, match="shape"):
        history.add(4.0, np.zeros(6))


def test_keep_free_cells_of_touching_and_centre_inside_boxes() -> None:
    config = OccupancyConfig(min_corner_m=(0.0, 0.0, 0.0), size_m=(0.1, 0.1, 0.1), resolution_m=0.01)
    box = TargetBox(name="b", centre=np.full(3, 0.05), rotation=np.eye(3), half_extents=np.full(3, 0.012))
    touching = keep_free_mask([box], config)
    assert np.count_nonzero(touching) == 4**3  # cells 3..6 touch [0.038, 0.062]
    inside = keep_free_mask([TargetBox(**{**box.__dict__, "touching": False})], config)
    assert np.count_nonzero(inside) == 2**3  # centres 0.045, 0.055
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    turned = TargetBox(**{**box.__dict__, "rotation": np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])})
    mask = keep_free_mask([turned], config)
    inside_points = np.random.default_rng(0).uniform(-1.0, 1.0, (20000, 3)) * box.half_extents
    cells = np.floor((inside_points @ turned.rotation.T + box.centre) / 0.01).astype(int)
    assert np.all(mask[tuple(cells.T)])  # every cell holding part of the turned box is free
    assert np.count_nonzero(mask) < 2 * len(np.unique(cells, axis=0))  # and not many more


def test_config_validation_names_the_field() -> None:
    with pytest.raises(ConfigError, match=r"SelfFilterConfig\.motion_margin_m"):
        SelfFilterConfig(motion_margin_m=-0.01)
    with pytest.raises(ConfigError, match=r"SelfFilterConfig\.epsilon_e_m"):
        SelfFilterConfig(epsilon_e_m=0.0)
    with pytest.raises(ConfigError, match=r"TargetClearingConfig\.pick_margin_m"):
        TargetClearingConfig(pick_margin_m=float("nan"))
    with pytest.raises(ConfigError, match=r"HeldObjectConfig\.min_free_observations"):
        HeldObjectConfig(min_free_observations=0)
    with pytest.raises(ConfigError, match=r"OccupancyConfig\.device: unknown 'tpu'"):
        OccupancyConfig(device="tpu")
