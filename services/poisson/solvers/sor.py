"""SorSolver: red-black successive over-relaxation, warm-started, to a relative residual."""

from __future__ import annotations

from services.poisson import kernels
from services.poisson.solvers.base import FieldSolver, Shape


class SorSolver(FieldSolver):
    """Red-black SOR with `config.omega` until ||f - L h|| / ||f|| <= `config.tolerance`.

    The residual is checked every `config.check_every` sweeps (and at the start,
    so a warm start that already meets the tolerance costs no sweep), up to
    `config.max_iterations` sweeps. On CUDA each block of sweeps plus its
    residual is one captured graph.
    """

    name = "sor"

    def _allocate_method(self, shape: Shape) -> None:
        pass

    def _block(self, sweeps: int) -> None:
        omega = self._config.omega
        for _ in range(sweeps):
            for colour in (kernels.RED, kernels.BLACK):
                inputs = [self._u, self._b, self._cell, self._sx, self._sy, self._s2, omega, colour]
                self._launch_cells(kernels.red_black_relax, inputs)
        self._residual_norm_into(self._u, self._dot)

    def _start(self) -> None:
        self._run(("block", 0), lambda: self._block(0))

    def _complete(self) -> tuple[int, float]:
        cfg = self._config
        relative = self._relative(self._read(self._dot))
        sweeps = 0
        while relative > cfg.tolerance and sweeps < cfg.max_iterations:
            n = min(cfg.check_every, cfg.max_iterations - sweeps)
            self._run(("block", n), lambda n=n: self._block(n))
            sweeps += n
            relative = self._relative(self._read(self._dot))
        return sweeps, relative
