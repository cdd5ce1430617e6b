"""Full-body barrier: the robot's surface samples against the (dual-level) Poisson safety field.

Each tick `update(q, gripper_width_m)` moves the epsilon-cover of the FR3
surface (and any held object) to q, samples the latest field at every point
and hands the result to a `PointBarrier`, which builds the paper's CBF-QP
rows (eq. CBF-QP), one per (level i, sample y):

    grad h_i(y)^T J(y) qd + dh_i/dt(y) >= -alpha (h(y) + Delta_i(y)),

with h = max(h_c, h_f) the OR-composed field and Delta_i = h - h_i >= 0
(zero on the level attaining the maximum). A single-level field gives the
plain CBF condition on h = h_c. The block is a `Constraint`: SafetyFilter
stacks its rows with the other barriers.

The field levels are `GridField`s on any warp device (the filter node puts
them on the CPU). Per tick, one pinocchio pass gives the joint poses and the
spatial Jacobian (`SurfaceSampleSet.joint_frames`) and one recorded kernel
launch (`barrier_rows.BarrierRowKernel`) moves the samples, samples both
levels and writes every row; `set_field` packs the levels for it once. The
numpy path (`SurfaceSampleSet.motion`, `queries.sample_dual`,
`PointBarrier.update`) is the same maths and the tests' reference.

Staleness: `update(..., field_age_s)` lowers h by
`BarrierConfig.stale_margin_per_s * field_age_s` in every row (and in the
reported min h), so an older field asks for more clearance.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from services.filter.barrier_rows import BarrierRowKernel
from services.filter.config import BarrierConfig
from services.filter.constraints.base import Constraint, FilterState, Inequality
from services.filter.constraints.point_barrier import PointBarrier
from services.filter.surface_samples import SurfaceSampleSet
from services.poisson.queries import GridField
from vlpsa.kinematics import FR3Kinematics


@dataclass(kw_only=True)
class BarrierUpdate:
    """What one `update` did. h values are those of the rows: composed h minus the stale margin.

    A plain record: `active_rows` is filled in after the solve (`FieldBarrier.record_active_rows`).

    Attributes:
        n_points: N, sample points.
        n_levels: L, field levels (rows = L * N).
        min_h: min over the points of the composed h - stale_margin (field units).
        min_h_per_group: the same min per sample group (`samples.group_names`:
            links, hand, fingers, held objects).
        stale_margin: stale_margin_per_s * field_age_s subtracted from h (field units).
        field_age_s: the field age the margin was computed from (s, >= 0).
        active_rows: rows of this block in the final (pruned) solve, set by the
            filter through `FieldBarrier.record_active_rows`; None until then.
        kinematics_ms: wall time of the joint poses + spatial Jacobian (pinocchio).
        query_ms: wall time of the kernel: sample points, both levels, every row.
        total_ms: wall time of the whole update (incl. building the rows).
    """

    n_points: int
    n_levels: int
    min_h: float
    min_h_per_group: dict[str, float]
    stale_margin: float
    field_age_s: float
    kinematics_ms: float
    query_ms: float
    total_ms: float
    active_rows: int | None = None


class FieldBarrier(Constraint):
    """CBF rows of the robot surface samples in the latest safety field.

    Inactive (returns None, `has_field` False) until `set_field` has been
    called; SafetyFilter brakes (FIELD_STALE) while an enabled FieldBarrier has
    no field. `update` must be called every tick before the QP is built (the
    rows are those of the last update's q).
    """

    name = "field_barrier"

    def __init__(
        self,
        config: BarrierConfig,
        kinematics: FR3Kinematics | None = None,
        *,
        samples: SurfaceSampleSet | None = None,
    ) -> None:
        """Args:
        config: barrier config (alpha, sample cover, stale margin).
        kinematics: FR3 kinematics in the field's (world) frame; the samples' own if None.
        samples: a prebuilt sample set (else built / loaded from `config.samples`).
        """
        self._config = config
        self._samples = (
            samples if samples is not None else SurfaceSampleSet.from_config(config.samples, kinematics)
        )
        self._barrier = PointBarrier(alpha_per_s=config.alpha_per_s)
        self._levels: tuple[GridField, ...] = ()
        self._level_gaps: tuple[float, ...] = ()
        self._rows_kernel: BarrierRowKernel | None = None
        self._layout_version = -1
        self._groups: tuple[tuple[str, ...], np.ndarray] = ((), np.zeros(0, dtype=np.int64))
        self._gripper_width_m: float | None = None
        self.last_update: BarrierUpdate | None = None

    @property
    def config(self) -> BarrierConfig:
        return self._config

    @property
    def samples(self) -> SurfaceSampleSet:
        """The surface samples (held objects are added / cleared here)."""
        return self._samples

    @property
    def point_barrier(self) -> PointBarrier:
        return self._barrier

    @property
    def has_field(self) -> bool:
        return bool(self._levels)

    @property
    def levels(self) -> tuple[GridField, ...]:
        """The stored field levels, coarse first."""
        return self._levels

    @property
    def level_gaps(self) -> tuple[float, ...]:
        """Per-level gap summaries from the message (max Delta_i, diagnostics only)."""
        return self._level_gaps

    @property
    def n_rows(self) -> int:
        return self._barrier.n_rows

    def set_field(self, levels: Sequence[GridField], gaps: Sequence[float] | None = None) -> None:
        """Store the latest field: 1 level (coarse) or 2 (coarse, fine).

        Args:
            levels: GridFields, coarse first.
            gaps: the message's per-level gap summaries (max Delta_i); kept for
                diagnostics only, the rows use the per-point Delta_i of the query.

        Costs one kernel launch per level (its node gradients are packed for
        the per-tick kernel): a few ms for 50^3 + 55 x 60 x 55 nodes on a CPU.

        Raises:
            ValueError: not 1 or 2 levels, gaps of another length, or levels on
                different devices (the old field is then kept).
        """
        levels = tuple(levels)
        if len(levels) not in (1, 2):
            raise ValueError(f"FieldBarrier.set_field: expected 1 or 2 levels, got {len(levels)}")
        gap_tuple = tuple(float(g) for g in gaps) if gaps is not None else (0.0,) * len(levels)
        if len(gap_tuple) != len(levels):
            raise ValueError(f"FieldBarrier.set_field: {len(gap_tuple)} gaps for {len(levels)} levels")
        kernel = BarrierRowKernel(levels)
        self._levels, self._level_gaps, self._rows_kernel = levels, gap_tuple, kernel
        self._layout_version = -1

    def clear_field(self) -> None:
        """Forget the field and the rows (the block is inactive again)."""
        self._levels, self._level_gaps, self._rows_kernel = (), (), None
        self._barrier.clear()
        self.last_update = None

    def update(
        self, q: np.ndarray, gripper_width_m: float | None = None, field_age_s: float = 0.0
    ) -> BarrierUpdate | None:
        """Rebuild the rows at q (7,) rad; None (and no rows) without a field.

        Args:
            q: joint positions, rad.
            gripper_width_m: finger opening (m); None keeps the last one set.
            field_age_s: age of the field (s); every row's h is lowered by
                `config.stale_margin_per_s * field_age_s`. A negative age (clock
                skew) counts as 0.

        Raises:
            ValueError: q of the wrong shape, a non-finite age, or non-finite
                field values at the samples (the rows are then left as they were).
        """
        kernel = self._rows_kernel
        if kernel is None:
            self._barrier.clear()
            self.last_update = None
            return None
        age = float(field_age_s)
        if not math.isfinite(age):
            raise ValueError(f"FieldBarrier.update: field_age_s must be finite, got {field_age_s!r}")
        age = max(age, 0.0)
        margin = self._config.stale_margin_per_s * age
        start = time.perf_counter()
        samples = self._samples
        if gripper_width_m is not None and gripper_width_m != self._gripper_width_m:
            samples.set_gripper_width(gripper_width_m)
            self._gripper_width_m = float(gripper_width_m)
        poses, spatial = samples.joint_frames(q)
        if samples.layout_version != self._layout_version:
            kernel.set_samples(samples.local_points, samples.point_joint)
            self._layout_version = samples.layout_version
            self._groups = (samples.group_names, samples.group_starts)
        kin_done = time.perf_counter()
        out = kernel.run(poses, spatial, self._barrier.alpha_per_s, margin)
        query_done = time.perf_counter()
        self._barrier.set_rows(out.G.copy(), out.rhs.copy(), (kernel.n_levels, kernel.n_points))
        h = out.h
        names, starts = self._groups
        per_group = np.minimum.reduceat(h, starts) if h.size else np.zeros(0)
        end = time.perf_counter()
        self.last_update = BarrierUpdate(
            n_points=int(h.shape[0]),
            n_levels=kernel.n_levels,
            min_h=float(h.min()) if h.size else math.nan,
            min_h_per_group=dict(zip(names, per_group.tolist(), strict=True)),
            stale_margin=margin,
            field_age_s=age,
            kinematics_ms=(kin_done - start) * 1e3,
            query_ms=(query_done - kin_done) * 1e3,
            total_ms=(end - start) * 1e3,
        )
        return self.last_update

    def record_active_rows(self, count: int) -> BarrierUpdate | None:
        """Store in `last_update.active_rows` how many of this block's rows the final solve used."""
        if self.last_update is not None:
            self.last_update.active_rows = int(count)
        return self.last_update

    def compute_qp_inequalities(self, state: FilterState, dt_s: float) -> Inequality | None:
        """The rows of the last `update` (None without a field)."""
        if self._rows_kernel is None:
            return None
        return self._barrier.compute_qp_inequalities(state, dt_s)
