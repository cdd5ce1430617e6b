"""Grasp-triggered sample injection (paper Sec. III-B, Proposition 1): the held object's samples.

When the object is grasped, its geometry is attached to the hand: the
bounding box of its geoms (in the object's body frame), inflated by d on
every side, placed at the object's pose in the `fr3_hand` frame (MuJoCo's
"hand" body: the same frame as pinocchio's `fr3_hand`), and covered by
`epsilon_cover_of_box` with radius epsilon_O. With epsilon_O no larger than
the filter's epsilon (the occupancy buffer), Proposition 1 keeps the held
object out of the obstacles. On release the event carries grasped = False
and no samples.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from services.filter.surface_samples import epsilon_cover_of_box
from services.sim.ground_truth import geom_collides, geom_local_half_extents
from vlpsa import fr3

_BOUNDED_TYPES = (
    int(mujoco.mjtGeom.mjGEOM_BOX),
    int(mujoco.mjtGeom.mjGEOM_SPHERE),
    int(mujoco.mjtGeom.mjGEOM_CAPSULE),
    int(mujoco.mjtGeom.mjGEOM_CYLINDER),
)


@dataclass(frozen=True, kw_only=True)
class GraspEvent:
    """A grasp (with the held object's samples) or a release.

    Attributes:
        time_s: sim time of the change (s).
        grasped: True on grasp, False on release.
        object_name: the object's body name.
        points_in_hand_m: (M, 3) samples in the `fr3_hand` frame (m); (0, 3) on release.
        cover_radius_m: epsilon_O, the cover radius of the samples (m); 0 on release.
        half_extents_m: (3,) the inflated box's half extents (m); zeros on release.
        box_pose_in_hand: (4, 4) the box's pose in the hand frame; identity on release.
    """

    time_s: float
    grasped: bool
    object_name: str
    points_in_hand_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    cover_radius_m: float = 0.0
    half_extents_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    box_pose_in_hand: np.ndarray = field(default_factory=lambda: np.eye(4))


def _pose(position: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = rotation, position
    return out


def object_bounding_box(model: mujoco.MjModel, body: str) -> tuple[np.ndarray, np.ndarray]:
    """Centre (3,) and half extents (3,) (m), in the body frame, of the box around a body's colliding geoms.

    Raises:
        ValueError: the body has no colliding box/sphere/capsule/cylinder geom.
    """
    body_id = model.body(body).id
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for g in range(model.ngeom):
        if int(model.geom_bodyid[g]) != body_id or not geom_collides(model, g):
            continue
        kind = int(model.geom_type[g])
        if kind not in _BOUNDED_TYPES:
            raise ValueError(f"object {body!r}: geom {model.geom(g).name!r} has no bounding box here")
        rotation = np.zeros(9)
        mujoco.mju_quat2Mat(rotation, model.geom_quat[g])
        half = np.abs(rotation.reshape(3, 3)) @ geom_local_half_extents(kind, model.geom_size[g])
        lo, hi = np.minimum(lo, model.geom_pos[g] - half), np.maximum(hi, model.geom_pos[g] + half)
    if not np.all(np.isfinite(lo)):
        raise ValueError(f"object {body!r}: no colliding geom")
    return 0.5 * (lo + hi), 0.5 * (hi - lo)


def _check_cover(inflation_m: float, cover_epsilon_m: float) -> None:
    if not (math.isfinite(inflation_m) and inflation_m >= 0.0):
        raise ValueError(f"grasp inflation_m: expected a finite number >= 0, got {inflation_m!r}")
    if not (math.isfinite(cover_epsilon_m) and cover_epsilon_m > 0.0):
        raise ValueError(f"grasp cover_epsilon_m: expected a finite number > 0, got {cover_epsilon_m!r}")


def held_object_event(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    object_name: str,
    *,
    inflation_m: float,
    cover_epsilon_m: float,
    hand_body: str = fr3.HAND_BODY,
) -> GraspEvent:
    """The grasp event of `object_name` held at its current pose (data's kinematics must be current).

    Args:
        model, data: the MuJoCo model and state.
        object_name: the held body.
        inflation_m: d, added to every half extent (m, >= 0).
        cover_epsilon_m: epsilon_O, the cover radius of the box samples (m, > 0).
        hand_body: the body whose frame the samples are expressed in.

    Raises:
        ValueError: a non-finite or out-of-range inflation / epsilon, or an object without box geometry.
    """
    _check_cover(inflation_m, cover_epsilon_m)
    centre, half = object_bounding_box(model, object_name)
    obj, hand = model.body(object_name).id, model.body(hand_body).id
    world_T_obj = _pose(data.xpos[obj], data.xmat[obj].reshape(3, 3))
    world_T_hand = _pose(data.xpos[hand], data.xmat[hand].reshape(3, 3))
    box_pose_in_hand = np.linalg.solve(world_T_hand, world_T_obj) @ _pose(centre, np.eye(3))
    inflated = half + inflation_m
    points = epsilon_cover_of_box(inflated, cover_epsilon_m, box_pose_in_hand)
    return GraspEvent(
        time_s=float(data.time),
        grasped=True,
        object_name=object_name,
        points_in_hand_m=points,
        cover_radius_m=float(cover_epsilon_m),
        half_extents_m=inflated,
        box_pose_in_hand=box_pose_in_hand,
    )


def release_event(time_s: float, object_name: str) -> GraspEvent:
    """The event of letting go of `object_name`."""
    return GraspEvent(time_s=float(time_s), grasped=False, object_name=object_name)


class GraspWatcher:
    """Turns the per-step `is_grasped` flag into grasp / release events.

    A grasp is reported on the first step the flag is on; a release once it
    has been off for `release_delay_s` in a row (the contact-based flag
    flickers while the fingers hold the object, and every release would
    drop the held samples). A flicker shorter than that reports nothing.
    """

    def __init__(
        self, object_name: str, *, inflation_m: float, cover_epsilon_m: float, release_delay_s: float = 0.05
    ) -> None:
        _check_cover(inflation_m, cover_epsilon_m)
        if not (math.isfinite(release_delay_s) and release_delay_s >= 0.0):
            raise ValueError(f"release_delay_s: expected a finite number >= 0, got {release_delay_s!r}")
        self.object_name = object_name
        self.inflation_m = inflation_m
        self.cover_epsilon_m = cover_epsilon_m
        self.release_delay_s = release_delay_s
        self.reset()

    @property
    def held(self) -> bool:
        """Whether the last event was a grasp."""
        return self._held

    def reset(self) -> None:
        self._held = False
        self._off_since_s: float | None = None

    def update(self, model: mujoco.MjModel, data: mujoco.MjData, grasped: bool) -> GraspEvent | None:
        """The event of this step (see the class docstring), else None."""
        now = float(data.time)
        if not self._held:
            if not grasped:
                return None
            event = held_object_event(
                model,
                data,
                self.object_name,
                inflation_m=self.inflation_m,
                cover_epsilon_m=self.cover_epsilon_m,
            )
            self._held, self._off_since_s = True, None
            return event
        if grasped:
            self._off_since_s = None
            return None
        if self._off_since_s is None:
            self._off_since_s = now
        if now - self._off_since_s < self.release_delay_s - 1e-12:
            return None
        self._held, self._off_since_s = False, None
        return release_event(now, self.object_name)
