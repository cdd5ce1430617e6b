"""SafetyFilter properties (hypothesis): every command meets every constraint row, or is the brake.

Random joint states inside the datasheet limits, random previous commands,
random chunks and random barriers (point-barrier rows from raw arrays, or a
small random Poisson-like GridField seen through the FieldBarrier). Oracle:
the limit rows are rebuilt here from the datasheet numbers, the point-barrier
rows from the raw barrier data (the field barrier's are its own, checked
against a direct query of the field's h), and a brake is accepted only when
those rows leave no strictly feasible joint velocity (scipy's LP says so).
Derandomized (a fixed example sequence, no database): the same examples in
every run and in CI; `example` pins cases that once broke the oracle.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
import scipy.optimize
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from services.filter.config import BarrierConfig, FilterConfig, QPConfig, SurfaceSamplesConfig
from services.filter.constraints.base import N_QD, FilterState
from services.filter.constraints.point_barrier import PointBarrier
from services.filter.qp.registry import known_backends
from services.filter.safety_filter import FilterStatus, SafetyFilter, brake_command
from vlpsa import fr3
from vlpsa.kinematics import FR3Kinematics
from vlpsa.types import ActionChunk

DT = 0.001
ALPHA = 5.0
ROW_TOL = 1e-6  # the filter's own acceptance tolerance (QPConfig.constraint_tol)
FEASIBLE_MARGIN = 1e-4  # an LP margin above this (rad/s-like) means the QP had to be solved
# libfranka's FR3 rate limiter per joint: (qd_max, c, k, a_upper, a_lower), see test_position_velocity_limit.
LIBFRANKA_FR3 = np.array(
    [
        [2.62, 0.30, 12.0, 2.75010, -2.75010],
        [2.62, 0.20, 5.17, 1.79180, -1.79180],
        [2.62, 0.20, 7.00, 2.90650, -2.90650],
        [2.62, 0.30, 8.00, -0.14580, -3.04810],
        [5.26, 0.35, 34.0, 2.81010, -2.81010],
        [4.18, 0.35, 11.0, 4.52050, 0.54092],
        [5.26, 0.35, 34.0, 3.01960, -3.01960],
    ]
)
# A scaled LP row's right-hand side is clipped to +-this (rad/s); see _lp_margin.
RHS_CLIP = 1e3
PROPERTY_SETTINGS = settings(
    max_examples=60,
    deadline=None,
    database=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow],
)


@pytest.fixture(scope="module")
def kin() -> FR3Kinematics:
    return FR3Kinematics()


def _chunk(kin: FR3Kinematics, q: np.ndarray, offset: np.ndarray, rotation: np.ndarray, duration_s: float):
    """11 waypoints from the TCP pose at q along a line and a constant-rate rotation."""
    position, start = kin.tcp_pose(q)
    rows = np.zeros((11, 8))
    for k in range(11):
        quat = pin.Quaternion(pin.exp3(k / 10 * rotation) @ start)
        rows[k, :3] = position + k / 10 * offset
        rows[k, 3:7] = [quat.w, quat.x, quat.y, quat.z]
    return ActionChunk(start_time_s=0.0, dt_s=duration_s / 10, actions=rows)


def _limit_rows(q: np.ndarray, qd_prev: np.ndarray, config: FilterConfig) -> tuple[np.ndarray, np.ndarray]:
    """Every joint limit as per-joint bounds lower <= qd <= upper, from the datasheet numbers."""
    vel = config.tracking.velocity_limit_scale * fr3.QD_MAX
    qd_max, c, k, a_up, a_lo = LIBFRANKA_FR3.T
    tol = config.limits.position_velocity_tolerance_rad_s
    pv_up = np.minimum(qd_max, np.maximum(0.0, -c + np.sqrt(np.maximum(0.0, k * (a_up - q)))))
    pv_lo = np.maximum(-qd_max, np.minimum(0.0, c - np.sqrt(np.maximum(0.0, k * (q - a_lo)))))
    margin, decel = config.limits.position_margin_rad, config.limits.braking_fraction * fr3.QDD_MAX
    d_up = np.maximum(fr3.Q_MAX - margin - q, 0.0)
    d_lo = np.maximum(q - fr3.Q_MIN - margin, 0.0)
    step = fr3.QDD_MAX * DT
    upper = np.min(
        [vel, np.maximum(pv_up - tol, 0.0), qd_prev + step, d_up / DT, np.sqrt(2 * decel * d_up)], axis=0
    )
    lower = np.max(
        [-vel, np.minimum(pv_lo + tol, 0.0), qd_prev - step, -d_lo / DT, -np.sqrt(2 * decel * d_lo)], axis=0
    )
    return lower, upper


def _lp_margin(lower: np.ndarray, upper: np.ndarray, A: np.ndarray, b: np.ndarray) -> float:
    """max t <= 1 such that some qd meets lower + t <= qd <= upper - t and A_i qd + t |A_i| <= b_i.

    t is how far (rad/s, Euclidean for the rows) qd can keep from every row;
    the filter had room to solve when t > 0. The LP is always feasible
    (t -> -inf meets every row), so HiGHS must report an optimum; it is
    solved with each row divided by |A_i| (the same set): HiGHS drops matrix
    entries below 1e-9, and a row like 5e-10 qd_1 <= -0.5 (a gradient of
    1e-9) became 0 <= -0.5, "infeasible". The scaled right-hand sides are
    clipped to +-RHS_CLIP: for t >= 0 every qd lies in [lower, upper], where
    |u . qd| <= |QD_MAX| < 11 for a unit u, so a row above RHS_CLIP does not
    bind there and one below -RHS_CLIP cannot be met; the answer is exact
    when it is >= 0 and stays < 0 otherwise. Rows with A_i = 0 are 0 <= b_i:
    met by any qd or by none.
    """
    scale = np.max(np.abs(A), axis=1, initial=0.0)
    flat = scale == 0.0
    if np.any(b[flat] < 0.0):
        return -np.inf
    A, b, scale = A[~flat] / scale[~flat, None], b[~flat], scale[~flat]
    norms = np.linalg.norm(A, axis=1)  # in [1, sqrt(7)]: no under- or overflow
    with np.errstate(over="ignore"):
        rhs = np.clip(b / scale / norms, -RHS_CLIP, RHS_CLIP)
    box = np.vstack([np.eye(N_QD), -np.eye(N_QD)])
    A_ub = np.vstack(
        [np.hstack([A / norms[:, None], np.ones((A.shape[0], 1))]), np.hstack([box, np.ones((2 * N_QD, 1))])]
    )
    b_ub = np.concatenate([rhs, upper, -lower])
    cost = np.zeros(N_QD + 1)
    cost[-1] = -1.0
    bounds = [(None, None)] * N_QD + [(None, 1.0)]
    result = scipy.optimize.linprog(cost, A_ub=A_ub, b_ub=b_ub, bounds=bounds, method="highs")
    assert result.status == 0, result.message
    return float(result.x[-1])


def test_lp_margin_is_exact_for_rows_of_any_scale() -> None:
    """The oracle itself: a known margin, unchanged when a row is scaled by 1e-10; tiny rows solve."""
    lower, upper = -np.ones(N_QD), np.ones(N_QD)
    row = np.zeros((1, N_QD))
    row[0, 0] = 1.0
    assert _lp_margin(lower, upper, np.zeros((0, N_QD)), np.zeros(0)) == pytest.approx(1.0)
    # qd_1 <= 0.5 and -1 + t <= qd_1: t = 0.75 at qd_1 = -0.25
    assert _lp_margin(lower, upper, row, np.array([0.5])) == pytest.approx(0.75)
    assert _lp_margin(lower, upper, 1e-10 * row, np.array([0.5e-10])) == pytest.approx(0.75)
    # the case that broke the oracle: -5e-10 qd_1 <= -0.5 needs qd_1 >= 1e9, far outside the box
    assert _lp_margin(lower, upper, -5e-10 * row, np.array([-0.5])) < 0.0
    assert _lp_margin(lower, upper, np.zeros((1, N_QD)), np.array([-1e-3])) == -np.inf


def _check(
    out_status: FilterStatus,
    qd_cmd: np.ndarray,
    qd_prev: np.ndarray,
    bounds: tuple[np.ndarray, np.ndarray],
    A: np.ndarray,
    b: np.ndarray,
    barrier_tol: float,
) -> None:
    """OK: every row holds; otherwise: the brake, and the rows really left (almost) no room."""
    lower, upper = bounds
    if out_status == FilterStatus.OK:
        assert np.all(qd_cmd <= upper + ROW_TOL) and np.all(qd_cmd >= lower - ROW_TOL)
        assert np.all(A @ qd_cmd <= b + barrier_tol), float(np.max(A @ qd_cmd - b))
    else:
        assert out_status == FilterStatus.INFEASIBLE_BRAKE
        np.testing.assert_array_equal(qd_cmd, brake_command(qd_prev, DT))
        assert _lp_margin(lower, upper, A, b) < FEASIBLE_MARGIN


def _report(statuses: list[FilterStatus], barrier_bound: list[bool]) -> None:
    """The property was not vacuous: many commands solved, some held back by a barrier row."""
    ok = statuses.count(FilterStatus.OK)
    print(f"{len(statuses)} examples: {ok} OK, {sum(barrier_bound)} with a barrier row active")
    assert ok >= 0.25 * len(statuses) and sum(barrier_bound) >= 3, (ok, sum(barrier_bound))


def _state(draw: st.DrawFn) -> dict:
    fraction = draw(hnp.arrays(np.float64, N_QD, elements=st.floats(0.0, 1.0)))
    speed = draw(st.sampled_from([0.02, 0.3, 0.95]))
    qd_unit = draw(hnp.arrays(np.float64, N_QD, elements=st.floats(-1.0, 1.0)))
    duration = draw(st.floats(0.3, 2.0))
    return {
        "q": fr3.Q_MIN + fraction * (fr3.Q_MAX - fr3.Q_MIN),
        "qd_prev": speed * qd_unit * fr3.QD_MAX,
        "offset": draw(hnp.arrays(np.float64, 3, elements=st.floats(-0.3, 0.3))),
        "rotation": draw(hnp.arrays(np.float64, 3, elements=st.floats(-1.0, 1.0))),
        "duration": duration,
        "time": draw(st.floats(0.0, duration)),
    }


@st.composite
def point_barrier_cases(draw: st.DrawFn) -> dict:
    case = _state(draw)
    levels, points = draw(st.integers(1, 2)), draw(st.integers(1, 6))
    floats = st.floats
    case["barrier"] = {
        "h": draw(hnp.arrays(np.float64, (levels, points), elements=floats(-0.05, 0.6))),
        "grad": draw(hnp.arrays(np.float64, (levels, points, 3), elements=floats(-1.0, 1.0))),
        "dh_dt": draw(hnp.arrays(np.float64, (levels, points), elements=floats(-0.5, 0.5))),
        "gap": draw(hnp.arrays(np.float64, (levels, points), elements=floats(0.0, 0.1))),
        "jacobians": draw(hnp.arrays(np.float64, (points, 3, N_QD), elements=floats(-0.6, 0.6))),
    }
    return case


# Found by a random run: a 1e-9 gradient makes the only barrier row -5e-10 qd_1 <= -0.5
# (infeasible, so the filter brakes), which HiGHS read as 0 <= -0.5 before _lp_margin scaled rows.
_JACOBIAN = np.zeros((1, 3, N_QD))
_JACOBIAN[0, 0, 0] = 0.5
TINY_GRADIENT_CASE = {
    "q": np.array([-2.7437, -1.7837, -2.9007, -3.0421, -2.8065, 0.5445, -3.0159]),
    "qd_prev": np.zeros(N_QD),
    "offset": np.zeros(3),
    "rotation": np.zeros(3),
    "duration": 1.0,
    "time": 0.0,
    "barrier": {
        "h": np.zeros((1, 1)),
        "grad": np.full((1, 1, 3), 1e-9),
        "dh_dt": np.full((1, 1), -0.5),
        "gap": np.zeros((1, 1)),
        "jacobians": _JACOBIAN,
    },
}


@pytest.mark.parametrize("backend", known_backends())
def test_every_row_holds_or_the_filter_brakes_point_barrier(kin: FR3Kinematics, backend: str) -> None:
    config = FilterConfig(qp=QPConfig(backend=backend))
    barrier = PointBarrier(alpha_per_s=ALPHA)
    filt = SafetyFilter(config, kin, barriers=[barrier])
    statuses: list[FilterStatus] = []
    barrier_bound: list[bool] = []

    @PROPERTY_SETTINGS
    @given(case=point_barrier_cases())
    @example(case=TINY_GRADIENT_CASE)
    def check(case: dict) -> None:
        data = case["barrier"]
        barrier.update(data["h"], data["grad"], data["dh_dt"], data["gap"], data["jacobians"])
        filt.reset()
        chunk = _chunk(kin, case["q"], case["offset"], case["rotation"], case["duration"])
        out = filt.step(case["time"], case["q"], case["qd_prev"], chunk, case["time"])
        statuses.append(out.diagnostics.status)
        barrier_bound.append("point_barrier[0]" in out.diagnostics.active_blocks)
        # the CBF condition per (level, point): grad^T J qd + dh_dt >= -alpha (h + gap)
        A = -np.einsum("lnk,nkj->lnj", data["grad"], data["jacobians"]).reshape(-1, N_QD)
        b = (ALPHA * (data["h"] + data["gap"]) + data["dh_dt"]).reshape(-1)
        bounds = _limit_rows(case["q"], case["qd_prev"], config)
        _check(out.diagnostics.status, out.qd_cmd, case["qd_prev"], bounds, A, b, ROW_TOL)

    check()
    _report(statuses, barrier_bound)


def _grid_field(h: np.ndarray, dh_dt: np.ndarray, origin: np.ndarray, spacing: float):
    import warp as wp

    from services.poisson.queries import GridField

    return GridField(
        h=wp.array(np.ascontiguousarray(h, dtype=np.float32), dtype=wp.float32, device="cpu"),
        dh_dt=wp.array(np.ascontiguousarray(dh_dt, dtype=np.float32), dtype=wp.float32, device="cpu"),
        origin_m=np.asarray(origin, dtype=np.float64),
        spacing_m=spacing,
    )


COARSE = {"shape": (5, 5, 5), "origin": np.array([-0.9, -0.9, -0.3]), "spacing": 0.45}
FINE = {"shape": (4, 4, 4), "origin": np.array([0.0, -0.3, 0.1]), "spacing": 0.2}


@st.composite
def field_cases(draw: st.DrawFn) -> dict:
    case = _state(draw)
    levels = [COARSE] + ([FINE] if draw(st.booleans()) else [])
    case["levels"] = [
        {
            "h": draw(hnp.arrays(np.float64, level["shape"], elements=st.floats(0.0, 1.0))),
            "dh_dt": draw(hnp.arrays(np.float64, level["shape"], elements=st.floats(-0.3, 0.3))),
            **level,
        }
        for level in levels
    ]
    return case


@pytest.fixture(scope="module")
def samples(kin: FR3Kinematics, tmp_path_factory: pytest.TempPathFactory):
    from services.filter.surface_samples import SurfaceSampleSet

    config = SurfaceSamplesConfig(epsilon_m=0.05, cache_dir=tmp_path_factory.mktemp("s"))
    return config, SurfaceSampleSet.from_config(config, kin)


def test_every_row_holds_or_the_filter_brakes_field_barrier(kin: FR3Kinematics, samples) -> None:
    """Through the FieldBarrier on a random (dual) grid field, with pruning: the same property."""
    from services.filter.field_barrier import FieldBarrier
    from services.poisson.queries import query_dual

    samples_config, sample_set = samples
    barrier_config = BarrierConfig(enabled=True, alpha_per_s=ALPHA, samples=samples_config, prune_rows=64)
    config = FilterConfig(barrier=barrier_config)
    barrier = FieldBarrier(barrier_config, samples=sample_set)
    filt = SafetyFilter(config, kin, barriers=[barrier])
    statuses: list[FilterStatus] = []
    barrier_bound: list[bool] = []

    @PROPERTY_SETTINGS
    @given(case=field_cases())
    def check(case: dict) -> None:
        fields = [_grid_field(lv["h"], lv["dh_dt"], lv["origin"], lv["spacing"]) for lv in case["levels"]]
        barrier.set_field(fields)
        filt.reset()
        q, qd_prev = case["q"], case["qd_prev"]
        chunk = _chunk(kin, q, case["offset"], case["rotation"], case["duration"])
        out = filt.step(case["time"], q, qd_prev, chunk, case["time"])
        statuses.append(out.diagnostics.status)
        barrier_bound.append("field_barrier[0]" in out.diagnostics.active_blocks)
        bounds = _limit_rows(q, qd_prev, config)
        # the filter's own stacked barrier rows, to the filter's tolerance
        rows = barrier.compute_qp_inequalities(FilterState(time_s=case["time"], q=q, qd_prev=qd_prev), DT)
        moving = sample_set.point_joint > 0  # the fixed base's samples have no rows: no command moves them
        assert rows is not None and rows.n_rows == len(fields) * np.count_nonzero(moving)
        _check(out.diagnostics.status, out.qd_cmd, qd_prev, bounds, rows.G[:, :N_QD], rows.h, ROW_TOL)
        # independent of the kernel: the h the rows use, from a direct query of the field at the row samples.
        # (The rows themselves are no longer the paper's continuous rows at y, which this test rebuilt
        # here: the field barrier now states discrete-time rows with margins and caps; their numpy twin
        # is the barrier's own test oracle, tests/filter/test_field_barrier.py.)
        fine = fields[1] if len(fields) > 1 else None
        sample = query_dual(fields[0], fine, sample_set.points_world(q)[moving], barrier_config.interpolant)
        assert out.diagnostics.barrier_min_h == pytest.approx(float(sample["h"].min()), abs=1e-6)

    check()
    _report(statuses, barrier_bound)
