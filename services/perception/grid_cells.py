"""Cell maths of a uniform grid on the host: cell centres, and the cells that points fall in.

Cell (i, j, k) of a grid with min corner m and edge e spans
m + e * [(i, j, k), (i + 1, j + 1, k + 1)); its centre is m + e * ((i, j, k) + 0.5).
"""

from __future__ import annotations

import numpy as np

from services.perception.config import OccupancyConfig


def cell_centres(min_corner: np.ndarray, edge_m: float, shape: tuple[int, int, int]) -> np.ndarray:
    """(nx, ny, nz, 3) float64 m, the centre of every cell (C order when reshaped to (-1, 3))."""
    corner = np.asarray(min_corner, dtype=float)
    axes = [corner[a] + edge_m * (np.arange(n) + 0.5) for a, n in enumerate(shape)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)


def hit_cells(
    points_world: np.ndarray, config: OccupancyConfig, keep_free: np.ndarray
) -> tuple[np.ndarray, int, int]:
    """(distinct flat cells hit, points outside the grid, points in kept-free cells) of (P, 3) points.

    A point p lies in cell floor((p - min_corner) / resolution); cells are half-open.
    """
    shape = config.shape
    cells = np.floor((points_world - np.asarray(config.min_corner_m)) / config.resolution_m)
    inside = np.all((cells >= 0) & (cells < np.asarray(shape)), axis=1)
    flat = np.ravel_multi_index(cells[inside].astype(np.intp).T, shape)
    in_target = keep_free.reshape(-1)[flat]
    outside = int(len(points_world) - len(flat))
    return np.unique(flat[~in_target]), outside, int(np.count_nonzero(in_target))
