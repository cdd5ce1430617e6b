"""The stale-field margin grows while the field ages; the barrier rows keep h - margin >= 0 all along.

The margin m(t) = stale_margin_per_s * age(t) rises by stale_margin_per_s every second the field
is not replaced. Rows that treated m as constant let a sample held against the barrier lag the
rising margin by about rate / alpha (h - m -> -rate / alpha), so the reported min h (composed
h - stale margin) went negative although every row was met. Oracle: the plane field
h = x_wall - x (exactly linear: the one-tick prediction of a point's h has no curvature error)
and the filter's own min h, every tick, in closed loop (q += qd dt at 1 kHz) on one field
stamped at t = 0.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
import warp as wp

from services.filter.config import BarrierConfig, FilterConfig, SurfaceSamplesConfig
from services.filter.field_barrier import FieldBarrier
from services.filter.safety_filter import FilterStatus, SafetyFilter
from services.filter.surface_samples import SurfaceSampleSet
from services.poisson.queries import GridField
from vlpsa import fr3
from vlpsa.kinematics import FR3Kinematics
from vlpsa.types import ActionChunk

DT = 0.001
ALPHA = 5.0
RATE = 0.01  # field units (m here) per s: 4 mm over the run, retreat well within retreat_rad_s
TICKS = 400
GAP_M = 0.002  # the wall this far in front of the foremost sample at the start
SPACING = 0.05
ORIGIN = np.array([-0.6, -0.6, -0.3])
UPPER = np.array([1.2, 0.6, 1.3])


@pytest.fixture(scope="module")
def kin() -> FR3Kinematics:
    return FR3Kinematics()


@pytest.fixture(scope="module")
def samples_config(tmp_path_factory: pytest.TempPathFactory) -> SurfaceSamplesConfig:
    return SurfaceSamplesConfig(epsilon_m=0.05, cache_dir=tmp_path_factory.mktemp("s"))


@pytest.fixture(scope="module")
def samples(kin: FR3Kinematics, samples_config: SurfaceSamplesConfig) -> SurfaceSampleSet:
    return SurfaceSampleSet.from_config(samples_config, kin)


def _plane_field(x_wall: float) -> GridField:
    shape = tuple(int(n) for n in np.round((UPPER - ORIGIN) / SPACING) + 1)
    x = ORIGIN[0] + SPACING * np.arange(shape[0])
    h = np.broadcast_to((x_wall - x)[:, None, None], shape).astype(np.float32).copy()
    return GridField(
        h=wp.array(h, dtype=wp.float32, device="cpu"),
        dh_dt=wp.zeros(shape, dtype=wp.float32, device="cpu"),
        origin_m=ORIGIN.copy(),
        spacing_m=SPACING,
    )


def _chunk(kin: FR3Kinematics, push_m: float) -> ActionChunk:
    """The TCP held at its pose at Q_HOME, or pushed `push_m` towards the wall (+x) over the run."""
    position, rotation = kin.tcp_pose(fr3.Q_HOME)
    quat = pin.Quaternion(rotation)
    rows = np.tile(np.concatenate([position, [quat.w, quat.x, quat.y, quat.z], [0.0]]), (5, 1))
    rows[:, 0] += np.linspace(0.0, push_m, 5)
    return ActionChunk(start_time_s=0.0, dt_s=TICKS * DT / 4, actions=rows)


@pytest.mark.parametrize("push_m", [0.0, 0.02], ids=["held", "slow_push"])
def test_h_minus_the_growing_stale_margin_stays_nonnegative(
    kin: FR3Kinematics, samples: SurfaceSampleSet, samples_config: SurfaceSamplesConfig, push_m: float
) -> None:
    x_wall = float(samples.points_world(fr3.Q_HOME)[:, 0].max()) + GAP_M
    config = BarrierConfig(enabled=True, alpha_per_s=ALPHA, samples=samples_config, stale_margin_per_s=RATE)
    barrier = FieldBarrier(config, samples=samples)
    barrier.set_field([_plane_field(x_wall)])
    filt = SafetyFilter(FilterConfig(barrier=config, field_max_age_s=1.0), kin, barriers=[barrier])
    chunk = _chunk(kin, push_m)
    q, qd = fr3.Q_HOME.copy(), np.zeros(7)
    min_h, statuses = [], []
    for i in range(TICKS):
        out = filt.step(i * DT, q, qd, chunk, 0.0)  # one field, stamped at t = 0: its age grows every tick
        statuses.append(out.diagnostics.status)
        min_h.append(out.diagnostics.barrier_min_h)  # min over the samples of h - stale margin
        qd = out.qd_cmd
        q = q + qd * DT
    margin = barrier.last_update.stale_margin
    print(f"push {push_m} m: min over the run of min h - margin {min(min_h):.3g}, final margin {margin:.3g}")
    assert margin == pytest.approx(RATE * (TICKS - 1) * DT)
    assert margin > 1.5 * GAP_M  # the margin overtook the start clearance: the arm had to back away
    assert statuses == [FilterStatus.OK] * TICKS, set(statuses)  # it did, no brake was needed
    assert min(min_h) >= 0.0  # h - stale margin, every tick (the rows keep the clearance margin too)
