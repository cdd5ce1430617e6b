"""Host side of `barrier_kernels.barrier_rows`: buffers and a recorded launch for one field.

Built once per field (`set_field`): the levels' node gradients are packed and
the kernel's arguments fixed, so a tick writes q-dependent inputs (joint
poses, spatial Jacobian, margin) into preallocated arrays and replays one
launch. On the CPU the inputs and outputs are numpy views of the warp arrays.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import warp as wp

from services.filter import barrier_kernels
from services.poisson.queries import GridField, pack_level

N_POSES = 8  # the base and the seven joint frames


@dataclass(frozen=True, kw_only=True)
class BarrierRows:
    """One run's outputs, host float64 (CPU: views of the buffers, overwritten by the next run).

    Attributes:
        points: (N, 3) world sample positions (m).
        h: (N,) composed h minus the margin.
        G: (L N, 8) rows on z = [qd, slack], row l N + n for level l, point n.
        rhs: (L N,) right-hand sides.
    """

    points: np.ndarray
    h: np.ndarray
    G: np.ndarray
    rhs: np.ndarray


class BarrierRowKernel:
    """The rows of one (1- or 2-level) field for a sample layout, one recorded launch per `run`."""

    def __init__(self, levels: Sequence[GridField]) -> None:
        """Args:
        levels: 1 (coarse) or 2 (coarse, fine) GridFields on one device.

        Raises:
            ValueError: not 1 or 2 levels, levels on different devices, or a level below 2 nodes a side.
        """
        levels = tuple(levels)
        if len(levels) not in (1, 2):
            raise ValueError(f"BarrierRowKernel: expected 1 or 2 levels, got {len(levels)}")
        self._device = levels[0].device
        if any(level.device != self._device for level in levels):
            raise ValueError(f"BarrierRowKernel: levels on {[level.device for level in levels]}")
        self._packed = [pack_level(level) for level in levels]
        self._on_host = wp.get_device(self._device).is_cpu
        self._poses = wp.zeros(N_POSES, dtype=wp.mat44d, device=self._device)
        self._v0 = wp.zeros(N_POSES - 1, dtype=wp.vec3d, device=self._device)
        self._w = wp.zeros(N_POSES - 1, dtype=wp.vec3d, device=self._device)
        self._n = -1
        self._args: dict[str, float] = {}
        self._launch: wp.Launch | None = None

    @property
    def n_levels(self) -> int:
        return len(self._packed)

    @property
    def n_points(self) -> int:
        """N of the current layout (-1 before `set_samples`)."""
        return self._n

    def set_samples(self, local: np.ndarray, joint: np.ndarray) -> None:
        """The sample layout: points (N, 3) m in the frames of their joints (N,) int in 0..7.

        Raises:
            ValueError: shapes disagree or a joint index is out of range.
        """
        local = np.asarray(local, dtype=np.float64)
        joint = np.asarray(joint)
        if local.ndim != 2 or local.shape[1] != 3 or joint.shape != (local.shape[0],):
            raise ValueError(f"BarrierRowKernel.set_samples: local {local.shape} and joint {joint.shape}")
        if joint.size and (joint.min() < 0 or joint.max() >= N_POSES):
            raise ValueError(f"BarrierRowKernel.set_samples: joint indices must be in 0..{N_POSES - 1}")
        n, device = local.shape[0], self._device
        if n != self._n:
            self._allocate(n)
        self._local.assign(wp.array(local, dtype=wp.vec3d, device=device))
        self._joint.assign(wp.array(joint.astype(np.int32), dtype=wp.int32, device=device))

    def _allocate(self, n: int) -> None:
        device, rows = self._device, self.n_levels * n
        self._local = wp.zeros(n, dtype=wp.vec3d, device=device)
        self._joint = wp.zeros(n, dtype=wp.int32, device=device)
        self._points = wp.zeros(n, dtype=wp.vec3d, device=device)
        self._h = wp.zeros(n, dtype=wp.float64, device=device)
        self._G = wp.zeros((rows, 8), dtype=wp.float64, device=device)
        self._rhs = wp.zeros(rows, dtype=wp.float64, device=device)
        fine = self._packed[
            -1
        ]  # a placeholder for a single level: the kernel reads it only when n_levels = 2
        self._launch = wp.launch(
            barrier_kernels.barrier_rows,
            dim=n,
            inputs=[
                *self._packed[0].launch_args(),
                *fine.launch_args(),
                self._local,
                self._joint,
                self._poses,
                self._v0,
                self._w,
                wp.float64(1.0),
                wp.float64(0.0),
                self.n_levels,
            ],
            outputs=[self._points, self._h, self._G, self._rhs],
            device=device,
            record_cmd=True,
        )
        if self._on_host:
            self._host_inputs = (self._poses.numpy(), self._v0.numpy(), self._w.numpy())
            self._host_out = BarrierRows(
                points=self._points.numpy(), h=self._h.numpy(), G=self._G.numpy(), rhs=self._rhs.numpy()
            )
        self._n = n
        self._args = {}

    def run(self, poses: np.ndarray, spatial: np.ndarray, alpha: float, margin: float) -> BarrierRows:
        """The rows for joint poses (8, 4, 4) (world; 0 = base) and the spatial Jacobian (6, 7) at q.

        Raises:
            RuntimeError: `set_samples` was never called.
        """
        if self._launch is None:
            raise RuntimeError("BarrierRowKernel.run before set_samples")
        if self._args.get("alpha") != alpha:
            self._launch.set_param_by_name("alpha", wp.float64(alpha))
            self._args["alpha"] = alpha
        if self._args.get("margin") != margin:
            self._launch.set_param_by_name("margin", wp.float64(margin))
            self._args["margin"] = margin
        if self._on_host:
            host_poses, host_v0, host_w = self._host_inputs
            host_poses[...] = poses
            host_v0[...] = spatial[:3].T
            host_w[...] = spatial[3:].T
            self._launch.launch()
            return self._host_out
        self._poses.assign(wp.array(np.ascontiguousarray(poses), dtype=wp.mat44d, device=self._device))
        self._v0.assign(wp.array(np.ascontiguousarray(spatial[:3].T), dtype=wp.vec3d, device=self._device))
        self._w.assign(wp.array(np.ascontiguousarray(spatial[3:].T), dtype=wp.vec3d, device=self._device))
        self._launch.launch()
        return BarrierRows(
            points=self._points.numpy(), h=self._h.numpy(), G=self._G.numpy(), rhs=self._rhs.numpy()
        )
