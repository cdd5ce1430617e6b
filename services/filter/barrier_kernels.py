"""Warp kernels of the field barrier: sample points and their field values, then the discrete-time CBF rows.

`sample_points` (once per `FieldBarrier.update`, i.e. per q) moves every
sample to world and samples each level's h there. `barrier_rows` (once per
`compute_qp_inequalities`, i.e. per previous command) samples each level at
the point the previous command leads to and writes the rows. The maths is
`constraints.point_barrier.discrete_barrier_rows` (the numpy reference,
tested against these kernels): per row point at y (samples on the fixed base
have none) and level l,

    s = grad h_l(y_p)^T J            (7,), with y_p = y + J qd_prev dt
    G row = -[s, 0],  rhs = that function's right-hand side.

s . qd = sum over the joints k moving the point of grad . v0_k + (p x grad) . w_k
(services.filter.point_jacobians). Field values are sampled in float32 (the
field's precision; cells and fractions in float64), rows are float64.
`sample_points` needs h alone: with the tricubic interpolant it skips the
rate and gradient sums (`tricubic_h`, half the work), the same float32
operations in the same order as `packed_sample`'s h, so the same value.
"""

from __future__ import annotations

import warp as wp

from services.poisson.query_kernels import (
    DH_DT,
    GRAD_X,
    INTERP_TRICUBIC,
    H,
    box_cell,
    cell_fractions,
    cubic_weights,
    grid_coordinates,
    in_box,
    node5,
    packed_sample,
    stencil_index,
)

INERT_ROW = wp.constant(wp.float64(1.0e-9))  # |s| (field units / rad) at or below which a row is inert


@wp.func
def tricubic_h(table: wp.array3d(dtype=node5), cell: wp.vec3i, f: wp.vec3) -> wp.float32:
    """h of `query_kernels.packed_tricubic` alone (its value sums, in its order)."""
    nx, ny, nz = table.shape[0], table.shape[1], table.shape[2]
    wx, wy, wz = (
        cubic_weights(f[0], cell[0], nx),
        cubic_weights(f[1], cell[1], ny),
        cubic_weights(f[2], cell[2], nz),
    )
    value = wp.float32(0.0)
    for a in range(4):
        i = stencil_index(cell[0], a, nx)
        for b in range(4):
            j = stencil_index(cell[1], b, ny)
            wab = wx[a] * wy[b]
            ch = wp.float32(0.0)
            for c in range(4):
                ch += wz[c] * table[i, j, stencil_index(cell[2], c, nz)][H]
            value += wab * ch
    return value


@wp.func
def sample_h(
    table: wp.array3d(dtype=node5), origin: wp.vec3d, spacing: wp.float64, interpolant: int, p: wp.vec3d
) -> wp.float32:
    """h of `query_kernels.packed_sample` at p (0 outside the level's box), without the rest."""
    value = wp.float32(0.0)
    if interpolant == INTERP_TRICUBIC:
        u = grid_coordinates(p, origin, spacing)
        nx, ny, nz = table.shape[0], table.shape[1], table.shape[2]
        if in_box(u, nx, ny, nz):
            cell = box_cell(u, nx, ny, nz)
            value = tricubic_h(table, cell, cell_fractions(u, cell))
    else:
        value = packed_sample(table, origin, spacing, interpolant, p)[H]
    return value


@wp.struct
class RowParams:
    """The scalars of the rows that change with the config only (`discrete_barrier_rows` documents each).

    The margins, which change as the field ages, are read from a small array
    instead (`MARGIN_*`), so a new field age rewrites two floats, not the launch.
    """

    alpha: wp.float64  # 1/s
    inv_dt: wp.float64  # 1/s
    retreat: wp.float64  # rad/s
    brake_share: wp.float64
    stale_rate: wp.float64  # d(stale margin)/dt: the stale margin's growth, field units / s


# the entries of the kernels' `margins` array (float64, field units)
MARGIN_STALE = wp.constant(0)  # stale margin, subtracted from the composed h (sample_points)
MARGIN_ROWS = wp.constant(1)  # stale + clearance margin of the rows (barrier_rows)


@wp.func
def row_rhs(
    hg: wp.float64,
    drift: wp.float64,
    along: wp.float64,
    s_norm: wp.float64,
    capacity: wp.float64,
    margin: wp.float64,
    params: RowParams,
) -> wp.float64:
    """The right-hand side of one row (the numpy twin: `discrete_barrier_rows`).

    Args:
        hg: h + Delta_l at y (field units).
        drift: (h_l(y_p) - h_l(y)) / dt + dh_l/dt(y_p) - s . qd_prev (field units / s).
        along: s . qd_prev (field units / s).
        s_norm: |s| (field units / rad).
        capacity: sum_k |s_k| qdd_max_k (field units / s^2).
        margin: stale + clearance margin m (field units).
        params: the rows' scalars. The stale margin grows at params.stale_rate as
            the field ages, so the row for h - m >= 0 has -stale_rate in its drift.
    """
    zero = wp.float64(0.0)
    share = params.brake_share * capacity
    brake = zero
    if share > zero:
        approach = wp.max(-along, zero)
        brake = approach * approach / (wp.float64(2.0) * share)
    full = params.alpha * (hg - margin - brake) + drift - params.stale_rate
    plain = params.alpha * hg + drift
    rhs = wp.max(full, wp.min(plain, -params.retreat * s_norm))
    rhs = wp.max(rhs, -along - share / params.inv_dt)
    if s_norm <= INERT_ROW:
        rhs = wp.max(rhs, zero)
    return rhs


@wp.func
def write_row(
    row: int,
    node: node5,
    p: wp.vec3d,
    n_moving: int,
    v0: wp.array(dtype=wp.vec3d),
    w: wp.array(dtype=wp.vec3d),
    qd_prev: wp.array(dtype=wp.float64),
    qdd_max: wp.array(dtype=wp.float64),
    hg: wp.float64,
    h_here: wp.float64,
    margin: wp.float64,
    params: RowParams,
    out_G: wp.array2d(dtype=wp.float64),
    out_rhs: wp.array(dtype=wp.float64),
):
    """Row `row` of G (7 joint columns, zero past n_moving or when inert, and a zero slack column) and rhs.

    Args:
        row: the row index, l M + r.
        node: [h, dh/dt, grad h] of level l at the predicted point y_p (float32).
        p: the point y in world (m).
        n_moving: the joints 1..n_moving move the point.
        v0, w: (7,) vec3d, read: the spatial Jacobian's columns (world).
        qd_prev: (7,) float64, read: the previous command (rad/s).
        qdd_max: (7,) float64, read: the joint acceleration limits (rad/s^2).
        hg: h + Delta_l at y; h_here: h_l(y) (field units).
        margin: stale + clearance margin (field units).
        params: the rows' scalars.
        out_G: (L M, 8) float64, row `row` written; out_rhs: (L M,) float64, element `row` written:
            NaN when the row has a non-finite entry (so a finite rhs vector means finite rows).
    """
    g = wp.vec3d(wp.float64(node[GRAD_X]), wp.float64(node[GRAD_X + 1]), wp.float64(node[GRAD_X + 2]))
    pg = wp.cross(p, g)
    along = wp.float64(0.0)
    norm2 = wp.float64(0.0)
    capacity = wp.float64(0.0)
    for k in range(7):  # a static loop: unrolled, twice as fast as range(n_moving) on the CPU
        value = wp.float64(0.0)
        if k < n_moving:
            value = wp.dot(g, v0[k]) + wp.dot(pg, w[k])
        out_G[row, k] = -value
        along += value * qd_prev[k]
        norm2 += value * value
        capacity += wp.abs(value) * qdd_max[k]
    out_G[row, 7] = wp.float64(0.0)
    s_norm = wp.sqrt(norm2)
    if s_norm <= INERT_ROW:
        for k in range(7):
            out_G[row, k] = wp.float64(0.0)
    drift = (wp.float64(node[H]) - h_here) * params.inv_dt + wp.float64(node[DH_DT]) - along
    rhs = row_rhs(hg, drift, along, s_norm, capacity, margin, params)
    # a non-finite G entry or field value where the command leads: a NaN rhs marks the row (the host
    # checks the rhs alone); wp.max could otherwise hide a NaN drift behind a finite bound
    if not (wp.isfinite(norm2) and wp.isfinite(node[H]) and wp.isfinite(node[DH_DT]) and wp.isfinite(rhs)):
        rhs = wp.float64(wp.nan)
    out_rhs[row] = rhs


@wp.kernel
def sample_points(
    table_c: wp.array3d(dtype=node5),
    origin_c: wp.vec3d,
    spacing_c: wp.float64,
    table_f: wp.array3d(dtype=node5),
    origin_f: wp.vec3d,
    spacing_f: wp.float64,
    interpolant: int,
    local: wp.array(dtype=wp.vec3d),
    joint: wp.array(dtype=wp.int32),
    poses: wp.array(dtype=wp.mat44d),
    margins: wp.array(dtype=wp.float64),
    out_points: wp.array(dtype=wp.vec3d),
    out_level_h: wp.array2d(dtype=wp.float64),
    out_h: wp.array(dtype=wp.float64),
):
    """One thread per sample point n: its world position, each level's h there and the composed h.

    Args:
        table_c, origin_c, spacing_c: the packed coarse level (`queries.PackedLevel`), read.
        table_f, origin_f, spacing_f: the packed fine level, read when L = out_level_h.shape[0] = 2.
        interpolant: the levels' interpolant (`query_kernels.INTERP_*`).
        local: (N,) vec3d, read: the point in the frame of its carrying joint (m).
        joint: (N,) int32, read: that joint, 0 (the base) .. 7.
        poses: (8,) mat44d, read: world pose of each joint frame (index 0: the base).
        margins: (2,) float64, read: margins[MARGIN_STALE] is subtracted from the composed h.
        out_points: (N,) vec3d world points (m), written.
        out_level_h: (L, N) float64 h_l at the points, written.
        out_h: (N,) float64 max_l h_l - stale_margin, written.
    """
    t = wp.tid()
    pose = poses[joint[t]]
    q = local[t]
    p = wp.vec3d(
        pose[0, 0] * q[0] + pose[0, 1] * q[1] + pose[0, 2] * q[2] + pose[0, 3],
        pose[1, 0] * q[0] + pose[1, 1] * q[1] + pose[1, 2] * q[2] + pose[1, 3],
        pose[2, 0] * q[0] + pose[2, 1] * q[1] + pose[2, 2] * q[2] + pose[2, 3],
    )
    out_points[t] = p
    a = wp.float64(sample_h(table_c, origin_c, spacing_c, interpolant, p))
    out_level_h[0, t] = a
    composed = a
    if out_level_h.shape[0] == 2:
        b = wp.float64(sample_h(table_f, origin_f, spacing_f, interpolant, p))
        out_level_h[1, t] = b
        composed = wp.max(a, b)
    out_h[t] = composed - margins[MARGIN_STALE]


@wp.kernel
def barrier_rows(
    table_c: wp.array3d(dtype=node5),
    origin_c: wp.vec3d,
    spacing_c: wp.float64,
    table_f: wp.array3d(dtype=node5),
    origin_f: wp.vec3d,
    spacing_f: wp.float64,
    interpolant: int,
    points: wp.array(dtype=wp.vec3d),
    level_h: wp.array2d(dtype=wp.float64),
    joint: wp.array(dtype=wp.int32),
    row_points: wp.array(dtype=wp.int32),
    v0: wp.array(dtype=wp.vec3d),
    w: wp.array(dtype=wp.vec3d),
    qd_prev: wp.array(dtype=wp.float64),
    qdd_max: wp.array(dtype=wp.float64),
    dt: wp.float64,
    params: RowParams,
    margins: wp.array(dtype=wp.float64),
    out_G: wp.array2d(dtype=wp.float64),
    out_rhs: wp.array(dtype=wp.float64),
):
    """One thread per row point r: its rows in every level, linearised about the previous command.

    Args:
        table_c, origin_c, spacing_c, table_f, origin_f, spacing_f, interpolant: as `sample_points`.
        points: (N,) vec3d, read: the sample points in world (`sample_points`).
        level_h: (L, N) float64, read: h_l at them (`sample_points`).
        joint: (N,) int32, read: each point's carrying joint.
        row_points: (M,) int32, read: the point n of row point r (those not on the base).
        v0, w: (7,) vec3d, read: spatial Jacobian columns in world (module docstring).
        qd_prev: (7,) float64, read: the previous command (rad/s).
        qdd_max: (7,) float64, read: the joint acceleration limits (rad/s^2).
        dt: control period (s), > 0.
        params: the rows' scalars.
        margins: (2,) float64, read: margins[MARGIN_ROWS], the rows' stale + clearance margin.
        out_G: (L M, 8) float64, written; out_rhs: (L M,) float64, written.
    """
    r = wp.tid()
    n = row_points[r]
    m = row_points.shape[0]
    j = joint[n]
    p = points[n]
    velocity = wp.vec3d(wp.float64(0.0), wp.float64(0.0), wp.float64(0.0))
    for k in range(7):
        if k < j:
            velocity += (v0[k] + wp.cross(w[k], p)) * qd_prev[k]
    predicted = p + velocity * dt
    h_c = level_h[0, n]
    composed = h_c
    two = level_h.shape[0] == 2
    if two:
        composed = wp.max(h_c, level_h[1, n])
    margin = margins[MARGIN_ROWS]
    ahead = packed_sample(table_c, origin_c, spacing_c, interpolant, predicted)
    hg = composed + (composed - h_c)
    write_row(r, ahead, p, j, v0, w, qd_prev, qdd_max, hg, h_c, margin, params, out_G, out_rhs)
    if two:
        h_f = level_h[1, n]
        ahead = packed_sample(table_f, origin_f, spacing_f, interpolant, predicted)
        hg = composed + (composed - h_f)
        write_row(m + r, ahead, p, j, v0, w, qd_prev, qdd_max, hg, h_f, margin, params, out_G, out_rhs)
