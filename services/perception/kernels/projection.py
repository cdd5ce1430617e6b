"""Sensor models on a Warp device and the forward-projection test (services/perception/projection.py).

`sensor_point` and `sees_through` have one overload per sensor struct
(`Pinhole`, `Lidar`), so a kernel generic in its sensor calls them once.
"""

from __future__ import annotations

import warp as wp

HALF_PI = wp.constant(1.5707963267948966)
TWO_PI = wp.constant(6.283185307179586)
SMALL_ASIN = wp.constant(0.05)
ASIN_C3 = wp.constant(1.0 / 6.0)
ASIN_C5 = wp.constant(3.0 / 40.0)
# Projected coordinates beyond this (pixels or beams) are outside any sensor.
FAR_INDEX = wp.constant(1.0e6)


@wp.struct
class Rigid:
    """A rigid map between two frames: x' = rot x + trans."""

    rot: wp.mat33
    trans: wp.vec3


@wp.struct
class Pinhole:
    """Intrinsics (pixels): pixel (r, c) at depth d is d ((c - cx) / fx, (r - cy) / fy, 1)."""

    fx: float
    fy: float
    cx: float
    cy: float


@wp.struct
class Lidar:
    """A spinning LiDAR's beam grid: elevation el0 + i d_el, azimuth k d_az (rad).

    directions: (n_el, n_az) vec3 unit beams in the sensor frame, read.
    centre_range: below this range (m) a footprint cone's half angle exceeds 0.52 beam steps
        (both ways), so the cone holds the beam nearest its axis; 0 when unknown.
    """

    n_el: int
    n_az: int
    el0: float
    d_el: float
    d_az: float
    directions: wp.array2d(dtype=wp.vec3)
    centre_range: float


@wp.struct
class SeeThrough:
    """The see-through test: margin epsilon_c (m), footprint radius (m), footprint cap per axis."""

    margin: float
    radius: float
    max_px: int


@wp.func
def apply_rigid(T: Rigid, p: wp.vec3) -> wp.vec3:
    return T.rot @ p + T.trans


@wp.func
def sensor_point(sensor: Pinhole, r: int, c: int, d: float) -> wp.vec3:
    """The optical-frame point (m) of pixel (r, c) at depth d (m)."""
    return wp.vec3((float(c) - sensor.cx) * d / sensor.fx, (float(r) - sensor.cy) * d / sensor.fy, d)


@wp.func
def sensor_point(sensor: Lidar, r: int, c: int, d: float) -> wp.vec3:  # noqa: F811 (an overload)
    """The sensor-frame point (m) of beam (r, c) at range d (m)."""
    return sensor.directions[r, c] * d


@wp.func
def footprint_lo(centre: float, half: float) -> float:
    """First index of the footprint span: min(ceil(c - h), round(c))."""
    return wp.min(wp.ceil(centre - half), wp.floor(centre + 0.5))


@wp.func
def footprint_hi(centre: float, half: float) -> float:
    """Last index of the footprint span: max(floor(c + h), round(c))."""
    return wp.max(wp.floor(centre + half), wp.floor(centre + 0.5))


@wp.func
def wrap_index(k: int, n: int) -> int:
    """k modulo n in [0, n) (without an integer division for k in [-n, 2n), as a footprint's are)."""
    if k >= 0 and k < n:
        return k
    if k < 0 and k >= -n:
        return k + n
    if k >= n and k < 2 * n:
        return k - n
    return ((k % n) + n) % n


@wp.func
def asin_small(x: float) -> float:
    """asin(x), x in [-1, 1], by its series to x^5 where |x| < SMALL_ASIN (relative error < 1e-9;
    a footprint's half angles mostly are): projection.asin_small."""
    if wp.abs(x) < SMALL_ASIN:
        x2 = x * x
        return x + x * x2 * (ASIN_C3 + x2 * ASIN_C5)
    return wp.asin(x)


@wp.func
def elevation(p: wp.vec3, rng: float) -> float:
    """Elevation (rad) of sensor-frame point p at range rng = |p| > 0."""
    return wp.asin(wp.clamp(p[2] / rng, -1.0, 1.0))


@wp.func
def azimuth(p: wp.vec3) -> float:
    """Azimuth (rad) of sensor-frame point p, in [0, 2 pi)."""
    az = wp.atan2(p[1], p[0])
    if az < 0.0:
        az = az + TWO_PI
    return az


@wp.func
def elevation_span(el: float, half: float, lidar: Lidar) -> tuple[float, float]:
    """(i0, i1): elevation indices of a cone (half angle `half`) about elevation el, clipped to the beams."""
    i0 = wp.max(wp.ceil((el - half - lidar.el0) / lidar.d_el), 0.0)
    i1 = wp.min(wp.floor((el + half - lidar.el0) / lidar.d_el), float(lidar.n_el - 1))
    return i0, i1


@wp.func
def azimuth_span(el: float, az: float, half: float, lidar: Lidar) -> tuple[float, float]:
    """(k0, k1): azimuth indices of the cone, not wrapped; all of them when it holds a pole or the sweep."""
    return azimuth_span_of(el, az, half, wp.sin(half) / wp.max(wp.cos(el), 1.0e-6), lidar)


@wp.func
def azimuth_span_of(el: float, az: float, half: float, ratio: float, lidar: Lidar) -> tuple[float, float]:
    """`azimuth_span` given ratio = sin(half) / cos(el) (so that a point's span needs no sin or cos)."""
    w = asin_small(wp.clamp(ratio, 0.0, 1.0))
    k0 = wp.ceil((az - w) / lidar.d_az)
    k1 = wp.floor((az + w) / lidar.d_az)
    if wp.abs(el) + half >= HALF_PI or k1 - k0 + 1.0 >= float(lidar.n_az):
        k0 = 0.0
        k1 = float(lidar.n_az - 1)
    return k0, k1


@wp.func
def all_beyond(image: wp.array2d(dtype=wp.float32), r0: int, r1: int, c0: int, c1: int, limit: float) -> bool:
    """Every value of image[r0..r1, c0..c1] (inclusive) is > limit."""
    for r in range(r0, r1 + 1):
        for c in range(c0, c1 + 1):
            if image[r, c] <= limit:
                return False
    return True


@wp.func
def table_beyond(
    table: wp.array3d(dtype=wp.float32), r0: int, r1: int, c0: int, c1: int, limit: float
) -> bool:
    """Every value of image[r0..r1, c0..c1] (inclusive) is > limit, read from its square-minimum table.

    table[a, r, c] = min of image[r .. r + 2^a - 1, c .. c + 2^a - 1] (level 0: the image). The
    rectangle is covered by overlapping squares of the largest level whose side fits its shorter side.
    """
    shortest = wp.min(r1 - r0, c1 - c0) + 1
    a = wp.int32(0)
    while a + 1 < table.shape[0] and (2 << a) <= shortest:
        a = a + 1
    side = 1 << a
    last_r = r1 - side + 1
    last_c = c1 - side + 1
    for q in range((r1 - r0 + side) >> a):
        r = wp.min(r0 + (q << a), last_r)
        for m in range((c1 - c0 + side) >> a):
            if table[a, r, wp.min(c0 + (m << a), last_c)] <= limit:
                return False
    return True


@wp.func
def footprint(
    p: wp.vec3, sensor: Pinhole, test: SeeThrough, rows: int, columns: int
) -> tuple[bool, wp.vec4i, float]:
    """(judged, (r0, r1, c0, c1), limit): p's footprint in an image of rows x columns, and the depth
    every pixel of it must exceed; judged is False when p cannot be seen through whatever the image holds.

    p: point in the optical frame (m).
    """
    z = p[2]
    if z <= 1.0e-6:
        return False, wp.vec4i(0), 0.0
    inv_z = 1.0 / z
    u = sensor.fx * p[0] * inv_z + sensor.cx
    v = sensor.fy * p[1] * inv_z + sensor.cy
    return pixel_footprint(u, v, z, inv_z, sensor, test, rows, columns)


@wp.func
def pixel_footprint(
    u: float, v: float, z: float, inv_z: float, sensor: Pinhole, test: SeeThrough, rows: int, columns: int
) -> tuple[bool, wp.vec4i, float]:
    """`footprint` of the optical-frame point at depth z > 0 (inv_z = 1 / z) projected to pixel (u, v)."""
    span = wp.vec4i(0)
    if wp.abs(u) > FAR_INDEX or wp.abs(v) > FAR_INDEX:
        return False, span, 0.0
    half_u = test.radius * sensor.fx * inv_z
    half_v = test.radius * sensor.fy * inv_z
    c0 = footprint_lo(u, half_u)
    c1 = footprint_hi(u, half_u)
    r0 = footprint_lo(v, half_v)
    r1 = footprint_hi(v, half_v)
    if c0 < 0.0 or r0 < 0.0 or c1 > float(columns - 1) or r1 > float(rows - 1):
        return False, span, 0.0
    if c1 - c0 >= float(test.max_px) or r1 - r0 >= float(test.max_px):
        return False, span, 0.0
    return True, wp.vec4i(int(r0), int(r1), int(c0), int(c1)), z + test.margin


@wp.func
def footprint(  # noqa: F811 (an overload)
    p: wp.vec3, sensor: Lidar, test: SeeThrough, rows: int, columns: int
) -> tuple[bool, wp.vec4i, float]:
    """(judged, (i0, i1, k0, k1), limit): p's footprint cone in the wrapped range image, and the
    range every beam of it must exceed; k0 is wrapped into [0, n_az), k1 = k0 + span.

    p: point in the sensor frame (m). rows, columns: unused (the layout's).
    """
    rng = wp.length(p)
    if rng <= test.radius:
        return False, wp.vec4i(0), 0.0
    return cone_footprint(p, rng, elevation(p, rng), azimuth(p), sensor, test)


@wp.func
def cone_footprint(
    p: wp.vec3, rng: float, el: float, az: float, sensor: Lidar, test: SeeThrough
) -> tuple[bool, wp.vec4i, float]:
    """`footprint` of the point p at range rng > radius, elevation el and azimuth az (rad).

    sin(half) / cos(el) is radius / |p_xy| (projection.cone_ratio), without a sin or cos."""
    span = wp.vec4i(0)
    half = asin_small(test.radius / rng)
    i0, i1 = elevation_span(el, half, sensor)
    if i0 > i1 or i1 - i0 >= float(test.max_px):
        return False, span, 0.0
    ratio = test.radius / wp.max(wp.sqrt(p[0] * p[0] + p[1] * p[1]), 1.0e-6 * rng)
    k0, k1 = azimuth_span_of(el, az, half, ratio, sensor)
    if k0 > k1 or k1 - k0 >= float(wp.min(test.max_px, sensor.n_az)):
        return False, span, 0.0
    start = wrap_index(int(k0), sensor.n_az)
    return True, wp.vec4i(int(i0), int(i1), start, start + int(k1 - k0)), rng + test.margin


@wp.func
def sees_through(
    p: wp.vec3, clearing: wp.array2d(dtype=wp.float32), sensor: Pinhole, test: SeeThrough
) -> bool:
    """Every pixel of p's footprint reports a depth > p.z + margin.

    p: point in the optical frame (m). clearing: (H, W) float32 clearing depth (0 where invalid), read.
    """
    judged, span, limit = footprint(p, sensor, test, clearing.shape[0], clearing.shape[1])
    if not judged:
        return False
    return all_beyond(clearing, span[0], span[1], span[2], span[3], limit)


@wp.func
def sees_through(  # noqa: F811 (an overload)
    p: wp.vec3, clearing: wp.array2d(dtype=wp.float32), sensor: Lidar, test: SeeThrough
) -> bool:
    """Every beam of p's footprint cone reports a range > |p| + margin.

    p: point in the sensor frame (m). clearing: (n_el, n_az + pad) float32 clearing ranges
    (0 where invalid), read; columns n_az.. repeat the first pad = min(max_px, n_az) azimuths.
    """
    judged, span, limit = footprint(p, sensor, test, clearing.shape[0], clearing.shape[1])
    if not judged:
        return False
    return all_beyond(clearing, span[0], span[1], span[2], span[3], limit)


@wp.func
def sees_through_table(
    p: wp.vec3, table: wp.array3d(dtype=wp.float32), sensor: Pinhole, test: SeeThrough
) -> bool:
    """`sees_through` against the square-minimum table of the clearing image (`table_beyond`).

    The pixel nearest p's projection lies in p's footprint, so it is read first: when it lies
    outside the image (the footprint does too: not judged) or does not report a surface beyond
    the margin, p is not seen through.
    """
    z = p[2]
    if z <= 1.0e-6:
        return False
    inv_z = 1.0 / z
    u = sensor.fx * p[0] * inv_z + sensor.cx
    v = sensor.fy * p[1] * inv_z + sensor.cy
    r = wp.floor(v + 0.5)
    c = wp.floor(u + 0.5)
    inside = r >= 0.0 and c >= 0.0 and r <= float(table.shape[1] - 1) and c <= float(table.shape[2] - 1)
    if not inside:
        return False
    if table[0, int(r), int(c)] <= z + test.margin:
        return False
    judged, span, limit = pixel_footprint(u, v, z, inv_z, sensor, test, table.shape[1], table.shape[2])
    if not judged:
        return False
    return table_beyond(table, span[0], span[1], span[2], span[3], limit)


@wp.func
def sees_through_table(  # noqa: F811 (an overload)
    p: wp.vec3, table: wp.array3d(dtype=wp.float32), sensor: Lidar, test: SeeThrough
) -> bool:
    """`sees_through` against the square-minimum table of the wrapped range image (`table_beyond`).

    Below `sensor.centre_range` p's cone is wider than a beam step, so it holds the beam nearest
    p's direction (when that beam exists): that beam is read first.
    """
    rng = wp.length(p)
    if rng <= test.radius:
        return False
    el = elevation(p, rng)
    az = azimuth(p)
    if rng < sensor.centre_range:
        i = wp.floor((el - sensor.el0) / sensor.d_el + 0.5)
        if i >= 0.0 and i <= float(sensor.n_el - 1):
            k = wrap_index(int(wp.floor(az / sensor.d_az + 0.5)), sensor.n_az)
            if table[0, int(i), k] <= rng + test.margin:
                return False
    judged, span, limit = cone_footprint(p, rng, el, az, sensor, test)
    if not judged:
        return False
    return table_beyond(table, span[0], span[1], span[2], span[3], limit)
