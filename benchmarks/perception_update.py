"""Prints perception's update time: ms per depth image and per LiDAR sweep, per grid and backend.

The frames are the sim's (pick_place_clutter, both 320x240 cameras and the
16 x 360 LiDAR) with the arm reaching into view, integrated by LiveMap with
self-filtering on (the default robot sample set, about 1400 samples) and the
task's targets kept free: the whole per-frame update of the node (joint-state
interpolation, samples, exclusion, hits, forward-projection clearing). The
warp backend runs its default update (culled on the CPU). For the paper-sized
sensors (2 x 640x480 + 128-beam LiDAR, 150^3) and the rate goals, see
`vlpsa bench perception`.

Grids: "deploy" is deploy/sim.yaml's perception grid (the default extent at
4 cm: 38^3 cells), "2 cm" the same extent at 2 cm (75^3), "paper" the default
1.5 m cube at 1 cm (150^3 cells).

Usage: python benchmarks/perception_update.py [--backends numpy,warp] [--device cpu|cuda] [--repeats N]
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import mujoco
import numpy as np

from services.perception import (
    DepthFrame,
    LidarFrame,
    LidarLayout,
    LiveMap,
    OccupancyConfig,
    TargetClearingConfig,
)
from services.sim.config import SimConfig
from services.sim.simulation import Simulation
from vlpsa import fr3

GRIDS = {
    "deploy (4 cm)": OccupancyConfig(resolution_m=0.04),
    "2 cm": OccupancyConfig(resolution_m=0.02),
    "paper (1 cm)": OccupancyConfig(),
}
REACH = np.array([0.35, 0.6, 0.0, -1.9, 0.0, 2.5, 0.8])


def sim_frames(sim: Simulation) -> tuple[list[DepthFrame], LidarFrame]:
    m, d = sim.model, sim.data
    for name, value in zip(fr3.JOINT_NAMES, REACH, strict=True):
        d.qpos[m.jnt_qposadr[m.joint(name).id]] = value
    mujoco.mj_forward(m, d)
    cameras = []
    for cam in sim.scene.cameras:
        f = sim.render_depth(cam.name)
        cameras.append(
            DepthFrame(
                sensor=cam.name,
                stamp_s=0.0,
                depth=f.depth,
                K=f.K,
                world_T_camera=f.world_T_camera,
                max_range_m=cam.max_range_m,
            )
        )
    spec = sim.scene.lidar
    assert spec is not None
    scan = sim.lidar_scan()
    layout = LidarLayout(
        n_elevation=spec.n_elevation,
        n_azimuth=spec.n_azimuth,
        min_elevation_rad=np.radians(spec.elevation_min_deg),
        max_elevation_rad=np.radians(spec.elevation_max_deg),
    )
    lidar = LidarFrame(
        sensor=spec.name,
        stamp_s=0.0,
        ranges=scan.ranges,
        layout=layout,
        world_T_sensor=scan.world_T_sensor,
        max_range_m=spec.max_range_m,
    )
    return cameras, lidar


def time_grid(
    config: OccupancyConfig, cameras: list[DepthFrame], lidar: LidarFrame, sim: Simulation, repeats: int
) -> tuple[float, float]:
    """Median ms per depth image and per LiDAR sweep (after one warm-up round)."""
    live = LiveMap(config, targets=TargetClearingConfig())
    live.set_task(sim.task)
    live.set_gripper_width(sim.gripper_width_m)
    depth_ms, lidar_ms = [], []
    for k in range(repeats + 1):
        t = 0.1 * k
        live.add_joint_state(t, REACH)
        for frame in cameras:
            report = live.integrate_depth(dataclasses.replace(frame, stamp_s=t))
            if k:
                depth_ms.append(report.update_ms)
        report = live.integrate_lidar(dataclasses.replace(lidar, stamp_s=t))
        if k:
            lidar_ms.append(report.update_ms)
    return float(np.median(depth_ms)), float(np.median(lidar_ms))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--backends", default="numpy,warp")
    parser.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    sim = Simulation(SimConfig())
    sim.reset(0)
    cameras, lidar = sim_frames(sim)
    h, w = cameras[0].shape
    print(f"frames: {len(cameras)} x {w}x{h} depth, LiDAR {lidar.layout.shape}")
    for name, grid in GRIDS.items():
        for backend in args.backends.split(","):
            device = args.device if backend == "warp" else "cpu"
            config = dataclasses.replace(grid, backend=backend, device=device)
            repeats = (
                args.repeats if backend == "warp" or grid.resolution_m > 0.02 else max(1, args.repeats // 2)
            )
            start = time.perf_counter()
            depth_ms, lidar_ms = time_grid(config, cameras, lidar, sim, repeats)
            total = time.perf_counter() - start
            print(
                f"{name:14s} {config.shape} {backend:5s} {device:4s}: {depth_ms:7.1f} ms per depth image, "
                f"{lidar_ms:7.1f} ms per LiDAR sweep  ({total:.1f} s incl. set-up)"
            )
    sim.close()


if __name__ == "__main__":
    main()
