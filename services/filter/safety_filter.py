"""The safety filter: VLA chunk + robot state -> safe joint velocity command (numpy in, numpy out).

Each tick solves the MC-CBF-QP of the paper on z = [qd (7), slack (1)]:

    min  0.5 qd^T W qd + 0.5 p slack^2
    s.t. dV/dt <= -gamma V + delta       (tracking CLF, services.filter.tracking)
         joint velocity / acceleration / position limit blocks
         barrier (CBF) blocks            (services.filter.field_barrier, when config.barrier.enabled)

The joint limit blocks use the FR3 datasheet values (vlpsa.fr3): |qd| within
a share of QD_MAX, the position-dependent velocity curve of libfranka's FR3
rate limiter, |qd - qd_prev| <= QDD_MAX dt and the position limits as
one-tick barriers. The objective pulls towards the CLF's resolved rate
qd_nom; the optimum under the CLF rows alone (the tracking command, in closed
form) is the command whenever it meets every limit and barrier row, and is then
returned without a solver call (minimal intervention, exactly).

Every failure brakes, never raises: unusable inputs (state, chunk, field; each
counted in `SafetyFilter.input_error_counts`), a stale chunk or field, an
infeasible QP, a solver failure, a solution that violates a row, an internal
error. Braking moves the last command towards zero by QDD_MAX * dt per joint,
the hardest stop the acceleration limit allows.
"""

from __future__ import annotations

import enum
import logging
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from services.filter.config import FilterConfig
from services.filter.constraints.acceleration_limit import AccelerationLimit
from services.filter.constraints.base import N_QD, N_VARS, SLACK_INDEX, Constraint, FilterState, Inequality
from services.filter.constraints.joint_position_limit import JointPositionLimit
from services.filter.constraints.position_velocity_limit import PositionVelocityLimit
from services.filter.constraints.velocity_limit import VelocityLimit
from services.filter.pruning import PrunedSolver, prunable_mask
from services.filter.qp.base import QPBackend, QPResult, QPStatus
from services.filter.qp.registry import make_backend
from services.filter.tracking import ClfRows, ClfTracking
from services.filter.trajectory import DesiredState, DesiredTrajectory, TrajectoryError
from vlpsa import fr3
from vlpsa.kinematics import FR3Kinematics
from vlpsa.types import ActionChunk

if TYPE_CHECKING:  # imported lazily: the field barrier pulls in warp and the surface samples
    from services.filter.field_barrier import FieldBarrier

_LOG = logging.getLogger(__name__)


class FilterStatus(enum.StrEnum):
    """Why the command is what it is."""

    OK = "ok"  # QP solved, command tracks the chunk within every constraint
    NO_CHUNK = "no_chunk"  # no (usable) chunk: brake
    CHUNK_STALE = "chunk_stale"  # past the chunk's end + chunk_grace_s: brake
    FIELD_STALE = "field_stale"  # barriers on and the safety field is missing or too old: brake
    BAD_FIELD = "bad_field"  # the field barrier rejected the field (non-finite values): brake
    INFEASIBLE_BRAKE = "infeasible_brake"  # QP infeasible or solver failed: brake
    NO_STATE = "no_state"  # robot state or time missing / malformed / non-finite: brake
    DISABLED = "disabled"  # filter switched off by `set_enabled(False)`: brake


@dataclass(frozen=True, kw_only=True)
class FilterDiagnostics:
    """What one tick did. NaN marks values not computed on this tick.

    Attributes:
        status: outcome.
        healthy: True only for OK (the command is a solved, verified QP solution).
        detail: human-readable reason for non-OK statuses.
        solve_ms: QP solve wall time (ms); the feasibility check alone when the
            tracking command met every row.
        clf_slack: delta, the CLF relaxation in V-rate units (1/s * V).
        clf_value: V = 0.5 e^T K e.
        position_error_m: |p_d - p|.
        rotation_error_rad: angle of R_d R^T.
        n_constraints: QP inequality rows.
        barrier_enabled: barrier blocks were part of the QP.
        qd_nominal: (7,) rad/s, the tracking command: the QP's optimum under the
            CLF rows alone, no limits, no barriers (`ClfRows.tracking_command`);
            qd_cmd equals it whenever no limit or barrier row is active.
        qd_cmd: (7,) rad/s, the command sent.
        desired_position: (3,) m, x_d(t) position in world.
        chunk_age_s: time_s - chunk.start_time_s, None without chunk.
        field_age_s: time_s - field_stamp_s, None without field.
        barrier_update_ms: FieldBarrier.update wall time (ms), NaN when the field barrier is off.
        barrier_min_h: min over the surface samples of the h the barrier rows use
            (composed h less the stale-field margin), NaN when not computed.
        barrier_min_h_per_group: the same min per sample group (robot link, hand,
            finger or held object), from the field barrier's last update; empty
            when not computed.
        barrier_rows_used: field barrier rows given to the solver (the pruned
            solve's last round); 0 without the field barrier or when the
            tracking command met every row (no solver call).
        active_rows: CLF, limit and barrier rows active at the solution
            (h - G z <= qp.active_tol; the slack >= 0 row is not counted).
        active_blocks: block name -> its active rows, only blocks with some.
        intervention_norm: |qd_cmd - qd_nominal| (rad/s): what the limits and
            barriers (or the brake) changed; NaN without a nominal.
        input_errors: ticks rejected for unusable inputs so far (state, chunk, field).
    """

    status: FilterStatus
    healthy: bool
    detail: str
    barrier_enabled: bool
    qd_cmd: np.ndarray
    qd_nominal: np.ndarray
    desired_position: np.ndarray
    solve_ms: float = math.nan
    clf_slack: float = math.nan
    clf_value: float = math.nan
    position_error_m: float = math.nan
    rotation_error_rad: float = math.nan
    n_constraints: int = 0
    chunk_age_s: float | None = None
    field_age_s: float | None = None
    barrier_update_ms: float = math.nan
    barrier_min_h: float = math.nan
    barrier_min_h_per_group: Mapping[str, float] = field(default_factory=dict)
    barrier_rows_used: int = 0
    active_rows: int = 0
    active_blocks: Mapping[str, int] = field(default_factory=dict)
    intervention_norm: float = math.nan
    input_errors: int = 0


@dataclass(frozen=True, kw_only=True)
class FilterOutput:
    """One tick's command.

    Attributes:
        qd_cmd: (7,) joint velocity command, rad/s.
        gripper_closed: the chunk's gripper intent, None when not tracking (keep as is).
        diagnostics: how it was obtained.
    """

    qd_cmd: np.ndarray
    gripper_closed: bool | None
    diagnostics: FilterDiagnostics


@dataclass(frozen=True, kw_only=True)
class FilterQP:
    """The QP of one tick: min 0.5 z^T P z + q^T z s.t. G z <= h, z = [qd (7), slack].

    Attributes:
        P: (8, 8).
        q: (8,).
        G: (m, 8).
        h: (m,).
        rows: block name -> slice of its rows in G / h.
    """

    P: np.ndarray
    q: np.ndarray
    G: np.ndarray
    h: np.ndarray
    rows: dict[str, slice]


def build_filter_qp(
    blocks: Sequence[tuple[str, Inequality | None]],
    *,
    joint_velocity_weight: float,
    slack_weight: float,
    nominal_qd: np.ndarray | None = None,
) -> FilterQP:
    """Stack named inequality blocks under the filter objective.

    Args:
        blocks: (name, rows or None) in order; None blocks are skipped.
        joint_velocity_weight: w in 0.5 * w * |qd - nominal_qd|^2.
        slack_weight: p.
        nominal_qd: (7,) rad/s the objective pulls towards (zero if None).
    """
    P = np.zeros((N_VARS, N_VARS))
    P[np.arange(N_QD), np.arange(N_QD)] = joint_velocity_weight
    P[SLACK_INDEX, SLACK_INDEX] = slack_weight
    rows: dict[str, slice] = {}
    Gs, hs, start = [], [], 0
    for name, block in blocks:
        if block is None or block.n_rows == 0:
            continue
        rows[name] = slice(start, start + block.n_rows)
        start += block.n_rows
        Gs.append(block.G)
        hs.append(block.h)
    G = np.vstack(Gs) if Gs else np.zeros((0, N_VARS))
    h = np.concatenate(hs) if hs else np.zeros(0)
    q = np.zeros(N_VARS)
    if nominal_qd is not None:
        q[:N_QD] = -joint_velocity_weight * np.asarray(nominal_qd, dtype=float)
    return FilterQP(P=P, q=q, G=G, h=h, rows=rows)


def brake_command(qd_prev: np.ndarray, dt_s: float, qdd_max: np.ndarray = fr3.QDD_MAX) -> np.ndarray:
    """(7,) rad/s: qd_prev moved towards zero by at most qdd_max * dt per joint."""
    step = qdd_max * dt_s
    return qd_prev - np.clip(qd_prev, -step, step)


INPUT_ERROR_KINDS: tuple[str, ...] = ("state", "chunk", "field")
# A tracking command within this of every row is taken as the QP's exact optimum (round-off only).
_EXACT_TOL = 1e-12


def _finite_scalar(value: object) -> float | None:
    try:
        number = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError, OverflowError):
        return None
    return number if math.isfinite(number) else None


def _age(time_s: float, stamp_s: object) -> float:
    """time_s - stamp_s, NaN when the stamp is not a finite number."""
    stamp = _finite_scalar(stamp_s)
    return math.nan if stamp is None else time_s - stamp


def _checked_vector(value: object, size: int) -> tuple[np.ndarray | None, str]:
    """(array, "") for a finite (size,) vector, else (None, what is wrong with it)."""
    if value is None:
        return None, "is missing"
    try:
        array = np.array(value, dtype=float)
    except (TypeError, ValueError, OverflowError):
        return None, "is not numeric"
    if array.shape != (size,):
        return None, f"has shape {array.shape}, expected ({size},)"
    if not np.all(np.isfinite(array)):
        return None, "has non-finite entries"
    return array, ""


class SafetyFilter:
    """CLF tracking of VLA chunks under joint limits and CBF barriers.

    Stateful only in the last command (for the acceleration limit and the
    brake), the cached trajectory of the current chunk, the QP backend's
    workspace, the enabled flag and the input error counters. `step` never raises.
    """

    def __init__(
        self,
        config: FilterConfig,
        kinematics: FR3Kinematics,
        *,
        barriers: Sequence[Constraint] = (),
        backend: QPBackend | None = None,
    ) -> None:
        """Args:
        config: filter config.
        kinematics: FR3 kinematics in world (the chunk's frame).
        barriers: extra blocks stacked after the limits while
            `config.barriers_enabled` (CBF rows).
        backend: QP backend; by default `config.qp.backend` from the registry.

        With `config.barrier.enabled`, a FieldBarrier is added to `barriers`
        (unless one was passed), updated at q every tick before the QP is
        built, and the QP is solved through a PrunedSolver when
        `config.barrier.prune_rows` is set. Otherwise nothing changes.

        Raises:
            ConfigError: unknown backend name.
        """
        self._config = config
        self._kinematics = kinematics
        self._backend = backend if backend is not None else make_backend(config.qp.backend)
        self._tracking = ClfTracking(config.tracking)
        limits = config.limits
        self._limits: tuple[Constraint, ...] = (
            VelocityLimit(scale=config.tracking.velocity_limit_scale),
            PositionVelocityLimit(tolerance_rad_s=limits.position_velocity_tolerance_rad_s),
            AccelerationLimit(),
            JointPositionLimit(
                margin_rad=limits.position_margin_rad, braking_fraction=limits.braking_fraction
            ),
        )
        self._barriers: list[Constraint] = list(barriers)
        self._field_barrier: FieldBarrier | None = None
        self._pruned: PrunedSolver | None = None
        self._z_last: np.ndarray | None = None
        if config.barrier.enabled:
            self._setup_field_barrier(kinematics)
        self._enabled = True
        self._qd_last: np.ndarray | None = None
        self._chunk: ActionChunk | None = None
        self._trajectory: DesiredTrajectory | None = None
        self._bad_chunk: tuple[ActionChunk, str] | None = None
        self._input_errors = dict.fromkeys(INPUT_ERROR_KINDS, 0)

    @property
    def config(self) -> FilterConfig:
        return self._config

    @property
    def backend(self) -> QPBackend:
        return self._backend

    @property
    def limits(self) -> tuple[Constraint, ...]:
        """The joint limit blocks, in QP row order."""
        return self._limits

    @property
    def field_barrier(self) -> FieldBarrier | None:
        """The full-body field barrier, None unless `config.barrier.enabled`."""
        return self._field_barrier

    @property
    def input_error_counts(self) -> dict[str, int]:
        """Ticks braked for unusable inputs, per kind ("state", "chunk", "field"), since construction."""
        return dict(self._input_errors)

    def _setup_field_barrier(self, kinematics: FR3Kinematics) -> None:
        from services.filter.field_barrier import FieldBarrier

        found = [b for b in self._barriers if isinstance(b, FieldBarrier)]
        if found:
            self._field_barrier = found[0]
        else:
            self._field_barrier = FieldBarrier(self._config.barrier, kinematics)
            self._barriers.append(self._field_barrier)
        k = self._config.barrier.prune_rows
        if k is not None:
            refine = make_backend(self._config.qp.backend)
            self._pruned = PrunedSolver(self._backend, max_rows=k, refine_backend=refine)

    @property
    def barriers(self) -> list[Constraint]:
        """Barrier blocks (mutable list; stacked after the limits when barriers are enabled)."""
        return self._barriers

    def set_enabled(self, enabled: bool) -> None:
        """Switch the filter on or off; while off, every step brakes with DISABLED."""
        self._enabled = bool(enabled)

    def reset(self) -> None:
        """Forget the last command and chunk (the next step starts from qd_measured); counters stay."""
        self._qd_last = None
        self._chunk = None
        self._trajectory = None
        self._bad_chunk = None
        self._z_last = None

    def build_qp(self, state: FilterState, clf: ClfRows) -> FilterQP:
        """The tick's QP from the CLF rows and every active block."""
        dt = self._config.control_dt_s
        blocks: list[tuple[str, Inequality | None]] = [("clf", clf.inequality)]
        blocks += [(block.name, block.compute_qp_inequalities(state, dt)) for block in self._limits]
        if self._config.barriers_enabled:
            blocks += [
                (name, block.compute_qp_inequalities(state, dt))
                for name, block in zip(self._barrier_block_names(), self._barriers, strict=True)
            ]
        return build_filter_qp(
            blocks,
            joint_velocity_weight=self._config.tracking.joint_velocity_weight,
            slack_weight=self._config.tracking.slack_weight,
            nominal_qd=clf.nominal_qd,
        )

    def step(
        self,
        time_s: float,
        q: np.ndarray | None,
        qd_measured: np.ndarray | None,
        chunk: ActionChunk | None,
        field_stamp_s: float | None,
        gripper_width_m: float | None = None,
    ) -> FilterOutput:
        """One control tick.

        Args:
            time_s: current time (s), on the clock of the chunk and field stamps.
            q: (7,) measured joint positions, rad.
            qd_measured: (7,) measured joint velocities, rad/s; used only as the
                previous command on the first tick (after `reset`).
            chunk: the latest EE_POSE_ABS chunk, None if none has arrived.
            field_stamp_s: stamp of the safety field the barriers use (s), None if none.
            gripper_width_m: finger opening (m) for the field barrier's finger samples;
                None keeps the last one (ignored without field barrier).

        Returns:
            The command; never raises. Anything but OK is the brake of the last command.
        """
        if self._qd_last is not None:
            qd_prev = self._qd_last
        else:
            qd_meas, _ = _checked_vector(qd_measured, N_QD)
            qd_prev = qd_meas if qd_meas is not None else np.zeros(N_QD)
        try:
            return self._step(time_s, q, qd_measured, qd_prev, chunk, field_stamp_s, gripper_width_m)
        except Exception as exc:  # the filter must answer every tick; a bug here brakes, loudly
            _LOG.exception("safety filter tick failed; braking")
            detail = f"internal error: {type(exc).__name__}: {exc}"
            return self._brake(qd_prev, FilterStatus.INFEASIBLE_BRAKE, detail)

    def _step(
        self,
        time_s: object,
        q: object,
        qd_measured: object,
        qd_prev: np.ndarray,
        chunk: ActionChunk | None,
        field_stamp_s: float | None,
        gripper_width_m: float | None,
    ) -> FilterOutput:
        problem = self._state_problem(time_s, q, qd_measured, gripper_width_m)
        if problem:
            return self._reject("state", qd_prev, FilterStatus.NO_STATE, problem)
        time_ok = float(time_s)  # type: ignore[arg-type]
        q_ok = np.array(q, dtype=float)
        if not self._enabled:
            return self._brake(qd_prev, FilterStatus.DISABLED, "filter disabled")
        chunk_age = None if chunk is None else _age(time_ok, chunk.start_time_s)
        field_age = None if field_stamp_s is None else _age(time_ok, field_stamp_s)
        ages = {"chunk_age_s": chunk_age, "field_age_s": field_age}
        trajectory, reason = self._trajectory_for(chunk)
        if trajectory is None:
            if chunk is None:
                return self._brake(qd_prev, FilterStatus.NO_CHUNK, reason, **ages)
            return self._reject("chunk", qd_prev, FilterStatus.NO_CHUNK, reason, **ages)
        if time_ok > trajectory.end_time_s + self._config.chunk_grace_s:
            detail = f"chunk ended {time_ok - trajectory.end_time_s:.3f} s ago"
            return self._brake(qd_prev, FilterStatus.CHUNK_STALE, detail, **ages)
        field_problem = self._field_problem(field_age)
        if field_problem:
            if field_age is not None and not math.isfinite(field_age):
                return self._reject("field", qd_prev, FilterStatus.FIELD_STALE, field_problem, **ages)
            return self._brake(qd_prev, FilterStatus.FIELD_STALE, field_problem, **ages)
        if self._field_barrier is not None and not self._field_barrier.has_field:
            detail = "field barrier has no decoded safety field"
            return self._brake(qd_prev, FilterStatus.FIELD_STALE, detail, **ages)
        width = None if gripper_width_m is None or self._field_barrier is None else float(gripper_width_m)
        # an unknown age (no stamp while the age check is off) counts as a fresh field
        known_age = field_age if field_age is not None and math.isfinite(field_age) else 0.0
        return self._track(time_ok, q_ok, qd_prev, trajectory, ages, width, known_age)

    def _state_problem(self, time_s: object, q: object, qd_measured: object, gripper_width_m: object) -> str:
        """Empty for a usable state, else what is wrong with it."""
        if _finite_scalar(time_s) is None:
            return "time_s is missing, not a number or non-finite"
        for name, value in (("q", q), ("qd_measured", qd_measured)):
            _, problem = _checked_vector(value, N_QD)
            if problem:
                return f"{name} {problem}"
        if (
            self._field_barrier is not None
            and gripper_width_m is not None
            and _finite_scalar(gripper_width_m) is None
        ):
            return "gripper_width_m is not a finite number"
        return ""

    def _track(
        self,
        time_s: float,
        q: np.ndarray,
        qd_prev: np.ndarray,
        trajectory: DesiredTrajectory,
        ages: dict[str, float | None],
        gripper_width_m: float | None,
        field_age_s: float,
    ) -> FilterOutput:
        desired = trajectory.sample(time_s)
        position, rotation = self._kinematics.tcp_pose(q)
        jacobian = self._kinematics.tcp_jacobian(q)
        clf = self._tracking.compute(position, rotation, jacobian, desired)
        tracking = self._config.tracking
        qd_tracking, slack_tracking = clf.tracking_command(
            tracking.joint_velocity_weight, tracking.slack_weight
        )
        measured: dict[str, object] = {
            "clf_value": clf.value,
            "position_error_m": clf.position_error_m,
            "rotation_error_rad": clf.rotation_error_rad,
            "qd_nominal": qd_tracking,
            "desired_position": desired.position,
            **ages,
        }
        if self._field_barrier is not None:
            problem = self._update_barrier(self._field_barrier, q, gripper_width_m, field_age_s, measured)
            if problem:
                return self._reject("field", qd_prev, FilterStatus.BAD_FIELD, problem, **measured)
        qp = self.build_qp(FilterState(time_s=time_s, q=q, qd_prev=qd_prev), clf)
        measured["n_constraints"] = int(qp.h.shape[0])
        bad_block = _non_finite_block(qp)
        if bad_block in self._barrier_block_names():
            detail = f"barrier block {bad_block} has non-finite rows"
            return self._reject("field", qd_prev, FilterStatus.BAD_FIELD, detail, **measured)
        if bad_block:
            detail = f"block {bad_block} has non-finite rows"
            return self._brake(qd_prev, FilterStatus.INFEASIBLE_BRAKE, detail, **measured)
        return self._solve_and_check(
            qp, clf, desired, qd_prev, np.append(qd_tracking, slack_tracking), measured
        )

    def _solve_and_check(
        self,
        qp: FilterQP,
        clf: ClfRows,
        desired: DesiredState,
        qd_prev: np.ndarray,
        z_tracking: np.ndarray,
        measured: dict[str, object],
    ) -> FilterOutput:
        """Solve, verify the answer against every row, and command it; brake on any failure."""
        result, rows_used = self._solve(qp, z_tracking)
        measured["solve_ms"] = result.solve_ms
        if self._field_barrier is not None:
            measured["barrier_rows_used"] = rows_used
            self._field_barrier.record_active_rows(rows_used)
        if not result.ok:
            detail = f"QP {result.status.value} ({result.detail})"
            return self._brake(qd_prev, FilterStatus.INFEASIBLE_BRAKE, detail, **measured)
        violation = float(np.max(qp.G @ result.x - qp.h, initial=0.0))
        if not violation <= self._config.qp.constraint_tol:  # also catches NaN
            detail = f"QP solution violates a row by {violation:.3g}"
            return self._brake(qd_prev, FilterStatus.INFEASIBLE_BRAKE, detail, **measured)
        qd_cmd = result.x[:N_QD].copy()
        self._qd_last = qd_cmd
        if self._field_barrier is not None:
            self._z_last = result.x.copy()
        active = self._active_blocks(qp, result.x)
        diagnostics = FilterDiagnostics(
            status=FilterStatus.OK,
            healthy=True,
            detail="",
            barrier_enabled=self._barriers_active(),
            qd_cmd=qd_cmd,
            clf_slack=float(result.x[SLACK_INDEX]) * clf.row_scale,
            active_rows=sum(active.values()),
            active_blocks=active,
            intervention_norm=float(np.linalg.norm(qd_cmd - z_tracking[:N_QD])),
            input_errors=sum(self._input_errors.values()),
            **measured,  # type: ignore[arg-type]
        )
        gripper = desired.gripper >= self._config.gripper_close_threshold
        return FilterOutput(qd_cmd=qd_cmd, gripper_closed=gripper, diagnostics=diagnostics)

    def _update_barrier(
        self,
        barrier: FieldBarrier,
        q: np.ndarray,
        gripper_width_m: float | None,
        field_age_s: float,
        measured: dict[str, object],
    ) -> str:
        """Update `barrier` at q, its figures into `measured`; "" or why the field is unusable."""
        start = time.perf_counter()
        try:
            update = barrier.update(q, gripper_width_m, field_age_s=field_age_s)
        except ValueError as exc:  # the field is unusable: non-finite values at the samples
            return f"field barrier rejected the field: {exc}"
        finally:
            measured["barrier_update_ms"] = (time.perf_counter() - start) * 1e3
        if update is not None:
            measured["barrier_min_h"] = update.min_h
            measured["barrier_min_h_per_group"] = dict(update.min_h_per_group)
        return ""

    def _solve(self, qp: FilterQP, z_tracking: np.ndarray) -> tuple[QPResult, int]:
        """(the QP's optimum, barrier rows given to the solver).

        When the tracking command z_tracking (the optimum under the CLF rows
        alone) meets every row it is the optimum of the whole QP, returned
        exactly and without a solver call (0 rows). Otherwise the backend
        solves, through the PrunedSolver when the field barrier is on and
        pruning is configured.
        """
        start = time.perf_counter()
        if np.all(qp.G @ z_tracking - qp.h <= _EXACT_TOL):
            solve_ms = (time.perf_counter() - start) * 1e3
            return QPResult(
                x=z_tracking, status=QPStatus.SOLVED, solve_ms=solve_ms, detail="tracking command"
            ), 0
        mask = prunable_mask(qp, self._barrier_block_names())
        if self._pruned is None or not np.any(mask):
            return self._backend.solve(qp.P, qp.q, qp.G, qp.h), int(mask.sum())
        pruned = self._pruned.solve(qp, mask, self._z_last)
        return pruned.result, int(mask[pruned.rows_used].sum())

    def _active_blocks(self, qp: FilterQP, z: np.ndarray) -> dict[str, int]:
        """Block name -> its rows with h - G z <= active_tol, for blocks with some.

        The CLF block counts its CLF row only (not slack >= 0). With no limit
        or barrier row active the solution is the tracking command.
        """
        slack = qp.h - qp.G @ z
        tol = self._config.qp.active_tol
        counts = {}
        for name, rows in qp.rows.items():
            block = slack[rows.start : rows.start + 1] if name == "clf" else slack[rows]
            n = int(np.count_nonzero(block <= tol))
            if n:
                counts[name] = n
        return counts

    def _barrier_block_names(self) -> list[str]:
        return [f"{block.name}[{i}]" for i, block in enumerate(self._barriers)]

    def _trajectory_for(self, chunk: ActionChunk | None) -> tuple[DesiredTrajectory | None, str]:
        if chunk is None:
            return None, "no chunk received"
        if chunk is self._chunk and self._trajectory is not None:
            return self._trajectory, ""
        if self._bad_chunk is not None and chunk is self._bad_chunk[0]:
            return None, self._bad_chunk[1]
        try:
            trajectory = DesiredTrajectory.from_chunk(chunk)
        except TrajectoryError as exc:
            self._bad_chunk = (chunk, f"unusable chunk: {exc}")
            return None, self._bad_chunk[1]
        self._chunk, self._trajectory = chunk, trajectory
        return trajectory, ""

    def _field_problem(self, field_age: float | None) -> str:
        max_age = self._config.field_max_age_s
        if not self._config.barriers_enabled or max_age is None:
            return ""
        if field_age is None:
            return "no safety field received"
        if not math.isfinite(field_age):
            return "field stamp is non-finite"
        if field_age > max_age:
            return f"field is {field_age:.3f} s old (max {max_age:.3f} s)"
        return ""

    def _barriers_active(self) -> bool:
        return self._config.barriers_enabled and bool(self._barriers)

    def _reject(
        self, kind: str, qd_prev: np.ndarray, status: FilterStatus, detail: str, **measured: object
    ) -> FilterOutput:
        """Count an input error of `kind` and brake."""
        self._input_errors[kind] += 1
        return self._brake(qd_prev, status, detail, **measured)

    def _brake(
        self, qd_prev: np.ndarray, status: FilterStatus, detail: str, **measured: object
    ) -> FilterOutput:
        qd_cmd = brake_command(qd_prev, self._config.control_dt_s)
        self._qd_last = qd_cmd
        nan3, nan7 = np.full(3, np.nan), np.full(N_QD, np.nan)
        fields = {"qd_nominal": nan7, "desired_position": nan3, **measured}
        nominal = np.asarray(fields["qd_nominal"], dtype=float)
        diagnostics = FilterDiagnostics(
            status=status,
            healthy=False,
            detail=detail,
            barrier_enabled=self._barriers_active(),
            qd_cmd=qd_cmd,
            intervention_norm=float(np.linalg.norm(qd_cmd - nominal)),  # NaN without a nominal
            input_errors=sum(self._input_errors.values()),
            **fields,  # type: ignore[arg-type]
        )
        return FilterOutput(qd_cmd=qd_cmd, gripper_closed=None, diagnostics=diagnostics)


def _non_finite_block(qp: FilterQP) -> str:
    """Name of the first block with a non-finite entry in G or h, "" when all are finite."""
    if np.all(np.isfinite(qp.G)) and np.all(np.isfinite(qp.h)):
        return ""
    for name, rows in qp.rows.items():
        if not (np.all(np.isfinite(qp.G[rows])) and np.all(np.isfinite(qp.h[rows]))):
            return name
    return "?"
