"""Perception service node: depth, LiDAR, joint state, task and grasps in; the live occupancy map out."""

from __future__ import annotations

import logging

import numpy as np

from services.filter.surface_samples import SurfaceSampleSet
from services.perception.codec import (
    depth_from_msg,
    grasp_from_msg,
    joint_state_from_msg,
    lidar_from_msg,
    occupancy_msg,
)
from services.perception.live_map import REJECT_MALFORMED, FrameReport, LiveMap
from vlpsa.errors import DecodeError
from vlpsa.runtime import topics
from vlpsa.runtime.bus import Bus
from vlpsa.runtime.config import to_dict
from vlpsa.runtime.domain_codec import task_from_msg
from vlpsa.runtime.node import Node
from vlpsa.stack import StackConfig
from vlpsa.v1 import episode_pb2, filter_pb2, robot_pb2, sensors_pb2

log = logging.getLogger(__name__)


class PerceptionService:
    """Integrates every sensor frame into the live map and publishes it at publish_rate_hz.

    Joint states, gripper states, the task and grasp events are plain
    subscriptions, so in lockstep they are handled before the frames of the
    same step (the trigger handlers), and a frame finds the joint state of its
    own stamp. Counters (admin endpoint): frames/<sensor>, rejected/<sensor>/<reason>,
    kept/<sensor>, self/<sensor>, target/<sensor>, update_ms/<sensor> (last).
    """

    def __init__(self, stack: StackConfig, bus: Bus, samples: SurfaceSampleSet | None = None) -> None:
        cfg = stack.perception
        self.live = LiveMap(cfg.core, cfg.self_filter, cfg.targets, cfg.held_object, samples=samples)
        self.node = Node("perception", bus, robot=stack.robot, clock=stack.clock, config=to_dict(cfg))
        self.node.subscribe(topics.JOINT_STATE, self._on_joint_state)
        self.node.subscribe(topics.GRIPPER_STATE, self._on_gripper)
        self.node.subscribe(topics.TASK, self._on_task)
        self.node.subscribe(topics.GRASP_EVENT, self._on_grasp)
        self.node.subscribe(topics.depth_image("*"), self._on_depth, trigger=True)
        self.node.subscribe(topics.lidar_scan("*"), self._on_lidar, trigger=True)
        self.node.every(1.0 / cfg.publish_rate_hz, self._publish)
        self._dirty = False

    def _on_joint_state(self, msg: robot_pb2.JointState) -> None:
        self.live.add_joint_state(*joint_state_from_msg(msg))

    def _on_gripper(self, msg: robot_pb2.GripperState) -> None:
        self.live.set_gripper_width(float(msg.width_m))

    def _on_task(self, msg: episode_pb2.TaskSpec) -> None:
        self.live.set_task(task_from_msg(msg))

    def _on_grasp(self, msg: filter_pb2.GraspEvent) -> None:
        grasp = grasp_from_msg(msg)
        if not grasp.grasped:
            self.live.release()
            return
        points = grasp.points
        if grasp.in_world:  # into the hand frame at the event's stamp
            T = self.live.hand_pose(self.live.history.at(grasp.stamp_s))
            points = (points - T[:3, 3]) @ T[:3, :3]
        self.live.grasp(grasp.object_name, points, grasp.cover_radius_m)
        log.info("perception: holding %s (%d samples)", grasp.object_name, len(points))

    def _on_depth(self, msg: sensors_pb2.DepthImage) -> None:
        try:
            frame = depth_from_msg(msg, self.live.map.config.max_range_m)
        except DecodeError:
            self._malformed(msg.image.frame_id.removesuffix("_optical") or "camera")
            raise
        self._count(self.live.integrate_depth(frame))

    def _on_lidar(self, msg: sensors_pb2.LidarScan) -> None:
        try:
            frame = lidar_from_msg(msg, self.live.map.config.max_range_m)
        except DecodeError:
            self._malformed(msg.header.frame_id or "lidar")
            raise
        self._count(self.live.integrate_lidar(frame))

    def _malformed(self, sensor: str) -> None:
        self.live.count_rejected(sensor, REJECT_MALFORMED)
        self.node.counters[f"rejected/{sensor}/{REJECT_MALFORMED}"] += 1

    def _count(self, report: FrameReport) -> None:
        c, sensor = self.node.counters, report.sensor
        if not report.accepted or report.stats is None:
            c[f"rejected/{sensor}/{report.reason}"] += 1
            return
        self._dirty = True
        c[f"frames/{sensor}"] += 1
        c[f"kept/{sensor}"] += report.stats.kept
        c[f"self/{sensor}"] += report.stats.excluded_self
        c[f"target/{sensor}"] += report.stats.excluded_target
        c[f"update_ms/{sensor}"] = int(np.ceil(report.update_ms))

    def _publish(self) -> None:
        stamp = self.live.map.last_stamp_s
        if not self._dirty or stamp is None:
            return
        self._dirty = False
        self.node.publish(topics.OCCUPANCY, occupancy_msg(self.live, stamp))


def run(stack: StackConfig, bus: Bus) -> int:
    PerceptionService(stack, bus).node.run()
    return 0
