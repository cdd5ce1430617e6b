"""The perception update of `vlpsa bench perception` without the sim there: frames saved, then replayed.

`vlpsa bench perception` renders its frames with MuJoCo and computes the
robot's samples with pinocchio. A GPU box may have neither, so this script
splits the work:

    python benchmarks/perception_device.py save .cache/perception_scene.pkl   # here: frames + exclusions
    python benchmarks/perception_device.py run .cache/perception_scene.pkl --device cuda   # there

`save` builds the bench's scene (two 640x480 depth images + a 128x1024 LiDAR
sweep, the arm in view) and, for each frame, the exclusion `LiveMap` would
pass (the 1385 robot samples at the arm's pose, r_E, the camera range
margin) and the task's kept-free cells. `run` times what `LiveMap` then
does, `OccupancyMap.integrate_depth / integrate_lidar` with those
exclusions, on the chosen device: median and p90 per sensor and per update.
The samples' transform (numpy, about 0.1 ms for 1385 points) is not in it.
"""

from __future__ import annotations

import argparse
import cProfile
import dataclasses
import importlib
import pickle
import sys
import time
import types
from pathlib import Path
from typing import Any

import numpy as np


def _save(path: Path, width: int, height: int, beams: int, azimuths: int) -> None:
    from services.perception.backends.base import Exclusion
    from services.perception.config import OccupancyConfig, TargetClearingConfig
    from services.perception.live_map import LiveMap
    from vlpsa.bench_perception import GRID_EXTENT_M, REACH, bench_scene

    scene = bench_scene(width, height, beams, azimuths)
    try:
        config = OccupancyConfig(resolution_m=GRID_EXTENT_M / 150, size_m=(GRID_EXTENT_M,) * 3)
        live = LiveMap(config, targets=TargetClearingConfig())
        live.set_task(scene.sim.task)
        live.set_gripper_width(scene.sim.gripper_width_m)
        r_e = live.exclusion_radius_m
        exclusion = Exclusion(
            samples_world=live.samples.points_world(REACH),
            radius_m=r_e,
            range_semi_axis_m=r_e + live.self_filter.camera_range_margin_m,
        )
        state = {
            "config": config,
            "depth": scene.depth,
            "lidar": scene.lidar,
            "exclusion": exclusion,
            "keep_free": live.map.keep_free.copy(),
        }
    finally:
        scene.sim.close()
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(pickle.dumps(state))
    print(
        f"wrote {path}: {len(state['depth'])} depth frames, 1 sweep, "
        f"{exclusion.samples_world.shape[0]} samples"
    )


def _import_without_pinocchio() -> None:
    """services.perception imports the filter's sample set (pinocchio) at load; the replay never calls it."""
    try:
        importlib.import_module("pinocchio")
    except ImportError:
        sys.modules["pinocchio"] = types.ModuleType("pinocchio")  # only its name is needed to import


def _backend(config: Any, variant: str) -> Any:
    """The Warp backend of a variant: "" (the device's default) or e.g. "images=host,culling=off,tps=1"."""
    from services.perception.backends.warp_backend import WarpBackend

    options: dict[str, Any] = {}
    for item in filter(None, variant.split(",")):
        key, _, value = item.partition("=")
        if key == "images":
            options["device_images"] = value == "device"
        elif key == "culling":
            options["culling"] = value == "on"
        elif key == "tps":
            options["threads_per_sample"] = int(value)
        else:
            raise SystemExit(f"variant {variant!r}: unknown option {key!r} (images=, culling=, tps=)")
    return WarpBackend(config, **options)


def _integrate_all(grid: Any, frames: list[Any], exclusion: Any, k: int) -> None:
    for n, frame in enumerate(frames):
        frame = dataclasses.replace(frame, stamp_s=0.05 * k)
        if n < len(frames) - 1:
            grid.integrate_depth(frame, exclusion)
        else:
            grid.integrate_lidar(frame, exclusion)


def _kernel_times(grid: Any, frames: list[Any], exclusion: Any, k: int) -> None:
    """One update under Warp's CUDA activity timer: time per kernel and copy."""
    import warp as wp

    wp.timing_begin(cuda_filter=wp.TIMING_ALL)
    _integrate_all(grid, frames, exclusion, k)
    results = wp.timing_end()
    table: dict[str, list[float]] = {}
    for r in results:
        table.setdefault(r.name or "?", []).append(r.elapsed)
    total = sum(sum(v) for v in table.values())
    print(f"  device activity of one update: {total:.3f} ms")
    for name, times in sorted(table.items(), key=lambda kv: -sum(kv[1]))[:14]:
        print(f"    {name[:48]:<48} {len(times):3d} x  {sum(times):8.3f} ms")


def _run(
    path: Path, device: str, updates: int, warmup: int, profile: Path | None = None, variant: str = ""
) -> None:
    _import_without_pinocchio()
    import warp as wp

    from services.perception.occupancy import OccupancyMap

    wp.config.quiet = True
    state: dict[str, Any] = pickle.loads(path.read_bytes())
    config = dataclasses.replace(state["config"], backend="warp", device=device)
    grid = OccupancyMap(config, backend=_backend(config, variant))
    grid.set_keep_free(state["keep_free"])
    frames = [*state["depth"], state["lidar"]]
    names = [f.sensor for f in frames]
    per: dict[str, list[float]] = {n: [] for n in names}
    totals = []
    profiler = cProfile.Profile() if profile is not None else None
    for k in range(warmup + updates):
        if profiler is not None and k == warmup:
            profiler.enable()  # the timed updates only (their own timing then includes the profiler's cost)
        start = time.perf_counter()
        for n, frame in enumerate(frames):
            frame = dataclasses.replace(frame, stamp_s=0.05 * k)
            begin = time.perf_counter()
            if n < len(frames) - 1:
                grid.integrate_depth(frame, state["exclusion"])
            else:
                grid.integrate_lidar(frame, state["exclusion"])
            wp.synchronize()
            if k >= warmup:
                per[frame.sensor].append(1e3 * (time.perf_counter() - begin))
        if k >= warmup:
            totals.append(1e3 * (time.perf_counter() - start))
    if profiler is not None and profile is not None:
        profiler.disable()
        profiler.dump_stats(profile)
    print(
        f"perception update on {wp.get_device(device)} ({variant or 'default'}): grid {grid.shape}, "
        f"{updates} updates after {warmup}" + (f" (under cProfile: {profile})" if profile is not None else "")
    )
    for name in [*names, "total"]:
        t = np.asarray(totals if name == "total" else per[name])
        med = float(np.median(t))
        print(f"  {name:<12} median {med:8.2f} ms  p90 {np.percentile(t, 90):8.2f} ms  ({1e3 / med:7.1f} Hz)")
    occupied = int((grid.log_odds > 0).sum())
    print(f"  occupied cells with log-odds > 0: {occupied}")
    if device != "cpu":
        _kernel_times(grid, frames, state["exclusion"], warmup + updates)
        _compare_with_cpu(state, config, frames, updates=3, variant=variant)


def _compare_with_cpu(
    state: dict[str, Any], config: Any, frames: list[Any], updates: int, variant: str
) -> None:
    """The same frames into a fresh map on `config.device` and on the CPU: cells whose occupancy differs."""
    from services.perception.occupancy import OccupancyMap

    maps = [
        OccupancyMap(config, backend=_backend(config, variant)),
        OccupancyMap(dataclasses.replace(config, device="cpu")),
    ]
    for grid in maps:
        grid.set_keep_free(state["keep_free"])
        for k in range(updates):
            _integrate_all(grid, frames, state["exclusion"], k)
    device_map, cpu_map = maps
    differ = int((device_map.occupied() != cpu_map.occupied()).sum())
    gap = float(np.abs(device_map.log_odds - cpu_map.log_odds).max())
    print(
        f"  against cpu after {updates} updates: {differ} of {cpu_map.occupied().size} cells differ in "
        f"occupancy, max |log-odds difference| {gap:.3g}, occupied {int(cpu_map.occupied().sum())}"
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    save = sub.add_parser("save")
    save.add_argument("path", type=Path)
    save.add_argument("--width", type=int, default=640)
    save.add_argument("--height", type=int, default=480)
    save.add_argument("--beams", type=int, default=128)
    save.add_argument("--azimuths", type=int, default=1024)
    run = sub.add_parser("run")
    run.add_argument("path", type=Path)
    run.add_argument("--device", default="cuda")
    run.add_argument("--updates", type=int, default=20)
    run.add_argument("--warmup", type=int, default=3)
    run.add_argument("--profile", type=Path, help="write cProfile stats of the timed updates here")
    run.add_argument(
        "--variant",
        action="append",
        default=None,
        help="backend options, e.g. images=host,tps=1 (the GPU path before device images); repeatable",
    )
    args = parser.parse_args()
    if args.cmd == "save":
        _save(args.path, args.width, args.height, args.beams, args.azimuths)
    else:
        for variant in args.variant or [""]:
            _run(args.path, args.device, args.updates, args.warmup, args.profile, variant)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
