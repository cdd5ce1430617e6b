"""A cheap all-finite test for the filter's per-tick float arrays.

`np.isfinite(a).all()` allocates a mask and reduces it: ~5 us for the field
barrier's 2800 right-hand sides. A dot product with zeros answers the same
question in one BLAS pass: 0 * x is (+-)0 for every finite x and NaN for an
infinite or NaN x, and a NaN term makes the sum NaN, so a . 0 is finite
exactly when every entry of a is.
"""

from __future__ import annotations

import math

import numpy as np

_ZEROS: dict[int, np.ndarray] = {}
_MAX_SIZES = 32  # distinct sizes kept; the filter uses a handful (7, 8, the rows of a layout)


def all_finite(array: np.ndarray) -> bool:
    """True when every entry of the float64 `array` (any shape) is finite, as np.isfinite(array).all()."""
    flat = array.reshape(-1)
    zeros = _ZEROS.get(flat.shape[0])
    if zeros is None:
        if len(_ZEROS) >= _MAX_SIZES:
            return bool(np.isfinite(flat).all())
        zeros = _ZEROS[flat.shape[0]] = np.zeros(flat.shape[0])
    return math.isfinite(flat.dot(zeros))
