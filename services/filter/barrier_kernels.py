"""Warp kernel of the field barrier's rows: sample points to world, both field levels, CBF rows, in one pass.

The maths is that of `PointBarrier.update` fed by `SurfaceSampleSet.motion`
and `services.poisson.queries.sample_dual` (the numpy reference, tested
against this kernel): for level l and point n, with h = max(h_c, h_f) - m
(m the staleness margin) and Delta_l = max(h_c, h_f) - h_l,

    G[l N + n] = -[grad h_l^T J_n, 0],   rhs[l N + n] = alpha (h + Delta_l) + dh_l/dt,

and grad h_l^T J_n = sum over the joints k moving the point of
grad . v0_k + (p x grad) . w_k (see services.filter.point_jacobians).
Field values are sampled in float32 (the field's precision), rows are float64.
"""

from __future__ import annotations

import warp as wp

from services.poisson.query_kernels import DH_DT, GRAD_X, H, node5, packed_trilinear


@wp.func
def write_row(
    row: int,
    node: node5,
    p: wp.vec3d,
    n_moving: int,
    v0: wp.array(dtype=wp.vec3d),
    w: wp.array(dtype=wp.vec3d),
    rhs_value: wp.float64,
    out_G: wp.array2d(dtype=wp.float64),
    out_rhs: wp.array(dtype=wp.float64),
):
    """Row `row` of G (7 joint columns, zero past n_moving, and a zero slack column) and rhs.

    Args:
        row: the row index, l N + n.
        node: [h, dh/dt, grad h] of level l at the point (float32); grad h is used.
        p: the point in world (m).
        n_moving: the joints 1..n_moving move the point (0 for the base).
        v0, w: (7,) vec3d, read: the spatial Jacobian's columns (world).
        rhs_value: the row's right-hand side.
        out_G: (L N, 8) float64, row `row` written; out_rhs: (L N,) float64, element `row` written.
    """
    g = wp.vec3d(wp.float64(node[GRAD_X]), wp.float64(node[GRAD_X + 1]), wp.float64(node[GRAD_X + 2]))
    pg = wp.cross(p, g)
    for k in range(7):  # a static loop: unrolled, twice as fast as range(n_moving) on the CPU
        value = wp.float64(0.0)
        if k < n_moving:
            value = -(wp.dot(g, v0[k]) + wp.dot(pg, w[k]))
        out_G[row, k] = value
    out_G[row, 7] = wp.float64(0.0)
    out_rhs[row] = rhs_value


@wp.kernel
def barrier_rows(
    table_c: wp.array3d(dtype=node5),
    origin_c: wp.vec3,
    spacing_c: float,
    table_f: wp.array3d(dtype=node5),
    origin_f: wp.vec3,
    spacing_f: float,
    local: wp.array(dtype=wp.vec3d),
    joint: wp.array(dtype=wp.int32),
    poses: wp.array(dtype=wp.mat44d),
    v0: wp.array(dtype=wp.vec3d),
    w: wp.array(dtype=wp.vec3d),
    alpha: wp.float64,
    margin: wp.float64,
    n_levels: int,
    out_points: wp.array(dtype=wp.vec3d),
    out_h: wp.array(dtype=wp.float64),
    out_G: wp.array2d(dtype=wp.float64),
    out_rhs: wp.array(dtype=wp.float64),
):
    """One thread per sample point n: its world position, h and the rows of every level.

    Args:
        table_c, origin_c, spacing_c: the packed coarse level (`queries.PackedLevel`), read.
        table_f, origin_f, spacing_f: the packed fine level, read when n_levels = 2.
        local: (N,) vec3d, read: the point in the frame of its carrying joint (m).
        joint: (N,) int32, read: that joint, 0 (the base) .. 7.
        poses: (8,) mat44d, read: world pose of each joint frame (index 0: the base).
        v0, w: (7,) vec3d, read: spatial Jacobian columns in world (module docstring).
        alpha: class-K gain (1/s); margin: staleness margin subtracted from h (field units).
        n_levels: 1 or 2.
        out_points: (N,) vec3d world points (m), written.
        out_h: (N,) float64 composed h - margin, written.
        out_G: (n_levels N, 8) float64, written; out_rhs: (n_levels N,) float64, written.
    """
    t = wp.tid()
    n = local.shape[0]
    j = joint[t]
    pose = poses[j]
    q = local[t]
    p = wp.vec3d(
        pose[0, 0] * q[0] + pose[0, 1] * q[1] + pose[0, 2] * q[2] + pose[0, 3],
        pose[1, 0] * q[0] + pose[1, 1] * q[1] + pose[1, 2] * q[2] + pose[1, 3],
        pose[2, 0] * q[0] + pose[2, 1] * q[1] + pose[2, 2] * q[2] + pose[2, 3],
    )
    out_points[t] = p
    pf = wp.vec3(wp.float32(p[0]), wp.float32(p[1]), wp.float32(p[2]))
    a = packed_trilinear(table_c, origin_c, spacing_c, pf)
    if n_levels == 1:
        h = wp.float64(a[H]) - margin
        out_h[t] = h
        write_row(t, a, p, j, v0, w, alpha * h + wp.float64(a[DH_DT]), out_G, out_rhs)
        return
    b = packed_trilinear(table_f, origin_f, spacing_f, pf)
    composed = wp.max(a[H], b[H])
    h = wp.float64(composed) - margin
    out_h[t] = h
    rhs_c = alpha * (h + wp.float64(composed - a[H])) + wp.float64(a[DH_DT])
    rhs_f = alpha * (h + wp.float64(composed - b[H])) + wp.float64(b[DH_DT])
    write_row(t, a, p, j, v0, w, rhs_c, out_G, out_rhs)
    write_row(n + t, b, p, j, v0, w, rhs_f, out_G, out_rhs)
