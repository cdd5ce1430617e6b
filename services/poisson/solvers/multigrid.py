"""MultigridSolver: conjugate gradients preconditioned by a symmetric geometric V-cycle."""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from services.poisson import kernels
from services.poisson.solvers.base import FieldSolver, Shape


def level_shapes(shape: Shape, coarsest_size: int) -> list[Shape]:
    """The grid shapes of the hierarchy: halve (rounding up) while every side stays >= coarsest_size."""
    shapes = [shape]
    while True:
        nxt = tuple((n + 1) // 2 for n in shapes[-1])
        if min(nxt) < coarsest_size or nxt == shapes[-1]:
            return shapes
        shapes.append((int(nxt[0]), int(nxt[1]), int(nxt[2])))


def coarsen_boundary(boundary: np.ndarray, coarse_shape: Shape) -> np.ndarray:
    """Coarse cell I (fine children 2I, 2I+1 per axis) is boundary if any child is, or it is a wall.

    The host reference of `kernels.coarsen_cells`, which the solver runs.
    """
    cx, cy, cz = coarse_shape
    padded = np.ones((2 * cx, 2 * cy, 2 * cz), dtype=bool)  # a missing child counts as boundary
    nx, ny, nz = boundary.shape
    padded[:nx, :ny, :nz] = boundary
    coarse = padded.reshape(cx, 2, cy, 2, cz, 2).any(axis=(1, 3, 5))
    coarse[[0, -1], :, :] = True
    coarse[:, [0, -1], :] = True
    coarse[:, :, [0, -1]] = True
    return coarse


class MultigridSolver(FieldSolver):
    """MGPCG: CG on A h = b (A = -Laplacian, b = -f), preconditioned by one V-cycle per iteration.

    The hierarchy coarsens by 2 (`level_shapes`); a coarse cell is Dirichlet if
    any of its fine children is (`coarsen_boundary`, run on the device), and
    each level uses the 7-point operator at its own spacing. The V-cycle:
    `mg_smoothing_sweeps` red-then-black Gauss-Seidel sweeps from 0, the
    residual restricted by full weighting R = P^T / 8 (P cell-centred
    trilinear), the coarser V-cycle, the correction prolonged by P, then as
    many black-then-red sweeps; the coarsest level does `mg_coarsest_sweeps`
    red-black then as many black-red sweeps in one single-thread launch. Each
    part is the adjoint of its mirror, so the preconditioner is symmetric and
    CG applies.

    The iterate x is float64 (the V-cycle and CG vectors are float32, sums
    float64), so the residual has no float32 floor. CG stops when the
    recursively updated residual meets `config.tolerance`; the true residual
    of x is then recomputed and, if it does not meet it, CG restarts from x.
    The stopping test runs on the device (`kernels.cg_continue` and
    `wp.capture_while`), so on CUDA a whole solve is one captured graph and
    the host reads two numbers at its end.
    """

    name = "multigrid"

    def _allocate_method(self, shape: Shape) -> None:
        self._shapes = level_shapes(shape, self._config.mg_coarsest_size)
        self._x = self._zeros(shape, wp.float64)
        self._z = self._zeros(shape)
        self._p = self._zeros(shape)
        self._q = self._zeros(shape)
        self._level_cells = [self._cell] + [self._zeros(s, wp.uint8) for s in self._shapes[1:]]
        self._rhs = [self._r] + [self._zeros(s) for s in self._shapes[1:]]
        self._zs = [self._z] + [self._zeros(s) for s in self._shapes[1:]]
        self._tmp = [self._zeros(s) for s in self._shapes[:-1]]
        self._rz = self._zeros((1,), wp.float64)
        self._rz_new = self._zeros((1,), wp.float64)
        self._pq = self._zeros((1,), wp.float64)
        self._iterations = self._zeros((1,), wp.int32)
        self._flag = self._zeros((1,), wp.int32)

    def _coarsen_cells(self) -> None:
        for level in range(1, len(self._shapes)):
            cells = [self._level_cells[level - 1], self._level_cells[level]]
            self._launch(kernels.coarsen_cells, self._shapes[level], cells)

    # ------------------------------------------------------------- V-cycle
    def _launch_level(self, kernel: object, level: int, inputs: list[object]) -> None:
        """A per-cell kernel over the flat views of level `level`'s grids in `inputs`."""
        nx, ny, nz = self._shapes[level]
        self._launch(kernel, nx * ny * nz, self._cells(inputs))

    def _strides(self, level: int) -> tuple[int, int]:
        _, ny, nz = self._shapes[level]
        return ny * nz, nz

    def _relax(self, level: int, colours: tuple[int, ...], sweeps: int, s2: float) -> None:
        sx, sy = self._strides(level)
        grids = [self._zs[level], self._rhs[level], self._level_cells[level], sx, sy, s2, 1.0]
        for _ in range(sweeps):
            for colour in colours:
                self._launch_level(kernels.red_black_relax, level, [*grids, colour])

    def _vcycle(self, level: int) -> None:
        """zs[level] ~= A_level^-1 rhs[level] (launches only)."""
        cfg = self._config
        s2 = self._s2 * 4.0**level
        sx, sy = self._strides(level)
        z, rhs, cells = self._zs[level], self._rhs[level], self._level_cells[level]
        if level == len(self._shapes) - 1:
            inputs = [self._flat(z), self._flat(rhs), self._flat(cells), sx, sy, s2, cfg.mg_coarsest_sweeps]
            self._launch(kernels.coarsest_relax, 1, inputs)
            return
        self._launch_level(kernels.red_relax_from_zero, level, [rhs, cells, s2, z])
        self._relax(level, (kernels.BLACK,), 1, s2)
        self._relax(level, (kernels.RED, kernels.BLACK), cfg.mg_smoothing_sweeps - 1, s2)
        self._launch_level(kernels.residual, level, [z, rhs, cells, sx, sy, 1.0 / s2, self._tmp[level]])
        coarse = level + 1
        inputs = [self._tmp[level], self._level_cells[coarse], self._rhs[coarse]]
        self._launch(kernels.restrict_full_weighting, self._shapes[coarse], inputs)
        self._vcycle(coarse)
        self._launch(kernels.prolong_add_trilinear, self._shapes[level], [self._zs[coarse], cells, z])
        self._relax(level, (kernels.BLACK, kernels.RED), cfg.mg_smoothing_sweeps, s2)

    # ------------------------------------------------------------------ CG
    def _check(self) -> None:
        """r = b - A x (float64 arithmetic), dot = ||r||^2."""
        self._launch(kernels.zero_scalars, 1, [self._dot, self._dot, self._dot])
        inputs = [
            self._x,
            self._b,
            self._cell,
            self._sx,
            self._sy,
            wp.float64(self._inv_s2),
            self._r,
            self._dot,
        ]
        self._launch_tiled(kernels.residual64_norm, inputs)

    def _continue(self, count: int) -> None:
        """flag = 1 while ||r||^2 (self._dot) is above the tolerance and iterations remain; rz = rz_new;
        zeroes the next iteration's sums."""
        cfg = self._config
        inputs = [self._dot, self._bb, wp.float64(cfg.tolerance**2), count, cfg.max_iterations]
        sums = [self._rz_new, self._rz, self._pq]
        self._launch(kernels.cg_continue, 1, [*inputs, self._iterations, self._flag, *sums])

    def _body(self) -> None:
        """One PCG iteration: z = M r; rz_new = r.z; p = z + (rz_new / rz) p; q = A p; alpha = rz_new / p.q;
        x += alpha p; r -= alpha q; dot = ||r||^2; then the stopping test."""
        self._vcycle(0)
        self._launch_tiled(kernels.dot, [self._r, self._z, self._rz_new])
        self._launch_cells(kernels.cg_step_direction, [self._z, self._rz_new, self._rz, self._p])
        inputs = [self._p, self._cell, self._sx, self._sy, self._inv_s2, self._q, self._pq]
        self._launch_tiled(kernels.operator_dot, inputs)
        inputs = [self._p, self._q, self._rz_new, self._pq, self._x, self._r, self._dot]
        self._launch_tiled(kernels.cg_step_solution, inputs)
        self._continue(1)

    def _cycle(self) -> None:
        """CG from x (a fresh start: r = b - A x, p = z), iterating on the device while the flag says so."""
        self._launch(kernels.zero_scalars, 1, [self._rz_new, self._rz, self._pq])
        self._check()
        self._continue(0)  # rz = rz_new = 0, so the first direction is p = z
        wp.capture_while(self._flag, self._body)
        self._check()  # the true residual of x

    def _start(self) -> None:
        self._iterations.zero_()
        self._launch_cells(kernels.widen, [self._u, self._x])
        self._run("cycle", self._cycle)

    def _complete(self) -> tuple[int, float]:
        cfg = self._config
        while True:
            relative = self._relative(self._read(self._dot))
            iterations = int(self._iterations.numpy()[0])
            if relative <= cfg.tolerance or iterations >= cfg.max_iterations or not math.isfinite(relative):
                break
            self._run("cycle", self._cycle)  # the true residual missed: restart CG from x
        self._launch_cells(kernels.narrow, [self._x, self._u])
        return iterations, relative
