"""`vlpsa bench perception`: the occupancy update per sensor frame, next to the rate goals.

Scene: the sim's pick_place_clutter (seed 0) with the arm reaching into view,
ray-cast with MuJoCo (`mj_multiRay`, no OpenGL, deterministic): its two
cameras at --width x --height (default 640x480, the scene's poses and field
of view) and its LiDAR with --beams elevations x --azimuths (default
128 x 1024, the scene's elevation range). Scene geoms and the robot's
collision meshes are hit, so the robot is in every frame.

One update = both depth images and the sweep through `LiveMap` (joint-state
interpolation, the robot's surface samples at the stamp, per-sensor
self-filter, hits, forward-projection clearing, task targets kept free) into
the 1.5 m cube at 1.5 m / --grid cells (default 150^3, 1 cm). Reported: wall
time per sensor and per update (median, p90, min over --updates after
--warmup), and the process CPU time per update, which other processes on a
shared machine do not inflate.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vlpsa.errors import ConfigError

GOAL_HZ = {"cpu": 15.0, "cuda": 100.0}
# The arm reaches over the table into both cameras' and the LiDAR's view.
REACH = np.array([0.35, 0.6, 0.0, -1.9, 0.0, 2.5, 0.8])
GRID_EXTENT_M = 1.5


@dataclass(frozen=True)
class BenchScene:
    """The fixed frames of one update and what integrating them needs."""

    sim: Any
    depth: list[Any]
    lidar: Any


def _cast(
    model: Any, data: Any, origin: np.ndarray, directions: np.ndarray, max_range_m: float
) -> np.ndarray:
    """(N,) distance along each unit world direction (N, 3) to the first scene or robot geom, 0: none."""
    import mujoco

    from services.sim.scene import ROBOT_COLLISION_GROUP, SCENE_GEOM_GROUP

    n = len(directions)
    geom, dist = np.zeros(n, dtype=np.int32), np.zeros(n, dtype=np.float64)
    groups = np.zeros(6, dtype=np.uint8)
    groups[[SCENE_GEOM_GROUP, 1, ROBOT_COLLISION_GROUP]] = 1
    vec = np.ascontiguousarray(directions, dtype=np.float64).ravel()
    mujoco.mj_multiRay(
        model, data, origin.astype(np.float64), vec, groups, 1, -1, geom, dist, None, n, max_range_m
    )
    dist[(geom < 0) | (dist < 0.0) | (dist > max_range_m)] = 0.0
    return dist


def depth_frame(
    sim: Any, camera: Any, width: int, height: int, world_T_camera: np.ndarray | None = None
) -> Any:
    """A ray-cast depth image of a scene camera (CameraSpec) at width x height; its pose unless given."""
    from services.perception import DepthFrame
    from services.sim.sensors import MUJOCO_TO_OPTICAL, intrinsics, pose_matrix

    m, d = sim.model, sim.data
    if world_T_camera is None:
        cam = m.camera(camera.name).id
        world_T_camera = pose_matrix(
            d.cam_xpos[cam].copy(), d.cam_xmat[cam].reshape(3, 3) @ MUJOCO_TO_OPTICAL
        )
    K = intrinsics(width, height, camera.fovy_deg)
    v, u = np.mgrid[0:height, 0:width]
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(u.shape)], axis=-1).reshape(
        -1, 3
    )
    norm = np.linalg.norm(rays, axis=1)
    R = world_T_camera[:3, :3]
    dist = _cast(m, d, world_T_camera[:3, 3], (rays / norm[:, None]) @ R.T, camera.max_range_m)
    return DepthFrame(
        sensor=camera.name,
        stamp_s=0.0,
        depth=(dist / norm).reshape(height, width).astype(np.float32),
        K=K,
        world_T_camera=world_T_camera,
        max_range_m=camera.max_range_m,
    )


def lidar_frame(sim: Any, beams: int, azimuths: int) -> Any:
    """A ray-cast sweep of the scene's LiDAR with `beams` elevations (its range) x `azimuths`."""
    from services.perception import LidarFrame, LidarLayout
    from services.sim.sensors import pose_matrix

    spec = sim.scene.lidar
    layout = LidarLayout(
        n_elevation=beams,
        n_azimuth=azimuths,
        min_elevation_rad=math.radians(spec.elevation_min_deg),
        max_elevation_rad=math.radians(spec.elevation_max_deg),
    )
    m, d = sim.model, sim.data
    site = m.site(spec.name).id
    T = pose_matrix(d.site_xpos[site].copy(), d.site_xmat[site].reshape(3, 3).copy())
    dist = _cast(m, d, T[:3, 3], layout.directions.reshape(-1, 3) @ T[:3, :3].T, spec.max_range_m)
    return LidarFrame(
        sensor=spec.name,
        stamp_s=0.0,
        ranges=dist.reshape(layout.shape).astype(np.float32),
        layout=layout,
        world_T_sensor=T,
        max_range_m=spec.max_range_m,
    )


def bench_scene(width: int, height: int, beams: int, azimuths: int) -> BenchScene:
    """The benchmark's frames: the sim at seed 0, the arm at REACH (the caller closes `sim`)."""
    import mujoco

    from services.sim import SimConfig, Simulation
    from vlpsa import fr3

    sim = Simulation(SimConfig(seed=0))
    sim.reset(0)
    m, d = sim.model, sim.data
    for name, value in zip(fr3.JOINT_NAMES, REACH, strict=True):
        d.qpos[m.jnt_qposadr[m.joint(name).id]] = value
    mujoco.mj_forward(m, d)
    depth = [depth_frame(sim, cam, width, height) for cam in sim.scene.cameras]
    return BenchScene(sim=sim, depth=depth, lidar=lidar_frame(sim, beams, azimuths))


def _stats(times_ms: list[float]) -> dict[str, float]:
    arr = np.asarray(times_ms)
    median = float(np.median(arr))
    return {
        "median_ms": median,
        "p90_ms": float(np.percentile(arr, 90)),
        "min_ms": float(arr.min()),
        "hz": 1e3 / median if median > 0 else math.inf,
        "count": len(arr),
    }


def _live_map(args: argparse.Namespace, scene: BenchScene) -> tuple[Any, str]:
    """(the LiveMap, "culled" | "whole-grid": the update its backend runs)."""
    from services.perception import LiveMap, OccupancyConfig, OccupancyMap, TargetClearingConfig
    from services.perception.backends.warp_backend import WarpBackend

    resolution = GRID_EXTENT_M / args.grid
    config = OccupancyConfig(
        resolution_m=resolution, size_m=(GRID_EXTENT_M,) * 3, backend=args.backend, device=args.device
    )
    live = LiveMap(config, targets=TargetClearingConfig())
    update = "whole-grid"
    if args.backend == "warp":
        culling = {"auto": None, "culled": True, "whole-grid": False}[args.update]
        backend = WarpBackend(config, culling=culling, cpu_threads=args.cpu_threads)
        live.map = OccupancyMap(config, backend=backend)
        update = "culled" if backend.culling else "whole-grid"
    live.set_task(scene.sim.task)
    live.set_gripper_width(scene.sim.gripper_width_m)
    return live, update


def run_bench(args: argparse.Namespace, scene: BenchScene) -> dict[str, Any]:
    """Times `args.updates` updates after `args.warmup`; the report's dict (see `main`)."""
    live, update = _live_map(args, scene)
    frames = [*scene.depth, scene.lidar]
    names = [f.sensor for f in frames]
    wall: dict[str, list[float]] = {name: [] for name in names}
    totals, cpu = [], []
    counts: dict[str, Any] = {}
    for k in range(args.warmup + args.updates):
        t = 0.05 * k
        stamped = [dataclasses.replace(f, stamp_s=t) for f in frames]  # fresh frames, as from the bus
        live.add_joint_state(t, REACH)
        cpu0, start = time.process_time(), time.perf_counter()
        for frame, name in zip(stamped, names, strict=True):
            begin = time.perf_counter()
            report = live.integrate_depth(frame) if frame in stamped[:-1] else live.integrate_lidar(frame)
            if k >= args.warmup:
                wall[name].append(1e3 * (time.perf_counter() - begin))
            if not report.accepted:
                raise RuntimeError(f"bench perception: {name} rejected: {report.detail}")
            counts[name] = dataclasses.asdict(report.stats)
        if k >= args.warmup:
            totals.append(1e3 * (time.perf_counter() - start))
            cpu.append(1e3 * (time.process_time() - cpu0))
    return {
        "sensors": {name: _stats(wall[name]) for name in names},
        "total": _stats(totals),
        "cpu_time": _stats(cpu),
        "counts": counts,
        "samples": int(live.samples.count),
        "update": update,
        "grid_shape": list(live.map.shape),
    }


def _check_device(device: str) -> None:
    if device not in GOAL_HZ:
        raise ConfigError(f"bench perception --device: unknown {device!r}; known: cpu, cuda")
    if device == "cuda":
        import warp as wp

        wp.config.quiet = True
        wp.init()
        if wp.get_cuda_device_count() == 0:
            raise ConfigError("bench perception --device cuda: Warp finds no CUDA device on this machine")


def _check_sizes(args: argparse.Namespace) -> None:
    for name in ("width", "height", "beams", "azimuths", "grid", "updates"):
        if getattr(args, name) < 1:
            raise ConfigError(f"bench perception --{name} must be >= 1, got {getattr(args, name)}")
    if args.warmup < 0:
        raise ConfigError(f"bench perception --warmup must be >= 0, got {args.warmup}")
    if args.cpu_threads not in (1, 2):
        raise ConfigError(f"bench perception --cpu-threads must be 1 or 2, got {args.cpu_threads}")
    if args.update not in ("auto", "culled", "whole-grid"):
        raise ConfigError(
            f"bench perception --update: unknown {args.update!r}; known: auto, culled, whole-grid"
        )
    if args.backend not in ("warp", "numpy") or (args.backend == "numpy" and args.device != "cpu"):
        raise ConfigError(
            f"bench perception --backend {args.backend!r} on --device {args.device!r} is not known"
        )


def _print_report(report: dict[str, Any]) -> None:
    goal = report["goal_hz"]
    print(
        f"vlpsa bench perception: {report['device']} ({report['variant']}), grid {report['grid']}, "
        f"{report['frames']}, {report['samples']} robot samples, {report['updates']} updates after "
        f"{report['warmup']} warm-up"
    )
    header = f"{'':<14} {'median ms':>10} {'p90 ms':>9} {'min ms':>9} {'Hz':>8}"
    print(header)
    print("-" * len(header))
    rows = [*report["sensors"].items(), ("update (all 3)", report["total"]), ("cpu time", report["cpu_time"])]
    for name, row in rows:
        hz = f"{row['hz']:>8.1f}" if name != "cpu time" else "  (process CPU time, all threads)"
        print(f"{name:<14} {row['median_ms']:>10.1f} {row['p90_ms']:>9.1f} {row['min_ms']:>9.1f} {hz}")
    verdict = "meets" if report["total"]["hz"] >= goal else "misses"
    print(
        f"goal: >= {goal:g} Hz per update on {report['device_kind']} (GPU >= {GOAL_HZ['cuda']:g} Hz, "
        f"this CPU >= {GOAL_HZ['cpu']:g} Hz): median {report['total']['hz']:.1f} Hz {verdict} it; "
        f"load average before the run {report['load_average'][0]:.2f}"
    )


def main(args: argparse.Namespace) -> int:
    _check_device(args.device)
    _check_sizes(args)
    load = os.getloadavg() if hasattr(os, "getloadavg") else (math.nan,) * 3
    scene = bench_scene(args.width, args.height, args.beams, args.azimuths)
    try:
        result = run_bench(args, scene)
    finally:
        scene.sim.close()
    device = args.device
    if device == "cuda":
        import warp as wp

        device = f"cuda ({wp.get_device('cuda').name})"
    variant = args.backend
    if args.backend == "warp":
        variant += f", {result['update']} update"
        if result["update"] == "culled" and args.device == "cpu":
            variant += f", {args.cpu_threads} thread{'s' if args.cpu_threads > 1 else ''}"
    n = result["grid_shape"]
    report = {
        "device": device,
        "device_kind": args.device,
        "variant": variant,
        "cpu": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
        "load_average": list(load),
        "grid": f"{n[0]}x{n[1]}x{n[2]} at {100 * GRID_EXTENT_M / args.grid:.2f} cm",
        "frames": f"2 x {args.width}x{args.height} depth + {args.beams}x{args.azimuths} LiDAR",
        "updates": args.updates,
        "warmup": args.warmup,
        "goal_hz": GOAL_HZ[args.device],
        **result,
    }
    report["meets_goal"] = bool(report["total"]["hz"] >= report["goal_hz"])
    _print_report(report)
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2))
        print(f"wrote {args.json}")
    return 0


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Adds `perception` to a `bench` subcommand group."""
    p = subparsers.add_parser("perception", help="occupancy update time per depth image and LiDAR sweep")
    p.add_argument("--device", default="cpu", help="cpu | cuda")
    p.add_argument("--json", default=None, help="write the results as JSON to this file")
    p.add_argument("--width", type=int, default=640, help="depth image width (px)")
    p.add_argument("--height", type=int, default=480, help="depth image height (px)")
    p.add_argument("--beams", type=int, default=128, help="LiDAR elevations")
    p.add_argument("--azimuths", type=int, default=1024, help="LiDAR azimuths per sweep")
    p.add_argument("--grid", type=int, default=150, help=f"cells per axis of the {GRID_EXTENT_M} m cube")
    p.add_argument("--updates", type=int, default=20, help="timed updates (2 depth images + 1 sweep each)")
    p.add_argument("--warmup", type=int, default=3, help="untimed updates first (kernel loading)")
    p.add_argument("--backend", default="warp", help="warp | numpy (the reference, CPU only)")
    p.add_argument("--cpu-threads", type=int, default=2, help="threads of the culled CPU update (1 or 2)")
    p.add_argument(
        "--update",
        default="auto",
        help="culled | whole-grid | auto (the backend's choice: culled on the CPU, whole-grid on a GPU)",
    )
    p.set_defaults(func=main)
    return p
