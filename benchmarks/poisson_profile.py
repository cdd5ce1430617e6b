"""Where a Poisson solve's time goes on one device: GPU time per kernel, launch overhead, host work.

For each grid of the benchmark scene (`vlpsa.bench_poisson.scene_occupancy`) and
each of the paper's 100 Jacobi sweeps and multigrid-PCG to 1e-4 from zero:

- the wall time of `solve()` as shipped (on CUDA: captured graphs),
- the same solve launched kernel by kernel with Warp's CUDA activity timer,
  giving the GPU time of every kernel (name, launches, total, mean),
- the host part: uploading the cells and forcing and reading back |b|.

The gap between the graph wall time and the summed kernel time is launch
and synchronisation overhead. Jacobi's effective memory bandwidth is printed
against the device's (H100 SXM: about 3.35 TB/s).

    python benchmarks/poisson_profile.py --device cuda --sizes 80 240 [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import warp as wp

from services.poisson.config import PoissonConfig
from services.poisson.domain import build_domain, domain_forcing
from services.poisson.solvers.registry import make_solver
from vlpsa.bench_poisson import scene_occupancy

JACOBI_BYTES_PER_CELL = 13  # one sweep: read u, b (4 B each), cell (1 B), write 4 B; neighbours hit cache


def _wall_ms(solve: Any, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        solve()
        wp.synchronize()
        times.append(1e3 * (time.perf_counter() - t0))
    return float(np.median(times))


def _kernel_table(solver: Any, solve: Any) -> tuple[float, dict[str, dict[str, float]]]:
    """One solve kernel by kernel: (summed ms, {kernel: launches, total ms}).

    On CUDA the times are Warp's CUDA activity timer's; on the CPU, where a
    launch runs the kernel to completion, the wall time of each launch.
    """
    solver.use_graphs = False
    solve()  # warm the non-graph path
    table: dict[str, dict[str, float]] = defaultdict(lambda: {"launches": 0, "total_ms": 0.0})

    def add(name: str, ms: float) -> None:
        table[name]["launches"] += 1
        table[name]["total_ms"] += ms

    if solver.device.startswith("cuda"):
        wp.timing_begin(cuda_filter=wp.TIMING_KERNEL)
        solve()
        for r in wp.timing_end():
            add(r.name.split()[-1] if r.name else "?", r.elapsed)
    else:
        launch = solver._launch

        def timed(kernel: Any, *args: Any, **kwargs: Any) -> None:
            t0 = time.perf_counter()
            launch(kernel, *args, **kwargs)
            add(kernel.key, 1e3 * (time.perf_counter() - t0))

        solver._launch = timed
        try:
            solve()
        finally:
            del solver._launch
    solver.use_graphs = True
    return sum(v["total_ms"] for v in table.values()), dict(table)


def _host_ms(solver: Any, domain: Any, forcing: float, repeats: int) -> float:
    """Upload of the cells and forcing plus the |b| readback, as `solve()` does them before iterating."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        solver._load_cells(np.asarray(domain.boundary, dtype=bool))
        solver._load_forcing(forcing, domain.shape)
        solver._dot_into(solver._b, solver._b, solver._bb)
        solver._read(solver._bb)
        times.append(1e3 * (time.perf_counter() - t0))
    return float(np.median(times))


def profile(device: str, n: int, repeats: int) -> dict[str, Any]:
    occ, _, s = scene_occupancy(n)
    domain = build_domain(occ, s, 0.02)
    forcing = domain_forcing(domain, PoissonConfig())
    out: dict[str, Any] = {"cells": n**3}
    for method in ("jacobi", "multigrid"):
        solver = make_solver(method, PoissonConfig(tolerance=1e-4), device)

        def solve(solver: Any = solver) -> Any:
            return solver.solve(domain, forcing)

        sol = solve()
        wall = _wall_ms(solve, repeats)
        kernel_ms, table = _kernel_table(solver, solve)
        row = {
            "wall_ms": wall,
            "kernel_ms": kernel_ms,
            "launches": sum(int(v["launches"]) for v in table.values()),
            "host_ms": _host_ms(solver, domain, forcing, repeats),
            "iterations": sol.iterations,
            "residual": sol.relative_residual,
            "kernels": table,
        }
        sweep = table.get("jacobi_double_sweep") or table.get("jacobi_sweep")
        if method == "jacobi" and sweep:
            per_sweep_ms = sweep["total_ms"] / sol.iterations
            row["sweep_us"] = 1e3 * per_sweep_ms
            row["sweep_gb_s"] = n**3 * JACOBI_BYTES_PER_CELL / (per_sweep_ms * 1e-3) / 1e9
        out[method] = row
    return out


def _print(n: int, rows: dict[str, Any]) -> None:
    for method in ("jacobi", "multigrid"):
        r = rows[method]
        extra = ""
        if "sweep_us" in r:
            extra = f", {r['sweep_us']:.1f} us per sweep of GPU time = {r['sweep_gb_s']:.0f} GB/s effective"
        print(
            f"{n}^3 {method}: solve {r['wall_ms']:.3f} ms (graphs), kernels {r['kernel_ms']:.3f} ms over "
            f"{r['launches']} launches, host upload + |b| {r['host_ms']:.3f} ms, "
            f"{r['iterations']} iterations, residual {r['residual']:.2e}{extra}"
        )
        top = sorted(r["kernels"].items(), key=lambda kv: -kv[1]["total_ms"])[:8]
        for name, v in top:
            mean_us = 1e3 * v["total_ms"] / v["launches"]
            print(
                f"    {name:<28} {int(v['launches']):>6} launches {v['total_ms']:>9.3f} ms"
                f"  {mean_us:>8.2f} us each"
            )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--sizes", type=int, nargs="*", default=[80, 240])
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    wp.config.quiet = True
    wp.init()
    print(f"device {wp.get_device(args.device)}")
    report = {}
    for n in args.sizes:
        report[str(n)] = profile(args.device, n, args.repeats)
        _print(n, report[str(n)])
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
