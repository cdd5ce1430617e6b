"""JacobiSolver: the paper's protocol, a fixed number of Jacobi sweeps (from zero by default)."""

from __future__ import annotations

import warp as wp

from services.poisson import kernels
from services.poisson.solvers.base import FieldSolver, Shape


class JacobiSolver(FieldSolver):
    """`config.jacobi_sweeps` Jacobi sweeps, h <- h + (s^2 b - sum_k (h - h_k)) / 6, then the residual.

    The sweep count is fixed (the paper uses 100 from zero); `converged` only
    reports whether that happened to reach `config.tolerance`. On CUDA the
    sweeps run two per launch (`kernels.jacobi_double_sweep`, the same
    arithmetic with half the launches and memory traffic; one single sweep
    when the count is odd), and all of them plus the residual are one
    captured graph. On the CPU, where the kernel is compute-bound, one sweep
    per launch is cheaper.
    """

    name = "jacobi"

    def _allocate_method(self, shape: Shape) -> None:
        self._u2 = self._zeros(shape)

    def _sweeps(self) -> None:
        a, b = self._u, self._u2
        sweeps = self._config.jacobi_sweeps
        pairs, odd = divmod(sweeps, 2) if self._device.is_cuda else (0, sweeps)
        for kernel in [kernels.jacobi_double_sweep] * pairs + [kernels.jacobi_sweep] * odd:
            self._launch_cells(kernel, [a, self._b, self._cell, self._sx, self._sy, self._s2, b])
            a, b = b, a
        if a is not self._u:
            wp.copy(self._u, a)
        self._residual_norm_into(self._u, self._dot)

    def _start(self) -> None:
        self._run("sweeps", self._sweeps)

    def _complete(self) -> tuple[int, float]:
        return self._config.jacobi_sweeps, self._relative(self._read(self._dot))
