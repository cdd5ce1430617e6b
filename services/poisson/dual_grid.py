"""The dual-resolution Poisson safety field (paper Sec. III-C): coarse workspace + fine task window.

Levels. One fine occupancy grid of spacing s_f gives both. Blocked fine
cells are the occupied ones and the free ones within epsilon of them
(PoissonConfig.epsilon_m, buffered once, at s_f, over the whole grid). The
coarse level (spacing s_c = k s_f, over the whole grid padded to a multiple
of k with free cells) marks a cell blocked when any blocked fine cell lies in
its k^3 block (the paper's rule, so O_f <= O_c and F_c <= F_f on the window);
with `conservative_interpolation` also when one lies within s_c (Chebyshev)
of its centre, i.e. in the support of its trilinear hat function, so the
interpolated h_c is 0 at the centre of every blocked fine cell. The fine
level is the window of fine cells whose centres lie in the task box. Each is
solved with h = 0 on its blocked cells and on its outer layer (walls).

Composition (eq. or-composition): h(y) = max(h_c(y), h_f(y)), a level read
as 0 outside its box of node centres, so h = h_c outside the fine window.

Gaps (eq. CBF-QP): Delta_i(y) = |h(y) - h_i(y)| = h(y) - h_i(y) >= 0, for
i in {c, f}; the filter imposes dh_i/dt >= -alpha (h + Delta_i) per level and
point. The level attaining the max has Delta_i = 0; min(Delta_c, Delta_f) = 0
at every point; Delta_c + Delta_f = |h_c - h_f|. `queries.sample_dual` gives
them per point; `SolvedLevel.gap` is a per-update summary, the largest
Delta_i over the fine window's nodes (0 for the coarse level of a single-level
field, whose fine gap is undefined and reported as 0 too).

Properties the filter relies on (tested; "= 0" up to the float32 rounding
of the query point): h >= 0 everywhere; h = 0 at the centre of every blocked
fine cell, in the window or not (outside it only with
conservative_interpolation); h = 0 at the centre of every blocked coarse
cell outside the fine window (inside it the fine level may know the centre
to be free, O_f <= O_c, and h = h_f > 0 there by design); h > 0 on the fine
window's walls where the workspace is free (the coarse level carries them:
no spurious zero set); h is continuous across the window walls (h_f = 0 on
them); Delta_i >= 0 with min(Delta_c, Delta_f) = 0.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import numpy as np
import warp as wp

from services.poisson.config import DualGridConfig, PoissonConfig
from services.poisson.domain import Domain, ball_offsets, build_domain, dilate, domain_forcing
from services.poisson.field_rate import FieldRate
from services.poisson.queries import GridField, sample_dual
from services.poisson.solvers.base import FieldSolution, FieldSolver
from services.poisson.solvers.registry import make_solver
from vlpsa.types import GridLevel

logger = logging.getLogger(__name__)


@dataclass(frozen=True, kw_only=True)
class LevelDomain:
    """A level's Poisson domain placed in the world: node (i, j, k) at origin_m + spacing_m (i, j, k)."""

    domain: Domain
    origin_m: np.ndarray

    @property
    def spacing_m(self) -> float:
        return self.domain.spacing_m


@dataclass(frozen=True, kw_only=True)
class DualLayout:
    """The levels of one occupancy grid, coarse first; `fine` is None for a single-level field.

    Attributes:
        coarse: the coarse level (or the whole grid at s_f for a single level).
        fine: the fine window.
        fine_index: the window as slices of the fine occupancy grid.
    """

    coarse: LevelDomain
    fine: LevelDomain | None = None
    fine_index: tuple[slice, slice, slice] | None = None

    @property
    def levels(self) -> tuple[LevelDomain, ...]:
        return (self.coarse,) if self.fine is None else (self.coarse, self.fine)


@dataclass(frozen=True, kw_only=True)
class SolvedLevel:
    """One solved level: its field and how the solve went.

    Attributes:
        field: h and dh/dt on the device.
        gap: the largest Delta_i over the fine window's nodes (m^2); see the module docstring.
        iterations, relative_residual, converged, solve_ms: the solver's report.
        solver: the solver's name.
    """

    field: GridField
    gap: float
    iterations: int
    relative_residual: float
    converged: bool
    solve_ms: float
    solver: str


@dataclass(frozen=True, kw_only=True)
class DualField:
    """The safety field of one update, coarse level first; `stamp_s` is the occupancy's time."""

    levels: tuple[SolvedLevel, ...]
    stamp_s: float
    solve_ms: float

    @property
    def coarse(self) -> GridField:
        return self.levels[0].field

    @property
    def fine(self) -> GridField | None:
        return self.levels[1].field if len(self.levels) > 1 else None


def occupied_cells(occupancy: GridLevel, occupied_threshold: float) -> np.ndarray:
    """(nx, ny, nz) bool: bool values as they are, uint8 probabilities > round(255 threshold)."""
    values = np.asarray(occupancy.values)
    if values.ndim != 3:
        raise ValueError(f"occupancy must be a 3-D grid, got shape {values.shape}")
    if values.dtype == np.bool_:
        return values
    if values.dtype == np.uint8:
        return values > round(255 * occupied_threshold)
    raise ValueError(f"occupancy must be uint8 probabilities or bool, got {values.dtype}")


def dilate_chebyshev(mask: np.ndarray, reach: int) -> np.ndarray:
    """(nx, ny, nz) bool: cells within `reach` cells of a `mask` cell along every axis (a cube); no wrap."""
    out = np.asarray(mask, dtype=bool)
    for axis in range(3):
        src = out
        out = src.copy()
        n = src.shape[axis]
        for d in range(1, min(reach, n - 1) + 1):
            lo = [slice(None)] * 3
            hi = [slice(None)] * 3
            lo[axis], hi[axis] = slice(0, n - d), slice(d, n)
            out[tuple(lo)] |= src[tuple(hi)]
            out[tuple(hi)] |= src[tuple(lo)]
    return out


def coarsen(blocked: np.ndarray, k: int, conservative_interpolation: bool) -> np.ndarray:
    """Max-pool of k^3 blocks (the grid padded with free cells to a multiple of k).

    With conservative_interpolation, blocked is first dilated by floor(k / 2)
    cells (Chebyshev): then a coarse cell is blocked iff a blocked fine cell
    centre lies within s_c of its centre along every axis.
    """
    if conservative_interpolation:
        blocked = dilate_chebyshev(blocked, k // 2)
    shape = [math.ceil(n / k) for n in blocked.shape]
    padded = np.zeros([n * k for n in shape], dtype=bool)
    padded[: blocked.shape[0], : blocked.shape[1], : blocked.shape[2]] = blocked
    return padded.reshape(shape[0], k, shape[1], k, shape[2], k).any(axis=(1, 3, 5))


def window_index(
    shape: tuple[int, ...], origin_m: np.ndarray, spacing_m: float, config: DualGridConfig
) -> tuple[slice, slice, slice]:
    """Slices of the cells whose centres lie in the task box; raises ValueError if < 3 cells a side."""
    lo = np.asarray(config.fine_min_corner_m, dtype=float)
    hi = lo + np.asarray(config.fine_size_m, dtype=float)
    rel_lo = (lo - origin_m) / spacing_m
    rel_hi = (hi - origin_m) / spacing_m
    index = []
    for a, n in enumerate(shape):
        start = max(0, math.ceil(rel_lo[a] - 1e-6))
        stop = min(n, math.floor(rel_hi[a] + 1e-6) + 1)
        if stop - start < 3:
            raise ValueError(
                f"fine window {config.fine_min_corner_m} + {config.fine_size_m} m covers"
                f" {max(0, stop - start)} cells along axis {a} of the occupancy grid (needs >= 3)"
            )
        index.append(slice(start, stop))
    return index[0], index[1], index[2]


def split_levels(
    occupied: np.ndarray,
    origin_m: np.ndarray,
    spacing_m: float,
    epsilon_m: float,
    config: DualGridConfig | None,
) -> DualLayout:
    """The level domains of a fine occupancy grid; config None gives one level, the whole grid.

    Args:
        occupied: (nx, ny, nz) bool, the fine occupancy.
        origin_m: (3,) world centre of fine cell (0, 0, 0).
        spacing_m: s_f (m).
        epsilon_m: buffer radius (m), applied at s_f.
        config: the dual layout, or None.
    """
    origin = np.asarray(origin_m, dtype=float)
    if config is None:
        return DualLayout(
            coarse=LevelDomain(domain=build_domain(occupied, spacing_m, epsilon_m), origin_m=origin)
        )
    blocked = dilate(occupied, ball_offsets(epsilon_m, spacing_m)) if epsilon_m > 0 else occupied.copy()
    k = config.coarsen_factor
    coarse = coarsen(blocked, k, config.conservative_interpolation)
    coarse_origin = origin + 0.5 * (k - 1) * spacing_m
    index = window_index(occupied.shape, origin, spacing_m, config)
    fine_origin = origin + spacing_m * np.array([s.start for s in index], dtype=float)
    return DualLayout(
        coarse=LevelDomain(domain=build_domain(coarse, k * spacing_m, 0.0), origin_m=coarse_origin),
        fine=LevelDomain(domain=build_domain(blocked[index], spacing_m, 0.0), origin_m=fine_origin),
        fine_index=index,
    )


def _max_gaps(coarse: GridField, fine: GridField) -> tuple[float, float]:
    """The largest Delta_c and Delta_f over the fine window's nodes."""
    sample = sample_dual(coarse, fine, fine.node_positions().reshape(-1, 3))
    return float(sample.gap_c.numpy().max()), float(sample.gap_f.numpy().max())


class DualGridSolver:
    """Solves the dual-resolution field of each new occupancy grid, warm-started from the last one."""

    def __init__(
        self,
        *,
        poisson: PoissonConfig,
        grid: DualGridConfig | None,
        solver: str = "multigrid",
        device: str = "cpu",
        dh_dt_time_constant_s: float = 0.1,
    ) -> None:
        self.poisson, self.grid, self.device = poisson, grid, device
        n_levels = 1 if grid is None else 2
        self._solvers: list[FieldSolver] = [make_solver(solver, poisson, device) for _ in range(n_levels)]
        self.solver_name = solver
        self._rates = [FieldRate(dh_dt_time_constant_s) for _ in range(n_levels)]
        self._last_h: list[wp.array | None] = [None] * n_levels

    def layout(self, occupancy: GridLevel, occupied_threshold: float = 0.7) -> DualLayout:
        """The level domains of `occupancy` (uint8 probabilities or bool); ValueError if malformed."""
        occupied = occupied_cells(occupancy, occupied_threshold)
        return split_levels(
            occupied, occupancy.origin, occupancy.spacing_m, self.poisson.epsilon_m, self.grid
        )

    def solve(self, occupancy: GridLevel, stamp_s: float, occupied_threshold: float = 0.7) -> DualField:
        """Solves every level of `occupancy`, updates dh/dt, composes the gaps.

        Raises:
            ValueError: malformed occupancy or a fine window outside the grid.
        """
        return self.solve_layout(self.layout(occupancy, occupied_threshold), stamp_s)

    def solve_layout(self, layout: DualLayout, stamp_s: float) -> DualField:
        """Solves the levels of `layout` (from `layout()`) for the occupancy of time stamp_s."""
        started = time.perf_counter()
        solved: list[tuple[GridField, FieldSolution]] = []
        # One f for both levels (the coarse level's), so h_c and h_f are comparable in the max.
        forcing = domain_forcing(layout.coarse.domain, self.poisson)
        pending = []
        for n, level in enumerate(layout.levels):  # launch every level first: their device work overlaps
            warm = self._last_h[n]
            if warm is not None and tuple(warm.shape) != level.domain.shape:
                warm = None
            pending.append(self._solvers[n].submit(level.domain, forcing, warm_start=warm))
        for n, level in enumerate(layout.levels):
            sol = self._solvers[n].finish(pending[n])
            self._last_h[n] = sol.h
            rate = wp.clone(self._rates[n].update(sol.h, stamp_s))
            solved.append(
                (GridField(h=sol.h, dh_dt=rate, origin_m=level.origin_m, spacing_m=level.spacing_m), sol)
            )
        gaps = [0.0] * len(solved)
        if len(solved) == 2:
            gaps = list(_max_gaps(solved[0][0], solved[1][0]))
        levels = tuple(
            SolvedLevel(
                field=f,
                gap=gap,
                iterations=int(sol.iterations),
                relative_residual=float(sol.relative_residual),
                converged=bool(sol.converged),
                solve_ms=float(sol.solve_ms),
                solver=self.solver_name,
            )
            for (f, sol), gap in zip(solved, gaps, strict=True)
        )
        return DualField(
            levels=levels, stamp_s=float(stamp_s), solve_ms=1e3 * (time.perf_counter() - started)
        )
