"""The tracking CLF: one slacked row pulling the TCP onto x_d(t).

With e = [p_d - p; log(R_d R^T)] (m; rad, rotation vector in world) and
V = 0.5 e^T K e, K = diag(k_p I3, k_r I3):

    dV/dt = e^T K (xdot_d - J qd),

exactly (not only for small errors): for the rotation part, e_r is the axis
of R_d R^T, so e_r^T de_r/dt = e_r^T (w_d - w). The CLF condition
dV/dt <= -gamma V + delta is affine in z = [qd, slack]:

    -(J^T K e)^T qd - delta <= -gamma V - e^T K xdot_d.

The row is divided by c = max(|J^T K e|, eps), which leaves its feasible set
unchanged and makes the QP slack s = delta / c a joint-speed-like quantity
(rad/s): then the trade-off between slack and motion no longer depends on the
size of the error (without scaling, a quadratically small row makes the slack
cheap near the target and lets the feed-forward leak). Diagnostics report
delta = c * s in V-rate units.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from services.filter.config import TrackingConfig
from services.filter.constraints.base import N_QD, N_VARS, SLACK_INDEX, Inequality
from services.filter.trajectory import DesiredState

_ROW_SCALE_EPS = 1e-6

try:  # np.linalg.solve's LAPACK gufunc itself (numpy is pinned; the wrapper is the fallback)
    from numpy.linalg._umath_linalg import solve1 as _solve1
except ImportError:  # pragma: no cover - another numpy layout
    _solve1 = None


@dataclass(frozen=True, kw_only=True)
class ClfRows:
    """The tracking rows of one tick and what went into them.

    Attributes:
        inequality: 2 rows on z: the scaled CLF row, then slack >= 0.
        error: (6,) e = [p_d - p (m); rotation vector (rad)].
        value: V = 0.5 e^T K e.
        row_scale: c, the CLF row's divisor (delta = c * slack).
        nominal_qd: (7,) rad/s, qd_nom: the damped least-squares resolved rate
            J^T (J J^T + lambda^2 I)^-1 (xdot_d + gain e) the objective pulls towards.
    """

    inequality: Inequality
    error: np.ndarray
    value: float
    row_scale: float
    nominal_qd: np.ndarray

    def tracking_command(self, joint_velocity_weight: float, slack_weight: float) -> tuple[np.ndarray, float]:
        """(qd (7,) rad/s, slack): the filter QP's optimum under these CLF rows alone, in closed form.

        The command the filter sends when no limit or barrier row is active:
        min 0.5 w |qd - qd_nom|^2 + 0.5 p s^2 s.t. g . qd - s <= rhs, s >= 0.
        qd_nom itself when it meets the CLF row; else, with excess = g . qd_nom - rhs > 0,
        mu = excess / (|g|^2 / w + 1 / p), qd = qd_nom - mu g / w and s = mu / p.
        (qd_nom is the damped least-squares rate, so near the target it can miss
        the CLF by a hair; this is the pure tracking command, before any safety row.)

        Args:
            joint_velocity_weight: w.
            slack_weight: p.
        """
        g = self.inequality.G[0, :N_QD]
        excess = float(g.dot(self.nominal_qd) - self.inequality.h[0])
        if excess <= 0.0:
            return self.nominal_qd.copy(), 0.0
        mu = excess / (float(g.dot(g)) / joint_velocity_weight + 1.0 / slack_weight)
        return self.nominal_qd - (mu / joint_velocity_weight) * g, mu / slack_weight

    @property
    def position_error_m(self) -> float:
        return float(np.linalg.norm(self.error[:3]))

    @property
    def rotation_error_rad(self) -> float:
        return float(np.linalg.norm(self.error[3:]))


class ClfTracking:
    """Builds the CLF rows from the TCP pose, its Jacobian and x_d(t)."""

    def __init__(self, config: TrackingConfig) -> None:
        self._config = config
        self._k = np.concatenate([np.full(3, config.position_weight), np.full(3, config.rotation_weight)])
        # per-tick constants: lambda^2 I of the damped inverse, and the CLF rows' fixed entries
        self._damping_eye = config.damping**2 * np.eye(6)
        self._rows_template = np.zeros((2, N_VARS))
        self._rows_template[:, SLACK_INDEX] = -1.0
        self._clf_rate = float(config.clf_rate)
        self._nominal_gain = float(config.nominal_gain)

    @property
    def weights(self) -> np.ndarray:
        """(6,) diagonal of K."""
        return self._k.copy()

    @staticmethod
    def pose_error(position: np.ndarray, rotation: np.ndarray, desired: DesiredState) -> np.ndarray:
        """(6,) e = [p_d - p; log(R_d R^T)], world frame, m and rad."""
        return np.concatenate([desired.position - position, pin.log3(desired.rotation @ rotation.T)])

    def compute(
        self, position: np.ndarray, rotation: np.ndarray, jacobian: np.ndarray, desired: DesiredState
    ) -> ClfRows:
        """CLF rows for one tick.

        Args:
            position: (3,) TCP position in world, m.
            rotation: (3, 3) TCP rotation in world.
            jacobian: (6, 7) world-aligned TCP Jacobian [linear; angular].
            desired: x_d and its twist at this tick.
        """
        # the same operations as pose_error, into one buffer
        error = np.empty(6)
        np.subtract(desired.position, position, out=error[:3])
        # ndarray.dot: the BLAS calls of `@` (the same numbers) without the matmul ufunc's overhead
        error[3:] = pin.log3(desired.rotation.dot(rotation.T))
        k_e = self._k * error
        value = 0.5 * float(error.dot(k_e))
        a = jacobian.T.dot(k_e)  # dV/dt = k_e . xdot_d - a . qd
        scale = max(math.sqrt(float(a.dot(a))), _ROW_SCALE_EPS)  # = np.linalg.norm(a), without its overhead
        twist = desired.twist
        rhs = (-self._clf_rate * value - float(k_e.dot(twist))) / scale
        G = self._rows_template.copy()
        np.divide(a, -scale, out=G[0, :N_QD])  # = -a / scale: IEEE division is sign-symmetric
        return ClfRows(
            inequality=Inequality(G=G, h=np.array([rhs, 0.0])),
            error=error,
            value=value,
            row_scale=scale,
            nominal_qd=self._nominal(jacobian, twist + self._nominal_gain * error),
        )

    def _nominal(self, jacobian: np.ndarray, twist: np.ndarray) -> np.ndarray:
        """J^T (J J^T + lambda^2 I)^-1 twist.

        np.linalg.solve's own LAPACK kernel (gesv), called without its Python
        wrapper (~4 us a tick): J J^T + lambda^2 I is symmetric positive definite
        (damping > 0, TrackingConfig checks it), so the wrapper's singular-matrix
        error cannot occur, and a non-finite J gives a non-finite command, which
        the filter's row check rejects.
        """
        system = jacobian.dot(jacobian.T)
        system += self._damping_eye
        if _solve1 is None:  # pragma: no cover
            return jacobian.T.dot(np.linalg.solve(system, twist))
        return jacobian.T.dot(_solve1(system, twist, signature="dd->d"))
