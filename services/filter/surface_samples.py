"""Robot surface samples (plus any held object) and their motion with q (paper: robot surface samples).

The epsilon-cover of every FR3 collision link comes from
`services.filter.surface_cover` (built once, cached on disk). At run time
`SurfaceSampleSet` maps q to the sample positions (N, 3) m and their
Jacobians with one pinocchio pass: each sample is stored in the frame of
the joint that carries it, so positions are one rigid transform per joint
and the Jacobians are the arm's 6 x 7 spatial Jacobian plus a joint mask
(`ChainPointJacobians`). A grasped object is added as samples rigidly
attached to the hand frame (paper, Sec. "Grasp-triggered Sample Injection");
the cover of its d-inflated bounding box comes from `epsilon_cover_of_box`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pinocchio as pin

from services.filter.collision_geometry import load_collision_geometry
from services.filter.config import SurfaceSamplesConfig
from services.filter.point_jacobians import ChainPointJacobians
from services.filter.surface_cover import LinkCover, build_link_covers, epsilon_cover_of_box
from vlpsa import fr3
from vlpsa.kinematics import HAND_FRAME, FR3Kinematics, spatial_in_world

__all__ = ["LinkCover", "SurfaceSampleSet", "epsilon_cover_of_box"]


class SurfaceSampleSet:
    """Robot surface samples (plus any held object) and their motion with q.

    Groups are the sampled links in URDF order, then held objects in the order
    added; `link_index` maps each sample to `group_names` and each group's
    samples are contiguous (`group_starts`). Every group is fixed in one
    pinocchio frame (held objects: `fr3_hand`) and is stored in the frame of
    that frame's parent joint; `joint_frames(q)` runs pinocchio once per call
    (its own data, independent of the kinematics' cache). `layout_version`
    changes whenever `local_points` / `point_joint` do (width, held objects).
    """

    def __init__(
        self,
        covers: dict[str, LinkCover],
        kinematics: FR3Kinematics,
        *,
        epsilon_m: float,
        finger_axes: dict[str, np.ndarray] | None = None,
        loaded_from_cache: bool = False,
    ) -> None:
        self._kinematics = kinematics
        self._epsilon_m = float(epsilon_m)
        self._covers = dict(covers)
        self._finger_axes = dict(finger_axes or {})
        self._gripper_width_m = 0.0
        self._held: dict[str, np.ndarray] = {}
        self._held_radius: dict[str, float] = {}
        self.loaded_from_cache = loaded_from_cache
        self._model = kinematics.model
        self._data = self._model.createData()
        self._base_pose = kinematics.base_pose
        self._base_is_identity = bool(np.array_equal(self._base_pose, np.eye(4)))
        self.layout_version = 0
        self._rebuild()

    @classmethod
    def from_config(
        cls,
        config: SurfaceSamplesConfig | None = None,
        kinematics: FR3Kinematics | None = None,
        urdf: Path | str | None = None,
    ) -> SurfaceSampleSet:
        """Build (or load from the cache) the samples of franky-sim's FR3 (or `urdf`)."""
        config = config or SurfaceSamplesConfig()
        covers, cached = build_link_covers(config, urdf)
        geometries = load_collision_geometry(urdf if urdf is not None else fr3.urdf_path())
        axes = {n: g.prismatic_axis for n, g in geometries.items() if g.prismatic_axis is not None}
        kinematics = kinematics or FR3Kinematics(urdf=urdf)
        return cls(covers, kinematics, epsilon_m=config.epsilon_m, finger_axes=axes, loaded_from_cache=cached)

    # -- sample set -------------------------------------------------------------------------------

    @property
    def kinematics(self) -> FR3Kinematics:
        """The kinematics the samples move with."""
        return self._kinematics

    @property
    def epsilon_m(self) -> float:
        """Target cover radius of the robot samples (m)."""
        return self._epsilon_m

    @property
    def link_covers(self) -> dict[str, LinkCover]:
        """Per-link covers (samples in the link frame, proven cover radius)."""
        return dict(self._covers)

    @property
    def cover_radius_m(self) -> float:
        """Achieved cover radius over every link and held object (m), max of the per-group radii."""
        radii = [c.cover_radius_m for c in self._covers.values()] + list(self._held_radius.values())
        return max(radii)

    @property
    def cover_radius_per_link_m(self) -> dict[str, float]:
        """Achieved cover radius (m) of each link: a proven bound, <= epsilon (surface_cover)."""
        return {name: c.cover_radius_m for name, c in self._covers.items()}

    @property
    def group_names(self) -> tuple[str, ...]:
        """Link names, then held-object names; `link_index` indexes this tuple."""
        return tuple(self._group_names)

    @property
    def link_index(self) -> np.ndarray:
        """(N,) int, the group of each sample."""
        return self._link_index.copy()

    @property
    def group_starts(self) -> np.ndarray:
        """(G,) int, index of each group's first sample (samples of a group are contiguous)."""
        return self._group_starts.copy()

    @property
    def local_points(self) -> np.ndarray:
        """(N, 3) m, every sample in the frame of its carrying joint (`point_joint`), at the current width."""
        return self._local.copy()

    @property
    def point_joint(self) -> np.ndarray:
        """(N,) int, the joint carrying each sample: 0 (the base) .. 7; `joint_frames` poses index it."""
        return self._point_joint.copy()

    @property
    def count(self) -> int:
        """N, the number of samples."""
        return len(self._link_index)

    def set_gripper_width(self, width_m: float) -> None:
        """Move the finger samples to the opening `width_m` (each finger travels width / 2)."""
        self._gripper_width_m = float(np.clip(width_m, 0.0, fr3.GRIPPER_MAX_WIDTH_M))
        self._apply_width()

    def add_held_object(
        self, points_in_hand_frame: np.ndarray, name: str, cover_radius_m: float = 0.0
    ) -> None:
        """Attach samples (M, 3) m, in the `fr3_hand` frame, of a grasped object.

        `cover_radius_m` is the object's cover radius (e.g. epsilon of
        `epsilon_cover_of_box`); it enters `cover_radius_m`. A second call with
        the same name replaces that object.
        """
        points = np.asarray(points_in_hand_frame, dtype=float)
        if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0 or not np.all(np.isfinite(points)):
            raise ValueError(f"held object {name!r}: expected finite (M, 3) points, got shape {points.shape}")
        if name in self._covers:
            raise ValueError(f"held object {name!r}: the name of a robot link")
        self._held[name] = points.copy()
        self._held_radius[name] = float(cover_radius_m)
        self._rebuild()

    def clear_held_object(self) -> None:
        """Drop every held-object sample (after release)."""
        self._held.clear()
        self._held_radius.clear()
        self._rebuild()

    # -- kinematics -------------------------------------------------------------------------------

    def joint_frames(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World poses of the joint frames and the spatial Jacobian at q (7,) rad, from one pinocchio pass.

        Returns:
            poses (8, 4, 4): homogeneous world pose of frame j (0 = the base, j = joint j);
            spatial (6, 7): world spatial Jacobian [v0; w] (services.filter.point_jacobians).

        Raises:
            ValueError: q is not of shape (7,).
        """
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (fr3.N_JOINTS,):
            raise ValueError(f"q: expected shape ({fr3.N_JOINTS},), got {q.shape}")
        pin.computeJointJacobians(self._model, self._data, q)
        poses = np.empty((fr3.N_JOINTS + 1, 4, 4))
        poses[0] = self._base_pose
        for joint in range(1, fr3.N_JOINTS + 1):
            poses[joint] = self._data.oMi[joint].homogeneous
        if not self._base_is_identity:
            poses[1:] = self._base_pose @ poses[1:]
        if self._base_is_identity:
            return poses, self._data.J.copy()
        return poses, spatial_in_world(self._data.J, self._base_pose)

    def motion(self, q: np.ndarray) -> ChainPointJacobians:
        """Sample positions (N, 3) m and Jacobians at q (7,) rad (numpy; see `joint_frames`)."""
        poses, spatial = self.joint_frames(q)
        points = np.empty((self.count, 3))
        for block in self._blocks:
            pose = poses[block.joint]
            points[block.rows] = block.local @ pose[:3, :3].T + pose[:3, 3]
        return ChainPointJacobians(points=points, spatial=spatial, mask=self._mask)

    def points_world(self, q: np.ndarray) -> np.ndarray:
        """(N, 3) m, sample positions in world at q (7,) rad."""
        return self.motion(q).points

    def jacobians(self, q: np.ndarray) -> np.ndarray:
        """(N, 3, 7) point Jacobians in world: d(points_world)/dq, m/rad."""
        return self.motion(q).dense()

    def _joint_of(self, frame: str) -> tuple[int, np.ndarray, np.ndarray]:
        """(parent joint, rotation, translation) of a frame in its joint's frame."""
        if not self._model.existFrame(frame):
            raise ValueError(f"surface samples: frame {frame!r} is not in the kinematic model")
        data = self._model.frames[self._model.getFrameId(frame)]
        return int(data.parentJoint), data.placement.rotation.copy(), data.placement.translation.copy()

    def _rebuild(self) -> None:
        """Regroup the samples by carrying joint (after a held object changed)."""
        groups = [(name, name, cover.points) for name, cover in self._covers.items()]
        groups += [(name, HAND_FRAME, points) for name, points in self._held.items()]
        self._group_names = [g[0] for g in groups]
        joints, bases, directions = [], [], []
        for name, frame, local in groups:
            joint, rotation, translation = self._joint_of(frame)
            joints.append(joint)
            bases.append(local @ rotation.T + translation)
            # a finger slides along its prismatic axis by width / 2: that axis in the joint frame
            axis = rotation @ self._finger_axes[name] if name in self._finger_axes else np.zeros(3)
            directions.append(np.broadcast_to(axis, local.shape))
        joint_array = np.array(joints)
        if np.any(np.diff(joint_array) < 0):
            raise ValueError(f"surface samples: groups must follow the chain order, got joints {joints}")
        counts = [len(base) for base in bases]
        self._group_starts = np.cumsum([0, *counts[:-1]])
        self._link_index = np.repeat(np.arange(len(groups)), counts)
        self._blocks = []
        start = 0
        for joint in np.unique(joint_array):
            ours = [i for i, j in enumerate(joints) if j == joint]
            base = np.concatenate([bases[i] for i in ours])
            direction = np.concatenate([directions[i] for i in ours])
            self._blocks.append(_JointBlock(int(joint), slice(start, start + len(base)), base, direction))
            start += len(base)
        point_joint = np.repeat(joint_array, counts)
        self._point_joint = point_joint
        # column k is joint k + 1: a point on joint j moves with joints 1..j
        self._mask = (np.arange(fr3.N_JOINTS)[None, :] < point_joint[:, None]).astype(np.float64)
        self._mask.setflags(write=False)
        self._apply_width()

    def _apply_width(self) -> None:
        for block in self._blocks:
            block.local = block.base + (0.5 * self._gripper_width_m) * block.direction
        self._local = np.concatenate([block.local for block in self._blocks])
        self.layout_version += 1


@dataclass(eq=False)
class _JointBlock:
    """Samples carried by one joint (contiguous rows) in its frame; fingers shift along `direction`."""

    joint: int
    rows: slice
    base: np.ndarray
    direction: np.ndarray
    local: np.ndarray = field(init=False)
