"""Full-body barrier: the robot's surface samples against the (dual-level) Poisson safety field.

Each tick `update(q, gripper_width_m, field_age_s)` moves the epsilon-cover
of the FR3 surface (and any held object) to q and samples the latest field
at every point; `compute_qp_inequalities(state, dt)` then builds the rows
for the previous command state.qd_prev, one per (level i, row sample y):
the discrete-time form of the paper's CBF-QP condition (eq. CBF-QP)

    h_i(y + J qd dt) >= h_i(y) - alpha dt (h(y) + Delta_i(y) - margins),

linearised about the point y_p = y + J qd_prev dt the previous command leads
to, with h = max(h_c, h_f) the OR-composed field and Delta_i = h - h_i >= 0
(zero on the level attaining the maximum). `constraints.point_barrier`
states the rows, their margins and caps, and the property they give: a
sample's h falls by at most a factor (1 - alpha dt) per tick, so none
reaches h = 0. The block is a `Constraint`: SafetyFilter stacks its rows
with the other barriers.

Samples on fr3_link0 get no rows: the base is fixed, no command moves them
(they sit in the table's buffer at h = 0 and would only make the QP
infeasible). They still appear in `min_h_per_group`.

The field levels are `GridField`s on any warp device (the filter node puts
them on the CPU). Per tick, the samples' kinematics give the joint poses and
the spatial Jacobian (`FR3Kinematics.joint_frames`, from the pinocchio pass
the filter's TCP already ran at that q); one recorded launch
moves the samples and samples the levels (`update`), one more writes every
row (`compute_qp_inequalities`, `barrier_rows.BarrierRowKernel`); `set_field`
packs the levels once. `bind_rows` lets the rows be written straight into
the filter's stacked QP (no copies); unbound, each build returns fresh
arrays. The numpy path (`SurfaceSampleSet.motion`,
`queries.sample_dual`, `PointBarrier.update_discrete`) is the same maths and
the tests' reference.

Staleness: `update(..., field_age_s)` lowers h by
`BarrierConfig.stale_margin_per_s * field_age_s` in every row (and in the
reported min h), so an older field asks for more clearance; as that margin
grows by stale_margin_per_s every second of age, each row's drift has
-stale_margin_per_s in it (the time derivative of the margin), so h - margin
is kept >= 0 while the field ages, not only at the age the rows were built.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from services.filter.barrier_rows import BarrierRowKernel, RowScalars
from services.filter.config import BarrierConfig
from services.filter.constraints.base import N_QD, N_VARS, Constraint, FilterState, Inequality
from services.filter.constraints.point_barrier import PointBarrier
from services.filter.finite import all_finite
from services.filter.surface_samples import SurfaceSampleSet
from services.poisson.queries import GridField
from vlpsa import fr3
from vlpsa.kinematics import FR3Kinematics

# rows that no command meets: what compute_qp_inequalities returns when the field is unusable there
_INFEASIBLE = Inequality(G=np.zeros((1, N_VARS)), h=np.array([-1.0]))


@dataclass(kw_only=True)
class BarrierUpdate:
    """What one `update` did. h values are those of the rows: composed h minus the stale margin.

    A plain record: `rows_ms` is filled in when the rows are built
    (`compute_qp_inequalities`), `active_rows` after the solve
    (`FieldBarrier.record_active_rows`).

    Attributes:
        n_points: N, sample points.
        n_row_points: M, the points with rows: all but those on the fixed base
            (fr3_link0), which no command moves (rows = L * M).
        n_levels: L, field levels.
        min_h: min over the M row points of the composed h - stale_margin (field units).
        min_h_per_group: the min over each sample group (`samples.group_names`:
            links, hand, fingers, held objects; fr3_link0 too, for information).
        stale_margin: stale_margin_per_s * field_age_s subtracted from h (field units).
        field_age_s: the field age the margin was computed from (s, >= 0).
        kinematics_ms: wall time of the joint poses + spatial Jacobian (pinocchio).
        query_ms: wall time of the sample kernel (points, every level).
        total_ms: wall time of the whole update.
        rows_ms: wall time of the last row build for this update; None before one.
        active_rows: rows of this block in the final (pruned) solve, set by the
            filter through `FieldBarrier.record_active_rows`; None until then.
    """

    n_points: int
    n_row_points: int
    n_levels: int
    min_h: float
    min_h_per_group: dict[str, float]
    stale_margin: float
    field_age_s: float
    kinematics_ms: float
    query_ms: float
    total_ms: float
    rows_ms: float | None = None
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
        config: barrier config (alpha, sample cover, margins, interpolant).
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
        self._has_row = np.zeros(0, dtype=bool)
        self._row_groups: list[int] | None = None
        self._gripper_width_m: float | None = None
        self._spatial: np.ndarray | None = None
        self._stale_margin = 0.0
        self._update_count = 0
        self._rows_key: tuple | None = None
        self._rows: Inequality | None = None
        self._scalars: RowScalars | None = None
        self._qdd_max = tuple(float(v) for v in fr3.QDD_MAX)
        self._bind_request: tuple[np.ndarray, np.ndarray] | None = None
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
        """The rows of the last build (`compute_qp_inequalities`), shape (L, M)."""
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

    @property
    def row_points(self) -> np.ndarray:
        """(N,) bool: the samples that have rows (all but those on the fixed base)."""
        return self._samples.point_joint > 0

    def set_field(self, levels: Sequence[GridField], gaps: Sequence[float] | None = None) -> None:
        """Store the latest field: 1 level (coarse) or 2 (coarse, fine).

        Args:
            levels: GridFields, coarse first.
            gaps: the message's per-level gap summaries (max Delta_i); kept for
                diagnostics only, the rows use the per-point Delta_i of the query.

        Costs one kernel launch per level (its nodes are packed for the
        per-tick kernels): a few ms for 50^3 + 55 x 60 x 55 nodes on a CPU.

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
        kernel = BarrierRowKernel(levels, self._config.interpolant)
        self._levels, self._level_gaps, self._rows_kernel = levels, gap_tuple, kernel
        self._layout_version = -1
        self._forget_rows()

    def clear_field(self) -> None:
        """Forget the field and the rows (the block is inactive again)."""
        self._levels, self._level_gaps, self._rows_kernel = (), (), None
        self._forget_rows()
        self.last_update = None

    def _forget_rows(self) -> None:
        self._barrier.clear()
        self._spatial, self._rows_key, self._rows = None, None, None

    def update(
        self, q: np.ndarray, gripper_width_m: float | None = None, field_age_s: float = 0.0
    ) -> BarrierUpdate | None:
        """Move the samples to q (7,) rad and sample the field there; None without a field.

        Args:
            q: joint positions, rad.
            gripper_width_m: finger opening (m); None keeps the last one set.
            field_age_s: age of the field (s); every row's h is lowered by
                `config.stale_margin_per_s * field_age_s`. A negative age (clock
                skew) counts as 0.

        Raises:
            ValueError: q of the wrong shape, a non-finite age, or non-finite
                field values at the samples (the rows are then dropped until the
                next good update).
        """
        kernel = self._rows_kernel
        if kernel is None:
            self._forget_rows()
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
        poses, spatial = samples.kinematics.joint_frames(q)
        if samples.layout_version != self._layout_version:
            kernel.set_samples(samples.local_points, samples.point_joint)
            self._layout_version = samples.layout_version
            self._groups = (samples.group_names, samples.group_starts)
            self._has_row = samples.point_joint > 0
            self._row_groups = _row_groups(self._has_row, self._groups[1])
            self._bind_kernel()
        kin_done = time.perf_counter()
        sampled = kernel.sample(poses, margin)
        query_done = time.perf_counter()
        self._forget_rows()
        h = sampled.h
        if not all_finite(sampled.level_h):
            raise ValueError("FieldBarrier.update: the field has non-finite values at the samples")
        self._spatial, self._stale_margin = spatial, margin
        self._update_count += 1
        names, starts = self._groups
        per_group = np.minimum.reduceat(h, starts).tolist() if h.size else []
        row_groups = self._row_groups
        if row_groups is not None:  # the row points are whole groups: min h from their minima (exact)
            min_h = min([per_group[i] for i in row_groups]) if row_groups else math.nan
        else:
            rows_h = h[self._has_row]
            min_h = float(rows_h.min()) if rows_h.size else math.nan
        end = time.perf_counter()
        self.last_update = BarrierUpdate(
            n_points=int(h.shape[0]),
            n_row_points=kernel.n_row_points,
            n_levels=kernel.n_levels,
            min_h=min_h,
            min_h_per_group=dict(zip(names, per_group, strict=True)),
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

    def row_scalars(self, dt_s: float) -> RowScalars:
        """The rows' scalars for control period dt_s (s) and the last update's stale margin."""
        config = self._config
        dt, margin = float(dt_s), self._stale_margin + config.clearance_margin
        last = self._scalars
        if last is not None and last.dt_s == dt and last.margin == margin:
            return last
        self._scalars = RowScalars(
            alpha_per_s=config.alpha_per_s,
            dt_s=dt,
            margin=margin,
            retreat_rad_s=config.retreat_rad_s,
            braking_share=config.braking_share,
            qdd_max=self._qdd_max,
            stale_rate_per_s=config.stale_margin_per_s,
        )
        return self._scalars

    def bind_rows(self, G: np.ndarray | None, h: np.ndarray | None) -> bool:
        """Build the rows into G (L M, 8) and h (L M,) (e.g. a slot of the filter's QP) from now on.

        The arrays are aliased: every later build overwrites them, and
        `compute_qp_inequalities` returns them (not copies). Only on the CPU
        and for the current row layout; a new layout (gripper width, held
        object, field) drops the binding. None unbinds.

        Returns:
            True when bound (False: the rows go to fresh arrays, as unbound).
        """
        self._bind_request = None if G is None or h is None else (G, h)
        self._rows_key = None  # the next build writes into the new target
        return self._bind_kernel()

    def _bind_kernel(self) -> bool:
        kernel, request = self._rows_kernel, self._bind_request
        if kernel is None or kernel.n_points < 0:
            return False
        bound = kernel.bind_rows(*(request if request is not None else (None, None)))
        if not bound:
            self._bind_request = None
        return bound

    def compute_qp_inequalities(self, state: FilterState, dt_s: float) -> Inequality | None:
        """The rows at the last `update`'s q for the previous command `state.qd_prev` and period dt_s.

        Built once per (update, qd_prev, dt_s): one launch. None without a
        field or before an update. A non-finite row (field values that are
        not finite where a command leads) gives one row no command meets, so
        the filter brakes. Fresh arrays per build, unless bound (`bind_rows`):
        then the bound arrays.

        Raises:
            ValueError: qd_prev not a finite (7,) vector or dt_s not finite and > 0.
        """
        kernel, spatial = self._rows_kernel, self._spatial
        if kernel is None or spatial is None:
            return None
        qd_prev = np.asarray(state.qd_prev, dtype=np.float64)
        if qd_prev.shape != (N_QD,) or not all_finite(qd_prev):
            raise ValueError(
                f"FieldBarrier: qd_prev must be a finite ({N_QD},) vector, got {state.qd_prev!r}"
            )
        dt = float(dt_s)
        if not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"FieldBarrier: dt_s must be finite and > 0, got {dt_s!r}")
        key = (self._update_count, qd_prev.tobytes(), dt)
        if key != self._rows_key:
            start = time.perf_counter()
            out = kernel.rows(spatial, qd_prev, self.row_scalars(dt))
            shape = (kernel.n_levels, kernel.n_row_points)
            if all_finite(out.rhs):  # the kernel marks a row with a non-finite entry by a NaN rhs
                bound = kernel.bound is not None
                G, h = (out.G, out.rhs) if bound else (out.G.copy(), out.rhs.copy())
                self._barrier.set_rows(G, h, shape, checked=True)
                self._rows = self._barrier.compute_qp_inequalities(state, dt)
            else:
                self._barrier.clear()
                self._rows = _INFEASIBLE
            self._rows_key = key
            if self.last_update is not None:
                self.last_update.rows_ms = (time.perf_counter() - start) * 1e3
        return self._rows


def _row_groups(has_row: np.ndarray, starts: np.ndarray) -> list[int] | None:
    """Indices of the sample groups with rows, or None unless every group is non-empty, all rows or none."""
    ends = np.append(starts[1:], has_row.shape[0])
    groups = []
    for index, (start, end) in enumerate(zip(starts.tolist(), ends.tolist(), strict=True)):
        if end <= start:
            return None
        rows = has_row[start:end]
        if rows.all():
            groups.append(index)
        elif rows.any():
            return None
    return groups
