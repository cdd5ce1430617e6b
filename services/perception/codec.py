"""Protobuf <-> the perception core's types: sensor frames, joint state, grasps, the published map.

Decoders validate sizes and values and raise DecodeError naming what is wrong.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.perception.live_map import LiveMap
from services.perception.sensor_frames import DepthFrame, LidarFrame, LidarLayout
from vlpsa import fr3
from vlpsa.errors import DecodeError
from vlpsa.kinematics import HAND_FRAME
from vlpsa.runtime.codec import stamp_to_s
from vlpsa.runtime.domain_codec import grid_to_msg, pose_matrix_from_msg
from vlpsa.v1 import field_pb2, filter_pb2, robot_pb2, sensors_pb2

MAX_PIXELS = 4096 * 4096
MAX_BEAMS = 2_000_000
HAND_FRAMES = ("", "hand", HAND_FRAME)


def _camera_name(msg: sensors_pb2.DepthImage) -> str:
    frame = msg.image.frame_id or msg.calibration.frame_id or "camera"
    return frame.removesuffix("_optical")


def depth_from_msg(msg: sensors_pb2.DepthImage, default_max_range_m: float) -> DepthFrame:
    """A DepthFrame (sensor = the image's frame id without "_optical"); DecodeError when malformed."""
    img = msg.image
    if img.encoding != "32FC1":
        raise DecodeError(f"depth image: encoding {img.encoding!r}, expected '32FC1'")
    w, h = img.width, img.height
    if w == 0 or h == 0 or w * h > MAX_PIXELS or img.step != 4 * w or len(img.data) != 4 * w * h:
        raise DecodeError(f"depth image: {len(img.data)} bytes for {w}x{h} (step {img.step})")
    if len(msg.calibration.K) != 9:
        raise DecodeError(f"depth image: intrinsics K must have 9 values, got {len(msg.calibration.K)}")
    depth = np.frombuffer(img.data, dtype=np.float32).reshape(h, w)
    try:
        return DepthFrame(
            sensor=_camera_name(msg),
            stamp_s=stamp_to_s(msg.header.stamp),
            depth=depth,
            K=np.asarray(msg.calibration.K, dtype=float).reshape(3, 3),
            world_T_camera=pose_matrix_from_msg(msg.camera_pose),
            max_range_m=msg.max_range_m or default_max_range_m,
        )
    except ValueError as err:
        raise DecodeError(f"depth image: {err}") from err


def lidar_from_msg(msg: sensors_pb2.LidarScan, default_max_range_m: float) -> LidarFrame:
    """A LidarFrame from the range image and beam layout (the cloud's points are not needed)."""
    n_el, n_az = msg.n_elevation, msg.n_azimuth
    if n_el == 0 or n_az == 0 or n_el * n_az > MAX_BEAMS:
        raise DecodeError(f"lidar: bad beam layout {n_el} x {n_az}")
    if len(msg.ranges) != n_el * n_az:
        raise DecodeError(f"lidar: {len(msg.ranges)} ranges for {n_el} x {n_az} beams")
    try:
        layout = LidarLayout(
            n_elevation=n_el,
            n_azimuth=n_az,
            min_elevation_rad=msg.min_elevation_rad,
            max_elevation_rad=msg.max_elevation_rad,
        )
        return LidarFrame(
            sensor=msg.header.frame_id or "lidar",
            stamp_s=stamp_to_s(msg.header.stamp),
            ranges=np.asarray(msg.ranges, dtype=np.float32).reshape(n_el, n_az),
            layout=layout,
            world_T_sensor=pose_matrix_from_msg(msg.cloud.pose),
            max_range_m=msg.max_range_m or default_max_range_m,
        )
    except ValueError as err:
        raise DecodeError(f"lidar: {err}") from err


def joint_state_from_msg(msg: robot_pb2.JointState) -> tuple[float, np.ndarray]:
    """(stamp s, q (7,) rad); DecodeError unless 7 finite positions in fr3.JOINT_NAMES order."""
    if len(msg.position) != fr3.N_JOINTS:
        raise DecodeError(f"joint state: {len(msg.position)} positions, expected {fr3.N_JOINTS}")
    if msg.name and tuple(msg.name) != fr3.JOINT_NAMES:
        raise DecodeError(f"joint state: joints {list(msg.name)}, expected {list(fr3.JOINT_NAMES)}")
    q = np.asarray(msg.position, dtype=float)
    if not np.all(np.isfinite(q)):
        raise DecodeError("joint state: non-finite position")
    return stamp_to_s(msg.header.stamp), q


@dataclass(frozen=True, kw_only=True)
class Grasp:
    """A decoded grasp event: on grasp, samples (M, 3) m in the hand frame or in world."""

    stamp_s: float
    grasped: bool
    object_name: str
    points: np.ndarray
    in_world: bool
    cover_radius_m: float


def grasp_from_msg(msg: filter_pb2.GraspEvent) -> Grasp:
    """A Grasp; the samples' frame is the hand ("fr3_hand", "hand" or unset) or "world"."""
    stamp = stamp_to_s(msg.header.stamp)
    if not msg.grasped:
        return Grasp(
            stamp_s=stamp,
            grasped=False,
            object_name=msg.object_name,
            points=np.zeros((0, 3)),
            in_world=False,
            cover_radius_m=0.0,
        )
    samples = msg.samples
    frame = samples.header.frame_id
    if frame not in (*HAND_FRAMES, "world"):
        raise DecodeError(f"grasp event: samples in frame {frame!r}, expected {HAND_FRAME!r} or 'world'")
    values = np.asarray(samples.points, dtype=float)
    if values.size == 0 or values.size % 3 or not np.all(np.isfinite(values)):
        raise DecodeError(f"grasp event: {values.size} sample values, expected a non-empty finite [n][3]")
    radius = float(samples.cover_radius_m)
    if not (math.isfinite(radius) and radius >= 0.0):
        raise DecodeError(f"grasp event: cover_radius_m must be finite and >= 0, got {radius!r}")
    return Grasp(
        stamp_s=stamp,
        grasped=True,
        object_name=msg.object_name or "held_object",
        points=values.reshape(-1, 3),
        in_world=frame == "world",
        cover_radius_m=radius,
    )


def occupancy_msg(live: LiveMap, stamp_s: float) -> field_pb2.OccupancyGrid:
    """The map (uint8 probabilities), the held-object volume and every sensor's totals."""
    grid = live.map
    msg = field_pb2.OccupancyGrid(occupied_threshold=grid.config.occupied_probability)
    msg.header.frame_id = "world"
    msg.data = grid_to_msg(grid.as_grid_level(), stamp_s, msg.grid)
    held = msg.held_object
    held.header.frame_id = HAND_FRAME
    held.body = fr3.HAND_BODY
    if live.held is not None:
        held.points.extend(live.held.boundary_points_hand().ravel().tolist())
        held.cover_radius_m = live.held.cover_radius_m
    for sensor, totals in sorted(live.totals.items()):
        msg.sensors.add(
            sensor=sensor,
            frames=totals.frames,
            rejected_frames=totals.rejected_frames,
            hits_kept=totals.kept,
            hits_self=totals.excluded_self,
            hits_target=totals.excluded_target,
            dropped=totals.dropped,
            outside=totals.outside,
            cleared_voxels=totals.cleared_voxels,
            last_update_ms=totals.last_update_ms,
            mean_update_ms=totals.mean_update_ms,
            last_stamp_s=totals.last_stamp_s or 0.0,
        )
    return msg
