"""Helpers of the perception tests: real sim frames as perception's types, and the sim's geometry."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from services.perception import DepthFrame, LidarFrame, LidarLayout
from services.sim import Simulation
from services.sim.simulation import BodyState
from vlpsa import fr3


def set_arm(sim: Simulation, q: np.ndarray) -> None:
    """Put the arm at q (7,) rad and update the kinematics (no physics step)."""
    m, d = sim.model, sim.data
    for name, value in zip(fr3.JOINT_NAMES, q, strict=True):
        d.qpos[m.jnt_qposadr[m.joint(name).id]] = value
    mujoco.mj_forward(m, d)


def depth_frame(sim: Simulation, camera: str) -> DepthFrame:
    try:
        f = sim.render_depth(camera)
    except RuntimeError as exc:  # no OpenGL backend on this machine
        pytest.skip(str(exc))
    spec = next(c for c in sim.scene.cameras if c.name == camera)
    return DepthFrame(
        sensor=camera,
        stamp_s=f.time_s,
        depth=f.depth,
        K=f.K,
        world_T_camera=f.world_T_camera,
        max_range_m=spec.max_range_m,
    )


def lidar_layout(sim: Simulation) -> LidarLayout:
    spec = sim.scene.lidar
    assert spec is not None
    return LidarLayout(
        n_elevation=spec.n_elevation,
        n_azimuth=spec.n_azimuth,
        min_elevation_rad=math.radians(spec.elevation_min_deg),
        max_elevation_rad=math.radians(spec.elevation_max_deg),
    )


def lidar_frame(sim: Simulation) -> LidarFrame:
    scan = sim.lidar_scan()
    spec = sim.scene.lidar
    assert spec is not None
    return LidarFrame(
        sensor=scan.name,
        stamp_s=scan.time_s,
        ranges=scan.ranges,
        layout=lidar_layout(sim),
        world_T_sensor=scan.world_T_sensor,
        max_range_m=spec.max_range_m,
    )


def all_frames(sim: Simulation) -> list[DepthFrame | LidarFrame]:
    """Both cameras and the LiDAR at the sim's current state."""
    return [*(depth_frame(sim, c) for c in sim.camera_names), lidar_frame(sim)]


def _rotation(quat_wxyz: np.ndarray) -> np.ndarray:
    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, np.asarray(quat_wxyz, dtype=float))
    return R.reshape(3, 3)


def signed_distance(body: BodyState, points: np.ndarray) -> np.ndarray:
    """(P,) m, signed distance of world points (P, 3) to one scene geom (< 0 inside)."""
    p = (np.asarray(points, dtype=float) - body.position) @ _rotation(body.quat_wxyz)
    s = body.size
    if body.kind == "box":
        q = np.abs(p) - s[:3]
        return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)
    if body.kind == "sphere":
        return np.linalg.norm(p, axis=1) - s[0]
    if body.kind == "capsule":
        axis = np.zeros_like(p)
        axis[:, 2] = np.clip(p[:, 2], -s[1], s[1])
        return np.linalg.norm(p - axis, axis=1) - s[0]
    d = np.stack([np.hypot(p[:, 0], p[:, 1]) - s[0], np.abs(p[:, 2]) - s[1]], axis=1)  # cylinder
    return np.linalg.norm(np.maximum(d, 0.0), axis=1) + np.minimum(d.max(axis=1), 0.0)
