"""Scripted nominal planner: pick and place along straight lines, ignoring obstacles.

The stand-in for pi0.5 (which cannot run here). It reads ground-truth object poses from the
simulator, turns each `On`/`In` goal predicate of the BDDL file into pick -> place, and emits
OSC_POSE delta actions at 20 Hz: a position step toward the current waypoint (capped at
`max_step_m`, so the tool moves along the straight segment to it), an orientation correction back to
the post-settle tool orientation, and the gripper command (-1 open, +1 closed).

Grasps from the object's collision-geometry box: objects narrower than the fingers' opening are
grasped at their centre a little below their top; wider ones (bowls, mugs) at the rim nearest the
robot, unless that rim is a protrusion (a mug's handle: the edge lies farther from the centre of
mass than the opposite one), then at the far wall.

An `In` goal whose region moves with a closed drawer (libero's site joints, e.g. the goal suite's
"open the top drawer and put the bowl inside") first opens the drawer: the tool turns to point at
the handle (the drawer geom that protrudes most along the opening direction) with the fingers
closing vertically, since a top-down grasp is blocked by the cabinet top (robosuite's hand
collision box is 21 cm wide along the closing axis); it grips the handle, pulls straight along the
slide joint to the far end of libero's "open" range, lets go, backs off and turns back above the
cabinet, over the next object to pick.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

POS_SCALE_M = 0.05
"""OSC_POSE maps action 1.0 to a 5 cm position offset per step (robosuite default output_max)."""
ROT_SCALE_RAD = 0.5
"""... and 1.0 to 0.5 rad of rotation."""
FINGER_PADS = ("gripper0_finger1_pad_collision", "gripper0_finger2_pad_collision")
SLIDE_JOINT = 2
"""MuJoCo's mjJNT_SLIDE."""


@dataclass(frozen=True, kw_only=True)
class PlannerConfig:
    max_step_m: float = 0.05
    """Largest commanded position offset per 20 Hz step (m); sets the cruise speed."""
    gain: float = 1.0
    """Proportional gain on the waypoint error."""
    reach_tol_m: float = 0.008
    """A waypoint counts as reached within this distance (m)."""
    phase_timeout_steps: int = 80
    """A motion phase gives up and moves on after this many steps."""
    grip_steps: int = 25
    """Steps to close or open the gripper."""
    approach_height_m: float = 0.10
    """Pre-grasp height above the grasp point (m)."""
    carry_clearance_m: float = 0.12
    """Transport height above the higher of pick and place heights (m)."""
    place_clearance_m: float = 0.03
    """Gap between the held object's bottom and the place surface at release (m)."""
    finger_opening_m: float = 0.07
    """Objects at most this wide along the closing axis are grasped whole."""
    rim_inset_m: float = 0.012
    """Rim grasps sit this far inside the object's outer edge (m)."""
    protrusion_tol_m: float = 0.015
    """An edge this much farther from the centre of mass than the opposite one is a handle (m)."""
    handle_standoff_m: float = 0.10
    """Pre-grasp distance in front of a drawer handle, along the opening direction (m)."""
    handle_backoff_m: float = 0.05
    """Distance the tool backs off the released handle before turning back (m)."""
    via_tol_m: float = 0.02
    """Reach tolerance of via points that need no precision (in front of a handle, backed off) (m)."""
    handle_grip_steps: int = 10
    """Steps to close on or let go of a drawer handle."""
    rot_tol_rad: float = 0.1
    """A phase with its own orientation also waits until the tool is within this angle of it."""


@dataclass(frozen=True, kw_only=True)
class Box:
    """Axis-aligned world bounding box (m)."""

    lo: np.ndarray
    hi: np.ndarray

    @property
    def centre(self) -> np.ndarray:
        return (self.lo + self.hi) / 2.0


def body_tree_box(sim: Any, root_body: str) -> Box:
    """World AABB of the collision geoms of the body tree rooted at `root_body`."""
    m, d = sim.model._model, sim.data._data
    root = sim.model.body_name2id(root_body)
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for g in np.flatnonzero(np.asarray(m.body_rootid)[np.asarray(m.geom_bodyid)] == root):
        if m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0:
            continue
        rot = d.geom_xmat[g].reshape(3, 3)
        centre = d.geom_xpos[g] + rot @ m.geom_aabb[g, :3]
        ext = np.abs(rot) @ m.geom_aabb[g, 3:]
        lo, hi = np.minimum(lo, centre - ext), np.maximum(hi, centre + ext)
    if not np.isfinite(lo).all():
        raise ValueError(f"body {root_body!r} has no collision geoms")
    return Box(lo=lo, hi=hi)


def rim_side(box: Box, com: np.ndarray, closing_axis: int, robot_side: float, cfg: PlannerConfig) -> float:
    """Which rim (+1 the `hi`, -1 the `lo` edge along `closing_axis`) a wide object is grasped at.

    The robot's side, unless that edge lies clearly farther from the centre of mass `com` than the
    opposite one: then it is a protrusion (a mug's handle), and the solid far wall is grasped.
    """
    to_lo = com[closing_axis] - box.lo[closing_axis]
    to_hi = box.hi[closing_axis] - com[closing_axis]
    near, far = (to_lo, to_hi) if robot_side < 0 else (to_hi, to_lo)
    if near - far > cfg.protrusion_tol_m:
        return -robot_side
    return robot_side


def grasp_point(box: Box, closing_axis: int, cfg: PlannerConfig, robot_side: float = -1.0) -> np.ndarray:
    """Tool-centre target (3,) m for grasping an object with bounding box `box`.

    `closing_axis` is the world axis (0 = x, 1 = y) the fingers close along; `robot_side` the sign
    of the direction from the object toward the robot along it (for wide objects: the rim grasped).
    """
    height = box.hi[2] - box.lo[2]
    width = box.hi[closing_axis] - box.lo[closing_axis]
    p = box.centre.copy()
    if width <= cfg.finger_opening_m:
        p[2] = box.hi[2] - min(0.03, 0.5 * height)
    else:
        edge = box.lo[closing_axis] if robot_side < 0 else box.hi[closing_axis]
        p[closing_axis] = edge - robot_side * cfg.rim_inset_m
        p[2] = box.hi[2] - min(0.02, 0.5 * height)
    return p


@dataclass(frozen=True, kw_only=True)
class Drawer:
    """What opening a drawer needs: its handle's box, opening direction and travel."""

    handle: Box
    """World AABB of the handle geom (the drawer geom that protrudes most along `direction`)."""
    direction: np.ndarray
    """Unit world vector the drawer moves along as it opens."""
    travel_m: float
    """Joint travel from the current position to the far end of the libero "open" range (m)."""


def drawer_for_site(env: Any, site: str) -> Drawer | None:
    """The closed drawer a region site moves with (libero's `object_sites_dict` joints), else None."""
    inner = env.env
    obj = inner.object_sites_dict.get(site)
    joints = list(getattr(obj, "joints", None) or [])
    parent = getattr(obj, "parent_name", None)
    if not joints or parent is None:
        return None
    art = inner.get_object(parent).object_properties["articulation"]
    open_r, close_r = art.get("default_open_ranges") or [], art.get("default_close_ranges") or []
    if not open_r or not close_r:
        return None
    sim = inner.sim
    m, d = sim.model._model, sim.data._data
    j = sim.model.joint_name2id(joints[0])
    if m.jnt_type[j] != SLIDE_JOINT:  # a revolute door is not a drawer
        return None
    q = float(d.qpos[m.jnt_qposadr[j]])
    if inner.get_object(parent).is_open(q):
        return None
    sign = 1.0 if np.mean(open_r) > np.mean(close_r) else -1.0
    far = max(open_r) if sign > 0 else min(open_r)
    direction = sign * np.asarray(d.xaxis[j], dtype=np.float64)
    direction /= np.linalg.norm(direction)
    body = m.jnt_bodyid[j]
    best, handle = -np.inf, None
    for g in range(m.body_geomadr[body], m.body_geomadr[body] + m.body_geomnum[body]):
        if m.geom_contype[g] == 0 and m.geom_conaffinity[g] == 0:
            continue
        rot = d.geom_xmat[g].reshape(3, 3)
        centre = d.geom_xpos[g] + rot @ m.geom_aabb[g, :3]
        ext = np.abs(rot) @ m.geom_aabb[g, 3:]
        reach = float(direction @ centre + np.abs(direction) @ ext)
        if reach > best:
            best, handle = reach, Box(lo=centre - ext, hi=centre + ext)
    if handle is None:
        return None
    return Drawer(handle=handle, direction=direction, travel_m=abs(far - q))


def front_rotation(ref: Rotation, closing: np.ndarray, approach: np.ndarray) -> Rotation:
    """Tool orientation pointing along `approach` with the fingers closing vertically.

    `ref` is the top-down orientation (tool pointing down, fingers closing along world `closing`);
    of the two vertical closing senses, the one nearer to `ref` is returned.
    """
    a_tool = ref.inv().apply([0.0, 0.0, -1.0])
    c_tool = ref.inv().apply(closing / np.linalg.norm(closing))
    tool = np.stack([a_tool, c_tool, np.cross(a_tool, c_tool)], axis=1)
    a = approach / np.linalg.norm(approach)
    best: Rotation | None = None
    for sense in (1.0, -1.0):
        c = np.array([0.0, 0.0, sense])
        rot = Rotation.from_matrix(np.stack([a, c, np.cross(a, c)], axis=1) @ tool.T)
        if best is None or (rot * ref.inv()).magnitude() < (best * ref.inv()).magnitude():
            best = rot
    return best


def drawer_waypoints(drawer: Drawer, cfg: PlannerConfig) -> dict[str, np.ndarray]:
    """Tool-centre waypoints (3,) m: in front of the handle, at it, pulled open, backed off."""
    grip = drawer.handle.centre
    u = drawer.direction
    pulled = grip + drawer.travel_m * u
    return {
        "pre-handle": grip + cfg.handle_standoff_m * u,
        "reach-handle": grip,
        "pull": pulled,
        "back-off": pulled + cfg.handle_backoff_m * u,
    }


@dataclass(kw_only=True)
class _Phase:
    name: str
    target: np.ndarray | None
    gripper: float
    hold_steps: int = 0
    rot: Rotation | None = None
    """Tool orientation to hold (None: the post-settle one)."""
    tol: float | None = None
    """Reach tolerance (m); None: the config's."""


@dataclass(kw_only=True)
class ScriptedPlanner:
    """Closed-loop waypoint follower for one episode: `reset(env, obs)`, then `act(env, obs)` each step."""

    cfg: PlannerConfig = field(default_factory=PlannerConfig)
    phase_log: list[tuple[int, str]] = field(default_factory=list)
    """(step, phase name) at each phase start, for failure analysis."""
    _goals: list[tuple[str, str]] = field(default_factory=list)
    """(object, target) picks in order; ("", site) opens the drawer that `site` moves with."""
    _phases: list[_Phase] = field(default_factory=list)
    _phase_steps: int = 0
    _t: int = 0
    _ref_rot: Rotation | None = None
    _closing_axis: int = 0
    _closing: np.ndarray | None = None
    _robot_xy: np.ndarray | None = None
    _obj: str = ""
    _target: str = ""
    _sim: Any = None
    _root: str = ""
    _carry_z: float = 0.0
    _rot_err: float = 0.0

    def reset(self, env: Any, obs: dict[str, Any]) -> None:
        """Read the goal predicates and the tool's post-settle orientation."""
        goals = env.env.parsed_problem["goal_state"]
        self._goals = []
        for g in goals:
            if g[0] == "in" and drawer_for_site(env, g[2]) is not None:
                self._goals.append(("", g[2]))
            if g[0] in ("on", "in"):
                self._goals.append((g[1], g[2]))
        if not self._goals:
            raise ValueError(f"no On/In goal predicate to plan for in {goals}")
        self._ref_rot = Rotation.from_matrix(_tool_rotation(env))
        sim = env.env.sim
        pads = [sim.data._data.geom_xpos[sim.model.geom_name2id(g)] for g in FINGER_PADS]
        self._closing = np.array([*(pads[1] - pads[0])[:2], 0.0])
        self._closing_axis = int(np.argmax(np.abs(self._closing[:2])))
        self._robot_xy = np.asarray(
            sim.data._data.xpos[sim.model.body_name2id("robot0_base")][:2], dtype=np.float64
        )
        self._phases, self._phase_steps, self._t, self.phase_log = [], 0, 0, []

    @property
    def phase(self) -> str:
        return self._phases[0].name if self._phases else "idle"

    def act(self, env: Any, obs: dict[str, Any]) -> np.ndarray:
        """The 7-D action for this step."""
        if not self._phases and self._goals:
            if self._goals[0][0]:
                self._plan_pick(env, obs)
            else:
                self._plan_open(env, obs)
        phase = self._phases[0] if self._phases else _Phase(name="idle", target=None, gripper=-1.0)
        eef = np.asarray(obs["robot0_eef_pos"], dtype=np.float64)
        action = np.zeros(7)
        action[6] = phase.gripper
        goal_rot = self._ref_rot if phase.rot is None else phase.rot
        err_rot = (goal_rot * Rotation.from_matrix(_tool_rotation(env)).inv()).as_rotvec()
        self._rot_err = float(np.linalg.norm(err_rot))
        action[3:6] = np.clip(err_rot / ROT_SCALE_RAD, -1.0, 1.0)
        if phase.target is not None:
            err = (phase.target - eef) * self.cfg.gain
            dist = float(np.linalg.norm(err))
            if dist > self.cfg.max_step_m:
                err *= self.cfg.max_step_m / dist
            action[:3] = np.clip(err / POS_SCALE_M, -1.0, 1.0)
        self._phase_steps += 1
        self._t += 1
        if self._phases and self._phase_done(phase, eef):
            self._advance(env)
        return action

    def _phase_done(self, phase: _Phase, eef: np.ndarray) -> bool:
        if phase.hold_steps:
            return self._phase_steps >= phase.hold_steps
        tol = self.cfg.reach_tol_m if phase.tol is None else phase.tol
        reached = phase.target is None or np.linalg.norm(phase.target - eef) < tol
        if phase.rot is not None:
            reached = reached and self._rot_err < self.cfg.rot_tol_rad
        return reached or self._phase_steps >= self.cfg.phase_timeout_steps

    def _advance(self, env: Any) -> None:
        self._phases.pop(0)
        self._phase_steps = 0
        if not self._phases:
            return
        nxt = self._phases[0]
        if nxt.name == "descend":  # re-read the object: it may have been nudged
            nxt.target = self._grasp(env)[0]
        elif nxt.name == "transport":  # place targets from the held object's actual pose
            self._set_place_targets(env)
        self.phase_log.append((self._t, nxt.name))

    def _plan_pick(self, env: Any, obs: dict[str, Any]) -> None:
        self._obj, self._target = self._goals.pop(0)
        grasp, _ = self._grasp(env)
        eef = np.asarray(obs["robot0_eef_pos"], dtype=np.float64)
        up = np.array([0.0, 0.0, self.cfg.approach_height_m])
        _, top = self._place_surface(env)
        carry_z = max(grasp[2], top + (grasp[2] - self._box().lo[2])) + self.cfg.carry_clearance_m
        self._phases = [
            _Phase(
                name="rise", target=np.array([eef[0], eef[1], max(eef[2], grasp[2] + up[2])]), gripper=-1.0
            ),
            _Phase(name="approach", target=grasp + up, gripper=-1.0),
            _Phase(name="descend", target=grasp, gripper=-1.0),
            _Phase(name="close", target=None, gripper=1.0, hold_steps=self.cfg.grip_steps),
            _Phase(name="lift", target=np.array([grasp[0], grasp[1], carry_z]), gripper=1.0),
            _Phase(name="transport", target=None, gripper=1.0),
            _Phase(name="lower", target=None, gripper=1.0),
            _Phase(name="release", target=None, gripper=-1.0, hold_steps=self.cfg.grip_steps),
            _Phase(name="retreat", target=None, gripper=-1.0),
        ]
        self._carry_z = carry_z
        self.phase_log.append((self._t, f"pick {self._obj} -> {self._target}"))

    def _plan_open(self, env: Any, obs: dict[str, Any]) -> None:
        """Front grasp of the drawer's handle, a straight pull along its joint, release, back off."""
        _, site = self._goals.pop(0)
        drawer = drawer_for_site(env, site)
        if drawer is None:  # opened meanwhile
            return
        wp = drawer_waypoints(drawer, self.cfg)
        front = front_rotation(self._ref_rot, self._closing, -drawer.direction)
        via = self.cfg.via_tol_m
        hold = self.cfg.handle_grip_steps
        clear = self._clear_point(env, site, wp["back-off"])
        self._phases = [
            _Phase(name="pre-handle", target=wp["pre-handle"], gripper=-1.0, rot=front, tol=via),
            _Phase(name="reach-handle", target=wp["reach-handle"], gripper=-1.0, rot=front),
            _Phase(name="grip-handle", target=None, gripper=1.0, hold_steps=hold, rot=front),
            _Phase(name="pull", target=wp["pull"], gripper=1.0, rot=front, tol=via),
            _Phase(name="let-go", target=None, gripper=-1.0, hold_steps=hold, rot=front),
            _Phase(name="back-off", target=wp["back-off"], gripper=-1.0, rot=front, tol=via),
            _Phase(name="clear", target=clear, gripper=-1.0, tol=via),  # turns back on the way
        ]
        self.phase_log.append((self._t, f"open drawer of {site}"))

    def _clear_point(self, env: Any, site: str, start: np.ndarray) -> np.ndarray:
        """Above the drawer's cabinet, over the next object to pick: the arm turns back up there, so
        the next approach descends without sweeping into the opened drawer."""
        inner = env.env
        owner = inner.get_object(inner.object_sites_dict[site].parent_name)
        z = body_tree_box(inner.sim, owner.root_body).hi[2] + self.cfg.approach_height_m
        xy = start[:2]
        if self._goals and self._goals[0][0] in inner.objects_dict:
            xy = body_tree_box(inner.sim, inner.objects_dict[self._goals[0][0]].root_body).centre[:2]
        return np.array([xy[0], xy[1], max(z, start[2])])

    def _box(self) -> Box:
        return body_tree_box(self._sim, self._root)

    def _grasp(self, env: Any) -> tuple[np.ndarray, Box]:
        self._sim = env.env.sim
        self._root = env.env.objects_dict[self._obj].root_body
        box = self._box()
        ax = self._closing_axis
        side = 1.0 if self._robot_xy[ax] - box.centre[ax] > 0 else -1.0
        com = np.asarray(self._sim.data._data.subtree_com[self._sim.model.body_name2id(self._root)])
        side = rim_side(box, com, ax, side, self.cfg)
        return grasp_point(box, ax, self.cfg, robot_side=side), box

    def _set_place_targets(self, env: Any) -> None:
        """Transport / lower / retreat targets so the held object lands centred on the place target."""
        held = self._box()
        tool = _tool_position(env)
        xy, top = self._place_surface(env)
        offset = tool[:2] - held.centre[:2]
        place = np.array([*(xy + offset), top + self.cfg.place_clearance_m + (tool[2] - held.lo[2])])
        names = [p.name for p in self._phases]
        self._phases[names.index("transport")].target = np.array([place[0], place[1], self._carry_z])
        self._phases[names.index("lower")].target = place
        self._phases[names.index("retreat")].target = place + np.array([0.0, 0.0, self.cfg.approach_height_m])

    def _place_surface(self, env: Any) -> tuple[np.ndarray, float]:
        """(xy centre, top z) of the place target: an object, a fixture or a region site."""
        inner = env.env
        name = self._target
        for table in (inner.objects_dict, inner.fixtures_dict):
            if name in table:
                box = body_tree_box(inner.sim, table[name].root_body)
                return box.centre[:2], float(box.hi[2])
        site = np.asarray(
            inner.sim.data._data.site_xpos[inner.sim.model.site_name2id(name)], dtype=np.float64
        )
        owners = [
            o
            for t in (inner.objects_dict, inner.fixtures_dict)
            for n, o in t.items()
            if name.startswith(n + "_")
        ]
        top = float(site[2])
        if owners:
            box = body_tree_box(inner.sim, owners[0].root_body)
            if np.all(site[:2] >= box.lo[:2]) and np.all(site[:2] <= box.hi[:2]):
                top = max(top, float(box.hi[2]))
        return site[:2], top


def _tool_rotation(env: Any) -> np.ndarray:
    sim = env.env.sim
    return np.asarray(sim.data._data.site_xmat[sim.model.site_name2id("gripper0_grip_site")]).reshape(3, 3)


def _tool_position(env: Any) -> np.ndarray:
    sim = env.env.sim
    return np.asarray(
        sim.data._data.site_xpos[sim.model.site_name2id("gripper0_grip_site")], dtype=np.float64
    )
