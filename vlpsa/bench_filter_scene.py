"""The fixed scene, arm motions and closed-loop runner of `vlpsa bench filter` (see bench_filter).

Scene: a cluttered tabletop around the FR3 base (table, boxes, a bottle, a
hanging ball, a shelf), its occupancy solved with the Poisson service on both
levels (coarse + fine window, CPU multigrid). Motions: seeded arm
configurations whose samples come close to the clutter, each with a chunk
that drives the TCP 25 cm down the field's gradient (towards the clutter).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

WORKSPACE_LO = np.array([-0.45, -0.75, -0.15])  # m, world = robot base frame
WORKSPACE_HI = np.array([1.05, 0.75, 1.20])
FINE_WINDOW = ((0.2, -0.3, -0.05), (0.55, 0.6, 0.55))  # min corner, size (m)


def scene_occupancy(spacing_m: float) -> tuple[np.ndarray, np.ndarray]:
    """The bench scene on a grid of `spacing_m` cells over WORKSPACE_LO .. WORKSPACE_HI.

    Returns occupied (nx, ny, nz) bool and the world centre of cell (0, 0, 0) (m).
    """
    n = np.round((WORKSPACE_HI - WORKSPACE_LO) / spacing_m).astype(int)
    axes = [WORKSPACE_LO[a] + spacing_m * (np.arange(n[a]) + 0.5) for a in range(3)]
    x, y, z = np.meshgrid(*axes, indexing="ij", sparse=True)
    occ = np.zeros(tuple(int(v) for v in n), dtype=bool)

    def box(c: tuple[float, float, float], half: tuple[float, float, float]) -> None:
        occ[...] |= (abs(x - c[0]) <= half[0]) & (abs(y - c[1]) <= half[1]) & (abs(z - c[2]) <= half[2])

    box((0.6, 0.0, -0.02), (0.3, 0.6, 0.02))  # table top, z -0.04 .. 0
    box((0.45, -0.2, 0.08), (0.05, 0.06, 0.08))
    box((0.55, 0.22, 0.12), (0.04, 0.04, 0.12))
    occ |= ((x - 0.62) ** 2 + (y + 0.02) ** 2 <= 0.035**2) & (z >= 0.0) & (z <= 0.25)  # bottle
    occ |= (x - 0.4) ** 2 + (y - 0.05) ** 2 + (z - 0.45) ** 2 <= 0.06**2  # hanging ball
    box((0.1, 0.55, 0.5), (0.15, 0.08, 0.5))  # shelf beside the arm
    return occ, WORKSPACE_LO + 0.5 * spacing_m


@dataclass(frozen=True)
class SceneField:
    """The solved bench field: GridFields on the CPU, coarse first, and how long the solve took."""

    levels: tuple[Any, ...]
    solve_s: float
    boundary_slope_m: float


def solve_scene(spacing_m: float, epsilon_m: float, coarsen: int = 3) -> SceneField:
    """Both levels of the scene, solved by services/poisson (CPU multigrid)."""
    from services.poisson.config import DualGridConfig, PoissonConfig
    from services.poisson.dual_grid import DualGridSolver
    from vlpsa.types import GridLevel

    occ, origin = scene_occupancy(spacing_m)
    grid = DualGridConfig(
        coarsen_factor=coarsen, fine_min_corner_m=FINE_WINDOW[0], fine_size_m=FINE_WINDOW[1]
    )
    poisson = PoissonConfig(method="multigrid", epsilon_m=epsilon_m)
    solver = DualGridSolver(poisson=poisson, grid=grid, solver="multigrid", device="cpu")
    start = time.perf_counter()
    field = solver.solve(GridLevel(origin=origin, spacing_m=spacing_m, values=occ), 0.0)
    solve_s = time.perf_counter() - start
    return SceneField(
        levels=tuple(level.field for level in field.levels),
        solve_s=solve_s,
        boundary_slope_m=_boundary_slope(field.levels[0].field),
    )


def _boundary_slope(level: Any) -> float:
    """Median |grad h| (m) on the free nodes next to an h = 0 node (the field's slope at obstacles)."""
    from services.poisson.dual_grid import dilate_chebyshev

    h = level.h.numpy()
    zero = h <= 0.0
    near = dilate_chebyshev(zero, 1) & ~zero
    near[[0, -1]] = near[:, [0, -1]] = near[:, :, [0, -1]] = False
    slope = np.linalg.norm(np.stack(np.gradient(h, level.spacing_m)), axis=0)[near]
    return float(np.median(slope)) if slope.size else float("nan")


def near_configurations(
    samples: Any, query: Any, count: int, seed: int = 0, h_range: tuple[float, float] = (5e-4, 6e-3)
) -> list[np.ndarray]:
    """`count` seeded configurations around the home pose whose samples come close to the clutter.

    A configuration qualifies when the composed h over its samples has its
    minimum in `h_range` (field units): near an obstacle, not in it.
    """
    from vlpsa import fr3

    rng = np.random.default_rng(seed)
    span = np.array([0.9, 0.6, 0.9, 0.6, 1.2, 0.6, 1.0])
    found: list[np.ndarray] = []
    for _ in range(20_000):
        q = np.clip(fr3.Q_HOME + rng.uniform(-span, span), fr3.Q_MIN + 0.1, fr3.Q_MAX - 0.1)
        min_h = float(query.sample(samples.points_world(q)).h.min())
        if h_range[0] < min_h < h_range[1]:
            found.append(q)
            if len(found) == count:
                return found
    raise RuntimeError(f"bench filter: found {len(found)} of {count} configurations near the clutter")


def push_chunk(kinematics: Any, query: Any, q: np.ndarray, push_m: float = 0.25) -> Any:
    """A 1 s chunk moving the TCP `push_m` from its pose at q down the field's gradient (towards clutter)."""
    from vlpsa.types import ActionChunk

    position, rotation = kinematics.tcp_pose(q)
    sample = query.sample(position[None])
    level = int(np.argmin(sample.gap[:, 0]))  # the level attaining the composed h
    direction = -np.asarray(sample.grad[level, 0], dtype=float)
    norm = float(np.linalg.norm(direction))
    direction = direction / norm if norm > 1e-9 else np.array([0.0, 0.0, -1.0])
    w, x, y, z = _quat_wxyz(rotation)
    rows = np.zeros((11, 8))
    for k in range(11):
        rows[k, :3] = position + (k / 10) * push_m * direction
        rows[k, 3:7] = (w, x, y, z)
    return ActionChunk(start_time_s=0.0, dt_s=0.1, actions=rows)


def _quat_wxyz(rotation: np.ndarray) -> tuple[float, float, float, float]:
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(rotation).as_quat()
    return float(w), float(x), float(y), float(z)


def timing_stats(values_ms: list[float]) -> dict[str, float]:
    """Median, p99 (ms) and count of a list of wall times in ms."""
    arr = np.asarray(values_ms, dtype=float)
    if arr.size == 0:
        return {"median_ms": float("nan"), "p99_ms": float("nan"), "count": 0}
    return {
        "median_ms": float(np.median(arr)),
        "p99_ms": float(np.percentile(arr, 99)),
        "count": int(arr.size),
    }


@dataclass
class BenchCase:
    """One sample set on the scene: samples, its field barrier, start configurations and their chunks."""

    name: str
    samples: Any
    barrier: Any
    configs: list[np.ndarray]
    chunks: list[Any]


def filter_config(barrier_config: Any, backend: str, prune_rows: int | None) -> Any:
    """A FilterConfig with the field barrier of `barrier_config`, the backend and the pruning k."""
    import dataclasses

    from services.filter.config import FilterConfig, QPConfig

    barrier = dataclasses.replace(barrier_config, prune_rows=prune_rows)
    return FilterConfig(qp=QPConfig(backend=backend), barrier=barrier)


def closed_loop(
    case: BenchCase, config: Any, kinematics: Any, ticks: int, on_tick: Any = None
) -> dict[str, Any]:
    """Runs every configuration's chunk closed loop (q += qd dt); times `SafetyFilter.step`."""
    from services.filter.safety_filter import FilterStatus, SafetyFilter

    dt = config.control_dt_s
    step_ms, update_ms, kin_ms, query_ms, solve_ms = [], [], [], [], []
    ok = rows_used = 0
    for q0, chunk in zip(case.configs, case.chunks, strict=True):
        filt = SafetyFilter(config, kinematics, barriers=[case.barrier])
        q, qd = q0.copy(), np.zeros(7)
        for i in range(ticks):
            t = i * dt
            qd_prev = qd
            start = time.perf_counter()
            out = filt.step(t, q, qd, chunk, t)
            step_ms.append((time.perf_counter() - start) * 1e3)
            diag = out.diagnostics
            update = case.barrier.last_update
            update_ms.append(diag.barrier_update_ms)
            solve_ms.append(diag.solve_ms)
            if update is not None:
                kin_ms.append(update.kinematics_ms)
                query_ms.append(update.query_ms + (getattr(update, "rows_ms", None) or 0.0))
            ok += diag.status is FilterStatus.OK
            rows_used += diag.barrier_rows_used
            if on_tick is not None:
                on_tick(filt, t, q, qd_prev, chunk)
            qd = out.qd_cmd
            q = q + qd * dt
    n = max(1, len(step_ms))
    return {
        "tick": timing_stats(step_ms),
        "barrier_update": timing_stats(update_ms),
        "kinematics": timing_stats(kin_ms),
        "query": timing_stats(query_ms),
        "solve": timing_stats(solve_ms),
        "ok_fraction": ok / n,
        "mean_barrier_rows_used": rows_used / n,
    }


def make_case(
    name: str,
    epsilon_m: float,
    kinematics: Any,
    scene: SceneField,
    *,
    dense_radius_m: float = 0.001,
    configs: int = 6,
    seed: int = 0,
    cache_dir: str | None = None,
    interpolant: str | None = None,
) -> BenchCase:
    """A sample set of cover radius `epsilon_m` on the scene, with `configs` near-clutter motions.

    `interpolant` picks `BarrierConfig.interpolant` (its default when None); the
    case's barrier config (`case.barrier.config`) is the one to run the filter with.
    The closed loop stamps the field at every tick (it never ages), so the config
    has no stale margin: with one, the rows assume the margin grows at its rate r
    and hold every sample r / alpha further out (1.25e-2 at the default rate),
    beyond these near-clutter starts (min h 5e-4 .. 6e-3), and most of them
    brake from rest. The per-tick work is the same either way.
    """
    from services.filter.config import BarrierConfig, SurfaceSamplesConfig
    from services.filter.field_barrier import FieldBarrier
    from services.filter.surface_samples import SurfaceSampleSet
    from services.poisson.queries import DualQuery

    samples_config = SurfaceSamplesConfig(
        epsilon_m=epsilon_m, dense_radius_m=dense_radius_m, cache_dir=cache_dir
    )
    samples = SurfaceSampleSet.from_config(samples_config, kinematics)
    options = {} if interpolant is None else {"interpolant": interpolant}
    barrier_config = BarrierConfig(enabled=True, samples=samples_config, stale_margin_per_s=0.0, **options)
    barrier = FieldBarrier(barrier_config, samples=samples)
    barrier.set_field(scene.levels)
    query = DualQuery(*scene.levels)
    starts = near_configurations(samples, query, configs, seed=seed)
    chunks = [push_chunk(kinematics, query, q) for q in starts]
    return BenchCase(name=name, samples=samples, barrier=barrier, configs=starts, chunks=chunks)
