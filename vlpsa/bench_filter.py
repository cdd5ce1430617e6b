"""`vlpsa bench filter`: the safety filter's barrier path on this CPU, next to the paper's figures.

Scene and motions (`bench_filter_scene`): a fixed cluttered tabletop solved
with the Poisson service on both levels, and seeded arm configurations near
the clutter whose chunks drive the TCP into it; the filter runs closed loop
at 1 kHz, so barrier rows are active.

Reported, per sample set (about 679 and about 1400 points, 2 levels):
  * QP: the filter's QP of every recorded tick, re-solved by each backend
    with every row ("full") and through the PrunedSolver ("pruned", wall time
    of the whole pruned solve: row selection, rounds and the check of every
    row), warm-started from the previous tick's answer as in the filter.
  * tick: `SafetyFilter.step` with the field barrier on (kinematics, point
    Jacobians, field query, rows, pruned QP), per backend; "update" is the
    field barrier's share (FieldBarrier.update and its row build), "rest"
    the filter's own work.
Medians and p99 over all ticks; other processes share this CPU, so repeat
the run (`--runs`) and read the medians of the runs.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

from vlpsa.bench_filter_scene import (
    BenchCase,
    closed_loop,
    filter_config,
    make_case,
    solve_scene,
    timing_stats,
)

# Paper (Table "solve-scaling", RTX 4090 host, |Y_aug| = 679): QP ms, mean +- std.
PAPER_QP_MS = {
    "single level, 679 rows (3.0 cm .. 0.5 cm grids)": "0.59 .. 0.78",
    "dual level 3.0/1.0 cm, 1358 rows": "1.35 +- 0.19",
}
PAPER_FILTER_RATE_HZ = 150


class _QPReplay:
    """Re-solves each tick's QP with every backend, full and pruned, warm-started from its own last answer."""

    def __init__(self, backends: tuple[str, ...], prune_rows: int, kinematics: Any, tracking: Any) -> None:
        from services.filter.pruning import PrunedSolver
        from services.filter.qp.registry import make_backend
        from services.filter.tracking import ClfTracking

        self._kinematics = kinematics
        self._tracking = ClfTracking(tracking)
        self.variants: dict[str, Any] = {}
        for name in backends:
            self.variants[f"{name}/full"] = make_backend(name)
            self.variants[f"{name}/pruned"] = PrunedSolver(
                make_backend(name), max_rows=prune_rows, refine_backend=make_backend(name)
            )
        self.times: dict[str, list[float]] = {key: [] for key in self.variants}
        self.failures: dict[str, int] = dict.fromkeys(self.variants, 0)
        self.rows: list[int] = []
        self.active_barrier_rows: list[int] = []
        self._z: dict[str, np.ndarray | None] = dict.fromkeys(self.variants)

    def reset(self) -> None:
        self._z = dict.fromkeys(self.variants)

    def __call__(self, filt: Any, t: float, q: np.ndarray, qd_prev: np.ndarray, chunk: Any) -> None:
        from services.filter.constraints.base import FilterState
        from services.filter.pruning import PrunableRows, prunable_mask
        from services.filter.trajectory import DesiredTrajectory

        if t == 0.0:
            self.reset()
        kin = self._kinematics
        desired = DesiredTrajectory.from_chunk(chunk).sample(t)
        position, rotation = kin.tcp_pose(q)
        clf = self._tracking.compute(position, rotation, kin.tcp_jacobian(q), desired)
        barrier = filt.field_barrier
        barrier.update(q)
        qp = filt.build_qp(FilterState(time_s=t, q=q, qd_prev=qd_prev), clf)  # the rows the filter solved
        names = [f"{block.name}[{i}]" for i, block in enumerate(filt.barriers)]
        mask = prunable_mask(qp, names)
        split = PrunableRows.from_mask(mask)  # once per row layout in the filter, so not timed
        self.rows.append(int(qp.h.size))
        for key, solver in self.variants.items():
            start = time.perf_counter()
            if key.endswith("/full"):
                result = solver.solve(qp.P, qp.q, qp.G, qp.h)
            else:
                result = solver.solve(qp, split, self._z[key]).result
            self.times[key].append((time.perf_counter() - start) * 1e3)
            ok = result.ok and float(np.max(qp.G @ result.x - qp.h, initial=0.0)) <= 1e-6
            self.failures[key] += not ok
            self._z[key] = result.x.copy() if ok else None
        x = self._z.get("daqp/full")
        if x is not None:
            slack = (qp.h - qp.G @ x)[mask]
            self.active_barrier_rows.append(int(np.count_nonzero(slack < 1e-6)))


def _run_case(case: BenchCase, args: argparse.Namespace, kinematics: Any) -> dict[str, Any]:
    barrier_config = case.barrier.config
    out: dict[str, Any] = {"ticks": {}, "qp": {}}
    for backend in args.backends:
        config = filter_config(barrier_config, backend, args.prune_rows)
        out["ticks"][backend] = closed_loop(case, config, kinematics, args.ticks)
    config = filter_config(barrier_config, "daqp", args.prune_rows)
    replay = _QPReplay(tuple(args.backends), args.prune_rows, kinematics, config.tracking)
    closed_loop(case, config, kinematics, args.qp_ticks, on_tick=replay)
    for key, times in replay.times.items():
        out["qp"][key] = {**timing_stats(times), "failures": replay.failures[key]}
    out["qp_rows"] = int(np.median(replay.rows)) if replay.rows else 0
    out["active_barrier_rows_median"] = float(np.median(replay.active_barrier_rows or [0]))
    out["ticks_with_active_barrier_rows"] = float(np.mean([n > 0 for n in replay.active_barrier_rows] or [0]))
    return out


def _median_of(runs: list[dict[str, Any]], *path: str) -> float:
    values = []
    for run in runs:
        node: Any = run
        for key in path:
            node = node[key]
        values.append(node)
    return float(np.median(values))


def _print_report(report: dict[str, Any]) -> None:
    print(f"vlpsa bench filter: {report['cpu']}; {report['runs']} runs, medians of the runs' figures")
    print(
        f"scene: coarse {report['scene']['shapes'][0]} + fine {report['scene']['shapes'][1]} nodes, "
        f"solved in {report['scene']['solve_s']:.2f} s; boundary slope (median |grad h|) "
        f"{report['scene']['boundary_slope_m']:.3f} m"
    )
    for name, case in report["cases"].items():
        radii = ", ".join(
            f"{k.removeprefix('fr3_')} {v * 1e3:.2f}" for k, v in case["cover_radius_m"].items()
        )
        eps_mm = case["epsilon_m"] * 1e3
        print(
            f"[{name}] N = {case['n_samples']} samples, eps {eps_mm:.1f} mm, rows from the "
            f"{case['interpolant']} interpolant; cover radius (mm): {radii}"
        )
    header = f"{'samples':<12} {'rows':>5} {'QP':<13} {'median':>7} {'p99':>7} {'unsolved':>8}  paper (PIQP)"
    print(header)
    print("-" * len(header))
    for name, case in report["cases"].items():
        paper = "1.35 +- 0.19 (1358 rows)" if case["n_samples"] > 1000 else "0.59 .. 0.78 (679 rows, 1 level)"
        for key, row in case["qp"].items():
            print(
                f"{name:<12} {case['qp_rows']:>5} {key:<13} {row['median_ms']:>7.3f} {row['p99_ms']:>7.3f}"
                f" {row['failures']:>8}  {paper}"
            )
    header = (
        f"{'samples':<12} {'tick':<6} {'median':>7} {'p99':>7}  {'update':>7} {'kin':>6} {'kernel':>6}"
        f" {'solve':>6} {'rest':>6}  {'ok':>5} {'rows':>5}"
    )
    print(header)
    print("-" * len(header))
    for name, case in report["cases"].items():
        for backend, row in case["ticks"].items():
            rest = row["tick_median_ms"] - row["update_median_ms"] - row["solve_median_ms"]
            print(
                f"{name:<12} {backend:<6} {row['tick_median_ms']:>7.3f} {row['tick_p99_ms']:>7.3f}"
                f"  {row['update_median_ms']:>7.3f} {row['kinematics_median_ms']:>6.3f}"
                f" {row['query_median_ms']:>6.3f} {row['solve_median_ms']:>6.3f} {rest:>6.3f}"
                f"  {row['ok_fraction']:>5.2f} {row['mean_barrier_rows_used']:>5.0f}"
            )
    print(
        f"paper: filter at {PAPER_FILTER_RATE_HZ} Hz with PIQP; here 1 kHz. QP 'pruned' = the whole pruned "
        "solve (row choice, rounds, check of every row). tick: 'update' = the field barrier: "
        "FieldBarrier.update and its row build (kin = joint poses + spatial Jacobian; kernel = the warp "
        "launches: sample points, both levels, every row), 'solve' = "
        "backend time, 'rest' = the other SafetyFilter work (CLF, limits, stacking, checks); 'rows' = "
        "barrier rows in the final pruned solve; 'unsolved' = QPs this variant did not solve (brake). "
        "The field is stamped every tick, so the rows carry no stale margin (bench_filter_scene.make_case)"
    )


def _summarise(name: str, case: BenchCase, epsilon_m: float, runs: list[dict[str, Any]]) -> dict[str, Any]:
    qp = {
        key: {
            "median_ms": _median_of(runs, "qp", key, "median_ms"),
            "p99_ms": _median_of(runs, "qp", key, "p99_ms"),
            "failures": int(sum(run["qp"][key]["failures"] for run in runs)),
        }
        for key in runs[0]["qp"]
    }
    ticks = {}
    for backend in runs[0]["ticks"]:
        ticks[backend] = {
            "tick_median_ms": _median_of(runs, "ticks", backend, "tick", "median_ms"),
            "tick_p99_ms": _median_of(runs, "ticks", backend, "tick", "p99_ms"),
            "update_median_ms": _median_of(runs, "ticks", backend, "barrier_update", "median_ms"),
            "kinematics_median_ms": _median_of(runs, "ticks", backend, "kinematics", "median_ms"),
            "query_median_ms": _median_of(runs, "ticks", backend, "query", "median_ms"),
            "solve_median_ms": _median_of(runs, "ticks", backend, "solve", "median_ms"),
            "ok_fraction": _median_of(runs, "ticks", backend, "ok_fraction"),
            "mean_barrier_rows_used": _median_of(runs, "ticks", backend, "mean_barrier_rows_used"),
        }
    return {
        "n_samples": case.samples.count,
        "epsilon_m": epsilon_m,
        "cover_radius_m": case.samples.cover_radius_per_link_m,
        "interpolant": getattr(case.barrier.config, "interpolant", "trilinear"),
        "qp_rows": runs[0]["qp_rows"],
        "active_barrier_rows_median": _median_of(runs, "active_barrier_rows_median"),
        "ticks_with_active_barrier_rows": _median_of(runs, "ticks_with_active_barrier_rows"),
        "qp": qp,
        "ticks": ticks,
        "runs": runs,
    }


def main(args: argparse.Namespace) -> int:
    import warp as wp

    from vlpsa.kinematics import FR3Kinematics

    wp.config.quiet = True
    wp.init()
    kinematics = FR3Kinematics()
    scene = solve_scene(args.grid_spacing_m, args.field_epsilon_m)
    report: dict[str, Any] = {
        "cpu": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores (shared)",
        "runs": args.runs,
        "ticks_per_config": args.ticks,
        "configs": args.configs,
        "prune_rows": args.prune_rows,
        "scene": {
            "shapes": [list(level.shape) for level in scene.levels],
            "solve_s": scene.solve_s,
            "boundary_slope_m": scene.boundary_slope_m,
        },
        "paper_qp_ms": PAPER_QP_MS,
        "cases": {},
    }
    for epsilon in args.epsilons:
        case = make_case(
            f"eps {epsilon * 100:.1f} cm",
            epsilon,
            kinematics,
            scene,
            dense_radius_m=args.dense_radius_m,
            configs=args.configs,
            seed=args.seed,
            cache_dir=args.cache_dir,
            interpolant=args.interpolant,
        )
        runs = [_run_case(case, args, kinematics) for _ in range(args.runs)]
        name = f"{case.samples.count} x 2"
        report["cases"][name] = _summarise(name, case, epsilon, runs)
    _print_report(report)
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2))
        print(f"wrote {args.json}")
    return 0


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Adds `filter` to a `bench` subcommand group."""
    p = subparsers.add_parser("filter", help="safety filter QP and whole-tick time with the field barrier")
    p.add_argument("--json", default=None, help="write the results as JSON to this file")
    p.add_argument(
        "--epsilons",
        type=float,
        nargs="+",
        default=[0.028, 0.02],
        help="sample cover radii (m); 0.028 gives about 679 samples, 0.02 about 1400",
    )
    p.add_argument("--dense-radius-m", type=float, default=0.001, help="cover build: dense set radius (m)")
    p.add_argument("--cache-dir", default=None, help="surface samples cache (default ~/.cache/vlpsa/samples)")
    p.add_argument("--backends", nargs="+", default=["piqp", "daqp"])
    p.add_argument("--prune-rows", type=int, default=64, help="k of the pruned solve")
    p.add_argument(
        "--interpolant", default=None, help="BarrierConfig.interpolant of the rows (default: the config's)"
    )
    p.add_argument("--configs", type=int, default=6, help="arm configurations near the clutter")
    p.add_argument("--ticks", type=int, default=200, help="timed filter ticks per configuration")
    p.add_argument("--qp-ticks", type=int, default=100, help="ticks per configuration whose QP is re-solved")
    p.add_argument(
        "--runs", type=int, default=3, help="repeat everything; the table shows medians of the runs"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the configuration search")
    p.add_argument("--grid-spacing-m", type=float, default=0.01, help="fine occupancy spacing (m)")
    p.add_argument("--field-epsilon-m", type=float, default=0.02, help="occupancy buffer of the field (m)")
    p.set_defaults(func=main)
    return p
