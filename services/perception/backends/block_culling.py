"""Block culling of the forward-projection update: which blocks of cells a frame can clear.

The grid is cut into blocks of COARSE^3 cells, each cut into 2^3 blocks of
FINE^3 cells. Per frame every coarse block, then every fine block of a coarse
block that is neither, is classed from bounds on the box of its cell centres,
computed in float64 (camera corners in float32) with slack (DEPTH_SLACK_M,
ANGLE_SLACK_RAD, a pixel or beam) so that float32 rounding in the per-cell
test cannot cross them:

- skipped: no cell of it can pass the see-through test: no footprint can lie
  inside the image, or every pixel / beam that could hold a passing cell's
  test (a camera: the pixel nearest each cell's projection, which its
  footprint always holds; a LiDAR: the cone of the whole block) reports a
  surface no more than the margin beyond the block's nearest cell centre;
- all free (BLOCK_ALL): every cell passes: every footprint lies inside the
  image (elevation range) within the footprint cap, and every pixel / beam
  the block's footprints can cover reports a surface more than the margin
  beyond its farthest cell centre;
- tested (BLOCK_TEST): the rest; their cells take the exact per-cell test.

So an update over the listed fine blocks clears exactly the cells the
whole-grid update clears (tests/perception/test_bench_perception.py checks it
on the bench scene). `frame_blocks` here is the numpy statement of the classes;
the Warp backend computes the same bounds per block in the `classify_blocks`
kernel (kernels/culling.py, float64), which lists the same blocks
(tests/perception/test_cpu_fast_paths.py). Rectangle minima and maxima of the clearing image are
read from tiles of TILE x TILE pixels (beams): the tile rectangle holds the
query rectangle, which keeps both bounds conservative.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.perception.config import OccupancyConfig
from services.perception.projection import SeeThroughTest, inverse_transform, wrapped_columns
from services.perception.sensor_frames import DepthFrame, LidarFrame

COARSE = 8
FINE = 4
BLOCK_ALL = 1
BLOCK_TEST = 2
TILE = 4
# Levels of the square-minimum table of the per-cell test (squares up to 2^SQUARE_LEVELS a side).
SQUARE_LEVELS = 3
# Slack of the bounds against float32 rounding in the per-cell test (m, rad).
DEPTH_SLACK_M = 1e-4
ANGLE_SLACK_RAD = 1e-4
# A block nearer than this to a camera's image plane (m) is always tested.
MIN_BLOCK_DEPTH_M = 1e-3

_CORNERS = np.array([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)], dtype=float)
_CHILDREN = _CORNERS.astype(np.intp)


@dataclass(frozen=True)
class Boxes:
    """Equal boxes holding the cell centres of blocks (a grid's last blocks may hold fewer cells).

    Attributes:
        centre: (N, 3) m, the middle of each box.
        half_extent: (3,) m, half its edges.
    """

    centre: np.ndarray
    half_extent: np.ndarray

    def __getitem__(self, index: np.ndarray) -> Boxes:
        return Boxes(centre=self.centre[index], half_extent=self.half_extent)

    @property
    def half_diagonal(self) -> float:
        return float(np.linalg.norm(self.half_extent))


def _boxes(config: OccupancyConfig, edge: int) -> tuple[np.ndarray, Boxes]:
    """(blocks per axis (3,), boxes in C order of blocks) of `edge`^3-cell blocks."""
    counts = -(-np.asarray(config.shape) // edge)
    index = np.stack(np.meshgrid(*(np.arange(n) for n in counts), indexing="ij"), axis=-1).reshape(-1, 3)
    corner, res = np.asarray(config.min_corner_m, dtype=float), float(config.resolution_m)
    centre = corner + res * (index * edge + 0.5 * edge)
    return counts, Boxes(centre=centre, half_extent=np.full(3, 0.5 * res * (edge - 1)))


class GridBlocks:
    """The coarse and fine blocks of a grid (their boxes of cell centres), built once per grid."""

    def __init__(self, config: OccupancyConfig) -> None:
        self.coarse_counts, self.coarse = _boxes(config, COARSE)
        self.fine_counts, self.fine = _boxes(config, FINE)
        coarse = np.stack(np.unravel_index(np.arange(len(self.coarse.centre)), self.coarse_counts), axis=1)
        child = (COARSE // FINE) * coarse[:, None, :] + _CHILDREN  # (Nc, 8, 3)
        real = np.all(child < self.fine_counts, axis=2)
        flat = np.ravel_multi_index(tuple(np.minimum(child, self.fine_counts - 1).T), self.fine_counts).T
        self.children = np.where(real, flat, -1)  # (Nc, 8) fine blocks of each coarse block, -1: none
        self.fine_origins = (
            FINE * np.stack(np.unravel_index(np.arange(len(self.fine.centre)), self.fine_counts), axis=1)
        ).astype(np.int32)  # (Nf, 3) first cell (i, j, k) of each fine block

    def children_of(self, coarse: np.ndarray) -> np.ndarray:
        """The fine blocks (flat) of the coarse blocks `coarse`."""
        kids = self.children[coarse].ravel()
        return kids[kids >= 0]


def _min_rows(values: np.ndarray) -> np.ndarray:
    """(N,) minimum over the rows of (8, N)."""
    a = np.minimum(values[:4], values[4:])
    a = np.minimum(a[:2], a[2:])
    return np.minimum(a[0], a[1])


def _max_rows(values: np.ndarray) -> np.ndarray:
    """(N,) maximum over the rows of (8, N)."""
    a = np.maximum(values[:4], values[4:])
    a = np.maximum(a[:2], a[2:])
    return np.maximum(a[0], a[1])


def _sparse_tables(image: np.ndarray, levels: int, reduce: np.ufunc) -> np.ndarray:
    """Flat (levels + 1)^2 * H * W table: [(a, b), r, c] = reduce of image[r .. r + 2^a - 1, c .. c + 2^b - 1]
    (clipped to the image)."""
    h, w = image.shape
    tables = np.empty((levels + 1, levels + 1, h, w), dtype=image.dtype)
    for a in range(levels + 1):
        row = tables[a, 0]
        if a == 0:
            row[...] = image
        else:
            prev, step = tables[a - 1, 0], 1 << (a - 1)
            row[...] = prev
            if step < h:
                reduce(prev[: h - step], prev[step:], out=row[: h - step])
        for b in range(1, levels + 1):
            prev, step, cur = tables[a, b - 1], 1 << (b - 1), tables[a, b]
            cur[...] = prev
            if step < w:
                reduce(prev[:, : w - step], prev[:, step:], out=cur[:, : w - step])
    return tables.ravel()


class TileBounds:
    """Minima and maxima of an image over integer rectangles, rounded out to whole tiles.

    `low` / `high`: (ceil(rows / tile), ceil(columns / tile)) float32 minimum / maximum of each tile.
    `lowest` is <= a rectangle's minimum and `highest` >= its maximum; rectangles of more than
    MAX_TILES tiles a side get -inf and +inf.
    """

    MAX_TILES = 15
    _LEVELS = 3  # sparse-table levels: 2^(3 + 1) - 1 = 15 tiles a side
    _LOG2 = np.array([0, 0, 1, 1, 2, 2, 2, 2, 3, 3, 3, 3, 3, 3, 3, 3])

    def __init__(self, image: np.ndarray, tile: int) -> None:
        h, w = image.shape
        th, tw = -(-h // tile), -(-w // tile)
        padded = np.pad(image, ((0, th * tile - h), (0, tw * tile - w)), mode="edge")
        columns = padded.reshape(th * tile, tw, tile)
        low, high = columns[:, :, 0].copy(), columns[:, :, 0].copy()
        for q in range(1, tile):
            np.minimum(low, columns[:, :, q], out=low)
            np.maximum(high, columns[:, :, q], out=high)
        self.tile = tile
        self.low = low.reshape(th, tile, tw).min(axis=1)
        self.high = high.reshape(th, tile, tw).max(axis=1)
        self._shape = (th, tw)
        self._tables: dict[str, np.ndarray] = {}

    def table(self, which: str) -> np.ndarray:
        """The flat sparse table of the tile minima ("min") or maxima ("max"): (levels + 1)^2 x tiles."""
        if which not in self._tables:
            image, reduce = (self.low, np.minimum) if which == "min" else (self.high, np.maximum)
            self._tables[which] = _sparse_tables(image, self._LEVELS, reduce)
        return self._tables[which]

    def _query(
        self, which: str, r0: np.ndarray, r1: np.ndarray, c0: np.ndarray, c1: np.ndarray
    ) -> np.ndarray:
        table, reduce = self.table(which), np.minimum if which == "min" else np.maximum
        t, most = self.tile, self.MAX_TILES - 1
        tr0, tr1, tc0, tc1 = r0 // t, r1 // t, c0 // t, c1 // t
        large = (tr1 - tr0 > most) | (tc1 - tc0 > most)
        tr1, tc1 = np.minimum(tr1, tr0 + most), np.minimum(tc1, tc0 + most)
        la, lb = self._LOG2[tr1 - tr0 + 1], self._LOG2[tc1 - tc0 + 1]
        th, tw = self._shape
        base = (la * (self._LEVELS + 1) + lb) * (th * tw)
        ra, cb = tr1 - (1 << la) + 1, tc1 - (1 << lb) + 1
        top, bottom = base + tr0 * tw, base + ra * tw
        corners = reduce(
            reduce(table.take(top + tc0), table.take(top + cb)),
            reduce(table.take(bottom + tc0), table.take(bottom + cb)),
        )
        return np.where(large, -np.inf if which == "min" else np.inf, corners)

    def lowest(self, r0: np.ndarray, r1: np.ndarray, c0: np.ndarray, c1: np.ndarray) -> np.ndarray:
        """(P,) <= the minimum over rows r0..r1, columns c0..c1 (inclusive ints inside the image)."""
        return self._query("min", r0, r1, c0, c1)

    def highest(self, r0: np.ndarray, r1: np.ndarray, c0: np.ndarray, c1: np.ndarray) -> np.ndarray:
        """(P,) >= the maximum over rows r0..r1, columns c0..c1 (inclusive ints inside the image)."""
        return self._query("max", r0, r1, c0, c1)


def square_minima(image: np.ndarray, levels: int, out: np.ndarray | None = None) -> np.ndarray:
    """(levels + 1, H, W) float32: [a, r, c] = min of image[r .. r + 2^a - 1, c .. c + 2^a - 1].

    Entries whose square leaves the image hold a smaller square's minimum (never read by the
    footprint tests, whose squares lie inside their rectangles). out: an array of that shape and
    dtype to write (a caller's buffer reused from frame to frame), else a new one.
    """
    h, w = image.shape
    shape = (levels + 1, h, w)
    if out is None or out.shape != shape or out.dtype != np.float32:
        out = np.empty(shape, dtype=np.float32)
    out[0] = image
    rows = np.empty((h, w), dtype=np.float32)  # one level's minima along the rows
    for a in range(1, levels + 1):
        half, prev, cur = 1 << (a - 1), out[a - 1], out[a]
        if half < w:
            np.minimum(prev[:, : w - half], prev[:, half:], out=rows[:, : w - half])
            rows[:, w - half :] = prev[:, w - half :]
        else:
            rows[...] = prev
        if half < h:
            np.minimum(rows[: h - half], rows[half:], out=cur[: h - half])
            cur[h - half :] = rows[h - half :]
        else:
            cur[...] = rows
    return out


def camera_classes(
    boxes: Boxes, frame: DepthFrame, test: SeeThroughTest, tiles: TileBounds
) -> tuple[np.ndarray, np.ndarray]:
    """(skip, every) (N,) bool of the boxes in the camera (module docstring)."""
    R, t = inverse_transform(frame.world_T_camera)
    # float32 (errors ~1e-7 m, ~1e-4 px) against slack of 1e-4 m and a pixel: twice as fast.
    middle = (boxes.centre @ R.T + t).T.astype(np.float32)  # (3, N)
    offsets = (((2.0 * _CORNERS - 1.0) * boxes.half_extent) @ R.T).astype(
        np.float32
    )  # (8, 3) about the middle
    x, y, z = (middle[a][None, :] + offsets[:, a][:, None] for a in range(3))  # (8, N) each
    z_min, z_max = _min_rows(z), _max_rows(z)
    front = z_min > MIN_BLOCK_DEPTH_M
    z = np.where(front, z, np.float32(1.0))
    K = frame.K
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    u, v = x / z, y / z
    u_lo, u_hi = fx * _min_rows(u) + cx, fx * _max_rows(u) + cx
    v_lo, v_hi = fy * _min_rows(v) + cy, fy * _max_rows(v) + cy
    z_near = np.where(front, z_min, 1.0)
    z_far = np.maximum(z_max, MIN_BLOCK_DEPTH_M)
    h, w = frame.shape
    margin = test.margin_m
    # Skipped: the pixel nearest each cell's projection lies in its footprint, so no cell passes
    # when every such pixel that a passing footprint could hold is nearer than z_min + margin.
    ru, rv = test.radius_m * fx / z_far, test.radius_m * fy / z_far  # the least footprint half-widths
    window = (
        np.maximum(np.floor(v_lo - 0.5) - 1, np.maximum(np.floor(rv - 1.5), 0)),
        np.minimum(np.ceil(v_hi + 0.5) + 1, np.minimum(np.ceil(h - rv + 0.5), h - 1)),
        np.maximum(np.floor(u_lo - 0.5) - 1, np.maximum(np.floor(ru - 1.5), 0)),
        np.minimum(np.ceil(u_hi + 0.5) + 1, np.minimum(np.ceil(w - ru + 0.5), w - 1)),
    )
    empty = (window[0] > window[1]) | (window[2] > window[3])
    rows = np.clip(window[0], 0, h - 1), np.clip(window[1], 0, h - 1)
    columns = np.clip(window[2], 0, w - 1), np.clip(window[3], 0, w - 1)
    rect = (rows[0], np.maximum(rows[0], rows[1]), columns[0], np.maximum(columns[0], columns[1]))
    highest = tiles.highest(*(a.astype(np.intp) for a in rect))
    narrowest = 2.0 * test.radius_m * min(fx, fy) / z_far - 3.0
    blind = empty | (highest <= z_min + margin - DEPTH_SLACK_M) | (narrowest >= test.max_px)
    skip = (z_max < 0.0) | (front & blind)
    # All free: every footprint lies inside the image, within the cap, and beyond the margin.
    ru = np.maximum(test.radius_m * fx / z_near, 0.5)  # the greatest; the span is widened to hold round(u)
    rv = np.maximum(test.radius_m * fy / z_near, 0.5)
    c0, c1 = np.floor(u_lo - ru) - 1, np.ceil(u_hi + ru) + 1
    r0, r1 = np.floor(v_lo - rv) - 1, np.ceil(v_hi + rv) + 1
    inside = (c0 >= 0) & (c1 <= w - 1) & (r0 >= 0) & (r1 <= h - 1)
    fits = 2.0 * np.maximum(ru, rv) + 1.0 < test.max_px
    clip = [np.clip(a, 0, n - 1).astype(np.intp) for a, n in ((r0, h), (r1, h), (c0, w), (c1, w))]
    lowest = tiles.lowest(*clip)
    every = front & inside & fits & (lowest > z_max + margin + DEPTH_SLACK_M)
    return skip, every


def lidar_classes(
    boxes: Boxes, frame: LidarFrame, test: SeeThroughTest, tiles: TileBounds
) -> tuple[np.ndarray, np.ndarray]:
    """(skip, every) (N,) bool of the boxes in the LiDAR (module docstring); `tiles` of the doubled sweep.

    Every cell footprint of a box lies in the cone tangent to the sphere of
    radius half_diagonal + rho about the box's middle.
    """
    layout = frame.layout
    R, t = inverse_transform(frame.world_T_sensor)
    c = boxes.centre @ R.T + t
    dist = np.sqrt(np.einsum("ij,ij->i", c, c))
    rho, half = test.radius_m, boxes.half_diagonal
    near, far = dist - half, dist + half
    away = near > rho + 1e-6
    d_el, d_az, el0 = layout.elevation_step_rad, layout.azimuth_step_rad, layout.min_elevation_rad
    n_el, n_az = layout.shape
    el_top = el0 + d_el * (n_el - 1)
    safe = np.where(away, dist, 1.0)
    cone = np.arcsin(np.clip((half + rho) / safe, 0.0, 1.0)) + ANGLE_SLACK_RAD
    el = np.arcsin(np.clip(c[:, 2] / safe, -1.0, 1.0))
    az = np.mod(np.arctan2(c[:, 1], c[:, 0]), 2.0 * math.pi)
    i0 = np.maximum(np.floor((el - cone - el0) / d_el) - 1, 0)
    i1 = np.minimum(np.ceil((el + cone - el0) / d_el) + 1, n_el - 1)
    polar = np.abs(el) + cone >= 0.5 * math.pi - ANGLE_SLACK_RAD
    spread = np.arcsin(np.clip(np.sin(cone) / np.maximum(np.cos(el), 1e-6), 0.0, 1.0))
    k0 = np.floor((az - spread) / d_az) - 1
    k1 = np.ceil((az + spread) / d_az) + 1
    full = polar | (k1 - k0 + 1 >= n_az)
    k0 = np.where(full, 0, k0)
    k1 = np.where(full, n_az - 1, k1)
    start = np.mod(k0, n_az)
    rows = (np.clip(i0, 0, n_el - 1).astype(np.intp), np.clip(i1, 0, n_el - 1).astype(np.intp))
    window = (*rows, start.astype(np.intp), (start + k1 - k0).astype(np.intp))
    lowest, highest = tiles.lowest(*window), tiles.highest(*window)
    margin = test.margin_m
    skip = away & ((i0 > i1) | (highest <= near + margin - DEPTH_SLACK_M))
    # Every cell's cone is nonempty in elevation and azimuth, within the cap, and clear of the poles.
    a_min = np.arcsin(np.clip(rho / np.maximum(far, 1e-6), 0.0, 1.0))
    a_max = np.arcsin(np.clip(rho / np.where(away, near, 1.0), 0.0, 1.0))
    wide_enough = 2.0 * a_min >= (1.0 + 1e-3) * max(d_el, d_az)
    within = (el - cone >= el0 + ANGLE_SLACK_RAD) & (el + cone <= el_top - ANGLE_SLACK_RAD)
    cap = min(test.max_px, n_az)
    fits = (2.0 * a_max / d_el + 1.0 < test.max_px) & (2.0 * spread / d_az + 1.0 < cap) & ~full
    every = away & wide_enough & within & fits & (lowest > far + margin + DEPTH_SLACK_M)
    return skip, every


def update_clearing(frame: DepthFrame | LidarFrame, test: SeeThroughTest) -> np.ndarray:
    """The clearing image the per-cell test reads: a camera's, or a LiDAR's with its first
    azimuths repeated after the last (`projection.wrapped_columns`)."""
    if isinstance(frame, DepthFrame):
        return frame.clearing
    return wrapped_columns(frame.clearing, min(test.max_px, frame.layout.n_azimuth))


def frame_tiles(frame: DepthFrame | LidarFrame) -> TileBounds:
    """TILE x TILE bounds of the frame's clearing image (a LiDAR's repeated once whole, for wrapping)."""
    if isinstance(frame, DepthFrame):
        return TileBounds(frame.clearing, TILE)
    return TileBounds(np.concatenate([frame.clearing, frame.clearing], axis=1), TILE)


def frame_blocks(
    blocks: GridBlocks, frame: DepthFrame | LidarFrame, test: SeeThroughTest, tiles: TileBounds
) -> tuple[np.ndarray, np.ndarray]:
    """(origins (M, 3), modes (M,)) int32 of the fine blocks the frame may clear.

    tiles: `frame_tiles(frame)`. origins: the first cell (i, j, k) of each listed
    block. modes: BLOCK_ALL or BLOCK_TEST.
    """

    def classes(boxes: Boxes) -> tuple[np.ndarray, np.ndarray]:
        if isinstance(frame, DepthFrame):
            return camera_classes(boxes, frame, test, tiles)
        return lidar_classes(boxes, frame, test, tiles)

    skip, every = classes(blocks.coarse)
    all_fine = blocks.children_of(np.flatnonzero(every))
    candidates = blocks.children_of(np.flatnonzero(~skip & ~every))
    fine_skip, fine_every = classes(blocks.fine[candidates])
    listed = np.concatenate([all_fine, candidates[~fine_skip]])
    modes = np.concatenate(
        [np.full(len(all_fine), BLOCK_ALL), np.where(fine_every[~fine_skip], BLOCK_ALL, BLOCK_TEST)]
    )
    return blocks.fine_origins[listed], modes.astype(np.int32)
