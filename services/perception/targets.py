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

A released object is a target too (`released_box`): at the release it sits
between the opening fingers, and once out of the self-filter it would mark
the cells at the hand. The bounding box of its grasp samples (its d-inflated
box, in the hand frame), placed with the hand at the release, keeps every
cell that touches it free for the rest of the task, as the pick box did
before the grasp.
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


def released_box(name: str, samples_hand: np.ndarray, world_T_hand: np.ndarray) -> TargetBox:
    """The bounding box of a released object's samples (M, 3) in the hand frame, placed in world.

    Raises:
        ValueError: samples not finite (M, 3) with M >= 1, or world_T_hand not a finite (4, 4).
    """
    points = np.asarray(samples_hand, dtype=float)
    pose = np.asarray(world_T_hand, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0 or not np.all(np.isfinite(points)):
        raise ValueError(f"released {name!r}: samples must be finite (M, 3), got shape {points.shape}")
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise ValueError(f"released {name!r}: world_T_hand must be a finite (4, 4), got shape {pose.shape}")
    low, high = points.min(axis=0), points.max(axis=0)
    rotation = pose[:3, :3]
    return TargetBox(
        name=f"released: {name}",
        centre=rotation @ (0.5 * (low + high)) + pose[:3, 3],
        rotation=rotation.copy(),
        half_extents=0.5 * (high - low),
    )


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
