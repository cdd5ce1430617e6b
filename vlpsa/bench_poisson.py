"""`vlpsa bench poisson`: Poisson solve cost and accuracy on a fixed cluttered 2.4 m scene (paper Table I).

Cases per grid: (a) the paper's fixed Jacobi sweeps from zero, (b) multigrid
from zero to the tolerance, (c) multigrid warm-started from the converged
field after one obstacle moves by one cell; plus the accuracy of (a) against
(b): max |h| and |grad h| error on free cells within 5 cells of the boundary.
The dual grid (coarse 80^3 at 3 cm + 50^3 window at 1 cm, from one 240^3
occupancy) times both levels' solves together.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

WORKSPACE_M = 2.4
PAPER_SIZES = (80, 120, 160, 240, 480)
NEAR_CELLS = 5


def scene_occupancy(n: int, shift_cells: int = 0) -> tuple[np.ndarray, np.ndarray, float]:
    """The benchmark scene on an n^3 grid of the 2.4 m cube x, y in [-1.2, 1.2], z in [0, 2.4].

    A table (top and four legs), three boxes, two cylinders and a sphere;
    `shift_cells` moves the sphere and one box by that many cells along +x.

    Returns:
        occupied (n, n, n) bool, the centre of cell (0, 0, 0) (m), the spacing (m).
    """
    s = WORKSPACE_M / n
    lo = np.array([-1.2, -1.2, 0.0])
    axes = [lo[a] + s * (np.arange(n) + 0.5) for a in range(3)]
    x, y, z = np.meshgrid(*axes, indexing="ij", sparse=True)
    dx = shift_cells * s
    occ = np.zeros((n, n, n), dtype=bool)

    def box(c: tuple[float, float, float], half: tuple[float, float, float]) -> None:
        occ[...] |= (abs(x - c[0]) <= half[0]) & (abs(y - c[1]) <= half[1]) & (abs(z - c[2]) <= half[2])

    def cylinder(cx: float, cy: float, r: float, z0: float, z1: float) -> None:
        occ[...] |= ((x - cx) ** 2 + (y - cy) ** 2 <= r * r) & (z >= z0) & (z <= z1)

    box((0.45, 0.0, 0.725), (0.4, 0.6, 0.025))  # table top, 0.70 .. 0.75 m
    for lx in (0.1, 0.8):
        for ly in (-0.55, 0.55):
            box((lx, ly, 0.35), (0.03, 0.03, 0.35))
    box((0.35 + dx, -0.25, 0.82), (0.06, 0.08, 0.07))
    box((0.65, 0.2, 0.85), (0.05, 0.05, 0.10))
    box((-0.6, 0.7, 0.4), (0.2, 0.15, 0.4))  # a shelf-sized block beside the robot
    cylinder(0.5, -0.05, 0.04, 0.75, 0.95)
    cylinder(0.25, 0.3, 0.03, 0.75, 1.05)
    occ |= (x - 0.55 - dx) ** 2 + (y + 0.35) ** 2 + (z - 0.85) ** 2 <= 0.07**2
    return occ, lo + 0.5 * s, s


def _stats(times_ms: list[float]) -> dict[str, float]:
    arr = np.asarray(times_ms)
    return {"median_ms": float(np.median(arr)), "p90_ms": float(np.percentile(arr, 90)), "count": len(arr)}


def _timed(solve: Any, repeats: int, warmup: int, max_s: float) -> tuple[dict[str, float], Any]:
    """Runs solve() warmup + up to `repeats` times (at least 3, stopping after max_s); wall times."""
    import warp as wp

    result = None
    for _ in range(warmup):
        result = solve()
    times: list[float] = []
    spent = 0.0
    while len(times) < repeats and (len(times) < 3 or spent < max_s):
        t0 = time.perf_counter()
        result = solve()
        wp.synchronize()
        times.append(1e3 * (time.perf_counter() - t0))
        spent += times[-1] / 1e3
    return _stats(times), result


def _near_boundary(boundary: np.ndarray) -> np.ndarray:
    from services.poisson.dual_grid import dilate_chebyshev

    interior = np.zeros_like(boundary)
    interior[1:-1, 1:-1, 1:-1] = boundary[1:-1, 1:-1, 1:-1]  # obstacles, not the grid walls
    return dilate_chebyshev(interior, NEAR_CELLS) & ~boundary


def _accuracy(h: np.ndarray, ref: np.ndarray, boundary: np.ndarray, s: float) -> dict[str, float]:
    near = _near_boundary(boundary)
    if not near.any():
        return {}
    grad_err = np.linalg.norm(np.stack(np.gradient(h - ref, s)), axis=0)
    grad_ref = np.linalg.norm(np.stack(np.gradient(ref, s)), axis=0)
    return {
        "h_max_abs_err": float(np.abs(h - ref)[near].max()),
        "h_ref_max": float(ref.max()),
        "grad_max_abs_err": float(grad_err[near].max()),
        "grad_ref_max_near": float(grad_ref[near].max()),
    }


def _solvers(args: argparse.Namespace) -> tuple[Any, Any]:
    from services.poisson.config import PoissonConfig
    from services.poisson.solvers.registry import make_solver

    base = PoissonConfig(tolerance=args.tolerance, max_iterations=args.max_iterations)
    jacobi = make_solver("jacobi", dataclasses.replace(base, jacobi_sweeps=args.sweeps), args.device)
    return jacobi, make_solver("multigrid", base, args.device)


def _bench_levels(args: argparse.Namespace, pairs: list[tuple[Any, Any]]) -> dict[str, Any]:
    """Cases (a)-(c) over one or more levels solved back to back; pairs = [(domain, moved domain)]."""
    from services.poisson.config import PoissonConfig
    from services.poisson.domain import domain_forcing

    cfg = PoissonConfig()
    made = [_solvers(args) for _ in pairs]
    forcing = [domain_forcing(d, cfg) for d, _ in pairs]
    reps, warm = args.repeats, args.warmup

    def run(kind: str, starts: list[Any] | None = None) -> list[Any]:
        out = []
        for n, ((d, moved), (jac, mg)) in enumerate(zip(pairs, made, strict=True)):
            if kind == "jacobi":
                out.append(jac.solve(d, forcing[n]))
            elif kind == "multigrid":
                out.append(mg.solve(d, forcing[n]))
            else:
                out.append(mg.solve(moved, forcing[n], warm_start=starts[n]))  # type: ignore[index]
        return out

    rows: dict[str, Any] = {}
    t, jac = _timed(lambda: run("jacobi"), reps, warm, args.max_seconds)
    rows["jacobi"] = {**t, "residual": max(s.relative_residual for s in jac), "iterations": jac[0].iterations}
    t, mg = _timed(lambda: run("multigrid"), reps, warm, args.max_seconds)
    rows["multigrid"] = {
        **t,
        "residual": max(s.relative_residual for s in mg),
        "iterations": mg[0].iterations,
    }
    starts = [s.h for s in mg]
    t, ws = _timed(lambda: run("warm", starts), reps, warm, args.max_seconds)
    rows["warm"] = {**t, "residual": max(s.relative_residual for s in ws), "iterations": ws[0].iterations}
    d0 = pairs[-1][0]
    rows["accuracy"] = _accuracy(jac[-1].numpy(), mg[-1].numpy(), d0.boundary, d0.spacing_m)
    return rows


def _single(args: argparse.Namespace, n: int) -> dict[str, Any]:
    from services.poisson.domain import build_domain

    occ, _, s = scene_occupancy(n)
    moved, _, _ = scene_occupancy(n, shift_cells=1)
    eps = args.epsilon_m
    return _bench_levels(args, [(build_domain(occ, s, eps), build_domain(moved, s, eps))])


def _dual(args: argparse.Namespace) -> dict[str, Any]:
    from services.poisson.config import DualGridConfig
    from services.poisson.dual_grid import split_levels

    n = args.dual_fine_n
    grid = DualGridConfig(
        coarsen_factor=args.dual_factor,
        fine_min_corner_m=(0.2, -0.25, 0.6),
        fine_size_m=(args.dual_window_m,) * 3,
    )
    layouts = []
    for shift in (0, 1):
        occ, origin, s = scene_occupancy(n, shift_cells=shift)
        layouts.append(split_levels(occ, origin, s, args.epsilon_m, grid))
    pairs = [(a.domain, b.domain) for a, b in zip(layouts[0].levels, layouts[1].levels, strict=True)]
    rows = _bench_levels(args, pairs)
    rows["shapes"] = [list(a.domain.shape) for a in layouts[0].levels]
    return rows


def _row(label: str, rows: dict[str, Any]) -> list[str]:
    out = []
    for case in ("jacobi", "multigrid", "warm"):
        r = rows[case]
        out.append(
            f"{label:<22} {case:<10} {r['median_ms']:>9.2f} {r['p90_ms']:>9.2f} {r['count']:>4}"
            f" {r['iterations']:>5} {r['residual']:>10.2e}"
        )
    acc = rows.get("accuracy") or {}
    if acc:
        out.append(
            f"{'':<22} accuracy of {rows['jacobi']['iterations']} sweeps near obstacles: max|dh| "
            f"{acc['h_max_abs_err']:.3g} (max h {acc['h_ref_max']:.3g}), max|d grad h| "
            f"{acc['grad_max_abs_err']:.3g} (max |grad h| there {acc['grad_ref_max_near']:.3g})"
        )
    return out


def main(args: argparse.Namespace) -> int:
    import warp as wp

    wp.config.quiet = True
    wp.init()
    device = args.device
    max_cells = args.max_cells if args.max_cells else (480**3 if device.startswith("cuda") else 120**3)
    sizes = args.sizes or list(PAPER_SIZES)
    print(
        f"vlpsa bench poisson: device {wp.get_device(device)}, workspace {WORKSPACE_M} m, "
        f"epsilon {args.epsilon_m} m, tolerance {args.tolerance:g}, {args.repeats} solves after "
        f"{args.warmup} warm-up (fewer past {args.max_seconds:g} s a case)"
    )
    header = f"{'grid':<22} {'case':<10} {'median':>9} {'p90':>9} {'n':>4} {'iters':>5} {'residual':>10}"
    print(header)
    print("-" * len(header))
    report: dict[str, Any] = {"device": str(wp.get_device(device)), "single": {}, "skipped": {}}
    for n in sizes:
        if n**3 > max_cells:
            reason = f"{n}^3 = {n**3} cells > --max-cells {max_cells}"
            report["skipped"][str(n)] = reason
            print(f"{n}^3 ({100 * WORKSPACE_M / n:.2f} cm): skipped, {reason}")
            continue
        try:
            rows = _single(args, n)
        except (MemoryError, RuntimeError) as exc:  # Warp reports a failed device allocation as RuntimeError
            if "memory" not in str(exc).lower() and not isinstance(exc, MemoryError):
                raise
            report["skipped"][str(n)] = f"out of memory: {exc}"
            print(f"{n}^3 ({100 * WORKSPACE_M / n:.2f} cm): skipped, out of memory ({exc})")
            continue
        report["single"][str(n)] = rows
        print("\n".join(_row(f"{n}^3 {100 * WORKSPACE_M / n:.2f} cm", rows)))
    if not args.no_dual:
        rows = _dual(args)
        report["dual"] = rows
        label = "+".join(f"{s[0]}x{s[1]}x{s[2]}" for s in rows["shapes"])
        print("\n".join(_row(label, rows)))
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2))
        print(f"wrote {args.json}")
    return 0


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Adds `poisson` to a `bench` subcommand group."""
    p = subparsers.add_parser("poisson", help="Poisson solve time and accuracy (paper Table I)")
    p.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N")
    p.add_argument("--json", default=None, help="write the results as JSON to this file")
    p.add_argument("--sizes", type=int, nargs="*", default=None, help=f"grid sizes N (default {PAPER_SIZES})")
    p.add_argument(
        "--max-cells", type=int, default=None, help="skip grids above this (default 120^3 cpu, 480^3 cuda)"
    )
    p.add_argument("--repeats", type=int, default=20, help="timed solves per case after warm-up")
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--max-seconds", type=float, default=math.inf, help="stop repeating a case after this")
    p.add_argument("--sweeps", type=int, default=100, help="Jacobi sweeps of case (a)")
    p.add_argument("--tolerance", type=float, default=1e-4, help="multigrid relative residual")
    p.add_argument("--max-iterations", type=int, default=2000)
    p.add_argument("--epsilon-m", type=float, default=0.02, help="obstacle buffer (m)")
    p.add_argument("--no-dual", action="store_true", help="skip the dual grid")
    p.add_argument("--dual-fine-n", type=int, default=240, help="the fine occupancy grid of the dual case")
    p.add_argument("--dual-factor", type=int, default=3, help="fine cells per coarse cell")
    p.add_argument("--dual-window-m", type=float, default=0.5, help="edge of the fine window (m)")
    p.set_defaults(func=main)
    return p
