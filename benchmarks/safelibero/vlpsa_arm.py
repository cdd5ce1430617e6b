"""The `vlpsa-ni` and `vlpsa` arms: the project's safety filter (services/filter) driving robosuite's Panda.

As the paper runs it: the policy's chunk is the desired TCP trajectory, the project's CLF-CBF QP
(one barrier row per robot-surface sample per Poisson-field level) turns it into joint velocities
at 100 Hz, and the field is the project's dual-grid Poisson solve of an occupancy grid. Design
(README "vlpsa arms" has the figures):

- policy: the scripted planner (scripted.py). Each 20 Hz step its OSC_POSE delta action becomes a
  one-row EE_POSE_DELTA chunk from the current grip-site pose: translation action[:3] * 0.05 m,
  rotation action[3:6] * 0.5 rad (world, on the left, as OSC applies it), gripper (a + 1) / 2,
  reached `CHUNK_HORIZON_S` = 0.15 s after the step's start (<= 0.33 m/s, about the speed OSC's
  lag gives the same deltas).
- robot: robosuite's Panda, modelled for the filter from the env's own MJCF (vlpsa_panda.panda_urdf:
  joint placements, collision geoms as hulls, grip site as TCP), so kinematics and surface samples
  are the Panda's, not the FR3's. Approximation: the joint limit blocks keep the FR3 datasheet
  values (services/filter reads vlpsa.fr3); the Panda's ranges differ by up to 0.6 rad.
- 20 Hz -> 100 Hz: the robot controller's `run_controller` (called every 2 ms physics substep
  inside env.step) is replaced for the episode: every 5th substep (10 ms) is a filter tick on the
  measured q, qd and finger width; in between, computed-torque joint-velocity tracking
  tau = M (KD (qd_cmd - qd) + KP (q_ref - q)) + bias, q_ref integrated from the tick's q. Five
  ticks per benchmark step; the gripper stays robosuite's (action[6]).
- occupancy: the scene's collision geoms voxelised at 1 cm (vlpsa_panda.occupancy) over a box round
  the robot base, without the robot and the task's targets (the objects and fixtures the goal
  predicates name, so also the held object), nor the cells of what a target rests on within
  `TARGET_CLEARANCE_M` of its box (a finger's reach plus the buffer: a grasp puts the finger tips
  next to the target's support); solved once at reset (static scene) by the project's dual-grid
  multigrid on the warp CPU device: 2 cm buffer (= epsilon, the sample cover radius), coarse level
  3 cm over the box, fine level 1 cm over the benchmark's workspace. The field is stamped at every
  tick, so the filter runs without the stale margin (vlpsa_server.STALE_MARGIN_PER_S).
- held object: `vlpsa` covers the grasped object's collision box, inflated by 1 cm, at epsilon
  (services/sim's rule) when both fingers touch it, and injects the samples at the first tick where
  all are clear of the occupancy (the paper's Proposition 1 assumes a clear box; one lifted off its
  support is not); dropped 0.2 s after the fingers let go. `vlpsa-ni` never injects.

One configuration for every suite (`vlpsa_server.filter_config` and the constants here).
"""

from __future__ import annotations

import math
import os
import subprocess
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
from contacts import contact_groups
from scipy.spatial.transform import Rotation
from scripted import POS_SCALE_M, ROT_SCALE_RAD, ScriptedPlanner, body_tree_box
from vlpsa_panda import HAND_BODY, GridSpec, PandaModel, held_box, occupancy, panda_urdf, support_roots
from vlpsa_server import decode, encode, read_message, write_message
from vlsa_arm import collision_points

HERE = Path(__file__).resolve().parent
REPO = HERE.parent.parent
PROJECT_PYTHON = Path(os.environ.get("VLPSA_PYTHON", REPO / ".venv" / "bin" / "python"))
CACHE = HERE / ".cache" / "vlpsa"

CHUNK_HORIZON_S = 0.15
TICK_SUBSTEPS = 5  # 2 ms physics substeps per 10 ms filter tick
TRACK_KP = 400.0  # 1/s^2
TRACK_KD = 40.0  # 1/s
EPSILON_M = 0.02
SPACING_M = 0.01
GRID_LO = np.array([-0.45, -0.85, -0.08])  # m, grid box relative to the robot base
GRID_HI = np.array([1.25, 0.85, 1.35])
WORKSPACE_HALF_M = 0.5
FINE_HEIGHT_M = 0.6
RELEASE_DELAY_S = 0.2
FINGER_REACH_M = 0.04
"""Half the Panda's largest finger opening (0.08 m): a finger touching a target is this close to its box."""
TARGET_CLEARANCE_M = FINGER_REACH_M + EPSILON_M + 0.5 * math.sqrt(3.0) * SPACING_M
"""A target's supports are cleared within this of its box: beyond a finger's reach, the support's
cells and their epsilon buffer (cells are marked within half a diagonal of a geom) stay out of it."""
INTERVENTION_RAD_S = 1e-6
STALL_ASK_M = 0.01
STALL_MOVE_M = 0.001


class FilterClient:
    """The filter server process (vlpsa_server.py under the project venv), one per harness process."""

    _shared: FilterClient | None = None

    def __init__(self) -> None:
        env = dict(os.environ, PYTHONPATH=str(REPO))
        self._proc = subprocess.Popen(
            [str(PROJECT_PYTHON), "-u", str(HERE / "vlpsa_server.py")],
            cwd=REPO,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            env=env,
        )

    @classmethod
    def shared(cls) -> FilterClient:
        if cls._shared is None or cls._shared._proc.poll() is not None:
            cls._shared = FilterClient()
        return cls._shared

    def request(self, op: str, **kw: Any) -> dict[str, Any]:
        write_message(self._proc.stdin, {"op": op, **kw})
        reply = read_message(self._proc.stdout)
        if reply is None:
            raise RuntimeError(f"vlpsa filter server exited (rc {self._proc.poll()})")
        if not reply.pop("ok"):
            raise RuntimeError(f"vlpsa filter server: {reply['error']}\n{reply['trace']}")
        return reply

    def close(self) -> None:
        if self._proc.poll() is None:
            write_message(self._proc.stdin, {"op": "quit"})
            self._proc.wait(timeout=10)


def excluded_roots(env: Any) -> set[int]:
    """Root body ids the occupancy leaves out: every object or fixture a goal predicate names (the
    picked object, so also the held one, and the place target or the owner of a target region)."""
    inner = env.env
    tables = (inner.objects_dict, inner.fixtures_dict)
    names = {str(n) for g in inner.parsed_problem["goal_state"] for n in g[1:]}
    roots = set()
    for table in tables:
        for name, obj in table.items():
            if name in names or any(n.startswith(name + "_") for n in names):
                roots.add(int(inner.sim.model.body_name2id(obj.root_body)))
    return roots


def target_clearing(env: Any, roots: set[int]) -> list[tuple[np.ndarray, np.ndarray, set[int]]]:
    """Per target root body: its collision box grown by `TARGET_CLEARANCE_M` and what it rests on.

    The targets' own geoms are left out of the occupancy (`excluded_roots`), but a grasp puts the
    fingers next to the target down to its support: an object 3 cm tall is grasped with the finger
    tips 5 mm above the table, inside the support's 2 cm buffer (h = 0), so the descent stalled. So
    the support's cells near the target are not marked either; no other body's are (an obstacle
    next to the target stays whole).
    """
    sim = env.env.sim
    m, d = sim.model._model, sim.data._data
    out = []
    for root in sorted(roots):
        try:
            box = body_tree_box(sim, m.body(root).name)
        except ValueError:  # no collision geoms: nothing to grasp or rest on
            continue
        supports = support_roots(m, d, root, float(box.lo[2])) - roots
        if supports:
            out.append((box.lo - TARGET_CLEARANCE_M, box.hi + TARGET_CLEARANCE_M, supports))
    return out


def scene_occupancy(env: Any, grid: GridSpec) -> np.ndarray:
    """The scene's occupancy without the robot, the task's targets and their supports near them."""
    sim = env.env.sim
    roots = excluded_roots(env)
    return occupancy(sim.model._model, sim.data._data, grid, roots, target_clearing(env, roots))


def scene_grid(env: Any, base: np.ndarray) -> tuple[GridSpec, np.ndarray, np.ndarray]:
    """The occupancy grid round the robot base and the fine window (lo, size) over the workspace.

    The window starts 5 cm below the lowest object in the workspace and inside the grid (an unused
    object parked under the table, as in the goal suite, would put it below the grid).
    """
    grid = GridSpec.from_box(base + GRID_LO, base + GRID_HI, SPACING_M)
    inner = env.env
    d = inner.sim.data._data
    positions = [d.xpos[inner.sim.model.body_name2id(o.root_body)] for o in inner.objects_dict.values()]
    zs = [
        float(p[2])
        for p in positions
        if np.all(np.abs(p[:2]) < WORKSPACE_HALF_M) and base[2] + GRID_LO[2] <= p[2] <= base[2] + GRID_HI[2]
    ]
    z0 = (min(zs) if zs else float(base[2])) - 0.05
    lo = np.array([-WORKSPACE_HALF_M, -WORKSPACE_HALF_M, z0])
    size = np.array([2 * WORKSPACE_HALF_M, 2 * WORKSPACE_HALF_M, FINE_HEIGHT_M])
    return grid, lo, size


def tcp_quat_wxyz(rotation: np.ndarray) -> np.ndarray:
    x, y, z, w = Rotation.from_matrix(rotation).as_quat()
    return np.array([w, x, y, z])


@dataclass(kw_only=True)
class VlpsaArm:
    """Policy: the planner's actions as chunks, executed through the project's filter at 100 Hz."""

    inject_held: bool = True
    nominal: ScriptedPlanner = field(default_factory=ScriptedPlanner)
    ticks: int = 0
    interventions: int = 0
    """Ticks whose command differs from the CLF tracking command (a limit or barrier row was active)."""
    brakes: int = 0
    """Ticks answered with a brake (status other than OK)."""
    stall_steps: int = 0
    """20 Hz steps where the planner asked for >= 1 cm and the TCP moved < 1 mm."""
    min_h: float = math.inf
    """Smallest composed h over the row samples at any tick (m^2)."""
    grasps: int = 0
    held_samples: int = 0
    """Held-object samples injected (the last grasp's); 0 while none has been."""
    inject_delay_s: float | None = None
    """Grasp to injection (s): injection waits until the inflated box is clear of the occupancy."""
    held_pending: bool = False
    _pending_points: int = 0
    _grasp_time: float = 0.0
    field_ms: float = 0.0
    statuses: dict[str, int] = field(default_factory=dict)
    _client: FilterClient | None = None
    _env: Any = None
    _panda: PandaModel | None = None
    _orig: Any = None
    _sub: int = 0
    _t0: float = 0.0
    _start_step: int = 0
    _chunk: dict[str, Any] | None = None
    _qd_cmd: np.ndarray | None = None
    _q_ref: np.ndarray | None = None
    _held: bool = False
    _unheld_s: float = 0.0
    _last_eef: np.ndarray | None = None
    _last_ask: float = 0.0
    _groups: Any = None

    @property
    def phase(self) -> str:
        return self.nominal.phase

    def row_fields(self) -> dict[str, Any]:
        return {
            "vlpsa_ticks": self.ticks,
            "vlpsa_interventions": self.interventions,
            "vlpsa_brakes": self.brakes,
            "vlpsa_stall_steps": self.stall_steps,
            "vlpsa_min_h": None if math.isinf(self.min_h) else round(self.min_h, 6),
            "vlpsa_grasps": self.grasps,
            "vlpsa_held_samples": self.held_samples,
            "vlpsa_inject_delay_s": None if self.inject_delay_s is None else round(self.inject_delay_s, 3),
            "vlpsa_field_ms": round(self.field_ms, 1),
            "vlpsa_statuses": dict(self.statuses),
        }

    # -- episode setup ---------------------------------------------------------------------------

    def reset(self, env: Any, obs: dict[str, Any]) -> None:
        """Model the Panda, voxelise the scene, solve the field, hook the controller."""
        self.nominal.reset(env, obs)
        inner = env.env
        sim = inner.sim
        m, d = sim.model._model, sim.data._data
        self._env = env
        self._panda = panda = panda_urdf(m, d, CACHE / f"panda_{os.getpid()}")
        self._client = client = FilterClient.shared()
        client.request(
            "setup",
            urdf=str(panda.urdf_path),
            base_pose=encode(panda.base_pose),
            epsilon_m=EPSILON_M,
            cache_dir=str(CACHE / "samples"),
        )
        grid, fine_lo, fine_size = scene_grid(env, panda.base_pose[:3, 3])
        occ = scene_occupancy(env, grid)
        reply = client.request(
            "field",
            occupancy=encode(occ),
            origin=encode(grid.origin),
            spacing_m=grid.spacing_m,
            fine_lo=fine_lo.tolist(),
            fine_size=fine_size.tolist(),
        )
        self.field_ms = float(reply["solve_ms"])
        self._groups = contact_groups(env, self.nominal_obstacle(env, obs))
        self.ticks = self.interventions = self.brakes = self.stall_steps = self.grasps = 0
        self.held_samples, self.min_h, self.statuses, self.inject_delay_s = 0, math.inf, {}, None
        self._held, self._unheld_s, self._chunk, self._qd_cmd = False, 0.0, None, None
        self._sub, self._t0, self._start_step = 0, float(d.time), int(inner.timestep)
        self._last_eef = None
        controller = inner.robots[0].controller
        self._orig = controller.run_controller
        controller.run_controller = self._run_controller

    @staticmethod
    def nominal_obstacle(env: Any, obs: dict[str, Any]) -> str:
        from env import obstacle_names
        from metrics import active_obstacle

        names = obstacle_names(env)
        return active_obstacle(names, {n: obs[f"{n}_pos"] for n in names})

    # -- 20 Hz ------------------------------------------------------------------------------------

    def act(self, env: Any, obs: dict[str, Any]) -> np.ndarray:
        action = np.asarray(self.nominal.act(env, obs), dtype=np.float64).copy()
        sim = env.env.sim
        d = sim.data._data
        site = sim.model.site_name2id("gripper0_grip_site")
        pos = np.array(d.site_xpos[site])
        rot = np.array(d.site_xmat[site]).reshape(3, 3)
        if self._last_eef is not None and self._last_ask >= STALL_ASK_M:
            self.stall_steps += int(np.linalg.norm(pos - self._last_eef) < STALL_MOVE_M)
        self._last_eef, self._last_ask = pos, float(np.linalg.norm(action[:3]) * POS_SCALE_M)
        row = np.concatenate(
            [action[:3] * POS_SCALE_M, action[3:6] * ROT_SCALE_RAD, [0.5 * (np.clip(action[6], -1, 1) + 1)]]
        )
        self._chunk = {
            "start": float(d.time) - self._t0,
            "dt": CHUNK_HORIZON_S,
            "actions": encode(row[None, :]),
            "ref_pos": encode(pos),
            "ref_quat": encode(tcp_quat_wxyz(rot)),
        }
        return action

    # -- 500 Hz substeps, 100 Hz ticks ------------------------------------------------------------

    def _active(self) -> bool:
        inner = self._env.env
        return (
            inner.timestep >= self._start_step
            and inner.robots[0].controller.run_controller == self._run_controller
        )

    def _run_controller(self) -> np.ndarray:
        if not self._active():
            return self._orig()
        sim = self._env.env.sim
        m, d = sim.model._model, sim.data._data
        panda = self._panda
        q, qd = d.qpos[panda.arm_qpos].copy(), d.qvel[panda.arm_dof].copy()
        dt = float(m.opt.timestep)
        if self._sub % TICK_SUBSTEPS == 0:
            self._tick(d, q, qd, dt * TICK_SUBSTEPS)
            self._q_ref = q.copy()
        else:
            self._q_ref = self._q_ref + self._qd_cmd * dt
        self._sub += 1
        full = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, full, d.qM)
        mass = full[np.ix_(panda.arm_dof, panda.arm_dof)]
        acc = TRACK_KD * (self._qd_cmd - qd) + TRACK_KP * (self._q_ref - q)
        return mass @ acc + d.qfrc_bias[panda.arm_dof]

    def _tick(self, d: Any, q: np.ndarray, qd: np.ndarray, tick_s: float) -> None:
        self._watch_grasp(d, tick_s)
        f = self._panda.finger_qpos
        width = float(d.qpos[f[0]] - d.qpos[f[1]])
        reply = self._client.request(
            "tick", t=float(d.time) - self._t0, q=encode(q), qd=encode(qd), width=width, chunk=self._chunk
        )
        self._chunk = None  # sent once; the server keeps tracking it
        self._qd_cmd = decode(reply["qd"])
        self.ticks += 1
        status = reply["status"]
        self.statuses[status] = self.statuses.get(status, 0) + 1
        self.brakes += int(status != "ok")
        if reply["injected"]:
            self.held_samples, self.inject_delay_s = self._pending_points, float(d.time) - self._grasp_time
        self.held_pending = reply["pending"]
        self.interventions += int(reply["intervention"] > INTERVENTION_RAD_S)
        if math.isfinite(reply["min_h"]):
            self.min_h = min(self.min_h, reply["min_h"])

    def _watch_grasp(self, d: Any, tick_s: float) -> None:
        """Grasp: an object touches a left and a right finger geom (contacts.py's rule)."""
        held = self.held_object(d)
        if held is not None and not self._held:
            self._held, self._unheld_s = True, 0.0
            self.grasps += 1
            if self.inject_held:
                self._inject(held)
        elif held is None and self._held:
            self._unheld_s += tick_s
            if self._unheld_s >= RELEASE_DELAY_S:
                self._held = False
                if self.inject_held:
                    self._client.request("release")
        elif held is not None:
            self._unheld_s = 0.0

    def held_object(self, d: Any) -> int | None:
        """Root body id of an object held between both fingers now, else None."""
        n = d.ncon
        if not n:
            return None
        g1, g2 = d.contact.geom1[:n], d.contact.geom2[:n]
        grp = self._groups
        o1, o2 = grp.object_id[g1], grp.object_id[g2]
        left = set(o2[grp.left_finger[g1]]) | set(o1[grp.left_finger[g2]])
        right = set(o2[grp.right_finger[g1]]) | set(o1[grp.right_finger[g2]])
        both = sorted(int(i) for i in (left & right) if i >= 0)
        if not both:
            return None
        m = self._env.env.sim.model._model
        body_of_geom = np.asarray(m.geom_bodyid)
        geom = int(np.flatnonzero(grp.object_id == both[0])[0])
        return int(m.body_rootid[body_of_geom[geom]])

    def _inject(self, root: int) -> None:
        sim = self._env.env.sim
        m, d = sim.model._model, sim.data._data
        pose, half = held_box(
            m, d, root, m.body(HAND_BODY).id, lambda g, p, r: collision_points(sim, g, p, r)
        )
        reply = self._client.request(
            "grasp", name=f"held_{m.body(root).name}", pose_in_hand=encode(pose), half_extents=encode(half)
        )
        self._pending_points, self._grasp_time = int(reply["n_points"]), float(d.time)


def vlpsa_ni() -> VlpsaArm:
    """`vlpsa-ni`: no held-object injection."""
    return VlpsaArm(inject_held=False)


def vlpsa_full() -> VlpsaArm:
    """`vlpsa`: held-object samples injected at grasp."""
    return VlpsaArm(inject_held=True)
