"""FieldSolver: the interface and shared plumbing of the Warp Poisson solvers.

Every solver solves Laplacian(h) = f on `domain.free`, h = 0 on `domain.boundary`,
with the 7-point stencil on cells of edge s. On the device it works with the
positive definite form A h = b, A = -Laplacian, b = -f (see `kernels`).
"""

from __future__ import annotations

import abc
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import warp as wp

from services.poisson import kernels
from services.poisson.config import PoissonConfig
from services.poisson.domain import Domain
from vlpsa.errors import SolverError

TILE_WIDTH = 256  # CUDA threads per block of the tiled reductions


Shape = tuple[int, int, int]


@dataclass(frozen=True, kw_only=True)
class FieldSolution:
    """A solved (or given-up) Poisson safety function on one device.

    Attributes:
        h: (nx, ny, nz) float32 wp.array on `device`, m^2 when f is
            dimensionless; 0 on the boundary. A copy owned by this solution
            (the solver's buffers are reused by the next solve).
        iterations: sweeps (jacobi, sor) or CG iterations (multigrid) done;
            0 when the start already met the tolerance.
        relative_residual: ||f - L h||_2 / ||f||_2 over the free cells,
            recomputed on the device from the final iterate (float32 for
            jacobi and sor; multigrid iterates in float64 and `h` is that
            iterate rounded to float32, within half an ulp of it).
        converged: relative_residual <= the configured tolerance.
        solve_ms: wall time of `solve()`, device work included.
        device: the Warp device, e.g. "cpu" or "cuda:0".
        empty: the domain has no free cell (fully occupied grid); h = 0.
    """

    h: wp.array
    iterations: int
    relative_residual: float
    converged: bool
    solve_ms: float
    device: str
    empty: bool = False

    def numpy(self) -> np.ndarray:
        """h copied to the host, (nx, ny, nz) float32."""
        return self.h.numpy()


@dataclass(frozen=True)
class PendingSolve:
    """A solve launched by `FieldSolver.submit`, to be passed to the same solver's `finish`."""

    solver: FieldSolver
    boundary: np.ndarray
    started_s: float


Forcing = float | np.ndarray | wp.array
WarmStart = wp.array | np.ndarray | None


class FieldSolver(abc.ABC):
    """Base of the Warp solvers: buffers per grid shape, input checks, residuals, graphs.

    Subclasses implement `_allocate_method(shape)` (their extra buffers),
    `_start()` (launch the method from `self._u` holding the start and
    `self._b` holding b = -f, both 0 off the free cells) and `_complete()`
    (read back what the method needs and finish it).
    """

    name: str = ""

    def __init__(self, config: PoissonConfig, device: str = "cpu") -> None:
        wp.init()
        self._config = config
        self._device = wp.get_device(device)
        self._shape: Shape | None = None
        self._spacing: float | None = None
        self._graphs: dict[Any, Any] = {}
        self.use_graphs = True  # False launches kernel by kernel on CUDA too (for profiling)
        self._stream = wp.Stream(self._device) if self._device.is_cuda else None
        wp.load_module(kernels, device=self._device)

    @property
    def config(self) -> PoissonConfig:
        return self._config

    @property
    def device(self) -> str:
        return str(self._device)

    # ---------------------------------------------------------------- buffers
    def _zeros(self, shape: Shape, dtype: Any = wp.float32) -> wp.array:
        return wp.zeros(shape, dtype=dtype, device=self._device)

    def _allocate(self, shape: Shape) -> None:
        """All buffers for grids of `shape`; called only when the shape changes.

        Grids are 3-D arrays; the per-cell kernels use their flat views (`_flat`).
        """
        self._shape = shape
        self._n = shape[0] * shape[1] * shape[2]
        self._sx, self._sy = shape[1] * shape[2], shape[2]
        self._graphs = {}
        self._cell = self._zeros(shape, wp.uint8)
        self._u = self._zeros(shape)
        self._b = self._zeros(shape)
        self._r = self._zeros(shape)
        self._dot = self._zeros((1,), wp.float64)
        self._bb = self._zeros((1,), wp.float64)
        self._count = self._zeros((1,), wp.int32)  # non-finite forcing values
        self._count_warm = self._zeros((1,), wp.int32)  # non-finite warm-start values
        self._allocate_method(shape)

    @staticmethod
    def _flat(a: wp.array) -> wp.array:
        """The 1-D view of a contiguous grid (no copy)."""
        return a.flatten()

    @abc.abstractmethod
    def _allocate_method(self, shape: Shape) -> None:
        """The subclass's own buffers for grids of `shape`."""

    @abc.abstractmethod
    def _start(self) -> None:
        """Launch the method on self._u (device work only, nothing read back: `submit` returns after it)."""

    @abc.abstractmethod
    def _complete(self) -> tuple[int, float]:
        """After `_start`: finish the method (reading back what it needs); return (iterations, relative
        residual), with the answer in self._u."""

    # ----------------------------------------------------------- small helpers
    def _launch(self, kernel: Any, dim: Any, inputs: list[Any], block_dim: int | None = None) -> None:
        wp.launch(kernel, dim=dim, inputs=inputs, device=self._device, block_dim=block_dim)

    def _cells(self, inputs: list[Any]) -> list[Any]:
        """Flat views for the grids in `inputs` (other values pass through)."""
        return [self._flat(a) if isinstance(a, wp.array) and a.ndim == 3 else a for a in inputs]

    def _launch_cells(self, kernel: Any, inputs: list[Any]) -> None:
        """A per-cell kernel over the flat views of the grids in `inputs`, one thread a cell."""
        self._launch(kernel, self._n, self._cells(inputs))

    def _launch_tiled(self, kernel: Any, inputs: list[Any]) -> None:
        """A tiled reduction kernel over every cell (see `kernels.tiled_cell`), grids as flat views."""
        width = TILE_WIDTH if self._device.is_cuda else 1
        blocks = -(-self._n // (width * kernels.cells_per_lane(width)))
        self._launch(kernel, [blocks, width], self._cells(inputs), block_dim=width)  # = wp.launch_tiled

    def _dot_into(self, a: wp.array, b: wp.array, out: wp.array) -> None:
        """out[0] = sum(a * b) in float64 over two grids of the finest shape (launches only: capturable)."""
        self._launch(kernels.zero_scalars, 1, [out, out, out])
        self._launch_tiled(kernels.dot, [a, b, out])

    def _residual_norm_into(self, u: wp.array, out: wp.array) -> None:
        """self._r = b - A u and out[0] = ||self._r||^2 on the finest grid (capturable)."""
        self._launch_cells(
            kernels.residual, [u, self._b, self._cell, self._sx, self._sy, self._inv_s2, self._r]
        )
        self._dot_into(self._r, self._r, out)

    def _read(self, scalar: wp.array) -> float:
        return float(scalar.numpy()[0])

    def _relative(self, squared_norm: float) -> float:
        return math.sqrt(max(squared_norm, 0.0)) / self._b_norm

    def _run(self, key: Any, body: Callable[[], None]) -> None:
        """Run `body` (launches only); on CUDA capture it once as a graph per key and replay it."""
        if not (self._device.is_cuda and self.use_graphs):
            body()
            return
        graph = self._graphs.get(key)
        if graph is None:
            with wp.ScopedCapture(device=self._device) as capture:
                body()
            graph = capture.graph
            self._graphs[key] = graph
        wp.capture_launch(graph)

    def _count_nonfinite(self, u: wp.array, count: wp.array) -> None:
        """count[0] = non-finite values of u on the free cells (read by `finish`)."""
        count.zero_()
        self._launch_cells(kernels.count_nonfinite, [u, self._cell, count])

    # ------------------------------------------------------------------ inputs
    def _load_forcing(self, forcing: Forcing, shape: Shape) -> None:
        """self._b = -f on free cells, 0 elsewhere."""
        self._count.zero_()
        if isinstance(forcing, (int, float, np.floating, np.integer)):
            value = float(forcing)
            if not math.isfinite(value):
                raise ValueError(f"forcing must be finite, got {forcing!r}")
            self._launch_cells(kernels.fill_masked, [-value, self._cell, self._b])
            return
        self._assign(self._b, forcing, "forcing must be a float or an array", shape)
        self._launch_cells(kernels.scale_masked, [self._b, -1.0, self._cell, self._b])
        self._count_nonfinite(self._b, self._count)

    @staticmethod
    def _assign(dst: wp.array, value: object, what: str, shape: Shape) -> None:
        """dst = value (a float32 wp.array or anything numpy reads) of shape `shape`; ValueError if not."""
        if isinstance(value, wp.array):
            if tuple(value.shape) != shape or value.dtype != wp.float32:
                raise ValueError(f"{what} of shape {shape} (float32), got {value.dtype} {value.shape}")
            wp.copy(dst, value)
            return
        arr = np.asarray(value)
        if arr.shape != shape:
            raise ValueError(f"{what} of shape {shape}, got {arr.shape}")
        dst.assign(np.ascontiguousarray(arr, dtype=np.float32))

    def _load_warm_start(self, warm_start: WarmStart, shape: Shape) -> None:
        """self._u = warm_start on free cells (0 elsewhere), or 0."""
        self._count_warm.zero_()
        if warm_start is None:
            self._u.zero_()
            return
        self._assign(self._u, warm_start, "warm_start must be an array", shape)
        self._launch_cells(kernels.scale_masked, [self._u, 1.0, self._cell, self._u])
        self._count_nonfinite(self._u, self._count_warm)

    # ------------------------------------------------------------------- solve
    def solve(self, domain: Domain, forcing: Forcing, warm_start: WarmStart = None) -> FieldSolution:
        """Solve Laplacian(h) = forcing on `domain.free`, h = 0 on `domain.boundary`.

        The same as `finish(submit(...))`; call those two to overlap several
        solvers' device work (each solver has its own CUDA stream).

        Args:
            domain: from `build_domain()`; its walls must be boundary.
            forcing: f, a float (e.g. `domain_forcing(domain, config)`) or an
                (nx, ny, nz) numpy / float32 wp.array (only free cells are read).
            warm_start: (nx, ny, nz) initial h, numpy or float32 wp.array on any
                device (e.g. the previous solution's `h`); boundary values are
                ignored. None starts from 0.

        Returns:
            The solution; `converged` is False when the iteration budget ran out
            first (nothing raised). A domain without free cells, or f = 0,
            gives h = 0 exactly (`empty` tells the first apart).

        Raises:
            ValueError: wrong shapes, non-finite forcing or warm start on free
                cells, or free grid walls.
            SolverError: the iterate stopped being finite.
        """
        return self.finish(self.submit(domain, forcing, warm_start))

    def submit(self, domain: Domain, forcing: Forcing, warm_start: WarmStart = None) -> PendingSolve:
        """Check the inputs, upload them and launch the solve on this solver's stream; read nothing back.

        Raises ValueError for malformed inputs found on the host; non-finite
        array values are found on the device and raised by `finish`.
        """
        started = time.perf_counter()
        boundary = np.asarray(domain.boundary, dtype=bool)
        if boundary.ndim != 3 or min(boundary.shape) < 3:
            raise ValueError(f"domain must be a 3-D grid of at least 3 cells a side, got {boundary.shape}")
        if not (boundary[[0, -1]].all() and boundary[:, [0, -1]].all() and boundary[:, :, [0, -1]].all()):
            raise ValueError("domain.boundary must include the grid walls (use build_domain)")
        shape = (int(boundary.shape[0]), int(boundary.shape[1]), int(boundary.shape[2]))
        spacing = float(domain.spacing_m)
        if not (math.isfinite(spacing) and spacing > 0.0):
            raise ValueError(f"domain.spacing_m must be finite and > 0, got {spacing!r}")
        with wp.ScopedStream(self._stream):
            if shape != self._shape:
                self._allocate(shape)
            if spacing != self._spacing:
                self._graphs = {}  # spacing is baked into captured launches
                self._spacing = spacing
            self._s2 = spacing * spacing
            self._inv_s2 = 1.0 / self._s2
            self._load_cells(boundary)
            self._load_forcing(forcing, shape)
            self._load_warm_start(warm_start, shape)
            self._dot_into(self._b, self._b, self._bb)
            self._start()
        return PendingSolve(solver=self, boundary=boundary, started_s=started)

    def finish(self, pending: PendingSolve) -> FieldSolution:
        """Wait for the solve `submit` launched, finish it and return its solution (see `solve`)."""
        if pending.solver is not self:
            raise ValueError("finish() takes the PendingSolve that this solver's submit() returned")
        with wp.ScopedStream(self._stream):
            if int(self._count.numpy()[0]):
                raise ValueError("forcing must be finite on the free cells")
            if int(self._count_warm.numpy()[0]):
                raise ValueError("warm_start must be finite on the free cells")
            self._b_norm = math.sqrt(max(self._read(self._bb), 0.0))
            empty = False
            if self._b_norm == 0.0:  # no free cell, or f = 0 on all of them
                empty = bool(pending.boundary.all())
                self._u.zero_()
                iterations, relative = 0, 0.0
            else:
                iterations, relative = self._complete()
                if not math.isfinite(relative):
                    raise SolverError(
                        f"{self.name}: the iterate stopped being finite after {iterations} iterations"
                    )
            h = wp.clone(self._u)
            if self._stream is not None:
                wp.synchronize_stream(self._stream)
        return FieldSolution(
            h=h,
            iterations=iterations,
            relative_residual=relative,
            converged=relative <= self._config.tolerance,
            solve_ms=1e3 * (time.perf_counter() - pending.started_s),
            device=self.device,
            empty=empty,
        )

    def _load_cells(self, boundary: np.ndarray) -> None:
        """self._cell from the host's boundary mask: one upload, the colour codes made on the device."""
        self._cell.assign(np.ascontiguousarray(boundary).view(np.uint8))
        self._launch(kernels.cells_from_boundary, self._shape, [self._cell, self._cell])
        self._coarsen_cells()

    def _coarsen_cells(self) -> None:  # noqa: B027 - an optional hook
        """Hook for solvers with coarser grids (multigrid): derive their cells from self._cell."""
