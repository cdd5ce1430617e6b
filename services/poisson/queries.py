"""Point queries of a safety field: h, grad h and dh/dt of one level or of the OR-composed dual field.

Interpolation: trilinear between node values; grad h is the trilinear
interpolation of the nodes' central-difference gradients (one-sided on the
grid's outer layer), not the derivative of the trilinear h. Outside a level's
box of node centres [origin, origin + spacing (n - 1)] that level reads
h = 0, grad h = 0, dh/dt = 0 (its walls are h = 0 boundary, so h stays
continuous). The composed field h = max(h_c, h_f) therefore equals h_c
outside the fine window.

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
    """(N, 3) world points (m) as a wp.array of vec3 on `device` (no copy if already there)."""
    if isinstance(points, wp.array):
        if points.dtype != wp.vec3 or str(points.device) != str(wp.get_device(device)):
            raise ValueError(
                f"points must be a vec3 wp.array on {device}, got {points.dtype} on {points.device}"
            )
        return points
    arr = np.asarray(points, dtype=np.float32)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {arr.shape}")
    return wp.array(np.ascontiguousarray(arr), dtype=wp.vec3, device=device)


def sample_level(field: GridField, points: np.ndarray | wp.array) -> FieldSample:
    """h, grad h and dh/dt of one level at `points` ((N, 3) world m), on the field's device."""
    device = field.device
    pts = as_points(points, device)
    out = _empty(pts.shape[0], device)
    wp.launch(
        query_kernels.sample_level,
        dim=pts.shape[0],
        inputs=[
            field.h,
            field.dh_dt,
            wp.vec3(*(float(v) for v in field.origin_m)),
            float(field.spacing_m),
            pts,
        ],
        outputs=[out.h, out.grad, out.dh_dt],
        device=device,
    )
    return out


def sample_dual(coarse: GridField, fine: GridField | None, points: np.ndarray | wp.array) -> DualSample:
    """The OR-composed field h = max(h_c, h_f) at `points`, with both levels and Delta_c, Delta_f."""
    device = coarse.device
    pts = as_points(points, device)
    c = sample_level(coarse, pts)
    if fine is None:
        gap_f = wp.clone(c.h)
        return DualSample(composed=c, coarse=c, fine=None, gap_c=wp.zeros_like(c.h), gap_f=gap_f)
    f = sample_level(fine, pts)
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


def query_level(field: GridField, points: np.ndarray) -> dict[str, np.ndarray]:
    """numpy in, numpy out: {"h": (N,), "grad": (N, 3), "dh_dt": (N,)}."""
    return sample_level(field, points).numpy()


def query_dual(coarse: GridField, fine: GridField | None, points: np.ndarray) -> dict[str, np.ndarray]:
    """numpy in, numpy out: composed h/grad/dh_dt, the levels' (suffix _c, _f) and gap_c, gap_f."""
    return sample_dual(coarse, fine, points).numpy()


@dataclass(frozen=True)
class PackedLevel:
    """A level ready for the per-tick kernels (`query_kernels.packed_trilinear`), on the field's device.

    Attributes:
        table: (nx, ny, nz) `query_kernels.node5` nodes [h, dh/dt, grad h].
        origin: world position (m) of node (0, 0, 0).
        spacing: node spacing (m).
    """

    table: wp.array
    origin: wp.vec3
    spacing: float

    def launch_args(self) -> list:
        """The three kernel arguments of this level, in `packed_trilinear` order."""
        return [self.table, self.origin, self.spacing]


def pack_level(level: GridField) -> PackedLevel:
    """`level` packed into one node table (one launch on its device).

    Raises:
        ValueError: fewer than 2 nodes along an axis.
    """
    if min(level.shape) < 2:
        raise ValueError(f"pack_level: a level needs >= 2 nodes a side, got {level.shape}")
    table = wp.empty(level.shape, dtype=query_kernels.node5, device=level.device)
    spacing = float(level.spacing_m)
    wp.launch(
        query_kernels.pack_nodes,
        dim=level.shape,
        inputs=[level.h, level.dh_dt, spacing],
        outputs=[table],
        device=level.device,
    )
    return PackedLevel(table=table, origin=wp.vec3(*(float(v) for v in level.origin_m)), spacing=spacing)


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

    def __init__(self, coarse: GridField, fine: GridField | None = None) -> None:
        """Args:
        coarse: the coarse level (or the only one).
        fine: the fine level, on the coarse level's device; None for a single-level field.

        Raises:
            ValueError: the levels sit on different devices or a level has fewer than 2 nodes a side.
        """
        levels = (coarse,) if fine is None else (coarse, fine)
        self._device = coarse.device
        if any(level.device != self._device for level in levels):
            raise ValueError(f"DualQuery: levels on {coarse.device} and {levels[-1].device}")
        self._levels = levels
        self._packed = [pack_level(level) for level in levels]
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
        self._points = wp.zeros(n, dtype=wp.vec3, device=device)
        self._h = wp.zeros(n, dtype=wp.float32, device=device)
        self._level_h = wp.zeros((n_levels, n), dtype=wp.float32, device=device)
        self._grad = wp.zeros((n_levels, n), dtype=wp.vec3, device=device)
        self._dh_dt = wp.zeros((n_levels, n), dtype=wp.float32, device=device)
        self._gap = wp.zeros((n_levels, n), dtype=wp.float32, device=device)
        fine = self._packed[-1]  # a placeholder when single-level: the kernel reads it only for L = 2
        self._launch = wp.launch(
            query_kernels.sample_composed,
            dim=n,
            inputs=[*self._packed[0].launch_args(), *fine.launch_args(), self._points],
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
            wp.array(np.ascontiguousarray(pts, dtype=np.float32), dtype=wp.vec3, device=self._device)
        )
        self._launch.launch()
        return ComposedSample(
            h=self._h.numpy(),
            level_h=self._level_h.numpy(),
            grad=self._grad.numpy(),
            dh_dt=self._dh_dt.numpy(),
            gap=self._gap.numpy(),
        )
