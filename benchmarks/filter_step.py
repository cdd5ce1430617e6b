"""Prints the wall time of one SafetyFilter.step per QP backend, without and with the field barrier.

Without: closed loop at 1 kHz on the kinematic model q += qd dt, tracking a
20 cm line over 1.6 s (CLF QP + kinematics). With (`--barrier`): the
cluttered scene and near-obstacle motions of `vlpsa bench filter` (about
1400 samples x 2 levels, pruned QP); that command gives the full table.
Usage: python benchmarks/filter_step.py [--ticks N] [--barrier]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.spatial.transform import Rotation

from services.filter.config import FilterConfig, QPConfig
from services.filter.qp.registry import make_backend
from services.filter.safety_filter import SafetyFilter
from vlpsa import fr3
from vlpsa.kinematics import FR3Kinematics
from vlpsa.types import ActionChunk


def line_chunk(kin: FR3Kinematics) -> ActionChunk:
    position, rotation = kin.tcp_pose(fr3.Q_HOME)
    x, y, z, w = Rotation.from_matrix(rotation).as_quat()
    rows = np.zeros((16, 8))
    for k in range(16):
        rows[k, :3] = position + k / 15 * np.array([0.0, 0.2, 0.0])
        rows[k, 3:7] = (w, x, y, z)
    return ActionChunk(start_time_s=0.0, dt_s=0.1, actions=rows)


def run(backend: str, ticks: int) -> tuple[float, float, float]:
    kin = FR3Kinematics()
    config = FilterConfig(qp=QPConfig(backend=backend), barriers_enabled=False)
    filt = SafetyFilter(config, kin, backend=make_backend(backend))
    chunk, q, qd = line_chunk(kin), fr3.Q_HOME.copy(), np.zeros(7)
    times = []
    for k in range(ticks):
        t0 = time.perf_counter()
        out = filt.step(k * 1e-3, q, qd, chunk, None)
        times.append(time.perf_counter() - t0)
        qd = out.qd_cmd
        q = q + qd * 1e-3
    err = float(np.linalg.norm(kin.tcp_pose(q)[0] - chunk.actions[-1, :3]))
    ms = np.array(times) * 1e3
    return float(ms.mean()), float(np.percentile(ms, 99)), err


def run_barrier(ticks: int) -> None:
    """Times SafetyFilter.step with the field barrier on the bench scene, per backend."""
    from vlpsa.bench_filter_scene import closed_loop, filter_config, make_case, solve_scene

    kin = FR3Kinematics()
    case = make_case("1400", 0.02, kin, solve_scene(0.01, 0.02), configs=4)
    for backend in ("piqp", "daqp"):
        config = filter_config(case.barrier.config, backend, 64)
        out = closed_loop(case, config, kin, max(1, ticks // 4))
        tick, update = out["tick"], out["barrier_update"]
        print(
            f"filter step + field barrier [{backend}, {case.samples.count} samples x 2 levels]: median "
            f"{tick['median_ms']:.3f} ms, p99 {tick['p99_ms']:.3f} ms (barrier update median "
            f"{update['median_ms']:.3f} ms, OK {out['ok_fraction']:.2f})"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=2000)
    parser.add_argument("--barrier", action="store_true", help="also time the field-barrier path")
    args = parser.parse_args()
    for backend in ("piqp", "daqp"):
        mean, p99, err = run(backend, args.ticks)
        print(
            f"filter step [{backend}]: mean {mean:.3f} ms, p99 {p99:.3f} ms; final error {err * 1e3:.2f} mm"
        )
    if args.barrier:
        run_barrier(args.ticks)


if __name__ == "__main__":
    main()
