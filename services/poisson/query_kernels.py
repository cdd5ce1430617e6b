"""Warp kernels of the field queries: h, grad h, dh/dt at points, OR-composition, dh/dt update.

Three interpolants of the node values (the `interpolant` argument; see
`services.poisson.queries` for which to use when):

- INTERP_TRICUBIC: tensor-product Catmull-Rom cubics (64 nodes), h, dh/dt
  and the exact gradient of that h; C1 (its gradient is continuous).
- INTERP_TRILINEAR: trilinear h and dh/dt with the exact gradient of that h
  (piecewise bilinear, it jumps across cell faces).
- INTERP_CENTRAL: trilinear h and dh/dt with the trilinear interpolation of
  the nodes' central-difference gradients (continuous, but not the
  derivative of the h it comes with).
"""

from __future__ import annotations

import warp as wp

INTERP_TRICUBIC = wp.constant(0)
INTERP_TRILINEAR = wp.constant(1)
INTERP_CENTRAL = wp.constant(2)
# a point this close (in cells) outside the box of node centres counts as on its wall (float64 round-off)
BOX_TOL = wp.constant(wp.float64(1.0e-9))


@wp.func
def fold_ends(w: wp.vec4, i: int, n: int) -> wp.vec4:
    """Fold the weight of a node past the grid's ends onto the two it extrapolates (p_-1 = 2 p_0 - p_1)."""
    out = w
    if i == 0:
        out = wp.vec4(0.0, out[1] + 2.0 * out[0], out[2] - out[0], out[3])
    if i + 2 > n - 1:
        out = wp.vec4(out[0], out[1] - out[3], out[2] + 2.0 * out[3], 0.0)
    return out


@wp.func
def cubic_weights(t: float, i: int, n: int) -> wp.vec4:
    """Catmull-Rom weights of nodes i - 1 .. i + 2 at fraction t in [0, 1] of cell [i, i + 1].

    Past the grid's ends (i = 0, i = n - 2) the missing node is the linear
    extrapolation of the last two (its weight folded onto them, zero left).
    """
    t2 = t * t
    t3 = t2 * t
    w = wp.vec4(
        0.5 * (-t3 + 2.0 * t2 - t),
        0.5 * (3.0 * t3 - 5.0 * t2 + 2.0),
        0.5 * (-3.0 * t3 + 4.0 * t2 + t),
        0.5 * (t3 - t2),
    )
    return fold_ends(w, i, n)


@wp.func
def cubic_slopes(t: float, i: int, n: int) -> wp.vec4:
    """d/dt of `cubic_weights` (per unit of t: divide by the spacing for per m)."""
    t2 = t * t
    d = wp.vec4(
        0.5 * (-3.0 * t2 + 4.0 * t - 1.0),
        0.5 * (9.0 * t2 - 10.0 * t),
        0.5 * (-9.0 * t2 + 8.0 * t + 1.0),
        0.5 * (3.0 * t2 - 2.0 * t),
    )
    return fold_ends(d, i, n)


@wp.func
def stencil_index(i: int, a: int, n: int) -> int:
    """Node i - 1 + a clamped into [0, n - 1] (a clamped node carries zero weight)."""
    return wp.min(wp.max(i - 1 + a, 0), n - 1)


@wp.func
def node_gradient(h: wp.array3d(dtype=wp.float32), i: int, j: int, k: int, inv_s: float) -> wp.vec3:
    """Central-difference grad h at node (i, j, k); one-sided on the grid's outer layer.

    Args:
        h: (nx, ny, nz) float32, read; each n >= 2.
        i, j, k: the node.
        inv_s: 1 / spacing (1/m).
    """
    nx, ny, nz = h.shape[0], h.shape[1], h.shape[2]
    il, ih = wp.max(i - 1, 0), wp.min(i + 1, nx - 1)
    jl, jh = wp.max(j - 1, 0), wp.min(j + 1, ny - 1)
    kl, kh = wp.max(k - 1, 0), wp.min(k + 1, nz - 1)
    gx = (h[ih, j, k] - h[il, j, k]) * inv_s / float(ih - il)
    gy = (h[i, jh, k] - h[i, jl, k]) * inv_s / float(jh - jl)
    gz = (h[i, j, kh] - h[i, j, kl]) * inv_s / float(kh - kl)
    return wp.vec3(gx, gy, gz)


@wp.func
def grid_coordinates(p: wp.vec3d, origin: wp.vec3d, spacing: wp.float64) -> wp.vec3d:
    """(p - origin) / spacing in float64: the point in units of cells from node (0, 0, 0)."""
    return (p - origin) / spacing


@wp.func
def in_box(u: wp.vec3d, nx: int, ny: int, nz: int) -> bool:
    """Grid coordinates u inside the box of node centres, to BOX_TOL cells (False for NaN)."""
    lo = -BOX_TOL
    inside = u[0] >= lo and u[0] <= wp.float64(nx - 1) + BOX_TOL
    inside = inside and u[1] >= lo and u[1] <= wp.float64(ny - 1) + BOX_TOL
    return inside and u[2] >= lo and u[2] <= wp.float64(nz - 1) + BOX_TOL


@wp.func
def box_cell(u: wp.vec3d, nx: int, ny: int, nz: int) -> wp.vec3i:
    """The cell (lower node) holding grid coordinates u: floor(u), the last cell on the upper walls."""
    return wp.vec3i(
        wp.clamp(int(wp.floor(u[0])), 0, nx - 2),
        wp.clamp(int(wp.floor(u[1])), 0, ny - 2),
        wp.clamp(int(wp.floor(u[2])), 0, nz - 2),
    )


@wp.func
def cell_fractions(u: wp.vec3d, cell: wp.vec3i) -> wp.vec3:
    """u - cell in [0, 1], float32."""
    one = wp.float64(1.0)
    zero = wp.float64(0.0)
    return wp.vec3(
        wp.float32(wp.clamp(u[0] - wp.float64(cell[0]), zero, one)),
        wp.float32(wp.clamp(u[1] - wp.float64(cell[1]), zero, one)),
        wp.float32(wp.clamp(u[2] - wp.float64(cell[2]), zero, one)),
    )


@wp.kernel
def sample_level(
    h: wp.array3d(dtype=wp.float32),
    dh_dt: wp.array3d(dtype=wp.float32),
    origin: wp.vec3d,
    spacing: wp.float64,
    interpolant: int,
    points: wp.array(dtype=wp.vec3d),
    out_h: wp.array(dtype=wp.float32),
    out_grad: wp.array(dtype=wp.vec3),
    out_dh_dt: wp.array(dtype=wp.float32),
):
    """h, grad h and dh/dt at each point, by `interpolant` (module docstring); the reference kernel.

    A point outside the box of node centres [origin, origin + spacing (n - 1)]
    (or not finite) gets h = 0, grad h = 0, dh/dt = 0. On a cell face (or a
    node) the exact gradients are those of the cell starting there (the last
    cell on the grid's upper walls).

    Args:
        h: (nx, ny, nz) float32 m^2, read; node (i, j, k) at origin + spacing (i, j, k); each n >= 2.
        dh_dt: (nx, ny, nz) float32 m^2/s, read.
        origin: world position (m) of node (0, 0, 0).
        spacing: node spacing (m).
        interpolant: INTERP_TRICUBIC, INTERP_TRILINEAR or INTERP_CENTRAL.
        points: (N,) vec3d world (m), read.
        out_h: (N,) float32, written.
        out_grad: (N,) vec3 m, written.
        out_dh_dt: (N,) float32, written.
    """
    t = wp.tid()
    inv_s = wp.float32(wp.float64(1.0) / spacing)
    u = grid_coordinates(points[t], origin, spacing)
    nx, ny, nz = h.shape[0], h.shape[1], h.shape[2]
    value = 0.0
    rate = 0.0
    grad = wp.vec3(0.0, 0.0, 0.0)
    if in_box(u, nx, ny, nz):
        cell = box_cell(u, nx, ny, nz)
        f = cell_fractions(u, cell)
        i0, j0, k0 = cell[0], cell[1], cell[2]
        fx, fy, fz = f[0], f[1], f[2]
        if interpolant == INTERP_TRICUBIC:
            wx, wy, wz = cubic_weights(fx, i0, nx), cubic_weights(fy, j0, ny), cubic_weights(fz, k0, nz)
            dx, dy, dz = cubic_slopes(fx, i0, nx), cubic_slopes(fy, j0, ny), cubic_slopes(fz, k0, nz)
            for a in range(4):
                i = stencil_index(i0, a, nx)
                for b in range(4):
                    j = stencil_index(j0, b, ny)
                    for c in range(4):
                        k = stencil_index(k0, c, nz)
                        node = h[i, j, k]
                        w = wx[a] * wy[b] * wz[c]
                        value += w * node
                        rate += w * dh_dt[i, j, k]
                        slopes = wp.vec3(dx[a] * wy[b] * wz[c], wx[a] * dy[b] * wz[c], wx[a] * wy[b] * dz[c])
                        grad += (node * inv_s) * slopes
        else:
            for c in range(8):
                di, dj, dk = c & 1, (c >> 1) & 1, (c >> 2) & 1
                lx = wp.where(di == 1, fx, 1.0 - fx)
                ly = wp.where(dj == 1, fy, 1.0 - fy)
                lz = wp.where(dk == 1, fz, 1.0 - fz)
                w = lx * ly * lz
                i, j, k = i0 + di, j0 + dj, k0 + dk
                node = h[i, j, k]
                value += w * node
                rate += w * dh_dt[i, j, k]
                if interpolant == INTERP_CENTRAL:
                    grad += w * node_gradient(h, i, j, k, inv_s)
                else:  # d w / d u of each corner: +-1 along the axis times the other two weights
                    sx = wp.where(di == 1, 1.0, -1.0)
                    sy = wp.where(dj == 1, 1.0, -1.0)
                    sz = wp.where(dk == 1, 1.0, -1.0)
                    grad += (node * inv_s) * wp.vec3(sx * ly * lz, sy * lx * lz, sz * lx * ly)
    out_h[t] = value
    out_grad[t] = grad
    out_dh_dt[t] = rate


@wp.kernel
def compose_max(
    h_c: wp.array(dtype=wp.float32),
    grad_c: wp.array(dtype=wp.vec3),
    dh_dt_c: wp.array(dtype=wp.float32),
    h_f: wp.array(dtype=wp.float32),
    grad_f: wp.array(dtype=wp.vec3),
    dh_dt_f: wp.array(dtype=wp.float32),
    out_h: wp.array(dtype=wp.float32),
    out_grad: wp.array(dtype=wp.vec3),
    out_dh_dt: wp.array(dtype=wp.float32),
    out_gap_c: wp.array(dtype=wp.float32),
    out_gap_f: wp.array(dtype=wp.float32),
):
    """h = max(h_c, h_f) per point, with grad and dh/dt of the level attaining it (coarse on ties).

    Args:
        h_c, grad_c, dh_dt_c: (N,) the coarse level's samples, read.
        h_f, grad_f, dh_dt_f: (N,) the fine level's samples, read.
        out_h, out_grad, out_dh_dt: (N,) the composed samples, written.
        out_gap_c, out_gap_f: (N,) float32 Delta_i = h - h_i >= 0, written.
    """
    t = wp.tid()
    fine = h_f[t] > h_c[t]
    value = wp.where(fine, h_f[t], h_c[t])
    out_h[t] = value
    out_grad[t] = wp.where(fine, grad_f[t], grad_c[t])
    out_dh_dt[t] = wp.where(fine, dh_dt_f[t], dh_dt_c[t])
    out_gap_c[t] = value - h_c[t]
    out_gap_f[t] = value - h_f[t]


@wp.kernel
def low_pass_rate(
    h_new: wp.array3d(dtype=wp.float32),
    h_old: wp.array3d(dtype=wp.float32),
    rate: wp.array3d(dtype=wp.float32),
    inv_dt: float,
    blend: float,
):
    """rate <- rate + blend ((h_new - h_old) / dt - rate), then h_old <- h_new.

    Args:
        h_new: (nx, ny, nz) float32 m^2, read.
        h_old: (nx, ny, nz) float32 m^2, read then written (becomes h_new).
        rate: (nx, ny, nz) float32 m^2/s, read and written.
        inv_dt: 1 / (time between the two fields) (1/s).
        blend: dt / (tau + dt) in (0, 1]; 1 is the raw finite difference.
    """
    i, j, k = wp.tid()
    raw = (h_new[i, j, k] - h_old[i, j, k]) * inv_dt
    rate[i, j, k] = rate[i, j, k] + blend * (raw - rate[i, j, k])
    h_old[i, j, k] = h_new[i, j, k]


# One node of a packed level: [h, dh/dt, dh/dx, dh/dy, dh/dz] (float32).
node5 = wp.types.vector(length=5, dtype=wp.float32)

H, DH_DT, GRAD_X = 0, 1, 2  # component indices of node5


@wp.kernel
def pack_nodes(
    h: wp.array3d(dtype=wp.float32),
    dh_dt: wp.array3d(dtype=wp.float32),
    spacing: float,
    interpolant: int,
    table: wp.array3d(dtype=node5),
):
    """table[i, j, k] = [h, dh/dt, node gradient] of every node (packed once per field).

    The node gradient is `node_gradient` for INTERP_CENTRAL and zero for the
    others (`packed_sample` differentiates their h itself).

    Args:
        h: (nx, ny, nz) float32 m^2, read; each n >= 2.
        dh_dt: (nx, ny, nz) float32 m^2/s, read.
        spacing: node spacing (m).
        interpolant: INTERP_TRICUBIC, INTERP_TRILINEAR or INTERP_CENTRAL.
        table: (nx, ny, nz) node5, written.
    """
    i, j, k = wp.tid()
    g = wp.vec3(0.0, 0.0, 0.0)
    if interpolant == INTERP_CENTRAL:
        g = node_gradient(h, i, j, k, 1.0 / spacing)
    table[i, j, k] = node5(h[i, j, k], dh_dt[i, j, k], g[0], g[1], g[2])


@wp.func
def packed_trilinear(table: wp.array3d(dtype=node5), cell: wp.vec3i, f: wp.vec3, inv_s: float, exact: bool):
    """[h, dh/dt, grad h] trilinear in the packed nodes of `cell` at fractions f (z, then y, then x).

    grad h is the exact derivative of that h when `exact`, else the trilinear
    interpolation of the table's node gradients.
    """
    i, j, k = cell[0], cell[1], cell[2]
    e00 = table[i, j, k + 1] - table[i, j, k]
    e01 = table[i, j + 1, k + 1] - table[i, j + 1, k]
    e10 = table[i + 1, j, k + 1] - table[i + 1, j, k]
    e11 = table[i + 1, j + 1, k + 1] - table[i + 1, j + 1, k]
    c00 = table[i, j, k] + f[2] * e00
    c01 = table[i, j + 1, k] + f[2] * e01
    c10 = table[i + 1, j, k] + f[2] * e10
    c11 = table[i + 1, j + 1, k] + f[2] * e11
    c0 = c00 + f[1] * (c01 - c00)
    c1 = c10 + f[1] * (c11 - c10)
    value = c0 + f[0] * (c1 - c0)
    if exact:
        ez0 = e00[H] + f[1] * (e01[H] - e00[H])
        ez1 = e10[H] + f[1] * (e11[H] - e10[H])
        value[GRAD_X] = (c1[H] - c0[H]) * inv_s
        value[GRAD_X + 1] = ((1.0 - f[0]) * (c01[H] - c00[H]) + f[0] * (c11[H] - c10[H])) * inv_s
        value[GRAD_X + 2] = (ez0 + f[0] * (ez1 - ez0)) * inv_s
    return value


@wp.func
def packed_tricubic(table: wp.array3d(dtype=node5), cell: wp.vec3i, f: wp.vec3, inv_s: float):
    """[h, dh/dt, grad h] tricubic (Catmull-Rom) in the 4 x 4 x 4 packed nodes around `cell`."""
    nx, ny, nz = table.shape[0], table.shape[1], table.shape[2]
    wx, wy, wz = (
        cubic_weights(f[0], cell[0], nx),
        cubic_weights(f[1], cell[1], ny),
        cubic_weights(f[2], cell[2], nz),
    )
    dx, dy, dz = (
        cubic_slopes(f[0], cell[0], nx),
        cubic_slopes(f[1], cell[1], ny),
        cubic_slopes(f[2], cell[2], nz),
    )
    value = 0.0
    rate = 0.0
    gx = 0.0
    gy = 0.0
    gz = 0.0
    for a in range(4):
        i = stencil_index(cell[0], a, nx)
        for b in range(4):
            j = stencil_index(cell[1], b, ny)
            wab = wx[a] * wy[b]
            dab = dx[a] * wy[b]
            adb = wx[a] * dy[b]
            # along z first: the column's value, rate and slope
            ch = 0.0
            cr = 0.0
            cz = 0.0
            for c in range(4):
                node = table[i, j, stencil_index(cell[2], c, nz)]
                ch += wz[c] * node[H]
                cr += wz[c] * node[DH_DT]
                cz += dz[c] * node[H]
            value += wab * ch
            rate += wab * cr
            gx += dab * ch
            gy += adb * ch
            gz += wab * cz
    return node5(value, rate, gx * inv_s, gy * inv_s, gz * inv_s)


@wp.func
def packed_sample(
    table: wp.array3d(dtype=node5), origin: wp.vec3d, spacing: wp.float64, interpolant: int, p: wp.vec3d
):
    """[h, dh/dt, grad h] at point p by `interpolant` in a packed level; all zeros outside.

    The same interpolants as `sample_level` (equal up to float32 rounding).
    The cell and the fractions within it are found in float64 (so a point
    moved by a micrometre moves the fractions by as much), the
    interpolation runs in float32.

    Args:
        table: (nx, ny, nz) node5 from `pack_nodes` (packed for the same interpolant), read.
        origin: world position (m) of node (0, 0, 0); spacing: node spacing (m).
        interpolant: INTERP_TRICUBIC, INTERP_TRILINEAR or INTERP_CENTRAL.
        p: the world point (m, float64); outside the box of node centres (or NaN) reads all zeros.
    """
    inv_s = wp.float32(wp.float64(1.0) / spacing)
    u = grid_coordinates(p, origin, spacing)
    nx, ny, nz = table.shape[0], table.shape[1], table.shape[2]
    value = node5()
    if in_box(u, nx, ny, nz):
        cell = box_cell(u, nx, ny, nz)
        f = cell_fractions(u, cell)
        if interpolant == INTERP_TRICUBIC:
            value = packed_tricubic(table, cell, f, inv_s)
        else:
            value = packed_trilinear(table, cell, f, inv_s, interpolant == INTERP_TRILINEAR)
    return value


@wp.kernel
def sample_composed(
    table_c: wp.array3d(dtype=node5),
    origin_c: wp.vec3d,
    spacing_c: wp.float64,
    table_f: wp.array3d(dtype=node5),
    origin_f: wp.vec3d,
    spacing_f: wp.float64,
    interpolant: int,
    points: wp.array(dtype=wp.vec3d),
    out_h: wp.array(dtype=wp.float32),
    out_level_h: wp.array2d(dtype=wp.float32),
    out_grad: wp.array2d(dtype=wp.vec3),
    out_dh_dt: wp.array2d(dtype=wp.float32),
    out_gap: wp.array2d(dtype=wp.float32),
):
    """Both levels at each point and their OR-composition h = max(h_c, h_f), in one pass.

    L = out_level_h.shape[0] is 1 (coarse only; the fine table is then an
    unused placeholder and h = h_c, gap 0) or 2 (coarse, fine).

    Args:
        table_c, origin_c, spacing_c: the packed coarse level (`pack_nodes`), read.
        table_f, origin_f, spacing_f: the packed fine level, read when L = 2.
        interpolant: INTERP_TRICUBIC, INTERP_TRILINEAR or INTERP_CENTRAL (both tables packed for it).
        points: (N,) vec3d world (m), read.
        out_h: (N,) float32 composed h, written.
        out_level_h, out_grad, out_dh_dt: (L, N) each level's h, grad h and dh/dt, written.
        out_gap: (L, N) float32 Delta_i = h - h_i >= 0, written.
    """
    t = wp.tid()
    p = points[t]
    a = packed_sample(table_c, origin_c, spacing_c, interpolant, p)
    out_level_h[0, t] = a[H]
    out_dh_dt[0, t] = a[DH_DT]
    out_grad[0, t] = wp.vec3(a[GRAD_X], a[GRAD_X + 1], a[GRAD_X + 2])
    value = a[H]
    if out_level_h.shape[0] == 2:
        b = packed_sample(table_f, origin_f, spacing_f, interpolant, p)
        out_level_h[1, t] = b[H]
        out_dh_dt[1, t] = b[DH_DT]
        out_grad[1, t] = wp.vec3(b[GRAD_X], b[GRAD_X + 1], b[GRAD_X + 2])
        value = wp.max(a[H], b[H])
        out_gap[1, t] = value - b[H]
    out_h[t] = value
    out_gap[0, t] = value - a[H]
