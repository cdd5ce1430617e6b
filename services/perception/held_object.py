"""Held-object carving: a grasped object's d-inflated box, cut down to what observations still support.

At grasp time the object is known only as a box B (in the hand frame) that
holds it even if it slips by up to d: the bounding box of the grasp event's
samples, which cover the d-inflated bounding box (paper: Grasp-triggered Sample
Injection). B is cut into cubes of `voxel_m`. A cube is carved away once
`min_free_observations` frames have seen through all of it: every pixel (beam)
of its footprint reports a surface more than half its diagonal +
`carve_margin_m` beyond its centre (the forward-projection test of the map,
services/perception/projection.py). Cubes that no sensor sees into (inside the
object, behind the fingers) are never carved, so the volume keeps the object.

The published volume is the set of cube centres on its boundary (a kept cube
with a carved or outside face neighbour): every point of the boundary of the
union of kept cubes lies within `cover_radius_m` = sqrt(3) / 2 * voxel_m of one,
an epsilon-cover in the sense of the safety filter's samples.
"""

from __future__ import annotations

import math

import numpy as np

from services.perception.grid_cells import cell_centres
from services.perception.projection import SeeThroughTest, sees_through
from services.perception.sensor_frames import DepthFrame, LidarFrame


class HeldObjectVolume:
    """The carved volume of one held object, in the hand frame.

    Args:
        name: the object.
        box_min, box_max: (3,) m, the d-inflated box in the hand frame.
        voxel_m: cube edge (m).
        carve_margin_m: extra depth margin (m) of the see-through test.
        min_free_observations: see-through frames that carve a cube.
        max_footprint_px: footprint cap of the test (pixels or beams per axis).
    """

    def __init__(
        self,
        name: str,
        box_min: np.ndarray,
        box_max: np.ndarray,
        *,
        voxel_m: float,
        carve_margin_m: float,
        min_free_observations: int,
        max_footprint_px: int = 32,
    ) -> None:
        lo, hi = np.asarray(box_min, dtype=float), np.asarray(box_max, dtype=float)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(np.isfinite(lo) & np.isfinite(hi) & (hi > lo)):
            raise ValueError(f"held object {name!r}: box must be finite with max > min, got {lo}, {hi}")
        self.name = name
        self.voxel_m = float(voxel_m)
        self.carve_margin_m = float(carve_margin_m)
        self.min_free_observations = int(min_free_observations)
        self.max_footprint_px = int(max_footprint_px)
        counts = np.maximum(1, np.ceil((hi - lo) / self.voxel_m - 1e-6).astype(int))
        self.shape: tuple[int, int, int] = (int(counts[0]), int(counts[1]), int(counts[2]))
        start = 0.5 * (lo + hi) - 0.5 * self.voxel_m * counts  # centred on the box, covering it
        self.centres_hand = cell_centres(start, self.voxel_m, self.shape).reshape(-1, 3)
        self._free_counts = np.zeros(len(self.centres_hand), dtype=np.int32)

    @classmethod
    def from_samples(cls, name: str, samples_hand: np.ndarray, **kwargs: float | int) -> HeldObjectVolume:
        """The volume of the bounding box of the grasp event's samples (M, 3) in the hand frame."""
        points = np.asarray(samples_hand, dtype=float)
        if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0 or not np.all(np.isfinite(points)):
            raise ValueError(f"held object {name!r}: samples must be finite (M, 3), got shape {points.shape}")
        return cls(name, points.min(axis=0), points.max(axis=0), **kwargs)  # type: ignore[arg-type]

    @property
    def cover_radius_m(self) -> float:
        return 0.5 * math.sqrt(3.0) * self.voxel_m

    @property
    def kept(self) -> np.ndarray:
        """(C,) bool, the cubes still in the volume."""
        return self._free_counts < self.min_free_observations

    @property
    def kept_fraction(self) -> float:
        return float(np.count_nonzero(self.kept)) / len(self.kept)

    def _world(self, world_T_hand: np.ndarray) -> np.ndarray:
        T = np.asarray(world_T_hand, dtype=float)
        return self.centres_hand @ T[:3, :3].T + T[:3, 3]

    def carve(self, frame: DepthFrame | LidarFrame, world_T_hand: np.ndarray) -> int:
        """Count a see-through for every cube the frame sees through; returns the cubes newly carved."""
        half = self.cover_radius_m
        test = SeeThroughTest(
            margin_m=half + self.carve_margin_m, radius_m=half, max_px=self.max_footprint_px
        )
        free = sees_through(self._world(world_T_hand), frame, test)
        before = np.count_nonzero(self.kept)
        self._free_counts[free] += 1
        return int(before - np.count_nonzero(self.kept))

    def boundary_points_hand(self) -> np.ndarray:
        """(B, 3) m, centres of the kept cubes with a carved or outside face neighbour (hand frame)."""
        kept = self.kept.reshape(self.shape)
        padded = np.pad(kept, 1, constant_values=False)
        interior = kept.copy()
        for axis in range(3):
            for shift in (-1, 1):
                interior &= np.roll(padded, shift, axis=axis)[1:-1, 1:-1, 1:-1]
        boundary = kept & ~interior
        return self.centres_hand[boundary.ravel()]
