"""Warp kernels of a depth image's preparation on the device (services/perception/sensor_frames.py).

On a GPU the host's numpy passes over a 640x480 image (flying pixels, the
clearing image, its tile bounds) cost more than the update itself, so the
Warp backend runs them here: `prepare_depth` drops the flying pixels and
writes the clearing image, `tile_bounds` the least and greatest clearing
depth of each tile. Both give exactly what the host functions give.
"""

from __future__ import annotations

import warp as wp


@wp.func
def has_depth(d: float) -> bool:
    """A valid depth for the flying-pixel test: finite and > 0 (no range limit)."""
    return wp.isfinite(d) and d > 0.0


@wp.func
def alike(d: float, r: int, c: int, raw: wp.array2d(dtype=wp.float32), jump: float) -> bool:
    """Pixel (r, c) is valid and within jump of depth d (NaN compares false, as numpy's does)."""
    e = raw[r, c]
    return has_depth(e) and wp.abs(e - d) <= jump


@wp.func
def is_flying(r: int, c: int, raw: wp.array2d(dtype=wp.float32), jump: float) -> bool:
    """`sensor_frames.flying_pixels` at (r, c): valid, some valid 4-neighbour, none within jump."""
    d = raw[r, c]
    if not has_depth(d):
        return False
    h = raw.shape[0]
    w = raw.shape[1]
    some = False
    near = False
    if c > 0:
        some = some or has_depth(raw[r, c - 1])
        near = near or alike(d, r, c - 1, raw, jump)
    if c + 1 < w:
        some = some or has_depth(raw[r, c + 1])
        near = near or alike(d, r, c + 1, raw, jump)
    if r > 0:
        some = some or has_depth(raw[r - 1, c])
        near = near or alike(d, r - 1, c, raw, jump)
    if r + 1 < h:
        some = some or has_depth(raw[r + 1, c])
        near = near or alike(d, r + 1, c, raw, jump)
    return some and not near


@wp.kernel
def prepare_depth(
    raw: wp.array2d(dtype=wp.float32),
    jump: float,
    max_range: float,
    returns: wp.array2d(dtype=wp.float32),
    clearing: wp.array2d(dtype=wp.float32),
):
    """The frame's returns with flying pixels NaN (jump <= 0: none dropped), and its clearing image.

    Launch dim = (H, W). raw: (H, W) float32 depth as received, read. returns: written, what
    `drop_flying_pixels` gives. clearing: written, `ReturnImage.clearing` of those returns (the
    depth where finite, > 0 and <= max_range, else 0).
    """
    r, c = wp.tid()
    d = raw[r, c]
    if jump > 0.0 and is_flying(r, c, raw, jump):
        d = wp.nan
    returns[r, c] = d
    if wp.isfinite(d) and d > 0.0 and d <= max_range:
        clearing[r, c] = d
    else:
        clearing[r, c] = 0.0


@wp.kernel
def tile_bounds(clearing: wp.array2d(dtype=wp.float32), tile: int, bounds: wp.array3d(dtype=wp.float32)):
    """`block_culling.TileBounds(clearing, tile)`'s low and high: bounds[0] / bounds[1] (th, tw).

    Launch dim = (ceil(H / tile), ceil(W / tile)). A tile cut by the image's edge takes the pixels
    it holds (the host's edge padding repeats them, which changes no minimum or maximum).
    """
    tr, tc = wp.tid()
    r0 = tr * tile
    c0 = tc * tile
    low = clearing[r0, c0]
    high = low
    for r in range(r0, wp.min(r0 + tile, clearing.shape[0])):
        for c in range(c0, wp.min(c0 + tile, clearing.shape[1])):
            v = clearing[r, c]
            low = wp.min(low, v)
            high = wp.max(high, v)
    bounds[0, tr, tc] = low
    bounds[1, tr, tc] = high
