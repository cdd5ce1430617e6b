"""Tests of services/poisson/solvers (the Warp Jacobi, SOR and multigrid-PCG solvers) and kernels.py."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import warp as wp
from scipy.spatial import cKDTree

from services.poisson import PoissonSolver, kernels
from services.poisson.config import KNOWN_METHODS, PoissonConfig
from services.poisson.domain import Domain, build_domain, domain_forcing
from services.poisson.solvers import known_solvers, make_solver
from services.poisson.solvers.multigrid import coarsen_boundary, level_shapes
from vlpsa.errors import ConfigError

wp.config.quiet = True
wp.init()
HAS_CUDA = wp.get_cuda_device_count() > 0
DEVICES = ["cpu"] + (["cuda:0"] if HAS_CUDA else [])
SOLVERS = ("jacobi", "sor", "multigrid")


def _laplacian(domain: Domain) -> sp.csr_matrix:
    """The 7-point Laplacian on the free cells (Dirichlet 0 elsewhere), with kron, in float64."""

    def second_difference(n: int) -> sp.csr_matrix:
        return sp.diags([np.ones(n - 1), -2.0 * np.ones(n), np.ones(n - 1)], [-1, 0, 1], format="csr")

    nx, ny, nz = domain.shape
    full = (
        sp.kron(sp.kron(second_difference(nx), sp.identity(ny)), sp.identity(nz))
        + sp.kron(sp.kron(sp.identity(nx), second_difference(ny)), sp.identity(nz))
        + sp.kron(sp.kron(sp.identity(nx), sp.identity(ny)), second_difference(nz))
    ).tocsr() / domain.spacing_m**2
    free = np.flatnonzero(domain.free.ravel())
    return full[free][:, free]


def _residual64(domain: Domain, h: np.ndarray, f: np.ndarray | float) -> float:
    """||f - L h|| / ||f|| over the free cells, in float64."""
    A = _laplacian(domain)
    rhs = np.broadcast_to(np.asarray(f, dtype=float), domain.shape)[domain.free]
    return float(np.linalg.norm(rhs - A @ h[domain.free].astype(float)) / np.linalg.norm(rhs))


def _sphere(n: int, centre: tuple[float, float, float], radius_cells: float) -> np.ndarray:
    g = np.indices((n, n, n)).astype(float)
    c = np.asarray(centre, dtype=float)[:, None, None, None]
    return ((g - c) ** 2).sum(0) <= radius_cells**2


def _central_gradient(h: np.ndarray, s: float) -> np.ndarray:
    """(3, nx, ny, nz) central differences of h (0 on the outer layer)."""
    g = np.zeros((3, *h.shape))
    g[0, 1:-1] = (h[2:] - h[:-2]) / (2 * s)
    g[1, :, 1:-1] = (h[:, 2:] - h[:, :-2]) / (2 * s)
    g[2, :, :, 1:-1] = (h[:, :, 2:] - h[:, :, :-2]) / (2 * s)
    return g


@pytest.fixture(scope="module")
def sphere_domain() -> Domain:
    occ = _sphere(25, (12, 12, 12), 4.0)
    return build_domain(occ, 0.02, 0.03)


# ------------------------------------------------------------------ kernels


@pytest.mark.parametrize("device", DEVICES)
def test_operator_and_transfer_kernels_match_numpy(device: str) -> None:
    rng = np.random.default_rng(0)
    boundary = build_domain(rng.random((11, 10, 9)) < 0.2, 0.1, 0.0).boundary
    free = (~boundary).astype(np.uint8)
    u = rng.standard_normal(boundary.shape).astype(np.float32) * free
    wfree, wu = wp.array(free, dtype=wp.uint8, device=device), wp.array(u, device=device)
    out = wp.zeros(u.shape, dtype=wp.float32, device=device)
    strides = (u.shape[1] * u.shape[2], u.shape[2])
    inputs = [wu.flatten(), wfree.flatten(), *strides, 100.0, out.flatten()]
    wp.launch(kernels.apply_operator, dim=u.size, inputs=inputs, device=device)
    nb = np.zeros_like(u, dtype=float)
    for axis in range(3):
        nb += np.roll(u, 1, axis) + np.roll(
            u, -1, axis
        )  # walls are Dirichlet, so no wrap-around reaches free cells
    expected = (6 * u - nb) * 100.0 * free
    np.testing.assert_allclose(out.numpy(), expected, rtol=1e-5, atol=1e-4)

    # Restriction is P^T / 8 with the masks: <R x, y>_coarse == <x, P y>_fine / 8.
    cshape = level_shapes(boundary.shape, 3)[1]
    cfree = (~coarsen_boundary(boundary, cshape)).astype(np.uint8)
    x = rng.standard_normal(u.shape).astype(np.float32) * free
    y = rng.standard_normal(cshape).astype(np.float32) * cfree
    rx = wp.zeros(cshape, dtype=wp.float32, device=device)
    wp.launch(
        kernels.restrict_full_weighting,
        dim=cshape,
        inputs=[wp.array(x, device=device), wp.array(cfree, dtype=wp.uint8, device=device), rx],
        device=device,
    )
    py = wp.zeros(u.shape, dtype=wp.float32, device=device)
    wp.launch(
        kernels.prolong_add_trilinear,
        dim=u.shape,
        inputs=[wp.array(y, device=device), wfree, py],
        device=device,
    )
    lhs = float(np.sum(rx.numpy().astype(float) * y))
    rhs = float(np.sum(x.astype(float) * py.numpy())) / 8.0
    assert lhs == pytest.approx(rhs, rel=1e-5)
    # Prolongation reproduces constants away from the walls.
    ones = wp.zeros(u.shape, dtype=wp.float32, device=device)
    allfree = np.zeros(u.shape, np.uint8)
    allfree[2:-2, 2:-2, 2:-2] = 1
    wp.launch(
        kernels.prolong_add_trilinear,
        dim=u.shape,
        inputs=[
            wp.array(np.ones(cshape, np.float32), device=device),
            wp.array(allfree, dtype=wp.uint8, device=device),
            ones,
        ],
        device=device,
    )
    np.testing.assert_allclose(ones.numpy()[2:-2, 2:-2, 2:-2], 1.0, rtol=1e-6)


def test_level_shapes_and_coarse_boundary() -> None:
    assert level_shapes((80, 80, 80), 3) == [
        (80, 80, 80),
        (40, 40, 40),
        (20, 20, 20),
        (10, 10, 10),
        (5, 5, 5),
        (3, 3, 3),
    ]
    assert level_shapes((9, 5, 33), 3) == [(9, 5, 33), (5, 3, 17)]
    boundary = build_domain(np.zeros((9, 9, 9), bool), 0.1, 0.0).boundary
    boundary[4, 4, 4] = True
    coarse = coarsen_boundary(boundary, (5, 5, 5))
    assert coarse[2, 2, 2] and not coarse[1, 1, 1] and coarse[0].all() and coarse[-1].all()


@pytest.mark.parametrize("device", DEVICES)
def test_device_coarsening_matches_the_host_reference(device: str) -> None:
    boundary = build_domain(np.random.default_rng(5).random((17, 12, 9)) < 0.1, 0.1, 0.0).boundary
    fine = wp.zeros(boundary.shape, dtype=wp.uint8, device=device)
    fine.assign(boundary.view(np.uint8))
    wp.launch(kernels.cells_from_boundary, dim=boundary.shape, inputs=[fine, fine], device=device)
    colour = 1 + np.indices(boundary.shape).sum(0) % 2
    np.testing.assert_array_equal(fine.numpy(), np.where(boundary, 0, colour))
    for shape in level_shapes(boundary.shape, 3)[1:]:
        coarse = wp.zeros(shape, dtype=wp.uint8, device=device)
        wp.launch(kernels.coarsen_cells, dim=shape, inputs=[fine, coarse], device=device)
        boundary = coarsen_boundary(boundary, shape)
        colour = 1 + np.indices(shape).sum(0) % 2
        np.testing.assert_array_equal(coarse.numpy(), np.where(boundary, 0, colour))
        fine = coarse


@pytest.mark.parametrize("device", DEVICES)
def test_double_sweep_equals_two_sweeps(device: str, sphere_domain: Domain) -> None:
    shape = sphere_domain.shape
    cell = wp.zeros(shape, dtype=wp.uint8, device=device)
    cell.assign(sphere_domain.boundary.view(np.uint8))
    wp.launch(kernels.cells_from_boundary, dim=shape, inputs=[cell, cell], device=device)
    rng = np.random.default_rng(2)
    u = wp.array((rng.random(shape) * sphere_domain.free).astype(np.float32), device=device)
    b = wp.array(rng.random(shape).astype(np.float32), device=device)
    one, two, both = (wp.zeros(shape, dtype=wp.float32, device=device) for _ in range(3))
    args = [b.flatten(), cell.flatten(), shape[1] * shape[2], shape[2], 4e-4]
    n = sphere_domain.boundary.size
    wp.launch(kernels.jacobi_sweep, dim=n, inputs=[u.flatten(), *args, one.flatten()], device=device)
    wp.launch(kernels.jacobi_sweep, dim=n, inputs=[one.flatten(), *args, two.flatten()], device=device)
    wp.launch(kernels.jacobi_double_sweep, dim=n, inputs=[u.flatten(), *args, both.flatten()], device=device)
    assert np.abs(two.numpy() - u.numpy()).max() > 1e-3  # the sweeps do change u
    np.testing.assert_allclose(both.numpy(), two.numpy(), rtol=0, atol=2e-7)


def test_multigrid_has_no_float32_residual_floor() -> None:
    """The float64 iterate reaches residuals a float32 iterate cannot (about 1e-4 at 1 cm here)."""
    occ = _sphere(41, (20, 20, 20), 6.0)
    domain = build_domain(occ, 0.01, 0.02)
    A = _laplacian(domain)
    direct = np.zeros(domain.shape)
    direct[domain.free] = spla.spsolve(A.tocsc(), np.full(A.shape[0], -1.0))
    sol = make_solver("multigrid", PoissonConfig(tolerance=1e-8), "cpu").solve(domain, -1.0)
    assert sol.converged and sol.relative_residual <= 1e-8
    # h is the float64 iterate rounded: within a few float32 ulps of the exact discrete solution.
    np.testing.assert_allclose(sol.numpy(), direct, rtol=0, atol=4 * np.spacing(np.float32(direct.max())))
    rounded = _residual64(domain, direct.astype(np.float32), -1.0)
    assert rounded > 1e-6  # the float32 rounding alone leaves this residual


# ---------------------------------------------------------------- accuracy


@pytest.mark.parametrize("name", ["sor", "multigrid"])
def test_manufactured_solution_is_second_order(name: str) -> None:
    errors = []
    for n in (9, 17, 33):
        s = 1.0 / (n - 1)  # walls at the cell centres x = 0 and x = 1, where h vanishes
        domain = build_domain(np.zeros((n, n, n), bool), s, 0.0)
        x = np.arange(n) * s
        X, Y, Z = np.meshgrid(x, x, x, indexing="ij")
        exact = np.sin(np.pi * X) * np.sin(np.pi * Y) * np.sin(np.pi * Z)
        f = (-3.0 * np.pi**2 * exact).astype(np.float32)
        sol = make_solver(name, PoissonConfig(tolerance=5e-5, omega=1.9), "cpu").solve(domain, f)
        assert sol.converged, sol
        errors.append(float(np.max(np.abs(sol.numpy() - exact))))
    assert errors[0] / errors[1] >= 3.5 and errors[1] / errors[2] >= 3.5, errors


def test_sphere_obstacle_field(sphere_domain: Domain) -> None:
    domain = sphere_domain
    sol = make_solver("multigrid", PoissonConfig(tolerance=1e-5), "cpu").solve(domain, -1.0)
    h = sol.numpy()
    assert sol.converged and np.all(h[domain.free] > 0.0) and np.all(h[domain.boundary] == 0.0)
    # The zero level set (every cell with h > 0 borders it) keeps epsilon from every occupied cell.
    centres = np.argwhere(domain.occupied) * domain.spacing_m
    dist, _ = cKDTree(centres).query(np.argwhere(h > 0.0) * domain.spacing_m)
    assert dist.min() > domain.epsilon_m
    # Near the obstacle (within 2 cells of the buffer, away from the walls) grad h points away from it.
    grad = _central_gradient(h.astype(float), domain.spacing_m)
    idx = np.argwhere(domain.free)
    rel = idx - 12.0
    r = np.linalg.norm(rel, axis=1)
    near = (r <= 4.0 + domain.epsilon_m / domain.spacing_m + 2.0) & (np.abs(rel).max(axis=1) < 8)
    radial = np.einsum(
        "ij,ij->i", grad[:, idx[near, 0], idx[near, 1], idx[near, 2]].T, rel[near] / r[near, None]
    )
    assert near.sum() > 50 and np.all(radial > 0.0)


@pytest.mark.parametrize("name", ["sor", "multigrid"])
def test_matches_a_sparse_direct_solve(name: str) -> None:
    occ = np.random.default_rng(3).random((13, 12, 11)) < 0.15
    domain = build_domain(occ, 0.05, 0.0)
    A = _laplacian(domain)
    direct = np.zeros(domain.shape)
    direct[domain.free] = spla.spsolve(A.tocsc(), np.full(A.shape[0], -1.0))
    config = PoissonConfig(tolerance=1e-5)
    sol = make_solver(name, config, "cpu").solve(domain, -1.0)
    h = sol.numpy()
    assert sol.converged and sol.relative_residual <= 1e-5
    assert _residual64(domain, h, -1.0) <= 2e-5  # the reported residual is honest
    np.testing.assert_allclose(h, direct, atol=1e-4 * np.abs(direct).max())


def test_sor_matches_the_numpy_reference(sphere_domain: Domain) -> None:
    config = PoissonConfig(tolerance=1e-6)
    ref = PoissonSolver(config).solve(sphere_domain)
    sol = make_solver("sor", config, "cpu").solve(sphere_domain, config.forcing)
    np.testing.assert_allclose(sol.numpy(), ref.h, atol=1e-5 * ref.h.max())


def test_jacobi_protocol_is_unconverged_where_multigrid_converges() -> None:
    occ = _sphere(33, (16, 16, 16), 5.0)
    domain = build_domain(occ, 0.01, 0.02)  # 1 cm cells
    jac = make_solver("jacobi", PoissonConfig(), "cpu").solve(domain, -1.0)
    mg = make_solver("multigrid", PoissonConfig(tolerance=1e-4), "cpu").solve(domain, -1.0)
    assert jac.iterations == 100 and not jac.converged and jac.relative_residual > 1e-2
    assert mg.converged and mg.relative_residual <= 1e-4
    assert _residual64(domain, jac.numpy(), -1.0) == pytest.approx(jac.relative_residual, rel=1e-3)


def test_warm_start_saves_sor_sweeps() -> None:
    solver = make_solver("sor", PoissonConfig(tolerance=1e-4), "cpu")
    before = build_domain(_sphere(25, (12, 12, 12), 4.0), 0.02, 0.02)
    after = build_domain(_sphere(25, (13, 12, 12), 4.0), 0.02, 0.02)
    first = solver.solve(before, -1.0)
    cold = solver.solve(after, -1.0)
    warm = solver.solve(after, -1.0, warm_start=first.h)
    warm_np = solver.solve(after, -1.0, warm_start=first.numpy())
    assert cold.converged and warm.converged
    assert warm.iterations < cold.iterations and warm_np.iterations == warm.iterations
    again = solver.solve(after, -1.0, warm_start=warm.h)
    assert again.iterations == 0 and again.converged  # already meets the tolerance: no sweep
    assert first.h.ptr != cold.h.ptr  # each solution owns its field


@pytest.mark.parametrize("name", SOLVERS)
def test_cpu_and_cuda_agree(name: str, sphere_domain: Domain) -> None:
    if not HAS_CUDA:
        pytest.skip("no CUDA device visible to Warp: CPU/CUDA agreement not checked")
    config = PoissonConfig(tolerance=1e-5)
    cpu = make_solver(name, config, "cpu").solve(sphere_domain, -1.0)
    gpu_solver = make_solver(name, config, "cuda:0")
    gpu_solver.solve(sphere_domain, -1.0)  # first solve captures the graphs
    gpu = gpu_solver.solve(sphere_domain, -1.0)
    assert gpu.device.startswith("cuda") and gpu.converged == cpu.converged
    np.testing.assert_allclose(gpu.numpy(), cpu.numpy(), atol=1e-4 * float(cpu.numpy().max()))


# ------------------------------------------------------------- bad inputs


@pytest.mark.parametrize("name", SOLVERS)
def test_degenerate_domains_give_the_zero_field(name: str) -> None:
    solver = make_solver(name, PoissonConfig(), "cpu")
    speck = np.zeros((5, 5, 5), bool)
    speck[2, 2, 2] = True
    for occ, epsilon in ((np.ones((6, 6, 6), bool), 0.0), (speck, 0.2)):  # occupied; all buffer
        sol = solver.solve(build_domain(occ, 0.05, epsilon), -1.0)
        assert sol.empty and sol.converged and sol.iterations == 0 and sol.relative_residual == 0.0
        assert np.all(sol.numpy() == 0.0) and sol.numpy().shape == occ.shape
    zero_f = solver.solve(build_domain(np.zeros((6, 6, 6), bool), 0.05, 0.0), 0.0)
    assert not zero_f.empty and zero_f.converged and np.all(zero_f.numpy() == 0.0)


def test_bad_inputs_raise_clear_errors(sphere_domain: Domain) -> None:
    solver = make_solver("multigrid", PoissonConfig(), "cpu")
    shape = sphere_domain.shape
    with pytest.raises(ValueError, match="forcing must be a float or an array of shape"):
        solver.solve(sphere_domain, np.zeros((3, 3, 3)))
    with pytest.raises(ValueError, match="forcing must be finite"):
        solver.solve(sphere_domain, float("nan"))
    bad_f = np.full(shape, -1.0)
    bad_f[12, 3, 3] = np.nan
    with pytest.raises(ValueError, match="forcing must be finite on the free cells"):
        solver.solve(sphere_domain, bad_f)
    with pytest.raises(ValueError, match="warm_start must be an array of shape"):
        solver.solve(sphere_domain, -1.0, warm_start=np.zeros((4, 4, 4)))
    warm = np.zeros(shape)
    warm[12, 3, 3] = np.inf
    with pytest.raises(ValueError, match="warm_start must be finite"):
        solver.solve(sphere_domain, -1.0, warm_start=warm)
    warm[12, 3, 3] = 0.0
    warm[0, 0, 0] = np.nan  # boundary values are ignored
    assert solver.solve(sphere_domain, -1.0, warm_start=warm).converged
    walls_free = dataclasses.replace(sphere_domain, boundary=np.zeros(shape, bool))
    with pytest.raises(ValueError, match="grid walls"):
        solver.solve(walls_free, -1.0)
    with pytest.raises(ValueError, match="NaN"):
        build_domain(np.full((5, 5, 5), np.nan), 0.1, 0.0)
    with pytest.raises(ConfigError, match=r"unknown field solver 'cholesky'; known: jacobi, multigrid, sor"):
        make_solver("cholesky", PoissonConfig())
    with pytest.raises(ConfigError, match=r"PoissonConfig\.forcing_mode"):
        PoissonConfig(forcing_mode="flux")
    with pytest.raises(ConfigError, match=r"PoissonConfig\.dh0"):
        PoissonConfig(dh0=0.0)
    assert set(known_solvers()) == set(KNOWN_METHODS)


def test_shape_change_reallocates() -> None:
    solver = make_solver("multigrid", PoissonConfig(tolerance=1e-5), "cpu")
    for n in (9, 12, 9):
        domain = build_domain(np.zeros((n, n + 1, n + 2), bool), 0.05, 0.0)
        sol = solver.solve(domain, -1.0)
        assert sol.converged and sol.numpy().shape == domain.shape


# --------------------------------------------------------------- forcing


def test_average_flux_forcing_sets_the_boundary_gradient() -> None:
    n, s = 29, 0.02
    two_boxes = np.zeros((n, n, n), bool)
    two_boxes[5:10, 5:24, 8:12] = True
    two_boxes[17:22, 6:12, 15:25] = True
    scenes = [_sphere(n, (14, 14, 14), 5.0), two_boxes]
    flux = PoissonConfig(forcing_mode="average_flux", dh0=0.3, tolerance=1e-5)
    solver = make_solver("multigrid", flux, "cpu")
    means, constant_means = [], []
    for occ in scenes:
        domain = build_domain(occ, s, 0.02)
        f = domain_forcing(domain, flux)
        assert f < 0.0
        for forcing, out in ((f, means), (-1.0, constant_means)):
            h = solver.solve(domain, forcing).numpy().astype(float)
            grad = np.linalg.norm(_central_gradient(h, s), axis=0)
            # Free cells that touch the boundary: the grid's nearest samples of it.
            touching = np.zeros_like(domain.free)
            for axis in range(3):
                for shift in (1, -1):
                    touching |= np.roll(domain.boundary, shift, axis)
            touching &= domain.free
            out.append(float(grad[touching].mean()))
    for m in means:
        assert abs(m - flux.dh0) <= 0.3 * flux.dh0, means
    assert max(constant_means) / min(constant_means) > max(means) / min(means)


def test_submitted_solves_overlap_and_match_sequential_ones(sphere_domain: Domain) -> None:
    """Two solvers launched before either is finished give what each gives alone."""
    config = PoissonConfig(tolerance=1e-6)
    a, b = (make_solver("multigrid", config, "cpu") for _ in range(2))
    moved = build_domain(_sphere(25, (13, 12, 12), 4.0), 0.02, 0.03)
    pending = [a.submit(sphere_domain, -1.0), b.submit(moved, -2.0)]
    with pytest.raises(ValueError, match="PendingSolve"):
        a.finish(pending[1])
    together = [a.finish(pending[0]), b.finish(pending[1])]
    alone = [
        make_solver("multigrid", config, "cpu").solve(d, f) for d, f in ((sphere_domain, -1.0), (moved, -2.0))
    ]
    for x, y in zip(together, alone, strict=True):
        assert x.converged and x.iterations == y.iterations
        np.testing.assert_array_equal(x.numpy(), y.numpy())
