"""Rotation conversions shared by the services (numpy only)."""

from __future__ import annotations

import numpy as np


def quat_wxyz_to_rotation(quat_wxyz: np.ndarray) -> np.ndarray:
    """(3, 3) rotation matrix of a quaternion [w, x, y, z] (normalised first).

    Raises:
        ValueError: a zero or non-finite quaternion.
    """
    q = np.asarray(quat_wxyz, dtype=float)
    norm = float(np.linalg.norm(q))
    if q.shape != (4,) or not np.isfinite(norm) or norm == 0.0:
        raise ValueError(f"quaternion [w, x, y, z] must be 4 finite values, not all 0; got {quat_wxyz!r}")
    w, x, y, z = q / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )
