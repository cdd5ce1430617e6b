"""Jacobians of points fixed on the links of a serial arm, in the compact spatial form.

For a point p (world, m) rigidly attached to the link of joint j, the world
velocity is v_p = sum over joints k <= j of (v0_k + w_k x p) qd_k, where the
column k = [v0_k; w_k] of the arm's spatial Jacobian (world frame, 6 x 7) is
joint k's twist: w_k its angular velocity per rad/s and v0_k the velocity of
the point at the world origin moving with joint k. So N point Jacobians need
one 6 x 7 matrix, the points and a (N, 7) mask of the joints each point
depends on, and a barrier row grad^T J_p is [grad, p x grad] @ [v0; w]
(one matmul for every point and level).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, kw_only=True)
class ChainPointJacobians:
    """World-frame Jacobians of N points on an arm with J joints.

    Attributes:
        points: (N, 3) world positions, m.
        spatial: (6, J) world spatial Jacobian [v0 (m/rad); w (rad/rad)], see the module docstring.
        mask: (N, J) float, 1 where the point moves with that joint, else 0.
    """

    points: np.ndarray
    spatial: np.ndarray
    mask: np.ndarray

    @property
    def count(self) -> int:
        return int(self.points.shape[0])

    @property
    def n_joints(self) -> int:
        return int(self.spatial.shape[1])

    def dense(self) -> np.ndarray:
        """(N, 3, J) point Jacobians d p / d q, m/rad."""
        v0, w = self.spatial[:3], self.spatial[3:]
        p = self.points
        cross = np.stack(
            [
                np.outer(p[:, 2], w[1]) - np.outer(p[:, 1], w[2]),
                np.outer(p[:, 0], w[2]) - np.outer(p[:, 2], w[0]),
                np.outer(p[:, 1], w[0]) - np.outer(p[:, 0], w[1]),
            ],
            axis=1,
        )  # (w_k x p) = -(p x w_k)
        return (v0[None] + cross) * self.mask[:, None, :]

    def project(self, grad: np.ndarray) -> np.ndarray:
        """(L, N, J): grad[l, n]^T J_n for gradients grad (L, N, 3) at the points."""
        grad = np.asarray(grad, dtype=np.float64)
        levels, n = grad.shape[0], grad.shape[1]
        px, py, pz = self.points[:, 0], self.points[:, 1], self.points[:, 2]
        gx, gy, gz = grad[..., 0], grad[..., 1], grad[..., 2]
        stacked = np.empty((levels, n, 6))
        stacked[..., :3] = grad
        # p x g: its dot with w_k equals g . (w_k x p)
        stacked[..., 3] = py * gz - pz * gy
        stacked[..., 4] = pz * gx - px * gz
        stacked[..., 5] = px * gy - py * gx
        rows = stacked @ self.spatial
        rows *= self.mask
        return rows
