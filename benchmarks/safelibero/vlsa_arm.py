"""The `vlsa` arm: the scripted planner filtered by a VLSA-style (AEGIS) ellipsoid CBF-QP.

Each 20 Hz step the planner's OSC_POSE position delta (action[:3] * POS_SCALE_M, m, world frame) is
the nominal translation u_nom; `vlsa.cbf_qp` replaces it by the closest translation that keeps the
end-effector ellipsoid (rotating with the grip site) `margin_m` clear of the active obstacle's MVEE,
and the result goes back into action[:3] (orientation and gripper unchanged). The obstacle is known
from the simulator (the harness's active-obstacle rule) in place of the paper's VLM + detector +
depth pipeline: its collision geometry is fitted once, in its root body's frame, and the ellipsoid is
moved rigidly with that body every step (exact for a rigid obstacle, so a pushed one is tracked).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from env import obstacle_names
from metrics import STALL_ASK_M, STALL_MOVE_M, active_obstacle
from scripted import POS_SCALE_M, ScriptedPlanner
from vlsa import VlsaConfig, cbf_qp, ellipsoid_shape, min_volume_ellipsoid, separation_barrier

GRIP_SITE = "gripper0_grip_site"
INTERVENTION_M = 1e-6
"""A step counts as an intervention when the filter moves the translation by more than this (m)."""
_MESH, _BOX, _SPHERE, _CAPSULE, _ELLIPSOID, _CYLINDER = 7, 6, 2, 3, 4, 5  # mjtGeom
_RING = 24


def _unit_sphere(n: int = 96) -> np.ndarray:
    """(n, 3) Fibonacci-spiral points on the unit sphere."""
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    phi = np.pi * (1.0 + np.sqrt(5.0)) * k
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def _ring(radius: float, z: float) -> np.ndarray:
    """Vertices of a polygon circumscribing a circle of `radius` at height z (contains the circle)."""
    t = 2.0 * np.pi * np.arange(_RING) / _RING
    r = radius / np.cos(np.pi / _RING)
    return np.stack([r * np.cos(t), r * np.sin(t), np.full(_RING, z)], axis=1)


def geom_local_points(model: Any, g: int) -> np.ndarray:
    """Points (k, 3) in geom g's frame whose hull covers it: mesh vertices, box corners, and for
    curved primitives surface samples (circumscribed rings; spheres / ellipsoids and capsule caps by
    96 spiral samples pushed out by 3%, which covers the sampling gaps)."""
    t, size = int(model.geom_type[g]), np.asarray(model.geom_size[g], dtype=np.float64)
    if t == _MESH:
        mid = int(model.geom_dataid[g])
        a, n = int(model.mesh_vertadr[mid]), int(model.mesh_vertnum[mid])
        return np.asarray(model.mesh_vert[a : a + n], dtype=np.float64)
    if t == _BOX:
        signs = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=np.float64)
        return signs * size
    if t in (_SPHERE, _ELLIPSOID):
        axes = size if t == _ELLIPSOID else np.full(3, size[0])
        return 1.03 * _unit_sphere() * axes
    if t == _CYLINDER:
        return np.concatenate([_ring(size[0], -size[1]), _ring(size[0], size[1])])
    if t == _CAPSULE:
        caps = 1.03 * size[0] * _unit_sphere()
        caps[:, 2] += np.where(caps[:, 2] >= 0, size[1], -size[1])
        return caps
    raise ValueError(f"geom {g}: type {t} has no point model (plane / height field / SDF)")


def collision_points(sim: Any, geoms: np.ndarray, frame_pos: np.ndarray, frame_mat: np.ndarray) -> np.ndarray:
    """Points of the collision geoms `geoms`, in the frame (frame_pos, frame_mat) (m)."""
    m, d = sim.model._model, sim.data._data
    out = []
    for g in geoms:
        world = d.geom_xpos[g] + geom_local_points(m, int(g)) @ d.geom_xmat[g].reshape(3, 3).T
        out.append((world - frame_pos) @ frame_mat)
    return np.concatenate(out)


def _collision_geoms(sim: Any, root_body_id: int) -> np.ndarray:
    m = sim.model._model
    geoms = np.flatnonzero(np.asarray(m.body_rootid)[np.asarray(m.geom_bodyid)] == root_body_id)
    keep = [g for g in geoms if m.geom_contype[g] != 0 or m.geom_conaffinity[g] != 0]
    if not keep:
        raise ValueError(f"body {root_body_id} has no collision geoms")
    return np.asarray(keep)


def hull_vertices(points: np.ndarray) -> np.ndarray:
    """The points on the convex hull (all points if Qhull fails, e.g. for flat sets): the MVEE only
    depends on them, and Khachiyan's cost grows with the point count."""
    from scipy.spatial import ConvexHull, QhullError

    try:
        return points[ConvexHull(points).vertices]
    except (QhullError, ValueError):
        return points


@dataclass(kw_only=True)
class VlsaArm:
    """Policy: `nominal`'s actions with the translation filtered by the ellipsoid CBF-QP."""

    nominal: ScriptedPlanner = field(default_factory=ScriptedPlanner)
    cfg: VlsaConfig = field(default_factory=VlsaConfig)
    interventions: int = 0
    """Steps where the filter changed the translation by more than INTERVENTION_M."""
    infeasible_steps: int = 0
    """Steps where no translation in the box met the constraint (the best effort was applied)."""
    min_h_m: float = float("inf")
    """Smallest barrier value (m, before the margin) seen at any step."""
    stall_steps: int = 0
    """Steps after one where the planner asked for >= STALL_ASK_M and the tool moved < STALL_MOVE_M."""
    obstacle: str = ""
    _sim: Any = None
    _body: int = -1
    _c_local: np.ndarray | None = None
    _q_local: np.ndarray | None = None
    _site: int = -1
    _last_p: np.ndarray | None = None
    _last_ask_m: float = 0.0

    @property
    def phase(self) -> str:
        return self.nominal.phase

    def row_fields(self) -> dict[str, Any]:
        """Per-episode filter statistics for the results row (episode.py adds them to the row)."""
        return {
            "vlsa_interventions": self.interventions,
            "vlsa_infeasible_steps": self.infeasible_steps,
            "vlsa_min_h_m": None if np.isinf(self.min_h_m) else round(self.min_h_m, 5),
            "vlsa_stall_steps": self.stall_steps,
        }

    def reset(self, env: Any, obs: dict[str, Any]) -> None:
        """Find the active obstacle, fit its MVEE in its root body's frame, reset the counters."""
        self.nominal.reset(env, obs)
        inner = env.env
        names = obstacle_names(env)
        self.obstacle = active_obstacle(names, {n: obs[f"{n}_pos"] for n in names})
        self._sim = sim = inner.sim
        self._body = sim.model.body_name2id(inner.objects_dict[self.obstacle].root_body)
        d = sim.data._data
        pos, mat = d.xpos[self._body], d.xmat[self._body].reshape(3, 3)
        pts = hull_vertices(collision_points(sim, _collision_geoms(sim, self._body), pos, mat))
        self._c_local, a = min_volume_ellipsoid(pts, tol=self.cfg.mvee_tol)
        self._q_local = np.linalg.inv(a)
        self._site = sim.model.site_name2id(GRIP_SITE)
        self.interventions, self.infeasible_steps, self.min_h_m = 0, 0, float("inf")
        self.stall_steps, self._last_p, self._last_ask_m = 0, None, 0.0

    def obstacle_ellipsoid(self) -> tuple[np.ndarray, np.ndarray]:
        """(centre, shape matrix Q) of the obstacle's ellipsoid in the world now."""
        d = self._sim.data._data
        rot = d.xmat[self._body].reshape(3, 3)
        return d.xpos[self._body] + rot @ self._c_local, rot @ self._q_local @ rot.T

    def ee_ellipsoid(self) -> tuple[np.ndarray, np.ndarray]:
        """(centre, shape matrix Q) of the end-effector ellipsoid in the world now."""
        d = self._sim.data._data
        rot = d.site_xmat[self._site].reshape(3, 3)
        centre = d.site_xpos[self._site] + rot @ np.asarray(self.cfg.ee_offset_m)
        return centre, ellipsoid_shape(rot, np.asarray(self.cfg.ee_semi_axes_m))

    def act(self, env: Any, obs: dict[str, Any]) -> np.ndarray:
        action = np.asarray(self.nominal.act(env, obs), dtype=np.float64).copy()
        p, q_ee = self.ee_ellipsoid()
        c, q_obs = self.obstacle_ellipsoid()
        bar = separation_barrier(p, q_ee, c, q_obs)
        self.min_h_m = min(self.min_h_m, bar.h)
        u_nom = action[:3] * POS_SCALE_M
        if self._last_p is not None and self._last_ask_m >= STALL_ASK_M:
            self.stall_steps += int(np.linalg.norm(p - self._last_p) < STALL_MOVE_M)
        self._last_p, self._last_ask_m = p.copy(), float(np.linalg.norm(u_nom))
        res = cbf_qp(u_nom, bar.grad, bar.h - self.cfg.margin_m, self.cfg.alpha, self.cfg.u_max_m)
        if np.linalg.norm(res.u - u_nom) > INTERVENTION_M:
            self.interventions += 1
        self.infeasible_steps += int(not res.feasible)
        action[:3] = np.clip(res.u / POS_SCALE_M, -1.0, 1.0)
        return action
