"""Host side of `barrier_kernels`: buffers and two recorded launches for one field.

Built once per field (`set_field`): the levels' nodes are packed and the
kernels' arguments fixed. `sample` (per q) writes the joint poses and replays
`sample_points`; `rows` (per previous command) writes the spatial Jacobian
and the command and replays `barrier_rows`. On the CPU the inputs and
outputs are numpy views of the warp arrays, and `bind_rows` points the rows'
outputs at caller memory (the filter's stacked QP), so they are written where
they are solved. The margins, which change with the field's age every tick,
are two floats of an array the kernels read, so the launches stay as
recorded; on the CPU each launch replays through `HostLaunch`.
"""

from __future__ import annotations

import ctypes
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import warp as wp

from services.filter import barrier_kernels
from services.poisson.queries import DEFAULT_INTERPOLANT, GridField, pack_level

N_POSES = 8  # the base and the seven joint frames


@dataclass(frozen=True, kw_only=True)
class RowScalars:
    """The scalars of the rows (`constraints.point_barrier.discrete_barrier_rows` documents each).

    Attributes:
        alpha_per_s: class-K gain (1/s).
        dt_s: control period (s), > 0.
        margin: stale + clearance margin (field units).
        retreat_rad_s: most joint speed the margins may ask for along a row (rad/s).
        braking_share: share of the acceleration limit a row counts on.
        qdd_max: the 7 joint acceleration limits (rad/s^2).
        stale_rate_per_s: how fast the stale part of `margin` grows (field units / s).
    """

    alpha_per_s: float
    dt_s: float
    margin: float
    retreat_rad_s: float
    braking_share: float
    qdd_max: tuple[float, ...]
    stale_rate_per_s: float = 0.0

    @property
    def launch_key(self) -> tuple[float, ...]:
        """The launch's dt and `RowParams` scalars (not the margin: the kernel reads it from an array)."""
        return (self.alpha_per_s, self.dt_s, self.retreat_rad_s, self.braking_share, self.stale_rate_per_s)

    def kernel_params(self) -> barrier_kernels.RowParams:
        params = barrier_kernels.RowParams()
        params.alpha = self.alpha_per_s
        params.inv_dt = 1.0 / self.dt_s
        params.retreat = self.retreat_rad_s
        params.brake_share = self.braking_share
        params.stale_rate = self.stale_rate_per_s
        return params


@dataclass(frozen=True, kw_only=True)
class SampledPoints:
    """`sample`'s outputs, host float64 (CPU: views of the buffers, overwritten by the next call).

    Attributes:
        points: (N, 3) world sample positions (m).
        level_h: (L, N) each level's h at them.
        h: (N,) composed h minus the stale margin, every sample.
    """

    points: np.ndarray
    level_h: np.ndarray
    h: np.ndarray


@dataclass(frozen=True, kw_only=True)
class BarrierRows:
    """`rows`' outputs, host float64 (CPU: views of the buffers, overwritten by the next call).

    Attributes:
        G: (L M, 8) rows on z = [qd, slack], row l M + r for level l and row point r.
        rhs: (L M,) right-hand sides; NaN on a row with a non-finite entry.
    """

    G: np.ndarray
    rhs: np.ndarray


class BarrierRowKernel:
    """The rows of one (1- or 2-level) field for a sample layout."""

    def __init__(self, levels: Sequence[GridField], interpolant: str = DEFAULT_INTERPOLANT) -> None:
        """Args:
        levels: 1 (coarse) or 2 (coarse, fine) GridFields on one device.
        interpolant: h and grad h of the rows (services.poisson.queries.INTERPOLANTS).

        Raises:
            ValueError: not 1 or 2 levels, levels on different devices, a level below 2 nodes a
                side, or an unknown interpolant.
        """
        levels = tuple(levels)
        if len(levels) not in (1, 2):
            raise ValueError(f"BarrierRowKernel: expected 1 or 2 levels, got {len(levels)}")
        self._device = levels[0].device
        if any(level.device != self._device for level in levels):
            raise ValueError(f"BarrierRowKernel: levels on {[level.device for level in levels]}")
        self._packed = [pack_level(level, interpolant) for level in levels]
        self._on_host = wp.get_device(self._device).is_cpu
        device = self._device
        self._poses = wp.zeros(N_POSES, dtype=wp.mat44d, device=device)
        self._v0 = wp.zeros(N_POSES - 1, dtype=wp.vec3d, device=device)
        self._w = wp.zeros(N_POSES - 1, dtype=wp.vec3d, device=device)
        self._qd_prev = wp.zeros(N_POSES - 1, dtype=wp.float64, device=device)
        self._qdd_max = wp.zeros(N_POSES - 1, dtype=wp.float64, device=device)
        # [stale margin, rows' margin] (barrier_kernels.MARGIN_*); the host copy is the CPU array itself
        self._margins = wp.zeros(2, dtype=wp.float64, device=device)
        self._margin_values = self._margins.numpy() if self._on_host else np.zeros(2)
        self._n = -1
        self._n_rows = 0
        self._scalars: RowScalars | None = None
        self._sample_launch: HostLaunch | wp.Launch | None = None
        self._rows_launch: HostLaunch | wp.Launch | None = None
        self._bound: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def n_levels(self) -> int:
        return len(self._packed)

    @property
    def n_points(self) -> int:
        """N of the current layout (-1 before `set_samples`)."""
        return self._n

    @property
    def n_row_points(self) -> int:
        """M, the points with rows (those not on the fixed base)."""
        return self._n_rows

    @property
    def launches(self) -> tuple[HostLaunch | wp.Launch | None, HostLaunch | wp.Launch | None]:
        """The (sample, rows) launches of the current layout (HostLaunch on the CPU), None before one."""
        return self._sample_launch, self._rows_launch

    @property
    def bound(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The (G, rhs) arrays the rows are written into (`bind_rows`), None for the own buffers."""
        return self._bound

    def bind_rows(self, G: np.ndarray | None, rhs: np.ndarray | None) -> bool:
        """Write the rows into G (L M, 8) and rhs (L M,) (C-contiguous float64, CPU) from now on.

        The arrays are aliased, not copied: keep them alive while bound. A new
        sample layout (`set_samples` with other sizes) unbinds; None unbinds.

        Returns:
            True when bound; False (own buffers) for None, another shape, dtype or
            layout, or a field not on the CPU.
        """
        self._bound = None
        ok = (
            G is not None
            and rhs is not None
            and self._on_host
            and self._rows_launch is not None
            and G.shape == (self.n_levels * self._n_rows, 8)
            and rhs.shape == (G.shape[0],)
            and G.dtype == np.float64
            and rhs.dtype == np.float64
            and G.flags.c_contiguous
            and rhs.flags.c_contiguous
        )
        if ok:
            out_G = wp.array(G, dtype=wp.float64, copy=False, device=self._device)
            out_rhs = wp.array(rhs, dtype=wp.float64, copy=False, device=self._device)
            self._bound = (G, rhs)
            self._host_rows = BarrierRows(G=G, rhs=rhs)
        elif self._rows_launch is not None:
            out_G, out_rhs = self._G, self._rhs
            if self._on_host:
                self._host_rows = BarrierRows(G=self._G.numpy(), rhs=self._rhs.numpy())
        else:
            return False
        self._rows_launch.set_param_by_name("out_G", out_G)
        self._rows_launch.set_param_by_name("out_rhs", out_rhs)
        self._bound_arrays = (out_G, out_rhs)  # the launch keeps pointers only
        return ok

    def set_samples(self, local: np.ndarray, joint: np.ndarray) -> None:
        """The sample layout: points (N, 3) m in the frames of their joints (N,) int in 0..7.

        Points on joint 0 (the fixed base) get no rows: no command moves them.

        Raises:
            ValueError: shapes disagree or a joint index is out of range.
        """
        local = np.asarray(local, dtype=np.float64)
        joint = np.asarray(joint)
        if local.ndim != 2 or local.shape[1] != 3 or joint.shape != (local.shape[0],):
            raise ValueError(f"BarrierRowKernel.set_samples: local {local.shape} and joint {joint.shape}")
        if joint.size and (joint.min() < 0 or joint.max() >= N_POSES):
            raise ValueError(f"BarrierRowKernel.set_samples: joint indices must be in 0..{N_POSES - 1}")
        row_points = np.flatnonzero(joint > 0).astype(np.int32)
        n, device = local.shape[0], self._device
        if n != self._n or row_points.size != self._n_rows:
            self._allocate(n, row_points.size)
        self._local.assign(wp.array(local, dtype=wp.vec3d, device=device))
        self._joint.assign(wp.array(joint.astype(np.int32), dtype=wp.int32, device=device))
        self._row_points.assign(wp.array(row_points, dtype=wp.int32, device=device))

    def _allocate(self, n: int, n_rows: int) -> None:
        device, levels = self._device, self.n_levels
        self._local = wp.zeros(n, dtype=wp.vec3d, device=device)
        self._joint = wp.zeros(n, dtype=wp.int32, device=device)
        self._row_points = wp.zeros(n_rows, dtype=wp.int32, device=device)
        self._points = wp.zeros(n, dtype=wp.vec3d, device=device)
        self._level_h = wp.zeros((levels, n), dtype=wp.float64, device=device)
        self._h = wp.zeros(n, dtype=wp.float64, device=device)
        self._G = wp.zeros((levels * n_rows, 8), dtype=wp.float64, device=device)
        self._rhs = wp.zeros(levels * n_rows, dtype=wp.float64, device=device)
        # a placeholder for a single level: the kernels read it only when L = 2
        tables = [
            *self._packed[0].launch_args(),
            *self._packed[-1].launch_args(),
            self._packed[0].interpolant,
        ]
        sample_launch = wp.launch(
            barrier_kernels.sample_points,
            dim=n,
            inputs=[*tables, self._local, self._joint, self._poses, self._margins],
            outputs=[self._points, self._level_h, self._h],
            device=device,
            record_cmd=True,
        )
        rows_launch = wp.launch(
            barrier_kernels.barrier_rows,
            dim=n_rows,
            inputs=[
                *tables,
                self._points,
                self._level_h,
                self._joint,
                self._row_points,
                self._v0,
                self._w,
                self._qd_prev,
                self._qdd_max,
                wp.float64(1.0e-3),
                barrier_kernels.RowParams(),
                self._margins,
            ],
            outputs=[self._G, self._rhs],
            device=device,
            record_cmd=True,
        )
        self._sample_launch = HostLaunch(sample_launch) if self._on_host else sample_launch
        self._rows_launch = HostLaunch(rows_launch) if self._on_host else rows_launch
        if self._on_host:
            self._host_in = (self._poses.numpy(), self._v0.numpy(), self._w.numpy(), self._qd_prev.numpy())
            self._host_sampled = SampledPoints(
                points=self._points.numpy(), level_h=self._level_h.numpy(), h=self._h.numpy()
            )
            self._host_rows = BarrierRows(G=self._G.numpy(), rhs=self._rhs.numpy())
        self._n, self._n_rows = n, n_rows
        self._scalars, self._bound = None, None

    def sample(self, poses: np.ndarray, stale_margin: float) -> SampledPoints:
        """World points and field values for joint poses (8, 4, 4) (world; 0 = base).

        Raises:
            RuntimeError: `set_samples` was never called.
        """
        if self._sample_launch is None:
            raise RuntimeError("BarrierRowKernel.sample before set_samples")
        self._margin_values[barrier_kernels.MARGIN_STALE] = stale_margin
        if self._on_host:
            self._host_in[0][...] = poses
            self._sample_launch.launch()
            return self._host_sampled
        self._margins.assign(wp.array(self._margin_values, dtype=wp.float64, device=self._device))
        self._poses.assign(wp.array(np.ascontiguousarray(poses), dtype=wp.mat44d, device=self._device))
        self._sample_launch.launch()
        return SampledPoints(points=self._points.numpy(), level_h=self._level_h.numpy(), h=self._h.numpy())

    def rows(self, spatial: np.ndarray, qd_prev: np.ndarray, scalars: RowScalars) -> BarrierRows:
        """The rows at the last `sample`'s points for the spatial Jacobian (6, 7) there and the
        previous command qd_prev (7,) rad/s.

        Raises:
            RuntimeError: `sample` was never called for this layout.
        """
        if self._rows_launch is None:
            raise RuntimeError("BarrierRowKernel.rows before set_samples")
        last = self._scalars
        if scalars is not last:  # FieldBarrier hands the same object while nothing changed
            if last is None or scalars.launch_key != last.launch_key:
                self._rows_launch.set_param_by_name("dt", wp.float64(scalars.dt_s))
                self._rows_launch.set_param_by_name("params", scalars.kernel_params())
            if last is None or scalars.qdd_max != last.qdd_max:
                qdd_max = np.asarray(scalars.qdd_max, dtype=np.float64)
                self._qdd_max.assign(wp.array(qdd_max, device=self._device))
            self._scalars = scalars
        self._margin_values[barrier_kernels.MARGIN_ROWS] = scalars.margin
        if self._on_host:
            _, host_v0, host_w, host_qd = self._host_in
            host_v0[...] = spatial[:3].T
            host_w[...] = spatial[3:].T
            host_qd[...] = qd_prev
            self._rows_launch.launch()
            return self._host_rows
        device = self._device
        self._margins.assign(wp.array(self._margin_values, dtype=wp.float64, device=device))
        self._v0.assign(wp.array(np.ascontiguousarray(spatial[:3].T), dtype=wp.vec3d, device=device))
        self._w.assign(wp.array(np.ascontiguousarray(spatial[3:].T), dtype=wp.vec3d, device=device))
        self._qd_prev.assign(wp.array(np.asarray(qd_prev, dtype=np.float64), dtype=wp.float64, device=device))
        self._rows_launch.launch()
        return BarrierRows(G=self._G.numpy(), rhs=self._rhs.numpy())


class HostLaunch:
    """A recorded CPU launch, replayed through the kernel's entry point with its argument struct built once.

    `wp.Launch.launch` packs every argument into a fresh ctypes struct on each
    call (~5 us for these kernels, twice a tick). This packs it when a
    parameter is set (`set_param_by_name`) and then calls the same entry
    point, with the same bounds and struct, that warp's own CPU path
    (`invoke`) calls. It leans on warp internals (`Launch.params`, `.hooks`,
    the kernel's struct cache), so it checks what it needs and otherwise
    replays through `wp.Launch.launch`, as it does while a graph capture is active.
    """

    def __init__(self, launch: wp.Launch) -> None:
        self.recorded = launch
        self._call: Callable[[], object] | None = None
        self._direct = True  # whether to try the entry point

    @property
    def direct(self) -> bool:
        """Whether launches now go through the entry point with the packed struct (not warp's path)."""
        return self._call is not None

    def set_param_by_name(self, name: str, value: object) -> None:
        self.recorded.set_param_by_name(name, value)
        self._call = None

    def launch(self) -> None:
        call = self._call
        if call is not None:
            call()
            return
        self.recorded.launch()  # warp's own path; it also caches the struct type used below
        if self._direct:
            self._call = self._entry_point()
            self._direct = self._call is not None

    def _entry_point(self) -> Callable[[], object] | None:
        launch = self.recorded
        try:
            from warp._src import context as warp_context

            if not launch.device.is_cpu or launch.adjoint or launch.block_dim > 1:
                return None
            params = launch.params
            cached = launch.kernel._invoke_cache.get((tuple(type(p) for p in params[1:]), False))
            if cached is None:
                return None
            struct_type, fields = cached
            args = struct_type()
            for index, field in enumerate(fields):
                setattr(args, field[0], params[1 + index])
            forward, bounds = launch.hooks.forward, params[0]
        except (AttributeError, ImportError, TypeError, ValueError):
            return None
        bounds_ref, args_ref = ctypes.byref(bounds), ctypes.byref(args)
        runtime = warp_context.runtime

        def call(keep: tuple[object, ...] = (args, bounds, params)) -> object:  # keep: the struct's owners
            if runtime._apic_capture is not None:  # a graph capture records launches: warp's own path
                return launch.launch()
            return forward(bounds_ref, args_ref)

        return call
