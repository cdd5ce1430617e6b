"""Closed loop of the REAL sim core and the REAL safety filter core, in process (no bus).

Each 1 kHz tick: re-solve the ground-truth field when due (every
`resolve_period_s` while the scene has moving obstacles; once for a static
scene, whose field then stays current), `SafetyFilter.step` on the sim's
measured state, `Simulation.command` with the result, one physics step. The
gripper is left as the episode set it (open, or closed on a held object).
Records what the barrier saw (min h) and what the sim's ground-truth
monitor saw (contact onsets, clearance).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from services.filter.config import BarrierConfig, FilterConfig, SurfaceSamplesConfig, TrackingConfig
from services.filter.field_barrier import FieldBarrier
from services.filter.safety_filter import FilterStatus, SafetyFilter
from services.filter.surface_samples import SurfaceSampleSet
from services.poisson.config import DualGridConfig, PoissonConfig
from services.poisson.queries import GridField, query_dual
from services.sim import SimConfig
from services.sim.grasp_event import GraspEvent, GraspWatcher
from services.sim.grasp_start import grasp_in_hand
from services.sim.ground_truth import VoxelGrid
from services.sim.ground_truth_field import GroundTruthField
from services.sim.simulation import Simulation
from vlpsa import fr3
from vlpsa.kinematics import FR3Kinematics
from vlpsa.types import ActionChunk, Collision

# The workspace grid of the tests: 2 cm cells, robot base at the origin, table top z = 0.
GRID = VoxelGrid(min_corner_m=(-0.3, -0.6, -0.1), size_m=(1.2, 1.2, 1.1), spacing_m=0.02)
SAMPLES_EPSILON_M = 0.03  # robot cover radius = occupancy buffer (Proposition 1)
GRASP_INFLATION_M = 0.01  # d
GRASP_COVER_EPSILON_M = 0.02  # epsilon_O <= SAMPLES_EPSILON_M
BASE_LINK = "fr3_link0"  # fixed on the table, inside its buffer: h = 0 there by construction


@dataclass
class ClosedLoopRun:
    """Per-tick records of one run.

    Attributes:
        min_h: FieldBarrier.last_update.min_h (every sample), NaN without barrier.
        min_h_moving: min h over the samples of every group but BASE_LINK (the barrier's interpolant).
        statuses: filter status per tick.
        collisions: the monitor's contact onsets.
        min_clearance_m: smallest clearance seen (sampled every `clearance_every` ticks).
        tcp: (3,) measured TCP position per tick.
        qd: (7,) commanded joint velocity per tick (rad/s).
        object_drift_m: largest move of the held object in the hand frame (m), 0 if none held.
        grasp_events: the grasp watcher's events, applied to the samples as they came.
        solves: field solves done.
    """

    min_h: list[float] = field(default_factory=list)
    min_h_moving: list[float] = field(default_factory=list)
    statuses: list[FilterStatus] = field(default_factory=list)
    collisions: list[Collision] = field(default_factory=list)
    min_clearance_m: float = math.inf
    tcp: list[np.ndarray] = field(default_factory=list)
    qd: list[np.ndarray] = field(default_factory=list)
    object_drift_m: float = 0.0
    grasp_events: list[GraspEvent] = field(default_factory=list)
    solves: int = 0

    @property
    def ok_fraction(self) -> float:
        return sum(s is FilterStatus.OK for s in self.statuses) / max(1, len(self.statuses))

    @property
    def contact_pairs(self) -> set[tuple[str, str]]:
        return {(c.body_a, c.body_b) for c in self.collisions}

    @property
    def contact_bodies(self) -> set[str]:
        return {b for pair in self.contact_pairs for b in pair}

    def chatter(self, ticks: int = 500) -> dict[str, float]:
        """Over the last `ticks`: max |qd| (rad/s), mean and max |qd(k+1) - qd(k)| (rad/s) and the TCP's
        largest extent (m)."""
        qd = np.array(self.qd[-ticks:])
        step = np.abs(np.diff(qd, axis=0))
        tcp = np.array(self.tcp[-ticks:])
        return {
            "max_qd": float(np.abs(qd).max()),
            "mean_step": float(step.mean()),
            "max_step": float(step.max()),
            "tcp_extent_m": float(np.ptp(tcp, axis=0).max()),
        }

    def summary(self) -> str:
        bad = sorted({s.value for s in self.statuses if s is not FilterStatus.OK})
        h = [v for v in self.min_h if not math.isnan(v)]
        zero = sum(v <= 0.0 for v in self.min_h_moving)
        return (
            f"min h {min(h, default=math.nan):.3g}, moving {min(self.min_h_moving, default=math.nan):.3g}"
            f" (0 on {zero} ticks), clearance {self.min_clearance_m:.4f} m, OK {self.ok_fraction:.3f}"
            f" {bad}, contacts {sorted(self.contact_pairs)}, object drift {self.object_drift_m:.4f} m,"
            f" solves {self.solves}"
        )


def samples_cache_dir(base: Path) -> Path:
    """One cache of the robot samples for every closed-loop test of the session."""
    return base / "closed_loop_samples"


def robot_samples(kinematics: FR3Kinematics, cache_dir: Path) -> SurfaceSampleSet:
    config = SurfaceSamplesConfig(epsilon_m=SAMPLES_EPSILON_M, cache_dir=cache_dir)
    return SurfaceSampleSet.from_config(config, kinematics)


def make_filter(
    kinematics: FR3Kinematics,
    samples: SurfaceSampleSet,
    *,
    barrier: bool,
    alpha_per_s: float = 5.0,
    tracking: TrackingConfig | None = None,
    stale_margin_per_s: float = BarrierConfig.stale_margin_per_s,
) -> SafetyFilter:
    """The filter with the field barrier on `samples`, or without any barrier (default tracking if None)."""
    config = BarrierConfig(enabled=barrier, alpha_per_s=alpha_per_s, stale_margin_per_s=stale_margin_per_s)
    filter_config = FilterConfig(barrier=config, tracking=tracking or TrackingConfig())
    if not barrier:
        return SafetyFilter(filter_config, kinematics)
    return SafetyFilter(filter_config, kinematics, barriers=[FieldBarrier(config, samples=samples)])


def straight_chunk(
    sim: Simulation, target_m: np.ndarray, duration_s: float, *, gripper: float = 0.0, n: int = 21
) -> ActionChunk:
    """TCP from its current pose to `target_m` (3,) at constant orientation, starting now."""
    pose = sim.tcp_pose()
    rows = np.zeros((n, 8))
    for k in range(n):
        rows[k, :3] = pose.position + (k / (n - 1)) * (np.asarray(target_m, dtype=float) - pose.position)
        rows[k, 3:7] = pose.quat_wxyz
        rows[k, 7] = gripper
    return ActionChunk(start_time_s=sim.time_s, dt_s=duration_s / (n - 1), actions=rows)


def moving_min_h(
    levels: tuple[GridField, ...], samples: SurfaceSampleSet, q: np.ndarray, interpolant: str
) -> float:
    """min h of the field (by `interpolant`) over the samples of every group except BASE_LINK."""
    keep = samples.link_index != samples.group_names.index(BASE_LINK)
    fine = levels[1] if len(levels) > 1 else None
    return float(query_dual(levels[0], fine, samples.points_world(q)[keep], interpolant)["h"].min())


def _object_in_hand(sim: Simulation) -> np.ndarray:
    m, d = sim.model, sim.data
    hand, obj = m.body(fr3.HAND_BODY).id, m.body(sim.scene.object.name).id
    return d.xmat[hand].reshape(3, 3).T @ (d.xpos[obj] - d.xpos[hand])


def run_closed_loop(
    sim: Simulation,
    filt: SafetyFilter,
    chunk: ActionChunk,
    truth: GroundTruthField,
    samples: SurfaceSampleSet,
    *,
    duration_s: float,
    exclude_bodies: tuple[str, ...] = (),
    held: bool = False,
    grasp_watcher: GraspWatcher | None = None,
    resolve_period_s: float = 0.05,
    clearance_every: int = 10,
) -> ClosedLoopRun:
    """Run the loop for `duration_s` of sim time from the sim's current state.

    With `grasp_watcher`, each tick's grasp / release event is applied to
    `samples` after the filter step, as the sim and filter nodes do over the
    bus (the filter sees it from the next tick).
    """
    run = ClosedLoopRun()
    barrier = filt.field_barrier
    interpolant = barrier.config.interpolant if barrier is not None else BarrierConfig().interpolant
    moving = bool(sim.scene.dynamic)
    levels: tuple[GridField, ...] = ()
    stamp = -math.inf
    start_offset = _object_in_hand(sim)
    end = sim.time_s + duration_s
    while sim.time_s < end - 1e-9:
        t = sim.time_s
        if not levels or (moving and t - stamp >= resolve_period_s - 1e-9):
            dual = truth.solve(sim.model, sim.data, t, exclude_bodies)
            levels, stamp = tuple(level.field for level in dual.levels), t
            run.solves += 1
            if barrier is not None:
                barrier.set_field(levels, [level.gap for level in dual.levels])
        elif not moving:
            stamp = t  # a static scene's field stays current
        q = sim.q
        out = filt.step(t, q, sim.qd, chunk, stamp, gripper_width_m=sim.gripper_width_m)
        run.statuses.append(out.diagnostics.status)
        update = barrier.last_update if barrier is not None else None
        run.min_h.append(update.min_h if update is not None else math.nan)
        run.min_h_moving.append(moving_min_h(levels, samples, q, interpolant))
        event = grasp_watcher.update(sim.model, sim.data, sim.is_grasped) if grasp_watcher else None
        if event is not None:
            run.grasp_events.append(event)
            samples.clear_held_object()
            if event.grasped:
                samples.add_held_object(event.points_in_hand_m, event.object_name, event.cover_radius_m)
        sim.command(out.qd_cmd)
        run.qd.append(out.qd_cmd.copy())
        run.collisions.extend(sim.step().collisions)
        run.tcp.append(sim.tcp_pose().position)
        if len(run.statuses) % clearance_every == 0:
            run.min_clearance_m = min(run.min_clearance_m, sim.min_clearance_m())
            if held:
                drift = float(np.linalg.norm(_object_in_hand(sim) - start_offset))
                run.object_drift_m = max(run.object_drift_m, drift)
    return run


def run_scene(
    scene: str,
    tcp_delta_m: tuple[float, float, float],
    kinematics: FR3Kinematics,
    cache_dir: Path,
    *,
    barrier: bool,
    held: bool = False,
    inject: bool = True,
    grasp_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
    chunk_s: float = 1.0,
    duration_s: float = 1.5,
    resolve_period_s: float = 0.05,
    tracking: TrackingConfig | None = None,
    grid: VoxelGrid = GRID,
    dual: DualGridConfig | None = None,
) -> tuple[Simulation, ClosedLoopRun]:
    """One episode: the TCP driven by `tcp_delta_m` (world) in `chunk_s`, then held there.

    With `held`, the scene's object starts in the hand (grasp_in_hand at
    `grasp_offset_m` in the TCP frame) and is left out of the occupancy; with
    `inject` too, a GraspWatcher (the sim node's) reports the grasp on the
    first tick and its samples join the filter's sample set from then on.
    `scene` is a scene name or a YAML path; a scene with moving obstacles is
    re-solved every `resolve_period_s`, with dh/dt the raw difference of
    successive fields. The ground truth is rasterised on `grid` and solved as
    one level or, with `dual`, as the paper's coarse level + fine window.
    """
    sim = Simulation(SimConfig(scene=scene))
    samples = robot_samples(kinematics, cache_dir)
    # a static scene's field is exact and current on every tick (run_closed_loop stamps it now): it never
    # ages, so it gets no stale margin (whose rows assume a margin growing at its rate, r / alpha of h
    # held in reserve); a moving scene's field ages between solves and keeps the default margin
    stale = BarrierConfig.stale_margin_per_s if sim.scene.dynamic else 0.0
    filt = make_filter(kinematics, samples, barrier=barrier, tracking=tracking, stale_margin_per_s=stale)
    exclude: tuple[str, ...] = ()
    watcher = None
    if held:
        grasp_in_hand(sim, offset_in_tcp_m=np.asarray(grasp_offset_m))
        assert sim.is_grasped, "the episode must start with the object grasped"
        exclude = (sim.scene.object.name,)
        if inject:
            watcher = GraspWatcher(
                exclude[0], inflation_m=GRASP_INFLATION_M, cover_epsilon_m=GRASP_COVER_EPSILON_M
            )
    target = sim.tcp_pose().position + np.asarray(tcp_delta_m)
    chunk = straight_chunk(sim, target, chunk_s, gripper=1.0 if held else 0.0)
    poisson = PoissonConfig(epsilon_m=SAMPLES_EPSILON_M, method="multigrid")
    truth = GroundTruthField(grid, poisson=poisson, dual=dual)
    run = run_closed_loop(
        sim,
        filt,
        chunk,
        truth,
        samples,
        duration_s=duration_s,
        exclude_bodies=exclude,
        held=held,
        grasp_watcher=watcher,
        resolve_period_s=resolve_period_s,
    )
    return sim, run
