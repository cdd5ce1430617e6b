"""Warp kernels of the field queries: trilinear h, grad h, dh/dt at points, OR-composition, dh/dt update."""

from __future__ import annotations

import warp as wp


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


@wp.kernel
def sample_level(
    h: wp.array3d(dtype=wp.float32),
    dh_dt: wp.array3d(dtype=wp.float32),
    origin: wp.vec3,
    spacing: float,
    points: wp.array(dtype=wp.vec3),
    out_h: wp.array(dtype=wp.float32),
    out_grad: wp.array(dtype=wp.vec3),
    out_dh_dt: wp.array(dtype=wp.float32),
):
    """Trilinear h, grad h (of the nodes' central differences) and dh/dt at each point.

    A point outside the box of node centres [origin, origin + spacing (n - 1)]
    (or not finite) gets h = 0, grad h = 0, dh/dt = 0.

    Args:
        h: (nx, ny, nz) float32 m^2, read; node (i, j, k) at origin + spacing (i, j, k).
        dh_dt: (nx, ny, nz) float32 m^2/s, read.
        origin: world position (m) of node (0, 0, 0).
        spacing: node spacing (m).
        points: (N,) vec3 world (m), read.
        out_h: (N,) float32, written.
        out_grad: (N,) vec3 m, written.
        out_dh_dt: (N,) float32, written.
    """
    t = wp.tid()
    inv_s = 1.0 / spacing
    u = (points[t] - origin) * inv_s
    nx, ny, nz = h.shape[0], h.shape[1], h.shape[2]
    inside = u[0] >= 0.0 and u[0] <= float(nx - 1)
    inside = inside and u[1] >= 0.0 and u[1] <= float(ny - 1)
    inside = inside and u[2] >= 0.0 and u[2] <= float(nz - 1)
    if not inside:
        out_h[t] = 0.0
        out_grad[t] = wp.vec3(0.0, 0.0, 0.0)
        out_dh_dt[t] = 0.0
        return
    i0 = wp.min(int(wp.floor(u[0])), nx - 2)
    j0 = wp.min(int(wp.floor(u[1])), ny - 2)
    k0 = wp.min(int(wp.floor(u[2])), nz - 2)
    fx = u[0] - float(i0)
    fy = u[1] - float(j0)
    fz = u[2] - float(k0)
    value = 0.0
    rate = 0.0
    grad = wp.vec3(0.0, 0.0, 0.0)
    for c in range(8):
        di, dj, dk = c & 1, (c >> 1) & 1, (c >> 2) & 1
        wx = wp.where(di == 1, fx, 1.0 - fx)
        wy = wp.where(dj == 1, fy, 1.0 - fy)
        wz = wp.where(dk == 1, fz, 1.0 - fz)
        w = wx * wy * wz
        i, j, k = i0 + di, j0 + dj, k0 + dk
        value += w * h[i, j, k]
        rate += w * dh_dt[i, j, k]
        grad += w * node_gradient(h, i, j, k, inv_s)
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
    table: wp.array3d(dtype=node5),
):
    """table[i, j, k] = [h, dh/dt, `node_gradient`] of every node (packed once per field).

    Args:
        h: (nx, ny, nz) float32 m^2, read; each n >= 2.
        dh_dt: (nx, ny, nz) float32 m^2/s, read.
        spacing: node spacing (m).
        table: (nx, ny, nz) node5, written.
    """
    i, j, k = wp.tid()
    g = node_gradient(h, i, j, k, 1.0 / spacing)
    table[i, j, k] = node5(h[i, j, k], dh_dt[i, j, k], g[0], g[1], g[2])


@wp.func
def packed_trilinear(table: wp.array3d(dtype=node5), origin: wp.vec3, spacing: float, p: wp.vec3):
    """[h, dh/dt, grad h] at point p, trilinear in the packed nodes (z, then y, then x); 0 outside.

    The same interpolant as `sample_level` (equal up to float32 rounding).

    Args:
        table: (nx, ny, nz) node5 from `pack_nodes`, read.
        origin: world position (m) of node (0, 0, 0); spacing: node spacing (m).
        p: the world point (m); outside the box of node centres (or NaN) reads all zeros.
    """
    u = (p - origin) * (1.0 / spacing)
    nx, ny, nz = table.shape[0], table.shape[1], table.shape[2]
    inside = u[0] >= 0.0 and u[0] <= float(nx - 1)
    inside = inside and u[1] >= 0.0 and u[1] <= float(ny - 1)
    inside = inside and u[2] >= 0.0 and u[2] <= float(nz - 1)
    value = node5()
    if inside:
        i = wp.min(int(wp.floor(u[0])), nx - 2)
        j = wp.min(int(wp.floor(u[1])), ny - 2)
        k = wp.min(int(wp.floor(u[2])), nz - 2)
        fx = u[0] - float(i)
        fy = u[1] - float(j)
        fz = u[2] - float(k)
        c00 = table[i, j, k] + fz * (table[i, j, k + 1] - table[i, j, k])
        c01 = table[i, j + 1, k] + fz * (table[i, j + 1, k + 1] - table[i, j + 1, k])
        c10 = table[i + 1, j, k] + fz * (table[i + 1, j, k + 1] - table[i + 1, j, k])
        c11 = table[i + 1, j + 1, k] + fz * (table[i + 1, j + 1, k + 1] - table[i + 1, j + 1, k])
        c0 = c00 + fy * (c01 - c00)
        c1 = c10 + fy * (c11 - c10)
        value = c0 + fx * (c1 - c0)
    return value


@wp.kernel
def sample_composed(
    table_c: wp.array3d(dtype=node5),
    origin_c: wp.vec3,
    spacing_c: float,
    table_f: wp.array3d(dtype=node5),
    origin_f: wp.vec3,
    spacing_f: float,
    points: wp.array(dtype=wp.vec3),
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
        points: (N,) vec3 world (m), read.
        out_h: (N,) float32 composed h, written.
        out_level_h, out_grad, out_dh_dt: (L, N) each level's h, grad h and dh/dt, written.
        out_gap: (L, N) float32 Delta_i = h - h_i >= 0, written.
    """
    t = wp.tid()
    p = points[t]
    a = packed_trilinear(table_c, origin_c, spacing_c, p)
    out_level_h[0, t] = a[H]
    out_dh_dt[0, t] = a[DH_DT]
    out_grad[0, t] = wp.vec3(a[GRAD_X], a[GRAD_X + 1], a[GRAD_X + 2])
    value = a[H]
    if out_level_h.shape[0] == 2:
        b = packed_trilinear(table_f, origin_f, spacing_f, p)
        out_level_h[1, t] = b[H]
        out_dh_dt[1, t] = b[DH_DT]
        out_grad[1, t] = wp.vec3(b[GRAD_X], b[GRAD_X + 1], b[GRAD_X + 2])
        value = wp.max(a[H], b[H])
        out_gap[1, t] = value - b[H]
    out_h[t] = value
    out_gap[0, t] = value - a[H]
