"""Point queries of a safety field: h, grad h and dh/dt of one level or of the OR-composed dual field.

Three interpolants of the node values (`interpolant=`, `INTERPOLANTS`):

- "central" (the default, issue 3's): trilinear h and dh/dt, and grad h the
  trilinear interpolation of the nodes' central-difference gradients
  (one-sided on the grid's outer layer). Continuous, but not the derivative
  of the h it comes with: a difference that straddles an h = 0 node halves
  the slope of the cell next to it, at obstacle edges and corners the
  direction is off, and inside the h = 0 set it is 0.
- "trilinear": the same h and dh/dt with the exact gradient of that h
  (piecewise bilinear; its normal component jumps across cell faces).
- "tricubic": tensor-product Catmull-Rom cubics over the 4 x 4 x 4 nodes
  around the cell (the grid's ends extrapolated linearly), h and dh/dt, and
  the exact gradient of that h. C1 and interpolating (h = the node values at
  the nodes, so h = 0 on blocked nodes); it may dip a little below 0 inside
  cells between h = 0 nodes. The field barrier's default.

Measured on the Poisson field of a buffered slab (2 cm cells,
tests/poisson/test_queries.py), 20000 steps of 0.3 mm (one 1 kHz tick at
0.3 m/s) from points with 1e-4 < h < 0.01 m^2: the first-order prediction
grad h . d misses the change of the query's own h by 0.3 % (median) / 2.2 %
(99th percentile) with "tricubic", 0.15 % / 12 % with "trilinear" (steps
across a face) and 14 % / 77 % with "central". A barrier that predicts h
one tick ahead needs "tricubic" or "trilinear"; only "tricubic" does not
jump between cells (services.filter.config.BarrierConfig.interpolant).

Outside a level's box of node centres [origin, origin + spacing (n - 1)]
that level reads h = 0, grad h = 0, dh/dt = 0 (its walls are h = 0
boundary, so h stays continuous). The composed field h = max(h_c, h_f)
therefore equals h_c outside the fine window. Points, origins and
spacings are float64 (the cell and the fractions within it are found in
float64); node values and results are float32.

`sample_level` / `sample_dual` (and their numpy wrappers) launch per call;
`DualQuery` is the per-tick path: the levels packed once into node tables
(`pack_level`), then one recorded launch per query, the same interpolant up
to float32 rounding.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from services.poisson import query_kernels

INTERPOLANTS = {
    "tricubic": int(query_kernels.INTERP_TRICUBIC),
    "trilinear": int(query_kernels.INTERP_TRILINEAR),
    "central": int(query_kernels.INTERP_CENTRAL),
}
DEFAULT_INTERPOLANT = "central"  # issue 3's interpolant; the field barrier's default is "tricubic"


def interpolant_code(interpolant: str) -> int:
    """The kernels' code of an interpolant name (`INTERPOLANTS`).

    Raises:
        ValueError: an unknown name (the message lists the known ones).
    """
    try:
        return INTERPOLANTS[interpolant]
    except (KeyError, TypeError):
        known = ", ".join(INTERPOLANTS)
        raise ValueError(f"interpolant must be one of {known}, got {interpolant!r}") from None


@dataclass(frozen=True, kw_only=True)
class GridField:
    """One level of the safety field, on its device.

    Attributes:
        h: wp.array (nx, ny, nz) float32, m^2; node (i, j, k) at origin_m + spacing_m (i, j, k).
        dh_dt: wp.array (nx, ny, nz) float32, m^2/s (zeros before a second solve).
        origin_m: (3,) world position of node (0, 0, 0), the centre of cell (0, 0, 0).
        spacing_m: node spacing (m).
    """

    h: wp.array
    dh_dt: wp.array
    origin_m: np.ndarray
    spacing_m: float

    @property
    def shape(self) -> tuple[int, int, int]:
        nx, ny, nz = self.h.shape
        return int(nx), int(ny), int(nz)

    @property
    def device(self) -> str:
        return str(self.h.device)

    def node_positions(self) -> np.ndarray:
        """(nx, ny, nz, 3) world positions (m) of the nodes."""
        idx = np.indices(self.shape, dtype=np.float64)
        return np.moveaxis(idx, 0, -1) * self.spacing_m + np.asarray(self.origin_m, dtype=np.float64)


@dataclass(frozen=True, kw_only=True)
class FieldSample:
    """Samples at N points (wp.arrays on the field's device).

    Attributes:
        h: (N,) float32 m^2.
        grad: (N,) vec3, grad h (m).
        dh_dt: (N,) float32 m^2/s.
    """

    h: wp.array
    grad: wp.array
    dh_dt: wp.array

    def numpy(self) -> dict[str, np.ndarray]:
        return {"h": self.h.numpy(), "grad": self.grad.numpy(), "dh_dt": self.dh_dt.numpy()}


@dataclass(frozen=True, kw_only=True)
class DualSample:
    """The composed field at N points, each level's samples and the gaps Delta_i = h - h_i (>= 0).

    `fine` is None (and gap_f = h) for a single-level field.
    """

    composed: FieldSample
    coarse: FieldSample
    fine: FieldSample | None
    gap_c: wp.array
    gap_f: wp.array

    def numpy(self) -> dict[str, np.ndarray]:
        out = {k: v for k, v in self.composed.numpy().items()}
        out.update({f"{k}_c": v for k, v in self.coarse.numpy().items()})
        if self.fine is not None:
            out.update({f"{k}_f": v for k, v in self.fine.numpy().items()})
        out["gap_c"], out["gap_f"] = self.gap_c.numpy(), self.gap_f.numpy()
        return out


def _empty(n: int, device: str) -> FieldSample:
    return FieldSample(
        h=wp.empty(n, dtype=wp.float32, device=device),
        grad=wp.empty(n, dtype=wp.vec3, device=device),
        dh_dt=wp.empty(n, dtype=wp.float32, device=device),
    )


def as_points(points: np.ndarray | wp.array, device: str) -> wp.array:
    """(N, 3) world points (m) as a wp.array of vec3d on `device` (no copy if already there)."""
    if isinstance(points, wp.array):
        if points.dtype != wp.vec3d or str(points.device) != str(wp.get_device(device)):
            raise ValueError(
                f"points must be a vec3d wp.array on {device}, got {points.dtype} on {points.device}"
            )
        return points
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {arr.shape}")
    return wp.array(np.ascontiguousarray(arr), dtype=wp.vec3d, device=device)


def sample_level(
    field: GridField, points: np.ndarray | wp.array, interpolant: str = DEFAULT_INTERPOLANT
) -> FieldSample:
    """h, grad h and dh/dt of one level at `points` ((N, 3) world m) by `interpolant` (module docstring)."""
    code = interpolant_code(interpolant)
    device = field.device
    pts = as_points(points, device)
    out = _empty(pts.shape[0], device)
    wp.launch(
        query_kernels.sample_level,
        dim=pts.shape[0],
        inputs=[
            field.h,
            field.dh_dt,
            wp.vec3d(*(float(v) for v in field.origin_m)),
            wp.float64(field.spacing_m),
            code,
            pts,
        ],
        outputs=[out.h, out.grad, out.dh_dt],
        device=device,
    )
    return out


def sample_dual(
    coarse: GridField,
    fine: GridField | None,
    points: np.ndarray | wp.array,
    interpolant: str = DEFAULT_INTERPOLANT,
) -> DualSample:
    """The OR-composed field h = max(h_c, h_f) at `points`, with both levels and Delta_c, Delta_f."""
    device = coarse.device
    pts = as_points(points, device)
    c = sample_level(coarse, pts, interpolant)
    if fine is None:
        gap_f = wp.clone(c.h)
        return DualSample(composed=c, coarse=c, fine=None, gap_c=wp.zeros_like(c.h), gap_f=gap_f)
    f = sample_level(fine, pts, interpolant)
    out = _empty(pts.shape[0], device)
    gap_c = wp.empty(pts.shape[0], dtype=wp.float32, device=device)
    gap_f = wp.empty(pts.shape[0], dtype=wp.float32, device=device)
    wp.launch(
        query_kernels.compose_max,
        dim=pts.shape[0],
        inputs=[c.h, c.grad, c.dh_dt, f.h, f.grad, f.dh_dt],
        outputs=[out.h, out.grad, out.dh_dt, gap_c, gap_f],
        device=device,
    )
    return DualSample(composed=out, coarse=c, fine=f, gap_c=gap_c, gap_f=gap_f)


def query_level(
    field: GridField, points: np.ndarray, interpolant: str = DEFAULT_INTERPOLANT
) -> dict[str, np.ndarray]:
    """numpy in, numpy out: {"h": (N,), "grad": (N, 3), "dh_dt": (N,)}."""
    return sample_level(field, points, interpolant).numpy()


def query_dual(
    coarse: GridField, fine: GridField | None, points: np.ndarray, interpolant: str = DEFAULT_INTERPOLANT
) -> dict[str, np.ndarray]:
    """numpy in, numpy out: composed h/grad/dh_dt, the levels' (suffix _c, _f) and gap_c, gap_f."""
    return sample_dual(coarse, fine, points, interpolant).numpy()


@dataclass(frozen=True)
class PackedLevel:
    """A level ready for the per-tick kernels (`query_kernels.packed_sample`), on the field's device.

    Attributes:
        table: (nx, ny, nz) `query_kernels.node5` nodes [h, dh/dt, node grad h] (`pack_nodes`).
        origin: world position (m) of node (0, 0, 0).
        spacing: node spacing (m).
        interpolant: the kernels' code of the interpolant it was packed for
            (`interpolant_code`); consumers pass it to `query_kernels.packed_sample`.
    """

    table: wp.array
    origin: wp.vec3d
    spacing: float
    interpolant: int

    def launch_args(self) -> list:
        """The three kernel arguments of this level (table, origin, spacing), in `packed_sample` order."""
        return [self.table, self.origin, wp.float64(self.spacing)]


def pack_level(level: GridField, interpolant: str = DEFAULT_INTERPOLANT) -> PackedLevel:
    """`level` packed into one node table for `interpolant` (one launch on its device).

    Raises:
        ValueError: fewer than 2 nodes along an axis, or an unknown interpolant.
    """
    code = interpolant_code(interpolant)
    if min(level.shape) < 2:
        raise ValueError(f"pack_level: a level needs >= 2 nodes a side, got {level.shape}")
    table = wp.empty(level.shape, dtype=query_kernels.node5, device=level.device)
    spacing = float(level.spacing_m)
    wp.launch(
        query_kernels.pack_nodes,
        dim=level.shape,
        inputs=[level.h, level.dh_dt, spacing, code],
        outputs=[table],
        device=level.device,
    )
    origin = wp.vec3d(*(float(v) for v in level.origin_m))
    return PackedLevel(table=table, origin=origin, spacing=spacing, interpolant=code)


@dataclass(frozen=True, kw_only=True)
class ComposedSample:
    """`DualQuery.sample` at N points, host numpy (float32); L = 1 or 2 levels, coarse first.

    On a CPU field these are views of the query's buffers: the next `sample` overwrites them.

    Attributes:
        h: (N,) composed h = max over the levels (m^2).
        level_h: (L, N) each level's h_i.
        grad: (L, N, 3) each level's grad h_i (m).
        dh_dt: (L, N) each level's dh_i/dt (m^2/s).
        gap: (L, N) Delta_i = h - h_i >= 0.
    """

    h: np.ndarray
    level_h: np.ndarray
    grad: np.ndarray
    dh_dt: np.ndarray
    gap: np.ndarray


class DualQuery:
    """Repeated point queries of one (dual) field with buffers and launches set up once.

    Every level is packed once here (`pack_level`, one launch each), then each
    `sample` is one recorded launch of `query_kernels.sample_composed`, which
    samples both levels and composes them. Results equal `sample_dual` up to
    float32 rounding (same interpolant, tested). On the
    CPU the point buffer and the outputs are numpy views of the warp arrays,
    so a sample costs no allocation and no argument packing.
    """

    def __init__(
        self, coarse: GridField, fine: GridField | None = None, *, interpolant: str = DEFAULT_INTERPOLANT
    ) -> None:
        """Args:
        coarse: the coarse level (or the only one).
        fine: the fine level, on the coarse level's device; None for a single-level field.
        interpolant: a name in `INTERPOLANTS` (module docstring).

        Raises:
            ValueError: the levels sit on different devices, a level has fewer than 2 nodes a
                side, or an unknown interpolant.
        """
        self._interpolant = interpolant_code(interpolant)
        levels = (coarse,) if fine is None else (coarse, fine)
        self._device = coarse.device
        if any(level.device != self._device for level in levels):
            raise ValueError(f"DualQuery: levels on {coarse.device} and {levels[-1].device}")
        self._levels = levels
        self._packed = [pack_level(level, interpolant) for level in levels]
        self._capacity = -1
        self._launch: wp.Launch | None = None

    @property
    def n_levels(self) -> int:
        return len(self._levels)

    @property
    def device(self) -> str:
        return self._device

    @property
    def packed(self) -> tuple[PackedLevel, ...]:
        """The packed levels, coarse first (for other kernels reading this field)."""
        return tuple(self._packed)

    def _allocate(self, n: int) -> None:
        device, n_levels = self._device, len(self._levels)
        self._points = wp.zeros(n, dtype=wp.vec3d, device=device)
        self._h = wp.zeros(n, dtype=wp.float32, device=device)
        self._level_h = wp.zeros((n_levels, n), dtype=wp.float32, device=device)
        self._grad = wp.zeros((n_levels, n), dtype=wp.vec3, device=device)
        self._dh_dt = wp.zeros((n_levels, n), dtype=wp.float32, device=device)
        self._gap = wp.zeros((n_levels, n), dtype=wp.float32, device=device)
        fine = self._packed[-1]  # a placeholder when single-level: the kernel reads it only for L = 2
        self._launch = wp.launch(
            query_kernels.sample_composed,
            dim=n,
            inputs=[*self._packed[0].launch_args(), *fine.launch_args(), self._interpolant, self._points],
            outputs=[self._h, self._level_h, self._grad, self._dh_dt, self._gap],
            device=device,
            record_cmd=True,
        )
        self._on_host = wp.get_device(device).is_cpu
        if self._on_host:
            self._points_host = self._points.numpy()
            self._views = ComposedSample(
                h=self._h.numpy(),
                level_h=self._level_h.numpy(),
                grad=self._grad.numpy(),
                dh_dt=self._dh_dt.numpy(),
                gap=self._gap.numpy(),
            )
        self._capacity = n

    def sample(self, points: np.ndarray) -> ComposedSample:
        """The composed field and every level at world points (N, 3) m.

        Raises:
            ValueError: points not of shape (N, 3).
        """
        pts = np.asarray(points)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"points must have shape (N, 3), got {pts.shape}")
        if pts.shape[0] != self._capacity:
            self._allocate(pts.shape[0])
        assert self._launch is not None
        if self._on_host:
            self._points_host[...] = pts
            self._launch.launch()
            return self._views
        self._points.assign(
            wp.array(np.ascontiguousarray(pts, dtype=np.float64), dtype=wp.vec3d, device=self._device)
        )
        self._launch.launch()
        return ComposedSample(
            h=self._h.numpy(),
            level_h=self._level_h.numpy(),
            grad=self._grad.numpy(),
            dh_dt=self._dh_dt.numpy(),
            gap=self._gap.numpy(),
        )
