"""Joint-state history: the arm's q at a sensor frame's stamp, by linear interpolation."""

from __future__ import annotations

import bisect
import math

import numpy as np

from vlpsa import fr3


class StaleStampError(ValueError):
    """A stamp the history cannot answer: before its oldest state, or too far after its newest."""


class JointStateHistory:
    """Time-ordered (t, q) pairs over the last `horizon_s` seconds.

    `at(t)` interpolates linearly between the two states around t; a t up to
    `max_extrapolation_s` after the newest state gets the newest state.
    """

    def __init__(self, horizon_s: float, max_extrapolation_s: float) -> None:
        self.horizon_s = float(horizon_s)
        self.max_extrapolation_s = float(max_extrapolation_s)
        self._t: list[float] = []
        self._q: list[np.ndarray] = []

    def __len__(self) -> int:
        return len(self._t)

    @property
    def newest_s(self) -> float | None:
        return self._t[-1] if self._t else None

    @property
    def oldest_s(self) -> float | None:
        return self._t[0] if self._t else None

    def add(self, t_s: float, q: np.ndarray) -> None:
        """Append a state; one at the newest stamp replaces it.

        Raises:
            ValueError: non-finite t or q, q not (7,), or t before the newest state.
        """
        q = np.asarray(q, dtype=float)
        if q.shape != (fr3.N_JOINTS,) or not np.all(np.isfinite(q)):
            raise ValueError(f"joint state: q must be finite with shape (7,), got {q.tolist()}")
        if not math.isfinite(t_s):
            raise ValueError(f"joint state: stamp must be finite, got {t_s!r}")
        if self._t and t_s < self._t[-1]:
            raise ValueError(f"joint state: stamp {t_s:.6f} s is before the newest one {self._t[-1]:.6f} s")
        if self._t and t_s == self._t[-1]:
            self._q[-1] = q
            return
        self._t.append(float(t_s))
        self._q.append(q)
        cut = bisect.bisect_left(self._t, t_s - self.horizon_s)
        if cut > 256 or cut == len(self._t) - 1:  # trim in batches, but always keep the newest
            del self._t[:cut]
            del self._q[:cut]

    def at(self, t_s: float) -> np.ndarray:
        """(7,) rad, q at t_s.

        Raises:
            StaleStampError: no state yet, t_s before the oldest kept one (or beyond the
                horizon), or more than max_extrapolation_s after the newest.
        """
        if not self._t:
            raise StaleStampError(f"no joint state yet for the frame at {t_s:.3f} s")
        newest = self._t[-1]
        oldest = max(self._t[0], newest - self.horizon_s)
        if t_s < oldest:
            raise StaleStampError(f"frame at {t_s:.3f} s is older than the joint history ({oldest:.3f} s)")
        if t_s > newest + self.max_extrapolation_s:
            raise StaleStampError(
                f"frame at {t_s:.3f} s is {t_s - newest:.3f} s after the newest joint state "
                f"(at most {self.max_extrapolation_s:.3f} s)"
            )
        if t_s >= newest:
            return self._q[-1].copy()
        i = bisect.bisect_right(self._t, t_s)
        t0, t1 = self._t[i - 1], self._t[i]
        w = (t_s - t0) / (t1 - t0)
        return (1.0 - w) * self._q[i - 1] + w * self._q[i]
