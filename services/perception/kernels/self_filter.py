"""Warp kernel of the self-filter (services/perception/self_filter.py): which returns a sample explains.

`exclude_returns` is generic in the sensor; `exclude_sample` has one overload
per sensor struct: the camera's ellipsoid, the LiDAR's occlusion shadow.
`mark_silhouette_rim` then widens a camera's exclusion by its silhouette rim.
"""

from __future__ import annotations

from typing import Any

import warp as wp

from services.perception.kernels.grid import return_kind
from services.perception.kernels.projection import (
    Lidar,
    Pinhole,
    Rigid,
    apply_rigid,
    azimuth,
    azimuth_span,
    elevation,
    elevation_span,
    sensor_point,
    wrap_index,
)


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


@wp.func
def exclude_sample(
    s: wp.vec3,
    returns: wp.array2d(dtype=wp.float32),
    max_range: float,
    sensor: Pinhole,
    radius: float,
    range_axis: float,
    tiles: wp.array3d(dtype=wp.float32),
    tile: int,
    excluded: wp.array2d(dtype=wp.uint8),
    part: int,
    parts: int,
):
    """Mark the valid returns inside the ellipsoid about s (semi-axes: radius across, range_axis along).

    s: sample in the optical frame (m). returns: (H, W) float32 raw depth, read.
    tiles: (2, ceil(H / tile), ceil(W / tile)) the least and the greatest valid depth (0 counts)
    of each tile x tile block of pixels, read: blocks no valid depth of which can lie in the
    ellipsoid's depth range are passed over. excluded: (H, W) uint8, written (1).
    part, parts: this call takes the image rows r with r % parts == part (one sample's window shared
    by `parts` threads).
    """
    if s[2] <= 1.0e-6:
        return
    axis = wp.normalize(s)
    hx = axis_half_extent(axis[0], range_axis, radius)
    hy = axis_half_extent(axis[1], range_axis, radius)
    hz = axis_half_extent(axis[2], range_axis, radius)
    z_near = wp.max(s[2] - hz, 1.0e-3)
    z_far = s[2] + hz
    us = span_of(s[0] - hx, s[0] + hx, z_near, z_far, sensor.fx, sensor.cx)
    vs = span_of(s[1] - hy, s[1] + hy, z_near, z_far, sensor.fy, sensor.cy)
    h = returns.shape[0]
    w = returns.shape[1]
    c0 = int(wp.clamp(wp.floor(us[0]), 0.0, float(w)))
    c1 = int(wp.clamp(wp.ceil(us[1]), -1.0, float(w - 1)))
    r0 = int(wp.clamp(wp.floor(vs[0]), 0.0, float(h)))
    r1 = int(wp.clamp(wp.ceil(vs[1]), -1.0, float(h - 1)))
    if r0 > r1 or c0 > c1:
        return
    inv_across = 1.0 / (radius * radius)
    inv_along = 1.0 / (range_axis * range_axis)
    # A return inside the ellipsoid lies within hz of s in depth; the slack covers float32 rounding.
    depth_reach = hz * 1.001 + 1.0e-5
    nearest = s[2] - depth_reach - 1.0e-4
    farthest = s[2] + depth_reach + 1.0e-4
    for tr in range(r0 // tile, r1 // tile + 1):
        for tc in range(c0 // tile, c1 // tile + 1):
            if tiles[0, tr, tc] > farthest or tiles[1, tr, tc] < nearest:
                continue
            first = wp.max(r0, tr * tile)
            first += (part - first % parts + parts) % parts
            for r in range(first, wp.min(r1, tr * tile + tile - 1) + 1, parts):
                for c in range(wp.max(c0, tc * tile), wp.min(c1, tc * tile + tile - 1) + 1):
                    d = returns[r, c]
                    if excluded[r, c] != wp.uint8(0) or wp.abs(d - s[2]) > depth_reach:
                        continue  # already excluded (by an earlier sample), or out of depth
                    if return_kind(d, max_range) < 0:
                        D = sensor_point(sensor, r, c, d) - s
                        along = wp.dot(D, axis)
                        across2 = wp.max(wp.dot(D, D) - along * along, 0.0)
                        if across2 * inv_across + along * along * inv_along <= 1.0:
                            excluded[r, c] = wp.uint8(1)


@wp.func
def exclude_sample(  # noqa: F811 (an overload)
    s: wp.vec3,
    returns: wp.array2d(dtype=wp.float32),
    max_range: float,
    sensor: Lidar,
    radius: float,
    range_axis: float,
    tiles: wp.array3d(dtype=wp.float32),
    tile: int,
    excluded: wp.array2d(dtype=wp.uint8),
    part: int,
    parts: int,
):
    """Mark the valid returns in the occlusion shadow of s (all of them when s is within radius).

    s: sample in the sensor frame (m). returns: (n_el, n_az) float32 raw ranges, read.
    range_axis, tiles, tile: unused (a camera's). excluded: (n_el, n_az) uint8, written (1).
    part, parts: this call takes the elevation rows i with i % parts == part.
    """
    dist = wp.length(s)
    i0 = 0.0
    i1 = float(sensor.n_el - 1)
    k0 = 0.0
    k1 = float(sensor.n_az - 1)
    axis = wp.vec3(0.0)
    cos_half = -2.0
    nearest = 0.0
    if dist > radius:
        axis = s / dist
        el = elevation(s, dist)
        half = wp.asin(radius / dist)
        cos_half = wp.cos(half)
        nearest = dist - radius
        i0, i1 = elevation_span(el, half, sensor)
        k0, k1 = azimuth_span(el, azimuth(s), half, sensor)
    first = int(i0)
    first += (part - first % parts + parts) % parts
    for i in range(first, int(i1) + 1, parts):
        for kk in range(int(k0), int(k1) + 1):
            k = wrap_index(kk, sensor.n_az)
            d = returns[i, k]
            shadowed = d >= nearest and wp.dot(sensor.directions[i, k], axis) >= cos_half
            if shadowed and return_kind(d, max_range) < 0:
                excluded[i, k] = wp.uint8(1)


@wp.kernel
def exclude_returns(
    samples: wp.array(dtype=wp.vec3),
    to_sensor: Rigid,
    returns: wp.array2d(dtype=wp.float32),
    max_range: float,
    sensor: Any,
    radius: float,
    range_axis: float,
    tiles: wp.array3d(dtype=wp.float32),
    tile: int,
    excluded: wp.array2d(dtype=wp.uint8),
    parts: int,
):
    """Mark the valid returns each sample explains (`exclude_sample` of the sensor).

    Launch dim = (N samples, parts): `parts` threads share each sample's rows (1 on the CPU, where a
    launch's threads run one after another; more on a GPU, where one thread per sample leaves it
    idle). samples: (N,) vec3 world, read. to_sensor: world -> sensor frame. returns: raw depth or
    ranges, read. sensor: Pinhole or Lidar. radius: r_E (m). range_axis: a camera ellipsoid's
    semi-axis along the ray (m). tiles, tile: a camera's depth range per tile (`exclude_sample`).
    excluded: uint8 like returns, written (1). parts: threads per sample.
    """
    i, part = wp.tid()
    s = apply_rigid(to_sensor, samples[i])
    exclude_sample(s, returns, max_range, sensor, radius, range_axis, tiles, tile, excluded, part, parts)


for _sensor in (Pinhole, Lidar):
    wp.overload(exclude_returns, {"sensor": _sensor})


@wp.func
def mark_rim(
    r: int,
    c: int,
    returns: wp.array2d(dtype=wp.float32),
    max_range: float,
    rim: int,
    excluded: wp.array2d(dtype=wp.uint8),
):
    """Mark (2) the valid unexcluded returns within `rim` pixels of (r, c) and behind it."""
    d = returns[r, c]
    h = returns.shape[0]
    w = returns.shape[1]
    for rr in range(wp.max(r - rim, 0), wp.min(r + rim, h - 1) + 1):
        for cc in range(wp.max(c - rim, 0), wp.min(c + rim, w - 1) + 1):
            e = returns[rr, cc]
            if excluded[rr, cc] == wp.uint8(0) and e > d and return_kind(e, max_range) < 0:
                excluded[rr, cc] = wp.uint8(2)


@wp.kernel
def mark_silhouette_rim(
    returns: wp.array2d(dtype=wp.float32),
    max_range: float,
    rim: int,
    excluded: wp.array2d(dtype=wp.uint8),
    first_row: int,
    columns_per_thread: int,
):
    """From each excluded (1) return, mark (2) the valid unexcluded returns within `rim` pixels behind it.

    Launch dim = (rows from first_row, ceil(W / columns_per_thread)). returns: (H, W) float32 raw
    depth, read. excluded: (H, W) uint8, read (the 1s of `exclude_returns`) and written (2):
    services.perception.self_filter.silhouette_rim.
    Threads only ever write 2 over 0 and only read 1s, so the result does not depend on their order
    (nor on how the rows are shared between launches that run at once).
    """
    row, part = wp.tid()
    r = first_row + row
    first = part * columns_per_thread
    for c in range(first, wp.min(first + columns_per_thread, returns.shape[1])):
        if excluded[r, c] == wp.uint8(1):
            mark_rim(r, c, returns, max_range, rim, excluded)
