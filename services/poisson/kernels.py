"""Warp kernels of the Poisson solvers (module-level @wp.func / @wp.kernel only).

Conventions shared by every kernel:

- Grids of shape (nx, ny, nz) are stored C-contiguous; the per-cell kernels take
  the flat 1-D view (`array.flatten()`, index c = (i ny + j) nz + k) and reach
  the six face neighbours at c -+ sx, c -+ sy, c -+ 1 with sx = ny nz, sy = nz.
  A 1-D launch needs no index division, which is most of a 3-D launch's cost
  for a stencil this small. The transfer kernels (restriction, prolongation,
  coarsening) take 3-D views and 3-D launches.
- `cell` is uint8 of the grid's shape: 0 where u = 0 (Dirichlet), otherwise
  1 + (i + j + k) % 2, the cell's red-black colour plus one (RED = 1, BLACK = 2).
  The outermost layer is never free, so a free cell's six neighbours are in range.
- The operator is the positive definite A = -Laplacian on cells of edge s,
  written as a sum of differences, A u = sum_k (u - u_k) / s^2 over the six face
  neighbours (Dirichlet neighbours count as u_k = 0). The difference form keeps
  float32 residuals accurate: each u - u_k is nearly exact, where
  6 u - sum u_k would cancel. The Poisson safety function solves
  Laplacian(h) = f, i.e. A h = b with b = -f.
- Scalars that must stay on the device (dot products, CG coefficients, the
  loop condition) are 1-element arrays, float64 for sums, so a whole solve can
  be captured in one CUDA graph. Dot products accumulate in float64.
"""

from __future__ import annotations

from typing import Any

import warp as wp

RED = 1
BLACK = 2


@wp.func
def neighbour_difference(u: wp.array(dtype=Any), c: int, sx: int, sy: int):
    """sum_k (u[c] - u_k) over the six face neighbours of free cell c (u flat, float32 or float64)."""
    v = u[c]
    return (
        (v - u[c - sx])
        + (v - u[c + sx])
        + (v - u[c - sy])
        + (v - u[c + sy])
        + (v - u[c - 1])
        + (v - u[c + 1])
    )


# ------------------------------------------------------------------ masks


@wp.kernel
def cells_from_boundary(boundary: wp.array3d(dtype=wp.uint8), cell: wp.array3d(dtype=wp.uint8)):
    """cell = 0 where boundary is set, else 1 + (i + j + k) % 2 (cell may be boundary). Launch dim = shape."""
    i, j, k = wp.tid()
    if boundary[i, j, k] != wp.uint8(0):
        cell[i, j, k] = wp.uint8(0)
    else:
        cell[i, j, k] = wp.uint8(1 + (i + j + k) % 2)


@wp.kernel
def coarsen_cells(fine: wp.array3d(dtype=wp.uint8), coarse: wp.array3d(dtype=wp.uint8)):
    """Coarse cell I (fine children 2I, 2I + 1 per axis) is free only if it is no wall and all 8 children
    exist and are free; a free coarse cell gets its colour code. Launch dim = coarse shape."""
    ci, cj, ck = wp.tid()
    cx = coarse.shape[0]
    cy = coarse.shape[1]
    cz = coarse.shape[2]
    free = ci > 0 and cj > 0 and ck > 0 and ci < cx - 1 and cj < cy - 1 and ck < cz - 1
    complete = 2 * ci + 1 < fine.shape[0] and 2 * cj + 1 < fine.shape[1] and 2 * ck + 1 < fine.shape[2]
    free = free and complete  # every index read below is in range
    if free:
        for a in range(2):
            for b in range(2):
                for c in range(2):
                    if fine[2 * ci + a, 2 * cj + b, 2 * ck + c] == wp.uint8(0):
                        free = False
    if free:
        coarse[ci, cj, ck] = wp.uint8(1 + (ci + cj + ck) % 2)
    else:
        coarse[ci, cj, ck] = wp.uint8(0)


# ---------------------------------------------------------- per-cell maps


@wp.kernel
def fill_masked(value: float, cell: wp.array(dtype=wp.uint8), out: wp.array(dtype=wp.float32)):
    """out = value on free cells, 0 elsewhere. Flat arrays; launch dim = cell count."""
    c = wp.tid()
    if cell[c] != wp.uint8(0):
        out[c] = value
    else:
        out[c] = 0.0


@wp.kernel
def scale_masked(
    src: wp.array(dtype=wp.float32),
    scale: float,
    cell: wp.array(dtype=wp.uint8),
    out: wp.array(dtype=wp.float32),
):
    """out = scale * src on free cells, 0 elsewhere (out may be src). Flat arrays; launch dim = cell count."""
    c = wp.tid()
    if cell[c] != wp.uint8(0):
        out[c] = scale * src[c]
    else:
        out[c] = 0.0


@wp.kernel
def widen(src: wp.array(dtype=wp.float32), out: wp.array(dtype=wp.float64)):
    """out = float64(src). Flat arrays; launch dim = cell count."""
    c = wp.tid()
    out[c] = wp.float64(src[c])


@wp.kernel
def narrow(src: wp.array(dtype=wp.float64), out: wp.array(dtype=wp.float32)):
    """out = float32(src), rounded to nearest. Flat arrays; launch dim = cell count."""
    c = wp.tid()
    out[c] = wp.float32(src[c])


@wp.kernel
def count_nonfinite(
    u: wp.array(dtype=wp.float32), cell: wp.array(dtype=wp.uint8), count: wp.array(dtype=wp.int32)
):
    """count[0] += number of free cells where u is NaN or infinite (zero it first). Flat; dim = cell count."""
    c = wp.tid()
    if cell[c] != wp.uint8(0) and not wp.isfinite(u[c]):
        wp.atomic_add(count, 0, 1)


# ------------------------------------------------------------- operators


@wp.kernel
def apply_operator(
    u: wp.array(dtype=wp.float32),
    cell: wp.array(dtype=wp.uint8),
    sx: int,
    sy: int,
    inv_s2: float,
    out: wp.array(dtype=wp.float32),
):
    """out = A u = sum_k (u - u_k) / s^2 on free cells, 0 elsewhere (u 0 off the free cells; out is not u).

    Flat arrays; sx = ny nz, sy = nz; inv_s2 = 1 / s^2. Launch dim = cell count.
    """
    c = wp.tid()
    if cell[c] != wp.uint8(0):
        out[c] = neighbour_difference(u, c, sx, sy) * inv_s2
    else:
        out[c] = 0.0


@wp.kernel
def residual(
    u: wp.array(dtype=wp.float32),
    b: wp.array(dtype=wp.float32),
    cell: wp.array(dtype=wp.uint8),
    sx: int,
    sy: int,
    inv_s2: float,
    out: wp.array(dtype=wp.float32),
):
    """out = b - A u on free cells, 0 elsewhere (u 0 off the free cells). Flat; launch dim = cell count."""
    c = wp.tid()
    if cell[c] != wp.uint8(0):
        out[c] = b[c] - neighbour_difference(u, c, sx, sy) * inv_s2
    else:
        out[c] = 0.0


# ------------------------------------------------------------ relaxation


@wp.func
def jacobi_value(
    u: wp.array(dtype=wp.float32), b: wp.array(dtype=wp.float32), c: int, sx: int, sy: int, s2: float
) -> float:
    """One Jacobi update of free cell c: u + (s^2 b - sum_k (u - u_k)) / 6."""
    return u[c] + (s2 * b[c] - neighbour_difference(u, c, sx, sy)) / 6.0


@wp.kernel
def jacobi_sweep(
    u: wp.array(dtype=wp.float32),
    b: wp.array(dtype=wp.float32),
    cell: wp.array(dtype=wp.uint8),
    sx: int,
    sy: int,
    s2: float,
    out: wp.array(dtype=wp.float32),
):
    """One Jacobi sweep of A u = b: out = u + (s^2 b - sum_k (u - u_k)) / 6 on free cells, 0 elsewhere.

    Flat arrays; out is a different array from u; s2 = s^2. Launch dim = cell count.
    """
    c = wp.tid()
    if cell[c] != wp.uint8(0):
        out[c] = jacobi_value(u, b, c, sx, sy, s2)
    else:
        out[c] = 0.0


@wp.func
def swept(
    u: wp.array(dtype=wp.float32),
    b: wp.array(dtype=wp.float32),
    cell: wp.array(dtype=wp.uint8),
    n: int,
    sx: int,
    sy: int,
    s2: float,
) -> float:
    """The value one Jacobi sweep gives cell n (0 on Dirichlet cells)."""
    if cell[n] == wp.uint8(0):
        return 0.0
    return jacobi_value(u, b, n, sx, sy, s2)


@wp.kernel
def jacobi_double_sweep(
    u: wp.array(dtype=wp.float32),
    b: wp.array(dtype=wp.float32),
    cell: wp.array(dtype=wp.uint8),
    sx: int,
    sy: int,
    s2: float,
    out: wp.array(dtype=wp.float32),
):
    """Two Jacobi sweeps in one launch: each free cell recomputes its six neighbours' first-sweep values.

    The same arithmetic as two `jacobi_sweep` launches (equal up to the
    compiler's fused multiply-adds), with half the launches and half the
    global-memory round trips. Flat arrays; out is not u. Launch dim = cell count.
    """
    c = wp.tid()
    if cell[c] == wp.uint8(0):
        out[c] = 0.0
        return
    v = swept(u, b, cell, c, sx, sy, s2)
    d = (
        (v - swept(u, b, cell, c - sx, sx, sy, s2))
        + (v - swept(u, b, cell, c + sx, sx, sy, s2))
        + (v - swept(u, b, cell, c - sy, sx, sy, s2))
        + (v - swept(u, b, cell, c + sy, sx, sy, s2))
        + (v - swept(u, b, cell, c - 1, sx, sy, s2))
        + (v - swept(u, b, cell, c + 1, sx, sy, s2))
    )
    out[c] = v + (s2 * b[c] - d) / 6.0


@wp.kernel
def red_black_relax(
    u: wp.array(dtype=wp.float32),
    b: wp.array(dtype=wp.float32),
    cell: wp.array(dtype=wp.uint8),
    sx: int,
    sy: int,
    s2: float,
    omega: float,
    colour: int,
):
    """Relax one colour of A u = b in place: u += omega (s^2 b - sum_k (u - u_k)) / 6 where cell == colour.

    Same-coloured cells never neighbour each other, so the update is
    order-independent (Gauss-Seidel for omega = 1, SOR otherwise). colour:
    RED or BLACK. Flat arrays; launch dim = cell count.
    """
    c = wp.tid()
    if int(cell[c]) != colour:
        return
    u[c] = u[c] + omega * (s2 * b[c] - neighbour_difference(u, c, sx, sy)) / 6.0


@wp.kernel
def red_relax_from_zero(
    b: wp.array(dtype=wp.float32),
    cell: wp.array(dtype=wp.uint8),
    s2: float,
    out: wp.array(dtype=wp.float32),
):
    """A red Gauss-Seidel pass from u = 0 (out is not read): out = s^2 b / 6 on red cells, 0 elsewhere.

    The same values as zeroing out and running `red_black_relax(RED)` with
    omega = 1. Flat arrays; launch dim = cell count.
    """
    c = wp.tid()
    if int(cell[c]) == RED:
        out[c] = (s2 * b[c]) / 6.0
    else:
        out[c] = 0.0


@wp.kernel
def coarsest_relax(
    u: wp.array(dtype=wp.float32),
    b: wp.array(dtype=wp.float32),
    cell: wp.array(dtype=wp.uint8),
    sx: int,
    sy: int,
    s2: float,
    sweeps: int,
):
    """On one thread, from u = 0: `sweeps` red-then-black passes, then `sweeps` black-then-red passes.

    The coarsest level has a handful of free cells, so one launch doing every
    pass replaces 4 * sweeps launches; within a pass same-coloured cells are
    independent, so the sequential order gives the parallel result. Flat
    arrays; launch dim = 1.
    """
    n = u.shape[0]
    for c in range(n):
        u[c] = 0.0
    for half in range(2):
        for _s in range(sweeps):
            for p in range(2):
                colour = RED + p
                if half == 1:
                    colour = BLACK - p
                for c in range(n):
                    if int(cell[c]) == colour:
                        u[c] = u[c] + (s2 * b[c] - neighbour_difference(u, c, sx, sy)) / 6.0


# ----------------------------------------------------------------- sums
#
# Reductions are tiled launches (`wp.launch_tiled(kernel, [blocks], block_dim=B)`):
# lane l of block k covers cells k B L + l + m B, m < L (L = `cells_per_lane(B)`)
# (neighbouring lanes read neighbouring cells), sums in float64, and the block
# adds its `wp.tile_sum` to the 1-element output with one atomic. B is 1 on the
# CPU (Warp's CPU tiles are one lane wide unless enabled).

CELLS_PER_THREAD = 8  # per CUDA lane
CELLS_PER_CPU_BLOCK = 4096  # per one-lane CPU block: fewer tile sums and atomics


def cells_per_lane(width: int) -> int:
    """Cells each lane of a tiled reduction covers, for blocks of `width` lanes (host side)."""
    return CELLS_PER_THREAD if width > 1 else CELLS_PER_CPU_BLOCK


@wp.func
def lane_cells() -> int:
    """`cells_per_lane(wp.block_dim())`, in a kernel."""
    if wp.block_dim() > 1:
        return CELLS_PER_THREAD
    return CELLS_PER_CPU_BLOCK


@wp.func
def tiled_cell(block: int, lane: int, m: int) -> int:
    """The m-th cell of lane `lane` of block `block` in a tiled reduction."""
    width = wp.block_dim()
    return block * width * lane_cells() + lane + m * width


@wp.kernel
def zero_scalars(a: wp.array(dtype=wp.float64), b: wp.array(dtype=wp.float64), c: wp.array(dtype=wp.float64)):
    """a[0] = b[0] = c[0] = 0 (a kernel, not a memset, so it may sit in any graph body). Launch dim = 1."""
    a[0] = wp.float64(0.0)
    b[0] = wp.float64(0.0)
    c[0] = wp.float64(0.0)


@wp.kernel
def dot(a: wp.array(dtype=wp.float32), b: wp.array(dtype=wp.float32), out: wp.array(dtype=wp.float64)):
    """out[0] += sum(a * b) in float64 over flat arrays (zero out first). Tiled launch."""
    block, lane = wp.tid()
    acc = wp.float64(0.0)
    for m in range(lane_cells()):
        c = tiled_cell(block, lane, m)
        if c < a.shape[0]:
            acc += wp.float64(a[c]) * wp.float64(b[c])
    wp.tile_atomic_add(out, wp.tile_sum(wp.tile(acc)))


@wp.kernel
def operator_dot(
    p: wp.array(dtype=wp.float32),
    cell: wp.array(dtype=wp.uint8),
    sx: int,
    sy: int,
    inv_s2: float,
    q: wp.array(dtype=wp.float32),
    pq: wp.array(dtype=wp.float64),
):
    """q = A p (0 off the free cells) and pq[0] += p . q in float64 (zero pq first). Flat; tiled launch."""
    block, lane = wp.tid()
    acc = wp.float64(0.0)
    for m in range(lane_cells()):
        c = tiled_cell(block, lane, m)
        if c < p.shape[0]:
            v = wp.float32(0.0)
            if cell[c] != wp.uint8(0):
                v = neighbour_difference(p, c, sx, sy) * inv_s2
            q[c] = v
            acc += wp.float64(p[c]) * wp.float64(v)
    wp.tile_atomic_add(pq, wp.tile_sum(wp.tile(acc)))


@wp.kernel
def residual64_norm(
    x: wp.array(dtype=wp.float64),
    b: wp.array(dtype=wp.float32),
    cell: wp.array(dtype=wp.uint8),
    sx: int,
    sy: int,
    inv_s2: wp.float64,
    r: wp.array(dtype=wp.float32),
    rr: wp.array(dtype=wp.float64),
):
    """r = b - A x computed in float64 from the float64 iterate x, stored as float32 (0 off the free cells),
    and rr[0] += ||b - A x||^2 in float64 (zero rr first). Flat; tiled launch.

    The float32 round-off of a float32 iterate bounds its residual at about
    eps32 |h| / (s^2 |f|) per cell (~1e-4 at 1 cm); a float64 iterate removes
    that floor.
    """
    block, lane = wp.tid()
    acc = wp.float64(0.0)
    for m in range(lane_cells()):
        c = tiled_cell(block, lane, m)
        if c < x.shape[0]:
            v = wp.float64(0.0)
            if cell[c] != wp.uint8(0):
                v = wp.float64(b[c]) - neighbour_difference(x, c, sx, sy) * inv_s2
            r[c] = wp.float32(v)
            acc += v * v
    wp.tile_atomic_add(rr, wp.tile_sum(wp.tile(acc)))


# ------------------------------------------------------------------- CG


@wp.kernel
def cg_step_solution(
    p: wp.array(dtype=wp.float32),
    q: wp.array(dtype=wp.float32),
    rz: wp.array(dtype=wp.float64),
    pq: wp.array(dtype=wp.float64),
    x: wp.array(dtype=wp.float64),
    r: wp.array(dtype=wp.float32),
    rr: wp.array(dtype=wp.float64),
):
    """CG update with alpha = rz / pq (0 if pq is 0): x += alpha p (float64), r -= alpha q, rr[0] += ||r||^2.

    p, q (= A p), r: float32 flat; x: float64 flat; rz, pq, rr: float64 (1,), rr zeroed first. Tiled launch.
    """
    block, lane = wp.tid()
    alpha = wp.float64(0.0)
    if pq[0] != wp.float64(0.0):
        alpha = rz[0] / pq[0]
    acc = wp.float64(0.0)
    for m in range(lane_cells()):
        c = tiled_cell(block, lane, m)
        if c < p.shape[0]:
            x[c] = x[c] + alpha * wp.float64(p[c])
            v = wp.float32(wp.float64(r[c]) - alpha * wp.float64(q[c]))
            r[c] = v
            acc += wp.float64(v) * wp.float64(v)
    wp.tile_atomic_add(rr, wp.tile_sum(wp.tile(acc)))


@wp.kernel
def cg_step_direction(
    z: wp.array(dtype=wp.float32),
    rz_new: wp.array(dtype=wp.float64),
    rz: wp.array(dtype=wp.float64),
    p: wp.array(dtype=wp.float32),
):
    """CG direction update with beta = rz_new / rz: p = z + beta p (p = z if rz is 0). Launch dim = cells."""
    c = wp.tid()
    if rz[0] == wp.float64(0.0):
        p[c] = z[c]  # a fresh start: the old p is not read (it may hold a failed solve's NaN)
    else:
        p[c] = wp.float32(wp.float64(z[c]) + (rz_new[0] / rz[0]) * wp.float64(p[c]))


@wp.kernel
def cg_continue(
    rr: wp.array(dtype=wp.float64),
    bb: wp.array(dtype=wp.float64),
    tolerance2: wp.float64,
    count: int,
    max_iterations: int,
    iterations: wp.array(dtype=wp.int32),
    flag: wp.array(dtype=wp.int32),
    rz_new: wp.array(dtype=wp.float64),
    rz: wp.array(dtype=wp.float64),
    pq: wp.array(dtype=wp.float64),
):
    """Ends a CG iteration: iterations[0] += count; flag[0] = 1 while rr > tolerance^2 bb > 0 and
    iterations < max_iterations, else 0 (a NaN rr gives 0: the loop stops, the host sees the NaN);
    then rz = rz_new and the next iteration's sums rz_new, pq, rr are zeroed. Launch dim = 1.
    """
    iterations[0] = iterations[0] + count
    flag[0] = 0
    if rr[0] > tolerance2 * bb[0] and bb[0] > wp.float64(0.0) and iterations[0] < max_iterations:
        flag[0] = 1
    rz[0] = rz_new[0]
    rz_new[0] = wp.float64(0.0)
    pq[0] = wp.float64(0.0)
    rr[0] = wp.float64(0.0)


# ------------------------------------------------------------- transfers


@wp.func
def restriction_weight(a: int) -> float:
    """Per-axis weight of fine cell 2I - 1 + a (a = 0..3) in coarse cell I: 1/4, 3/4, 3/4, 1/4."""
    if a == 0 or a == 3:
        return 0.25
    return 0.75


@wp.kernel
def restrict_full_weighting(
    fine: wp.array3d(dtype=wp.float32),
    coarse_cell: wp.array3d(dtype=wp.uint8),
    coarse: wp.array3d(dtype=wp.float32),
):
    """coarse = R fine, R = P^T / 8 (P the trilinear prolongation), on free coarse cells; 0 elsewhere.

    Along each axis coarse cell I gathers fine cells 2I-1, 2I, 2I+1, 2I+2 with weights
    1/4, 3/4, 3/4, 1/4; the product of the three weights over 8 gives R. A free coarse
    cell is no wall, so all 64 fine cells are in range. fine: float32 (nx, ny, nz), read
    (0 on non-free fine cells). coarse_cell: uint8 (cx, cy, cz), read. coarse: float32
    (cx, cy, cz), written. Launch dim = coarse shape.
    """
    ci, cj, ck = wp.tid()
    if coarse_cell[ci, cj, ck] == wp.uint8(0):
        coarse[ci, cj, ck] = 0.0
        return
    acc = wp.float32(0.0)
    for a in range(4):
        fi = 2 * ci - 1 + a
        wi = restriction_weight(a)
        for b in range(4):
            fj = 2 * cj - 1 + b
            wij = wi * restriction_weight(b)
            for c in range(4):
                acc += wij * restriction_weight(c) * fine[fi, fj, 2 * ck - 1 + c]
    coarse[ci, cj, ck] = acc * 0.125


@wp.kernel
def prolong_add_trilinear(
    coarse: wp.array3d(dtype=wp.float32),
    fine_cell: wp.array3d(dtype=wp.uint8),
    fine: wp.array3d(dtype=wp.float32),
):
    """fine += P coarse on free fine cells (P: cell-centred trilinear interpolation).

    Fine cell i interpolates coarse cells i // 2 (weight 3/4 per axis) and its neighbour
    i // 2 + (2 (i % 2) - 1) (weight 1/4). A free fine cell is no wall, so both are in
    range (coarse walls hold 0). coarse: float32 (cx, cy, cz), read (0 on non-free coarse
    cells). fine_cell: uint8 (nx, ny, nz), read. fine: float32 (nx, ny, nz), read and
    written. Launch dim = fine shape.
    """
    i, j, k = wp.tid()
    if fine_cell[i, j, k] == wp.uint8(0):
        return
    pi = i // 2
    pj = j // 2
    pk = k // 2
    si = 2 * (i % 2) - 1
    sj = 2 * (j % 2) - 1
    sk = 2 * (k % 2) - 1
    acc = wp.float32(0.0)
    for a in range(2):
        ci = pi + a * si
        wi = 0.75 - 0.5 * float(a)
        for b in range(2):
            cj = pj + b * sj
            wij = wi * (0.75 - 0.5 * float(b))
            for c in range(2):
                acc += wij * (0.75 - 0.5 * float(c)) * coarse[ci, cj, pk + c * sk]
    fine[i, j, k] = fine[i, j, k] + acc
