"""Helpers of the perception tests: real sim frames as perception's types, and the sim's geometry."""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np
import pytest

from services.perception import DepthFrame, LidarFrame, LidarLayout, LiveMap
from services.sim import Simulation
from services.sim.ground_truth import depth_points_world
from services.sim.sensors import (
    DepthCamera,
    OffscreenGL,
    RangeNoiseConfig,
    noise_rng,
    noisy_depth,
    noisy_scan,
)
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


class SimSensors:
    """The scene's cameras (optionally at a reduced resolution) and LiDAR, with optional noise.

    Each call renders the sim's current state as perception's frames; the exact
    (noise-free) depth and ranges of the last call stay in `exact` (sensor -> world
    points of the returns), for `ground_truth.observed_cells`.

    Args:
        sim: the simulation.
        scale: camera resolution factor (0.5: half the width and height; the field of view is kept).
        camera_noise, lidar_noise: RangeNoiseConfig or None (exact).
    """

    def __init__(
        self,
        sim: Simulation,
        *,
        scale: float = 1.0,
        camera_noise: RangeNoiseConfig | None = None,
        lidar_noise: RangeNoiseConfig | None = None,
    ) -> None:
        self.sim = sim
        try:
            self._gl = OffscreenGL(sim.model, sim.config.gl_backends)
        except RuntimeError as exc:  # no OpenGL backend on this machine
            pytest.skip(str(exc))
        self._cameras = []
        for spec in sim.scene.cameras:
            small = dataclasses.replace(
                spec, width=round(spec.width * scale), height=round(spec.height * scale)
            )
            self._cameras.append(DepthCamera(sim.model, small, self._gl))
        self._camera_noise, self._lidar_noise = camera_noise, lidar_noise
        self._rngs = {
            name: noise_rng(noise, name)
            for name, noise in [*((c.spec.name, camera_noise) for c in self._cameras), ("lidar", lidar_noise)]
            if noise is not None
        }
        self.layout = lidar_layout(sim)
        self.exact: dict[str, np.ndarray] = {}

    def frames(self, stamp_s: float | None = None) -> list[DepthFrame | LidarFrame]:
        """Both cameras and the LiDAR at the sim's current state, stamped `stamp_s` (None: sim time)."""
        sim, out = self.sim, []
        for camera in self._cameras:
            f = camera.render(sim.data)
            self.exact[camera.spec.name] = depth_points_world(f.depth, f.K, f.world_T_camera)
            if self._camera_noise is not None:
                f = noisy_depth(f, self._camera_noise, self._rngs[camera.spec.name], camera.spec.max_range_m)
            out.append(
                DepthFrame(
                    sensor=f.camera,
                    stamp_s=f.time_s if stamp_s is None else stamp_s,
                    depth=f.depth,
                    K=f.K,
                    world_T_camera=f.world_T_camera,
                    max_range_m=camera.spec.max_range_m,
                )
            )
        scan, spec = sim.lidar_scan(), sim.scene.lidar
        assert spec is not None
        T = scan.world_T_sensor
        self.exact[scan.name] = scan.points.astype(float) @ T[:3, :3].T + T[:3, 3]
        if self._lidar_noise is not None:
            scan = noisy_scan(scan, self._lidar_noise, self._rngs["lidar"], spec.max_range_m)
        out.append(
            LidarFrame(
                sensor=scan.name,
                stamp_s=scan.time_s if stamp_s is None else stamp_s,
                ranges=scan.ranges,
                layout=self.layout,
                world_T_sensor=T,
                max_range_m=spec.max_range_m,
            )
        )
        return out

    def close(self) -> None:
        self._gl.close()


def integrate(live: LiveMap, frames: list[DepthFrame | LidarFrame]) -> None:
    """Integrate every frame; each must be accepted."""
    for frame in frames:
        report = live.integrate_depth(frame) if isinstance(frame, DepthFrame) else live.integrate_lidar(frame)
        assert report.accepted, report.detail
