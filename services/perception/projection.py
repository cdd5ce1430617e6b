"""Forward projection (numpy reference): which points does a depth image or a LiDAR sweep see through?

A point p (a cell centre) with footprint radius rho is projected into the
sensor: a camera gives (u, v, z), a LiDAR (elevation, azimuth, range). Its
footprint is the rectangle of pixels (beams) that a sphere of radius rho about
p covers. p is seen through ("free") when the footprint lies inside the image
(within the LiDAR's elevations), spans at most `max_px` pixels (beams) per axis,
and every pixel (beam) in it reports a valid surface more than `margin` beyond
p: z-depth > z + margin for cameras, range > |p| + margin for LiDARs. This
stands in for a ray through the cell (paper: forward projection instead of
ray tracing). Invalid pixels carry 0 and so block. The Warp kernels
(services/perception/kernels/projection.py) compute the same footprints and tests.

Footprints. Camera: columns ceil(u - ru) .. floor(u + ru) with ru = rho fx / z
(rows alike), widened to hold round(u) when rho projects below a pixel.
LiDAR: the cone of half angle a = asin(rho / r) about p's direction covers
elevation indices ceil((el - a - el_0) / d_el) .. floor((el + a - el_0) / d_el)
(clipped to the beams there are; none: not seen) and azimuths within
asin(sin a / cos el) of p's (all of them when the cone holds a pole).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.perception.sensor_frames import DepthFrame, LidarFrame, LidarLayout

_FLOAT = np.float32


def inverse_transform(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R (3, 3), t (3,)) with x_sensor = R x_world + t, for the pose T = world_T_sensor."""
    R = T[:3, :3].T
    return R, -R @ T[:3, 3]


class WindowMin:
    """Minimum of an image over axis-aligned rectangles, by a 2-D sparse table.

    Level (a, b) holds min over rows [r, r + 2^a) and columns [c, c + 2^b); a
    query takes four overlapping power-of-two blocks. Rectangles may be up to
    `max_size` on a side and must lie inside the image.
    """

    def __init__(self, image: np.ndarray, max_size: int) -> None:
        h, w = image.shape
        self.levels = max(0, math.floor(math.log2(max(1, max_size))))
        tables = [[np.empty(0)] * (self.levels + 1) for _ in range(self.levels + 1)]
        base = np.asarray(image, dtype=_FLOAT)
        for a in range(self.levels + 1):
            if a == 0:
                row = base
            else:
                prev, step = tables[a - 1][0], 1 << (a - 1)
                row = prev.copy()
                if step < h:  # rows past h - 2^a are never queried at this level
                    row[: h - step] = np.minimum(prev[: h - step], prev[step:])
            tables[a][0] = row
            for b in range(1, self.levels + 1):
                prev, step = tables[a][b - 1], 1 << (b - 1)
                block = prev.copy()
                if step < w:
                    block[:, : w - step] = np.minimum(prev[:, : w - step], prev[:, step:])
                tables[a][b] = block
        self._stack = np.stack([t for row in tables for t in row])

    def query(self, r0: np.ndarray, r1: np.ndarray, c0: np.ndarray, c1: np.ndarray) -> np.ndarray:
        """(P,) min over rows r0..r1 and columns c0..c1 (inclusive int arrays, (P,) each)."""
        la = np.floor(np.log2(r1 - r0 + 1)).astype(np.intp)
        lb = np.floor(np.log2(c1 - c0 + 1)).astype(np.intp)
        level = la * (self.levels + 1) + lb
        ra, cb = r1 - (1 << la) + 1, c1 - (1 << lb) + 1
        s = self._stack
        return np.minimum(
            np.minimum(s[level, r0, c0], s[level, ra, c0]), np.minimum(s[level, r0, cb], s[level, ra, cb])
        )


def _span(centre: np.ndarray, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inclusive integer span ceil(c - h) .. floor(c + h), widened to hold round(c)."""
    nearest = np.floor(centre + _FLOAT(0.5))
    lo = np.minimum(np.ceil(centre - half), nearest)
    hi = np.maximum(np.floor(centre + half), nearest)
    return lo, hi


@dataclass(frozen=True, kw_only=True)
class SeeThroughTest:
    """The forward-projection test of a point (module docstring).

    Attributes:
        margin_m: epsilon_c, how far beyond the point every surface of its footprint must lie (m).
        radius_m: rho, the footprint radius about the point (m).
        max_px: footprint cap per axis (pixels or beams): a wider footprint is not seen through.
    """

    margin_m: float
    radius_m: float
    max_px: int


def to_sensor(points_world: np.ndarray, world_T_sensor: np.ndarray) -> np.ndarray:
    """(P, 3) float32 sensor-frame points of (P, 3) world points, for the pose world_T_sensor (4, 4)."""
    R, t = inverse_transform(world_T_sensor)
    return np.asarray(points_world, dtype=_FLOAT) @ R.T.astype(_FLOAT) + t.astype(_FLOAT)


def sees_through(
    points_world: np.ndarray, frame: DepthFrame | LidarFrame, test: SeeThroughTest
) -> np.ndarray:
    """(P,) bool: the frame's sensor sees through each world point (P, 3) m (`camera_free` / `lidar_free`)."""
    if isinstance(frame, DepthFrame):
        return camera_free(points_world, frame, test)
    return lidar_free(points_world, frame, test)


def camera_free(points_world: np.ndarray, frame: DepthFrame, test: SeeThroughTest) -> np.ndarray:
    """(P,) bool: the camera sees through each world point (P, 3) m, against `frame.clearing`."""
    p = to_sensor(points_world, frame.world_T_camera)
    h, w = frame.shape
    K = frame.K
    fx, fy, cx, cy = (_FLOAT(v) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    out = np.zeros(len(p), dtype=bool)
    z = p[:, 2]
    front = np.nonzero(z > _FLOAT(1e-6))[0]
    z = z[front]
    inv_z = _FLOAT(1.0) / z  # one division a point, as the kernels do
    u = fx * p[front, 0] * inv_z + cx
    v = fy * p[front, 1] * inv_z + cy
    c0, c1 = _span(u, _FLOAT(test.radius_m) * fx * inv_z)
    r0, r1 = _span(v, _FLOAT(test.radius_m) * fy * inv_z)
    ok = (c0 >= 0) & (c1 <= w - 1) & (r0 >= 0) & (r1 <= h - 1)
    ok &= (c1 - c0 < test.max_px) & (r1 - r0 < test.max_px)
    idx = np.nonzero(ok)[0]
    table = WindowMin(frame.clearing, test.max_px)
    lowest = table.query(*(a[idx].astype(np.intp) for a in (r0, r1, c0, c1)))
    out[front[idx]] = lowest > z[idx] + _FLOAT(test.margin_m)
    return out


def asin_small(x: np.ndarray) -> np.ndarray:
    """float32 asin(x), x in [-1, 1], by its series to x^5 where |x| < 0.05 (relative error < 1e-9),
    as the kernels compute it (kernels/projection.asin_small): a footprint's half angles mostly are."""
    x = np.asarray(x, dtype=_FLOAT)
    x2 = x * x
    series = x + x * x2 * (_FLOAT(1.0 / 6.0) + x2 * _FLOAT(3.0 / 40.0))
    return np.where(np.abs(x) < _FLOAT(0.05), series, np.arcsin(x)).astype(_FLOAT)


def lidar_angles(p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(range, elevation, azimuth in [0, 2 pi)) of sensor-frame points (P, 3)."""
    rng = np.sqrt(np.sum(p * p, axis=1))
    el = np.arcsin(np.clip(p[:, 2] / np.maximum(rng, _FLOAT(1e-12)), -1.0, 1.0))
    az = np.mod(np.arctan2(p[:, 1], p[:, 0]), _FLOAT(2.0 * math.pi))
    return rng, el, az


def lidar_windows(
    el: np.ndarray,
    az: np.ndarray,
    half_angle: np.ndarray,
    layout: LidarLayout,
    ratio: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Beam index spans (i0, i1, k0, k1), inclusive, of cones about (el, az) (P,) of half angle (P,).

    ratio: sin(half_angle) / cos(el) where the caller has it without a sin or cos (`cone_ratio`).
    i is clipped to the layout (i0 > i1: no beam); k is not wrapped (k0 may be
    < 0, k1 >= n_azimuth) and spans all azimuths (0 .. n - 1) when the cone
    holds a pole or is wider than the sweep; k0 > k1: the cone falls between two azimuths.
    """
    d_el, d_az = _FLOAT(layout.elevation_step_rad), _FLOAT(layout.azimuth_step_rad)
    el0 = _FLOAT(layout.min_elevation_rad)
    i0 = np.maximum(np.ceil((el - half_angle - el0) / d_el), 0)
    i1 = np.minimum(np.floor((el + half_angle - el0) / d_el), layout.n_elevation - 1)
    polar = np.abs(el) + half_angle >= _FLOAT(0.5 * math.pi)
    if ratio is None:
        ratio = np.sin(half_angle) / np.maximum(np.cos(el), _FLOAT(1e-6))
    w = asin_small(np.clip(ratio, 0.0, 1.0).astype(_FLOAT))
    k0 = np.ceil((az - w) / d_az)
    k1 = np.floor((az + w) / d_az)
    full = polar | (k1 - k0 + 1 >= layout.n_azimuth)
    k0 = np.where(full, 0, k0)
    k1 = np.where(full, layout.n_azimuth - 1, k1)
    return i0, i1, k0, k1


def cone_ratio(p: np.ndarray, rng: np.ndarray, radius_m: float) -> np.ndarray:
    """(P,) sin(half) / cos(el) of the cones of radius_m about sensor-frame points p (P, 3) at range rng:
    radius / |p_xy| (half = asin(radius / rng), cos(el) = |p_xy| / rng), as the kernels compute it."""
    rxy = np.sqrt(p[:, 0] * p[:, 0] + p[:, 1] * p[:, 1])
    return _FLOAT(radius_m) / np.maximum(rxy, _FLOAT(1e-6) * rng)


def lidar_free(points_world: np.ndarray, frame: LidarFrame, test: SeeThroughTest) -> np.ndarray:
    """(P,) bool: the LiDAR sees through each world point (P, 3) m, against `frame.clearing`."""
    p = to_sensor(points_world, frame.world_T_sensor)
    layout = frame.layout
    out = np.zeros(len(p), dtype=bool)
    rng, el, az = lidar_angles(p)
    outside = np.nonzero(rng > _FLOAT(test.radius_m))[0]
    p, rng, el, az = p[outside], rng[outside], el[outside], az[outside]
    half = asin_small(_FLOAT(test.radius_m) / rng)
    i0, i1, k0, k1 = lidar_windows(el, az, half, layout, cone_ratio(p, rng, test.radius_m))
    n_az = layout.n_azimuth
    cap = min(test.max_px, n_az)
    ok = (i0 <= i1) & (k0 <= k1) & (i1 - i0 < test.max_px) & (k1 - k0 < cap)
    idx = np.nonzero(ok)[0]
    k_start = np.mod(k0[idx], n_az)
    table = WindowMin(wrapped_columns(frame.clearing, cap), test.max_px)
    lowest = table.query(
        i0[idx].astype(np.intp),
        i1[idx].astype(np.intp),
        k_start.astype(np.intp),
        (k_start + (k1[idx] - k0[idx])).astype(np.intp),
    )
    out[outside[idx]] = lowest > rng[idx] + _FLOAT(test.margin_m)
    return out


def wrapped_columns(image: np.ndarray, pad: int) -> np.ndarray:
    """(rows, columns + pad): a range image with its first `pad` azimuth columns repeated after the last."""
    return np.concatenate([image, image[:, :pad]], axis=1)


def return_points(frame: DepthFrame | LidarFrame, mask: np.ndarray) -> np.ndarray:
    """(M, 3) world points of the frame's returns where mask (rows, columns) is set, in row-major order."""
    if isinstance(frame, DepthFrame):
        return back_project(frame, mask)
    return lidar_points(frame, mask)


def back_project(frame: DepthFrame, mask: np.ndarray) -> np.ndarray:
    """(M, 3) world points of the pixels where mask (H, W) is set, in row-major order."""
    v, u = np.nonzero(mask)
    z = frame.depth[v, u].astype(float)
    K, T = frame.K, frame.world_T_camera
    cam = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=-1)
    return cam @ T[:3, :3].T + T[:3, 3]


def lidar_points(frame: LidarFrame, mask: np.ndarray) -> np.ndarray:
    """(M, 3) world points of the beams where mask (n_elevation, n_azimuth) is set, in row-major order."""
    local = frame.layout.directions[mask] * frame.ranges[mask].astype(float)[:, None]
    T = frame.world_T_sensor
    return local @ T[:3, :3].T + T[:3, 3]
