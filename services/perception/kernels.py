"""Warp kernels of the occupancy update (module-level @wp.func / @wp.kernel only).

The same maths as the numpy reference (services/perception/projection.py,
self_filter.py, backends/numpy_backend.py), in float32:

- The grid is flat, C-ordered: cell (i, j, k) of shape (nx, ny, nz) is index
  (i * ny + j) * nz + k, centred at min_corner + res * ((i, j, k) + 0.5).
- `rot`, `trans` map a point between world and a sensor frame (x' = rot x + trans);
  which way is stated per kernel.
- `stats` is a (N_STATS,) int32 array of counters (atomic adds), indexed by the
  STAT_* constants; every return of a frame lands in exactly one of the first
  seven.
- A frame is integrated by three launches: the exclusion splat (per sample),
  the hits (per pixel or beam: `hit` flags), then the update (per cell: the hit
  increment where flagged, else the miss increment where the sensor sees through).
"""

from __future__ import annotations

import warp as wp

STAT_INVALID = wp.constant(0)
STAT_NO_RETURN = wp.constant(1)
STAT_BEYOND = wp.constant(2)
STAT_SELF = wp.constant(3)
STAT_OUTSIDE = wp.constant(4)
STAT_TARGET = wp.constant(5)
STAT_KEPT = wp.constant(6)
STAT_HIT_VOXELS = wp.constant(7)
STAT_CLEARED = wp.constant(8)
N_STATS = 9

HALF_PI = wp.constant(1.5707963267948966)
TWO_PI = wp.constant(6.283185307179586)
# Projected coordinates beyond this (pixels or beams) are outside any sensor.
FAR_INDEX = wp.constant(1.0e6)


@wp.func
def return_kind(value: float, max_range: float) -> int:
    """STAT_INVALID / STAT_NO_RETURN / STAT_BEYOND of a depth or range value, -1 when it is a valid return."""
    if not wp.isfinite(value) or value < 0.0:
        return STAT_INVALID
    if value == 0.0:
        return STAT_NO_RETURN
    if value > max_range:
        return STAT_BEYOND
    return -1


@wp.func
def cell_of(p: wp.vec3, min_corner: wp.vec3, res: float, nx: int, ny: int, nz: int) -> int:
    """Flat index of the cell holding world point p (m), -1 outside the grid."""
    g = (p - min_corner) / res
    if g[0] < 0.0 or g[1] < 0.0 or g[2] < 0.0:
        return -1
    if g[0] >= float(nx) or g[1] >= float(ny) or g[2] >= float(nz):
        return -1
    return (int(wp.floor(g[0])) * ny + int(wp.floor(g[1]))) * nz + int(wp.floor(g[2]))


@wp.func
def cell_centre(index: int, ny: int, nz: int, min_corner: wp.vec3, res: float) -> wp.vec3:
    """World centre (m) of the cell with flat index `index`."""
    i = index // (ny * nz)
    j = (index // nz) % ny
    k = index % nz
    return min_corner + res * wp.vec3(float(i) + 0.5, float(j) + 0.5, float(k) + 0.5)


@wp.func
def footprint_lo(centre: float, half: float) -> float:
    """First index of the footprint span: min(ceil(c - h), round(c))."""
    return wp.min(wp.ceil(centre - half), wp.floor(centre + 0.5))


@wp.func
def footprint_hi(centre: float, half: float) -> float:
    """Last index of the footprint span: max(floor(c + h), round(c))."""
    return wp.max(wp.floor(centre + half), wp.floor(centre + 0.5))


@wp.func
def camera_sees_through(
    p: wp.vec3,
    depth: wp.array2d(dtype=wp.float32),
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    margin: float,
    radius: float,
    max_px: int,
) -> bool:
    """Every pixel of p's footprint (radius m) reports a depth > p.z + margin.

    Args:
        p: point in the optical frame (m).
        depth: (H, W) float32 clearing depth (0 where invalid), read.
        fx, fy, cx, cy: intrinsics (pixels).
        margin: epsilon_c (m). radius: footprint radius (m). max_px: footprint cap per axis.
    """
    z = p[2]
    if z <= 1.0e-6:
        return False
    u = fx * p[0] / z + cx
    v = fy * p[1] / z + cy
    if wp.abs(u) > FAR_INDEX or wp.abs(v) > FAR_INDEX:
        return False
    c0 = footprint_lo(u, radius * fx / z)
    c1 = footprint_hi(u, radius * fx / z)
    r0 = footprint_lo(v, radius * fy / z)
    r1 = footprint_hi(v, radius * fy / z)
    if c0 < 0.0 or r0 < 0.0 or c1 > float(depth.shape[1] - 1) or r1 > float(depth.shape[0] - 1):
        return False
    if c1 - c0 >= float(max_px) or r1 - r0 >= float(max_px):
        return False
    limit = z + margin
    for r in range(int(r0), int(r1) + 1):
        for c in range(int(c0), int(c1) + 1):
            if depth[r, c] <= limit:
                return False
    return True


@wp.func
def wrap_index(k: int, n: int) -> int:
    """k modulo n in [0, n)."""
    return ((k % n) + n) % n


@wp.func
def lidar_sees_through(
    p: wp.vec3,
    ranges: wp.array2d(dtype=wp.float32),
    n_az: int,
    el0: float,
    d_el: float,
    d_az: float,
    margin: float,
    radius: float,
    max_px: int,
) -> bool:
    """Every beam of p's footprint cone (radius m) reports a range > |p| + margin.

    Args:
        p: point in the sensor frame (m).
        ranges: (n_el, n_az + pad) float32 clearing ranges (0 where invalid), read;
            columns n_az.. repeat the first `pad` azimuths, pad = min(max_px, n_az).
        n_az: azimuths of the sweep. el0, d_el, d_az: layout (rad).
        margin: epsilon_c (m). radius: footprint radius (m). max_px: footprint cap per axis.
    """
    rng = wp.length(p)
    if rng <= radius:
        return False
    el = wp.asin(wp.clamp(p[2] / rng, -1.0, 1.0))
    half = wp.asin(radius / rng)
    i0 = wp.max(wp.ceil((el - half - el0) / d_el), 0.0)
    i1 = wp.min(wp.floor((el + half - el0) / d_el), float(ranges.shape[0] - 1))
    if i0 > i1 or i1 - i0 >= float(max_px):
        return False
    az = wp.atan2(p[1], p[0])
    if az < 0.0:
        az = az + TWO_PI
    ratio = wp.sin(half) / wp.max(wp.cos(el), 1.0e-6)
    w = wp.asin(wp.clamp(ratio, 0.0, 1.0))
    k0 = wp.ceil((az - w) / d_az)
    k1 = wp.floor((az + w) / d_az)
    if wp.abs(el) + half >= HALF_PI or k1 - k0 + 1.0 >= float(n_az):
        k0 = 0.0
        k1 = float(n_az - 1)
    if k0 > k1 or k1 - k0 >= float(wp.min(max_px, n_az)):
        return False
    start = wrap_index(int(k0), n_az)
    limit = rng + margin
    for i in range(int(i0), int(i1) + 1):
        for k in range(start, start + int(k1 - k0) + 1):
            if ranges[i, k] <= limit:
                return False
    return True


@wp.kernel
def depth_hits(
    depth: wp.array2d(dtype=wp.float32),
    excluded: wp.array2d(dtype=wp.uint8),
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    max_range: float,
    rot: wp.mat33,
    trans: wp.vec3,
    min_corner: wp.vec3,
    res: float,
    nx: int,
    ny: int,
    nz: int,
    keep_free: wp.array(dtype=wp.uint8),
    hit: wp.array(dtype=wp.uint8),
    stats: wp.array(dtype=wp.int32),
):
    """Classify each pixel and flag the cell of each kept return. Launch dim = (H, W).

    depth: (H, W) float32 raw depth, read. excluded: (H, W) uint8 self-filter mask, read.
    rot, trans: optical frame -> world. keep_free: (V,) uint8, read. hit: (V,) uint8, written (1).
    stats: (N_STATS,) int32, atomic adds.
    """
    r, c = wp.tid()
    d = depth[r, c]
    kind = return_kind(d, max_range)
    if kind >= 0:
        wp.atomic_add(stats, kind, 1)
        return
    if excluded[r, c] != wp.uint8(0):
        wp.atomic_add(stats, STAT_SELF, 1)
        return
    p_cam = wp.vec3((float(c) - cx) * d / fx, (float(r) - cy) * d / fy, d)
    cell = cell_of(rot @ p_cam + trans, min_corner, res, nx, ny, nz)
    if cell < 0:
        wp.atomic_add(stats, STAT_OUTSIDE, 1)
        return
    if keep_free[cell] != wp.uint8(0):
        wp.atomic_add(stats, STAT_TARGET, 1)
        return
    wp.atomic_add(stats, STAT_KEPT, 1)
    hit[cell] = wp.uint8(1)


@wp.kernel
def lidar_hits(
    ranges: wp.array2d(dtype=wp.float32),
    excluded: wp.array2d(dtype=wp.uint8),
    directions: wp.array2d(dtype=wp.vec3),
    max_range: float,
    rot: wp.mat33,
    trans: wp.vec3,
    min_corner: wp.vec3,
    res: float,
    nx: int,
    ny: int,
    nz: int,
    keep_free: wp.array(dtype=wp.uint8),
    hit: wp.array(dtype=wp.uint8),
    stats: wp.array(dtype=wp.int32),
):
    """Classify each beam and flag the cell of each kept return. Launch dim = (n_el, n_az).

    ranges: (n_el, n_az) float32 raw ranges, read. excluded: (n_el, n_az) uint8, read.
    directions: (n_el, n_az) vec3 unit beams (sensor frame), read. rot, trans: sensor -> world.
    keep_free: (V,) uint8, read. hit: (V,) uint8, written (1). stats: (N_STATS,) int32, atomic adds.
    """
    i, k = wp.tid()
    d = ranges[i, k]
    kind = return_kind(d, max_range)
    if kind >= 0:
        wp.atomic_add(stats, kind, 1)
        return
    if excluded[i, k] != wp.uint8(0):
        wp.atomic_add(stats, STAT_SELF, 1)
        return
    cell = cell_of(rot @ (directions[i, k] * d) + trans, min_corner, res, nx, ny, nz)
    if cell < 0:
        wp.atomic_add(stats, STAT_OUTSIDE, 1)
        return
    if keep_free[cell] != wp.uint8(0):
        wp.atomic_add(stats, STAT_TARGET, 1)
        return
    wp.atomic_add(stats, STAT_KEPT, 1)
    hit[cell] = wp.uint8(1)


@wp.func
def apply_hit(log_odds: wp.array(dtype=wp.float32), index: int, delta: float, lo: float, hi: float):
    log_odds[index] = wp.clamp(log_odds[index] + delta, lo, hi)


@wp.kernel
def camera_update(
    log_odds: wp.array(dtype=wp.float32),
    hit: wp.array(dtype=wp.uint8),
    depth: wp.array2d(dtype=wp.float32),
    rot: wp.mat33,
    trans: wp.vec3,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    min_corner: wp.vec3,
    res: float,
    ny: int,
    nz: int,
    margin: float,
    radius: float,
    max_px: int,
    hit_delta: float,
    miss_delta: float,
    lo: float,
    hi: float,
    stats: wp.array(dtype=wp.int32),
):
    """Hit increment on flagged cells (and unflag them), else miss increment where the camera sees through.

    Launch dim = V. log_odds: (V,) float32, read/written. hit: (V,) uint8, read/written (0).
    depth: (H, W) float32 clearing depth, read. rot, trans: world -> optical frame.
    stats: (N_STATS,) int32, atomic adds.
    """
    index = wp.tid()
    if hit[index] != wp.uint8(0):
        apply_hit(log_odds, index, hit_delta, lo, hi)
        hit[index] = wp.uint8(0)
        wp.atomic_add(stats, STAT_HIT_VOXELS, 1)
        return
    p = rot @ cell_centre(index, ny, nz, min_corner, res) + trans
    if camera_sees_through(p, depth, fx, fy, cx, cy, margin, radius, max_px):
        apply_hit(log_odds, index, miss_delta, lo, hi)
        wp.atomic_add(stats, STAT_CLEARED, 1)


@wp.kernel
def lidar_update(
    log_odds: wp.array(dtype=wp.float32),
    hit: wp.array(dtype=wp.uint8),
    ranges: wp.array2d(dtype=wp.float32),
    n_az: int,
    el0: float,
    d_el: float,
    d_az: float,
    rot: wp.mat33,
    trans: wp.vec3,
    min_corner: wp.vec3,
    res: float,
    ny: int,
    nz: int,
    margin: float,
    radius: float,
    max_px: int,
    hit_delta: float,
    miss_delta: float,
    lo: float,
    hi: float,
    stats: wp.array(dtype=wp.int32),
):
    """As camera_update, for a LiDAR. Launch dim = V.

    ranges: (n_el, n_az + pad) float32 clearing ranges with wrapped columns, read.
    rot, trans: world -> sensor frame.
    """
    index = wp.tid()
    if hit[index] != wp.uint8(0):
        apply_hit(log_odds, index, hit_delta, lo, hi)
        hit[index] = wp.uint8(0)
        wp.atomic_add(stats, STAT_HIT_VOXELS, 1)
        return
    p = rot @ cell_centre(index, ny, nz, min_corner, res) + trans
    if lidar_sees_through(p, ranges, n_az, el0, d_el, d_az, margin, radius, max_px):
        apply_hit(log_odds, index, miss_delta, lo, hi)
        wp.atomic_add(stats, STAT_CLEARED, 1)


@wp.func
def axis_half_extent(a: float, along: float, across: float) -> float:
    """Half extent of an ellipsoid (semi-axes along / across its axis) on a unit axis; a = axis component."""
    return wp.sqrt(along * along * a * a + across * across * (1.0 - a * a))


@wp.func
def span_of(lo: float, hi: float, z_near: float, z_far: float, f: float, c: float) -> wp.vec2:
    """Pixel span (min, max) of the coordinate interval [lo, hi] over depths [z_near, z_far]."""
    a = lo / z_near
    b = lo / z_far
    e = hi / z_near
    g = hi / z_far
    return wp.vec2(f * wp.min(wp.min(a, b), wp.min(e, g)) + c, f * wp.max(wp.max(a, b), wp.max(e, g)) + c)


@wp.kernel
def camera_exclusion(
    samples: wp.array(dtype=wp.vec3),
    rot: wp.mat33,
    trans: wp.vec3,
    depth: wp.array2d(dtype=wp.float32),
    max_range: float,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    radius: float,
    range_axis: float,
    excluded: wp.array2d(dtype=wp.uint8),
):
    """Mark the valid returns inside each sample's ellipsoid (semi-axes: radius across, range_axis along).

    Launch dim = N samples. samples: (N,) vec3 world, read. rot, trans: world -> optical frame.
    depth: (H, W) float32 raw depth, read. excluded: (H, W) uint8, written (1).
    """
    s = rot @ samples[wp.tid()] + trans
    if s[2] <= 1.0e-6:
        return
    axis = wp.normalize(s)
    hx = axis_half_extent(axis[0], range_axis, radius)
    hy = axis_half_extent(axis[1], range_axis, radius)
    hz = axis_half_extent(axis[2], range_axis, radius)
    z_near = wp.max(s[2] - hz, 1.0e-3)
    z_far = s[2] + hz
    us = span_of(s[0] - hx, s[0] + hx, z_near, z_far, fx, cx)
    vs = span_of(s[1] - hy, s[1] + hy, z_near, z_far, fy, cy)
    h = depth.shape[0]
    w = depth.shape[1]
    c0 = int(wp.clamp(wp.floor(us[0]), 0.0, float(w)))
    c1 = int(wp.clamp(wp.ceil(us[1]), -1.0, float(w - 1)))
    r0 = int(wp.clamp(wp.floor(vs[0]), 0.0, float(h)))
    r1 = int(wp.clamp(wp.ceil(vs[1]), -1.0, float(h - 1)))
    inv_across = 1.0 / (radius * radius)
    inv_along = 1.0 / (range_axis * range_axis)
    for r in range(r0, r1 + 1):
        for c in range(c0, c1 + 1):
            d = depth[r, c]
            if return_kind(d, max_range) < 0:
                q = wp.vec3((float(c) - cx) * d / fx, (float(r) - cy) * d / fy, d)
                D = q - s
                along = wp.dot(D, axis)
                across2 = wp.max(wp.dot(D, D) - along * along, 0.0)
                if across2 * inv_across + along * along * inv_along <= 1.0:
                    excluded[r, c] = wp.uint8(1)


@wp.kernel
def lidar_exclusion(
    samples: wp.array(dtype=wp.vec3),
    rot: wp.mat33,
    trans: wp.vec3,
    ranges: wp.array2d(dtype=wp.float32),
    directions: wp.array2d(dtype=wp.vec3),
    max_range: float,
    el0: float,
    d_el: float,
    d_az: float,
    radius: float,
    excluded: wp.array2d(dtype=wp.uint8),
):
    """Mark the valid returns in each sample's occlusion shadow (a sample within radius shadows all).

    Launch dim = N samples. samples: (N,) vec3 world, read. rot, trans: world -> sensor frame.
    ranges: (n_el, n_az) float32 raw ranges, read. directions: (n_el, n_az) vec3, read.
    excluded: (n_el, n_az) uint8, written (1).
    """
    s = rot @ samples[wp.tid()] + trans
    n_el = ranges.shape[0]
    n_az = ranges.shape[1]
    dist = wp.length(s)
    i0 = 0.0
    i1 = float(n_el - 1)
    k0 = 0.0
    k1 = float(n_az - 1)
    cos_half = -2.0
    nearest = 0.0
    if dist > radius:
        axis = s / dist
        el = wp.asin(wp.clamp(axis[2], -1.0, 1.0))
        az = wp.atan2(s[1], s[0])
        if az < 0.0:
            az = az + TWO_PI
        half = wp.asin(radius / dist)
        cos_half = wp.cos(half)
        nearest = dist - radius
        i0 = wp.max(wp.ceil((el - half - el0) / d_el), 0.0)
        i1 = wp.min(wp.floor((el + half - el0) / d_el), float(n_el - 1))
        w = wp.asin(wp.clamp(wp.sin(half) / wp.max(wp.cos(el), 1.0e-6), 0.0, 1.0))
        k0 = wp.ceil((az - w) / d_az)
        k1 = wp.floor((az + w) / d_az)
        if wp.abs(el) + half >= HALF_PI or k1 - k0 + 1.0 >= float(n_az):
            k0 = 0.0
            k1 = float(n_az - 1)
    axis = wp.vec3(0.0)
    if dist > radius:
        axis = s / dist
    for i in range(int(i0), int(i1) + 1):
        for kk in range(int(k0), int(k1) + 1):
            k = wrap_index(kk, n_az)
            d = ranges[i, k]
            shadowed = d >= nearest and wp.dot(directions[i, k], axis) >= cos_half
            if shadowed and return_kind(d, max_range) < 0:
                excluded[i, k] = wp.uint8(1)
