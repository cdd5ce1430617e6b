"""A converged Poisson safety field of a sim scene's true geometry (tests and benchmarks without perception).

`GroundTruthField.solve(model, data, stamp_s)` rasterises the scene's
non-robot geoms at their current poses (services.sim.ground_truth) and solves
the (single- or dual-level) field with services.poisson's DualGridSolver,
warm-started from the previous solve, with dh/dt from successive solves. Each
level must converge to the Poisson tolerance; otherwise SolverError.
Imports warp (through services.poisson): keep it out of the sim's core path.
"""

from __future__ import annotations

from collections.abc import Collection

import mujoco

from services.poisson.config import DualGridConfig, PoissonConfig
from services.poisson.dual_grid import DualField, DualGridSolver
from services.sim.ground_truth import VoxelGrid, occupancy_grid
from vlpsa.errors import SolverError
from vlpsa.types import GridLevel


class GroundTruthField:
    """Ground-truth occupancy -> Poisson safety field, re-solved on demand."""

    def __init__(
        self,
        grid: VoxelGrid,
        *,
        poisson: PoissonConfig | None = None,
        dual: DualGridConfig | None = None,
        solver: str = "multigrid",
        device: str = "cpu",
        dh_dt_time_constant_s: float = 0.0,
        inflate_m: float | None = None,
    ) -> None:
        """Args:
        grid: the (fine) occupancy grid.
        poisson: the solve (forcing, buffer epsilon_m, tolerance); PoissonConfig() when None.
        dual: coarse level + fine window; None: one level, the whole grid at grid.spacing_m.
        solver: a services.poisson solver name ("multigrid", "sor", "jacobi").
        device: the Warp device of the fields.
        dh_dt_time_constant_s: low-pass of dh/dt between solves (0: raw finite difference).
        inflate_m: rasterisation inflation (see `occupancy_grid`); None: conservative.
        """
        self.grid = grid
        self.inflate_m = inflate_m
        self._solver = DualGridSolver(
            poisson=poisson or PoissonConfig(),
            grid=dual,
            solver=solver,
            device=device,
            dh_dt_time_constant_s=dh_dt_time_constant_s,
        )
        self.last_occupancy: GridLevel | None = None

    def occupancy(
        self, model: mujoco.MjModel, data: mujoco.MjData, exclude_bodies: Collection[str] = ()
    ) -> GridLevel:
        """The scene's occupancy at the current state (bool GridLevel)."""
        return occupancy_grid(model, data, self.grid, exclude_bodies=exclude_bodies, inflate_m=self.inflate_m)

    def solve(
        self,
        model: mujoco.MjModel,
        data: mujoco.MjData,
        stamp_s: float,
        exclude_bodies: Collection[str] = (),
    ) -> DualField:
        """The field of the current state, stamped `stamp_s` (s).

        Raises:
            SolverError: a level did not reach the Poisson tolerance.
        """
        self.last_occupancy = self.occupancy(model, data, exclude_bodies)
        field = self._solver.solve(self.last_occupancy, stamp_s)
        for i, level in enumerate(field.levels):
            if not level.converged:
                raise SolverError(
                    f"ground-truth field level {i}: {level.solver} stopped at relative residual"
                    f" {level.relative_residual:.2e} after {level.iterations} iterations"
                )
        return field
