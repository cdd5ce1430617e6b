"""Task-target clearing: the cells of the pick and place boxes, which the map must not mark.

The arm has to touch what it picks and where it places, so those cells must
not be obstacles (paper: target bounding boxes clear the occupancy map). A
target is an oriented box (centre, rotation, half extents) grown by a margin.

The pick box grows by `pick_margin_m` on every side, so it takes the support
surface under the object down to that depth and the space around the object,
where the fingers close; every cell that touches it is kept free: it overlaps
the box along each of the box's three axes (the cell's extent along box axis a
is (resolution / 2) * sum_j |R_ja|; exact for axis-aligned boxes, a slight
superset for rotated ones). The place box is the container's inner volume
(from the task), grown by `place_margin_m`; only the cells whose centres lie
inside it are kept free: the container's floor, where the object is set down,
but not its walls, which the carried object must still avoid.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.perception.config import OccupancyConfig, TargetClearingConfig
from vlpsa.rotations import quat_wxyz_to_rotation
from vlpsa.types import Pose, TaskSpec


@dataclass(frozen=True, kw_only=True)
class TargetBox:
    """An oriented box in world.

    Attributes:
        name: what it is ("pick: cube", "place: bin").
        centre: (3,) m.
        rotation: (3, 3), box axes as columns, in world.
        half_extents: (3,) m, along the box axes (already grown by its margin).
        touching: keep every cell that touches the box free (else only those whose
            centre lies inside).
    """

    name: str
    centre: np.ndarray
    rotation: np.ndarray
    half_extents: np.ndarray
    touching: bool = True

    def contains(self, points_world: np.ndarray) -> np.ndarray:
        """(P,) bool: points (P, 3) inside the box (faces included)."""
        local = (np.asarray(points_world, dtype=float) - self.centre) @ self.rotation
        return np.all(np.abs(local) <= self.half_extents, axis=1)


def target_boxes(task: TaskSpec, config: TargetClearingConfig) -> list[TargetBox]:
    """The pick box (object pose and half extents) and the place box, each grown by its margin."""
    return [
        _grown_box(
            f"pick: {task.object_name}", task.object_pose, task.object_half_extents, config.pick_margin_m
        ),
        _grown_box(
            f"place: {task.place_name}",
            task.place_pose,
            task.place_half_extents,
            config.place_margin_m,
            touching=False,
        ),
    ]


def _grown_box(
    name: str, pose: Pose, half_extents: np.ndarray, margin_m: float, *, touching: bool = True
) -> TargetBox:
    return TargetBox(
        name=name,
        centre=np.asarray(pose.position, dtype=float),
        rotation=quat_wxyz_to_rotation(pose.quat_wxyz),
        half_extents=np.asarray(half_extents, dtype=float) + margin_m,
        touching=touching,
    )


def keep_free_mask(boxes: list[TargetBox], config: OccupancyConfig) -> np.ndarray:
    """(nx, ny, nz) bool, the cells each box keeps free (module docstring)."""
    shape = config.shape
    res = config.resolution_m
    corner = np.asarray(config.min_corner_m, dtype=float)
    mask = np.zeros(shape, dtype=bool)
    for box in boxes:
        cell_half = 0.5 * res * np.abs(box.rotation).sum(axis=0)  # cell extent along each box axis
        if not box.touching:
            cell_half = np.zeros(3)
        reach = np.abs(box.rotation) @ (box.half_extents + cell_half)  # world AABB half size
        lo = np.clip(np.floor((box.centre - reach - corner) / res).astype(int), 0, shape)
        hi = np.clip(np.ceil((box.centre + reach - corner) / res).astype(int) + 1, 0, shape)
        if np.any(hi <= lo):
            continue
        axes = [corner[a] + res * (np.arange(lo[a], hi[a]) + 0.5) for a in range(3)]
        centres = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        local = (centres - box.centre) @ box.rotation
        overlap = np.all(np.abs(local) <= box.half_extents + cell_half, axis=1)
        block = tuple(slice(lo[a], hi[a]) for a in range(3))
        mask[block] |= overlap.reshape(mask[block].shape)
    return mask
