"""Tests of services/poisson/queries.py, query_kernels.py and field_rate.py against numpy references."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp
from scipy.interpolate import RegularGridInterpolator

from services.poisson.field_rate import FieldRate
from services.poisson.queries import GridField, query_dual, query_level

DEVICES = ["cpu"] + (["cuda"] if wp.is_cuda_available() else [])


def _field(h: np.ndarray, dh_dt: np.ndarray, origin: np.ndarray, s: float, device: str) -> GridField:
    return GridField(
        h=wp.array(h.astype(np.float32), dtype=wp.float32, device=device),
        dh_dt=wp.array(dh_dt.astype(np.float32), dtype=wp.float32, device=device),
        origin_m=origin,
        spacing_m=s,
    )


def _reference(h: np.ndarray, dh_dt: np.ndarray, origin: np.ndarray, s: float, pts: np.ndarray) -> dict:
    """scipy trilinear of h, dh/dt and of np.gradient (central inside, one-sided at the edges); 0 outside."""
    axes = [origin[a] + s * np.arange(h.shape[a]) for a in range(3)]
    grad = np.stack(np.gradient(h.astype(np.float64), s), axis=-1)

    def interp(values: np.ndarray) -> np.ndarray:
        return RegularGridInterpolator(axes, values, bounds_error=False, fill_value=0.0)(pts)

    return {
        "h": interp(h),
        "dh_dt": interp(dh_dt),
        "grad": np.stack([interp(grad[..., a]) for a in range(3)], -1),
    }


@pytest.mark.parametrize("device", DEVICES)
def test_level_matches_scipy_inside_at_edges_and_outside(device: str) -> None:
    rng = np.random.default_rng(0)
    shape, s = (7, 6, 5), 0.1
    origin = np.array([0.3, -0.2, 0.05])
    h, rate = rng.random(shape), rng.standard_normal(shape)
    hi = origin + s * (np.array(shape) - 1)
    inside = origin + rng.random((200, 3)) * (hi - origin)
    nodes = origin + s * np.array([[0, 0, 0], [6, 5, 4], [6, 0, 2], [3, 5, 0]])
    faces = inside.copy()
    faces[:50, 0], faces[50:100, 1], faces[100:150, 2] = origin[0], hi[1], hi[2]  # on the walls
    step_x = np.array([1e-3, 0.0, 0.0])
    outside = np.array([origin - 1e-3, hi + step_x, [origin[0] - 1.0, 0.0, 0.2], hi + step_x[::-1] * 10])
    pts = np.concatenate([inside, nodes, faces, outside])
    got = query_level(_field(h, rate, origin, s, device), pts)
    ref = _reference(h, rate, origin, s, pts)
    for key in ("h", "dh_dt", "grad"):
        np.testing.assert_allclose(got[key], ref[key], rtol=0, atol=2e-5 * max(1.0, np.abs(ref[key]).max()))
    np.testing.assert_allclose(got["h"][200:204], h[(0, 6, 6, 3), (0, 5, 0, 5), (0, 4, 2, 0)], atol=1e-6)
    assert not got["h"][-4:].any() and not got["grad"][-4:].any() and not got["dh_dt"][-4:].any()


def test_gradient_of_a_linear_field_is_exact_and_nan_points_read_zero() -> None:
    s = 0.05
    idx = np.indices((6, 6, 6)).astype(float) * s
    h = 1.0 + 2.0 * idx[0] - 3.0 * idx[1] + 0.5 * idx[2]
    field = _field(h, np.zeros_like(h), np.zeros(3), s, "cpu")
    pts = np.random.default_rng(1).random((50, 3)) * 5 * s
    got = query_level(field, np.concatenate([pts, [[np.nan, 0.1, 0.1]]]))
    np.testing.assert_allclose(got["grad"][:50], np.tile([2.0, -3.0, 0.5], (50, 1)), atol=1e-4)
    assert got["h"][50] == 0.0


def test_dual_composition_is_the_max_with_the_active_levels_gradient_and_gaps() -> None:
    rng = np.random.default_rng(2)
    coarse = _field(rng.random((6, 6, 6)), rng.random((6, 6, 6)), np.zeros(3), 0.3, "cpu")
    fine = _field(rng.random((8, 8, 8)), rng.random((8, 8, 8)), np.full(3, 0.4), 0.1, "cpu")
    pts = rng.random((300, 3)) * 1.5
    got = query_dual(coarse, fine, pts)
    c, f = query_level(coarse, pts), query_level(fine, pts)
    np.testing.assert_allclose(got["h"], np.maximum(c["h"], f["h"]))
    fine_wins = f["h"] > c["h"]
    assert 0 < fine_wins.sum() < len(pts)
    np.testing.assert_allclose(got["grad"], np.where(fine_wins[:, None], f["grad"], c["grad"]))
    np.testing.assert_allclose(got["dh_dt"], np.where(fine_wins, f["dh_dt"], c["dh_dt"]))
    np.testing.assert_allclose(got["gap_c"], got["h"] - c["h"])
    np.testing.assert_allclose(got["gap_f"], got["h"] - f["h"])
    assert np.all(got["gap_c"] >= 0) and np.all(got["gap_f"] >= 0)
    assert np.all(np.minimum(got["gap_c"], got["gap_f"]) == 0)
    single = query_dual(coarse, None, pts)
    np.testing.assert_allclose(single["h"], c["h"])
    assert not single["gap_c"].any()


def test_bad_points_raise() -> None:
    field = _field(np.zeros((3, 3, 3)), np.zeros((3, 3, 3)), np.zeros(3), 0.1, "cpu")
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        query_level(field, np.zeros((4, 2)))


@pytest.mark.parametrize("device", DEVICES)
def test_field_rate_is_a_low_passed_finite_difference(device: str) -> None:
    rng = np.random.default_rng(3)
    h0, h1, h2 = (rng.random((4, 5, 6)).astype(np.float32) for _ in range(3))

    def arr(a: np.ndarray) -> wp.array:
        return wp.array(a, dtype=wp.float32, device=device)

    raw = FieldRate(0.0)
    assert not raw.update(arr(h0), 1.0).numpy().any()  # first field: rate 0
    np.testing.assert_allclose(raw.update(arr(h1), 1.1).numpy(), (h1 - h0) / 0.1, rtol=1e-4, atol=1e-4)
    tau = 0.3
    smooth = FieldRate(tau)
    smooth.update(arr(h0), 0.0)
    r1 = smooth.update(arr(h1), 0.1).numpy().copy()
    a = 0.1 / (tau + 0.1)
    np.testing.assert_allclose(r1, a * (h1 - h0) / 0.1, rtol=1e-4, atol=1e-4)
    r2 = smooth.update(arr(h2), 0.3).numpy()
    b = 0.2 / (tau + 0.2)
    np.testing.assert_allclose(r2, r1 + b * ((h2 - h1) / 0.2 - r1), rtol=1e-4, atol=1e-4)
    assert not smooth.update(arr(np.zeros((3, 3, 3), np.float32)), 0.4).numpy().any()  # new shape: reset
    with pytest.raises(ValueError, match="time_constant_s"):
        FieldRate(-1.0)


def _dual_pair(device: str) -> tuple[GridField, GridField, np.ndarray]:
    rng = np.random.default_rng(5)
    coarse = _field(
        rng.random((7, 6, 8)), rng.standard_normal((7, 6, 8)), np.array([-0.1, 0.0, 0.1]), 0.2, device
    )
    fine = _field(
        rng.random((9, 9, 9)), rng.standard_normal((9, 9, 9)), np.array([0.3, 0.2, 0.4]), 0.07, device
    )
    pts = np.concatenate(
        [
            np.array([-0.1, 0.0, 0.1]) + rng.random((300, 3)) * [1.2, 1.0, 1.4],  # inside coarse, some fine
            [[np.nan, 0.5, 0.5], [5.0, 5.0, 5.0], [0.3, 0.2, 0.4]],  # NaN, outside both, a fine node
        ]
    )
    return coarse, fine, pts


@pytest.mark.parametrize("interpolant", ["central", "trilinear", "tricubic"])
@pytest.mark.parametrize("device", DEVICES)
def test_dual_query_equals_sample_dual(device: str, interpolant: str) -> None:
    """The per-tick path (packed nodes, one recorded launch) against the reference kernels."""
    from services.poisson.queries import DualQuery

    coarse, fine, pts = _dual_pair(device)
    ref = query_dual(coarse, fine, pts, interpolant)
    query = DualQuery(coarse, fine, interpolant=interpolant)
    assert query.n_levels == 2
    for points in (pts, pts[:50], pts):  # a new count reallocates; going back works too
        got = query.sample(points)
        n = len(points)
        scale = 1e-5 * max(1.0, float(np.abs(ref["grad_c"]).max()))
        np.testing.assert_allclose(got.h, ref["h"][:n], atol=1e-6)
        for i, level in enumerate("cf"):
            np.testing.assert_allclose(got.level_h[i], ref[f"h_{level}"][:n], atol=1e-6)
            np.testing.assert_allclose(got.dh_dt[i], ref[f"dh_dt_{level}"][:n], atol=1e-5)
            np.testing.assert_allclose(got.grad[i], ref[f"grad_{level}"][:n], atol=scale)
            np.testing.assert_allclose(got.gap[i], ref[f"gap_{level}"][:n], atol=1e-6)
    assert np.all(got.gap >= 0) and np.all(got.gap.min(axis=0) == 0)
    assert not got.h[300:302].any() and not got.grad[:, 300:302].any()  # NaN and outside read 0
    copied = DualQuery(coarse, fine, interpolant=interpolant)
    copied.sample(pts)
    copied._on_host = False  # the device branch (upload, launch, download) on the CPU arrays
    again = copied.sample(pts)
    np.testing.assert_array_equal(again.h, query.sample(pts).h)
    np.testing.assert_array_equal(again.grad, query.sample(pts).grad)
    single = DualQuery(coarse, interpolant=interpolant).sample(pts)
    np.testing.assert_allclose(single.h, query_level(coarse, pts, interpolant)["h"], atol=1e-6)
    assert single.level_h.shape == (1, len(pts)) and not single.gap.any()


def test_dual_query_rejects_bad_input() -> None:
    from services.poisson.queries import DualQuery, pack_level

    coarse, fine, _ = _dual_pair("cpu")
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        DualQuery(coarse, fine).sample(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="2 nodes a side"):
        pack_level(_field(np.zeros((1, 3, 3)), np.zeros((1, 3, 3)), np.zeros(3), 0.1, "cpu"))


# --- the interpolants: tricubic (the field barrier's), exact trilinear, central (issue 3's) -------------


def _cubic(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Catmull-Rom weights (4, P) of nodes i-1..i+2 at fractions t (P,), and their d/dt."""
    t2, t3 = t * t, t * t * t
    w = 0.5 * np.stack([-t3 + 2 * t2 - t, 3 * t3 - 5 * t2 + 2, -3 * t3 + 4 * t2 + t, t3 - t2])
    d = 0.5 * np.stack([-3 * t2 + 4 * t - 1, 9 * t2 - 10 * t, -9 * t2 + 8 * t + 1, 3 * t2 - 2 * t])
    return w, d


def _tricubic_reference(values: np.ndarray, origin: np.ndarray, s: float, pts: np.ndarray) -> dict:
    """numpy Catmull-Rom in 3-D, the grid padded by linear extrapolation; h, its exact gradient; 0 outside."""
    padded = values.astype(np.float64)
    for axis in range(3):
        first = 2 * padded.take([0], axis) - padded.take([1], axis)
        last = 2 * padded.take([-1], axis) - padded.take([-2], axis)
        padded = np.concatenate([first, padded, last], axis=axis)
    n = np.array(values.shape)
    u = (pts - origin) / s
    inside = np.all((u >= -1e-9) & (u <= n - 1 + 1e-9), axis=1)
    u = np.where(inside[:, None], u, 0.0)  # outside (or NaN) reads 0; any cell will do
    cell = np.clip(np.floor(u), 0, n - 2).astype(int)
    f = np.clip(u - cell, 0.0, 1.0)
    (wx, dx), (wy, dy), (wz, dz) = (_cubic(f[:, a]) for a in range(3))
    h, grad = np.zeros(len(pts)), np.zeros((len(pts), 3))
    for a in range(4):
        for b in range(4):
            for c in range(4):
                node = padded[cell[:, 0] + a, cell[:, 1] + b, cell[:, 2] + c]
                h += wx[a] * wy[b] * wz[c] * node
                grad[:, 0] += dx[a] * wy[b] * wz[c] * node / s
                grad[:, 1] += wx[a] * dy[b] * wz[c] * node / s
                grad[:, 2] += wx[a] * wy[b] * dz[c] * node / s
    return {"h": np.where(inside, h, 0.0), "grad": np.where(inside[:, None], grad, 0.0)}


def _query_points(rng: np.random.Generator, origin: np.ndarray, s: float, shape: tuple) -> np.ndarray:
    hi = origin + s * (np.array(shape) - 1)
    inside = origin + rng.random((300, 3)) * (hi - origin)
    faces = inside[:90].copy()
    faces[:30, 0], faces[30:60, 1], faces[60:, 2] = origin[0], hi[1], origin[2] + 2 * s  # walls, a face
    nodes = origin + s * np.array([[0, 0, 0], [6, 5, 4], [6, 0, 2], [3, 5, 0], [2, 2, 2]])
    outside = np.array([origin - 1e-3, hi + np.array([1e-3, 0, 0]), [np.nan, 0.0, 0.2]])
    return np.concatenate([inside, faces, nodes, outside])


@pytest.mark.parametrize("device", DEVICES)
def test_tricubic_matches_a_numpy_catmull_rom_inside_on_walls_and_outside(device: str) -> None:
    rng = np.random.default_rng(7)
    shape, s = (7, 6, 5), 0.1
    origin = np.array([0.3, -0.2, 0.05])
    h, rate = rng.random(shape), rng.standard_normal(shape)
    pts = _query_points(rng, origin, s, shape)
    got = query_level(_field(h, rate, origin, s, device), pts, interpolant="tricubic")
    ref = _tricubic_reference(h, origin, s, pts)
    np.testing.assert_allclose(got["h"], ref["h"], atol=2e-6)
    np.testing.assert_allclose(got["grad"], ref["grad"], atol=2e-5 * np.abs(ref["grad"]).max())
    np.testing.assert_allclose(got["dh_dt"], _tricubic_reference(rate, origin, s, pts)["h"], atol=1e-5)
    nodes = slice(390, 395)  # Catmull-Rom interpolates: the node values at the nodes
    np.testing.assert_allclose(
        got["h"][nodes], h[(0, 6, 6, 3, 2), (0, 5, 0, 5, 2), (0, 4, 2, 0, 2)], atol=1e-6
    )
    assert not got["h"][-3:].any() and not got["grad"][-3:].any()


@pytest.mark.parametrize("interpolant", ["tricubic", "trilinear"])
def test_the_consistent_gradients_are_the_derivative_of_their_h(interpolant: str) -> None:
    """A central finite difference of the query's own h (within a cell) equals its grad h."""
    rng = np.random.default_rng(8)
    field = _field(rng.random((6, 6, 6)), np.zeros((6, 6, 6)), np.zeros(3), 0.1, "cpu")
    cells = rng.integers(0, 5, (100, 3)) + rng.uniform(0.2, 0.8, (100, 3))  # away from the faces
    pts, step = cells * 0.1, 1e-4
    grad = query_level(field, pts, interpolant)["grad"]
    for axis in range(3):
        d = np.zeros(3)
        d[axis] = step
        fd = query_level(field, pts + d, interpolant)["h"] - query_level(field, pts - d, interpolant)["h"]
        np.testing.assert_allclose(fd / (2 * step), grad[:, axis], atol=3e-3)


def test_tricubic_gradient_is_continuous_across_faces_the_trilinear_one_is_not() -> None:
    rng = np.random.default_rng(9)
    field = _field(rng.random((6, 6, 6)), np.zeros((6, 6, 6)), np.zeros(3), 0.1, "cpu")
    pts = 0.1 * (rng.integers(1, 4, (50, 3)) + rng.uniform(0.1, 0.9, (50, 3)))
    pts[:, 0] = 0.1 * rng.integers(1, 5, 50)  # on x faces
    d = np.array([1e-6, 0.0, 0.0])
    jumps = {}
    for interpolant in ("tricubic", "trilinear"):
        below = query_level(field, pts - d, interpolant)["grad"]
        above = query_level(field, pts + d, interpolant)["grad"]
        jumps[interpolant] = np.abs(above - below).max()
    assert jumps["tricubic"] < 1e-3 < 0.1 < jumps["trilinear"], jumps


def _poisson_slab() -> tuple[GridField, np.ndarray]:
    """The buffered Poisson field of a 10 x 10 x 4 cm slab (2 cm cells) and its cell centres' blocked mask."""
    from services.poisson.config import PoissonConfig
    from services.poisson.dual_grid import DualGridSolver
    from vlpsa.types import GridLevel

    occ = np.zeros((30, 30, 30), dtype=bool)
    occ[10:15, 10:15, 12:14] = True
    solver = DualGridSolver(
        poisson=PoissonConfig(epsilon_m=0.02), grid=None, solver="multigrid", device="cpu"
    )
    level = GridLevel(origin=np.zeros(3), spacing_m=0.02, values=(255 * occ).astype(np.uint8))
    field = solver.solve(level, stamp_s=0.0).coarse
    return field, occ


def test_only_the_consistent_gradients_predict_the_change_of_h_near_an_obstacle() -> None:
    """grad h . d against h(y + d) - h(y), 0.3 mm steps (a 1 kHz tick at 0.3 m/s), near a Poisson slab."""
    field, _ = _poisson_slab()
    rng = np.random.default_rng(10)
    pts = np.array([0.2, 0.2, 0.25]) + rng.uniform(-0.12, 0.12, (20000, 3))
    steps = rng.normal(size=pts.shape)
    steps *= 3e-4 / np.linalg.norm(steps, axis=1, keepdims=True)
    errors = {}
    for interpolant in ("tricubic", "trilinear", "central"):
        here = query_level(field, pts, interpolant)
        there = query_level(field, pts + steps, interpolant)["h"]
        change = there.astype(np.float64) - here["h"]
        near = (here["h"] > 1e-4) & (here["h"] < 0.01) & (np.abs(change) > 2e-5)  # h falls or rises
        predicted = np.einsum("nk,nk->n", here["grad"], steps)
        errors[interpolant] = np.abs(predicted[near] - change[near]) / np.abs(change[near])
    figures = {k: (float(np.median(v)), float(np.percentile(v, 99))) for k, v in errors.items()}
    print("relative first-order prediction error (median, 99th percentile):", figures)
    assert figures["tricubic"][1] < 0.05  # measured 0.3 % median, 2.2 % 99th percentile
    assert figures["trilinear"][0] < 0.01  # 0.15 % median; 12 % at the 99th (steps across faces)
    assert figures["central"][0] > 0.05 and figures["central"][1] > 0.3  # 14 % median, 77 %


def test_unknown_interpolant_raises() -> None:
    field = _field(np.zeros((3, 3, 3)), np.zeros((3, 3, 3)), np.zeros(3), 0.1, "cpu")
    with pytest.raises(ValueError, match="interpolant must be one of tricubic, trilinear, central"):
        query_level(field, np.zeros((1, 3)), interpolant="cubic")
