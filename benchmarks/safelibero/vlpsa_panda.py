"""The benchmark side of the `vlpsa` arms: Panda model, scene occupancy and held-object box, from MuJoCo.

Runs in the harness venv (numpy 1.26, mujoco 3.2.3); the filter itself runs in the project's venv
(vlpsa_server.py). Three things are read off the compiled MuJoCo model of a built libero env:

- `panda_urdf`: robosuite's Panda as a URDF in the names the project's filter expects (`fr3_joint1..7`,
  `fr3_link0..7`, `fr3_hand`, `fr3_leftfinger` / `fr3_rightfinger` on prismatic joints, `fr3_hand_tcp`),
  so `FR3Kinematics` and the surface-sample cover run unchanged on the Panda. Joint placements and
  axes are MuJoCo's body poses at q = 0; each collision geom becomes a `<collision>` element: boxes
  as boxes, meshes as the convex hull of their vertices (MuJoCo collides meshes by their hull),
  written as binary STL. `fr3_hand` is the `gripper0_right_gripper` body (the hand mesh's frame),
  `fr3_hand_tcp` the `gripper0_grip_site` (robosuite's eef site). Fingers open along +/-y of the
  hand by width / 2 each (width = qpos(finger 1) - qpos(finger 2)).
- `occupancy`: the scene's collision geoms voxelised on a regular grid, except the robot, the
  bodies passed as excluded (task targets, held object) and, inside given boxes, given bodies (a
  target's supports, `support_roots`, near it). A cell is occupied when its centre lies within
  `spacing * sqrt(3) / 2` of the geom (planes: below it), so every geom point is within that
  distance of an occupied centre; the Poisson buffer (epsilon) comes on top of it.
- `held_box`: the held object's collision-geom points as a box in the `fr3_hand` frame (centre pose,
  half extents) for grasp-triggered sample injection.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import ConvexHull

ROBOT_PREFIXES: tuple[str, ...] = ("robot0_", "gripper0_", "mount0_")
ARM_BODIES: tuple[str, ...] = tuple(f"robot0_link{i}" for i in range(8))
HAND_BODY = "gripper0_right_gripper"
FINGER_BODIES: tuple[tuple[str, str, float], ...] = (
    ("gripper0_leftfinger", "gripper0_finger_joint1", 1.0),
    ("gripper0_rightfinger", "gripper0_finger_joint2", -1.0),
)  # (body, joint, sign that makes the opening positive)
GRIP_SITE = "gripper0_grip_site"
_PLANE, _SPHERE, _CAPSULE, _ELLIPSOID, _CYLINDER, _BOX, _MESH = 0, 2, 3, 4, 5, 6, 7  # mjtGeom


def quat_to_rotation(quat_wxyz: np.ndarray) -> np.ndarray:
    """(3, 3) rotation of a unit quaternion [w, x, y, z]."""
    w, x, y, z = (float(v) for v in np.asarray(quat_wxyz, dtype=float) / np.linalg.norm(quat_wxyz))
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotation_to_rpy(rotation: np.ndarray) -> np.ndarray:
    """URDF roll-pitch-yaw (rad) with rotation = Rz(yaw) Ry(pitch) Rx(roll)."""
    r = np.asarray(rotation, dtype=float)
    pitch = math.atan2(-r[2, 0], math.hypot(r[0, 0], r[1, 0]))
    if math.hypot(r[0, 0], r[1, 0]) < 1e-9:  # gimbal lock: put everything in yaw
        return np.array([0.0, pitch, math.atan2(-r[0, 1], r[1, 1])])
    return np.array([math.atan2(r[2, 1], r[2, 2]), pitch, math.atan2(r[1, 0], r[0, 0])])


def _pose(position: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = rotation, position
    return out


def body_local_pose(model: Any, body: int) -> np.ndarray:
    """(4, 4) pose of `body` in its parent at q = 0 (MuJoCo body_pos / body_quat)."""
    return _pose(model.body_pos[body], quat_to_rotation(model.body_quat[body]))


def body_world_pose(data: Any, body: int) -> np.ndarray:
    return _pose(data.xpos[body], np.asarray(data.xmat[body]).reshape(3, 3))


def fixed_pose(model: Any, body: int, ancestor: int) -> np.ndarray:
    """Pose of `body` in `ancestor` through joint-free bodies (ValueError if a joint lies between)."""
    pose = np.eye(4)
    while body != ancestor:
        if model.body_jntnum[body]:
            raise ValueError(f"body {model.body(body).name} has a joint below {model.body(ancestor).name}")
        pose = body_local_pose(model, body) @ pose
        body = int(model.body_parentid[body])
        if body == 0:
            raise ValueError(f"body {model.body(ancestor).name} is not an ancestor")
    return pose


def geom_collides(model: Any, g: int) -> bool:
    return bool(model.geom_contype[g] or model.geom_conaffinity[g])


def mesh_hull(model: Any, mesh: int) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (V, 3), triangles (T, 3) indices) of a mesh's convex hull, in the mesh (= geom) frame."""
    a, n = int(model.mesh_vertadr[mesh]), int(model.mesh_vertnum[mesh])
    verts = np.asarray(model.mesh_vert[a : a + n], dtype=np.float64)
    hull = ConvexHull(verts)
    tris = hull.simplices.copy()
    # orient outwards: the normal of each facet is hull.equations[:, :3]
    normals = np.cross(verts[tris[:, 1]] - verts[tris[:, 0]], verts[tris[:, 2]] - verts[tris[:, 0]])
    flip = np.einsum("ij,ij->i", normals, hull.equations[:, :3]) < 0
    tris[flip] = tris[flip][:, [0, 2, 1]]
    return verts, tris


def write_stl(path: Path, triangles: np.ndarray) -> None:
    """Binary STL of (T, 3, 3) triangle vertices (m)."""
    tri = np.asarray(triangles, dtype=np.float32)
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    record = np.dtype([("normal", "<f4", 3), ("vertices", "<f4", (3, 3)), ("attr", "<u2")])
    faces = np.zeros(len(tri), dtype=record)
    faces["normal"], faces["vertices"] = normals, tri
    path.write_bytes(b"\0" * 80 + struct.pack("<I", len(tri)) + faces.tobytes())


def _origin_xml(pose: np.ndarray) -> str:
    xyz = " ".join(f"{v:.9g}" for v in pose[:3, 3])
    rpy = " ".join(f"{v:.9g}" for v in rotation_to_rpy(pose[:3, :3]))
    return f'<origin xyz="{xyz}" rpy="{rpy}"/>'


def _collisions_xml(model: Any, bodies: list[tuple[int, np.ndarray]], mesh_dir: Path) -> list[str]:
    """<collision> elements of the colliding geoms of `bodies` ((body id, body pose in the link))."""
    out = []
    for body, in_link in bodies:
        start, count = int(model.body_geomadr[body]), int(model.body_geomnum[body])
        for g in range(start, start + count):
            if not geom_collides(model, g):
                continue
            pose = in_link @ _pose(model.geom_pos[g], quat_to_rotation(model.geom_quat[g]))
            kind, size = int(model.geom_type[g]), np.asarray(model.geom_size[g], dtype=float)
            if kind == _BOX:
                shape = f'<box size="{" ".join(f"{2 * v:.9g}" for v in size)}"/>'
            elif kind == _MESH:
                verts, tris = mesh_hull(model, int(model.geom_dataid[g]))
                path = mesh_dir / f"{model.geom(g).name}.stl"
                write_stl(path, verts[tris])
                shape = f'<mesh filename="{path}"/>'
            else:
                raise ValueError(f"robot geom {model.geom(g).name}: type {kind} not supported (box, mesh)")
            out.append(f"    <collision>{_origin_xml(pose)}<geometry>{shape}</geometry></collision>")
    return out


def _link_xml(name: str, collisions: list[str]) -> str:
    inertia = 'ixx="1e-3" ixy="0" ixz="0" iyy="1e-3" iyz="0" izz="1e-3"'
    inertial = f'    <inertial><mass value="1"/><inertia {inertia}/></inertial>'
    return "\n".join([f'  <link name="{name}">', inertial, *collisions, "  </link>"])


def _joint_xml(
    name: str,
    kind: str,
    parent: str,
    child: str,
    pose: np.ndarray,
    axis: np.ndarray | None = None,
    limits: tuple[float, float] | None = None,
) -> str:
    parts = [
        f'  <joint name="{name}" type="{kind}">',
        f'    <parent link="{parent}"/>',
        f'    <child link="{child}"/>',
    ]
    parts.append(f"    {_origin_xml(pose)}")
    if axis is not None:
        parts.append(f'    <axis xyz="{" ".join(f"{v:.9g}" for v in axis)}"/>')
    if limits is not None:
        lo, hi = limits
        parts.append(f'    <limit lower="{lo:.9g}" upper="{hi:.9g}" effort="100" velocity="3"/>')
    parts.append("  </joint>")
    return "\n".join(parts)


def _descendants(model: Any, root: int, stop: set[int]) -> list[int]:
    """Bodies under `root` (itself included) not passing through `stop` bodies."""
    out, todo = [], [root]
    while todo:
        b = todo.pop()
        out.append(b)
        todo += [
            c for c in range(model.nbody) if int(model.body_parentid[c]) == b and c != b and c not in stop
        ]
    return out


@dataclass(frozen=True, kw_only=True)
class PandaModel:
    """The Panda of one env: URDF text (mesh files written next to it) and its world base pose."""

    urdf_path: Path
    base_pose: np.ndarray
    """(4, 4) world pose of robot0_link0 (the URDF root `fr3_link0`)."""
    arm_qpos: np.ndarray
    """(7,) qpos indices of robot0_joint1..7."""
    arm_dof: np.ndarray
    """(7,) dof indices of the same joints."""
    finger_qpos: np.ndarray
    """(2,) qpos indices of the two finger joints (width = qpos[0] - qpos[1])."""


def panda_urdf(model: Any, data: Any, out_dir: Path) -> PandaModel:
    """Write robosuite's Panda of `model` as `out_dir/panda.urdf` (+ STL hulls) and return its handles."""
    out_dir.mkdir(parents=True, exist_ok=True)
    ids = [model.body(n).id for n in ARM_BODIES]
    hand = model.body(HAND_BODY).id
    fingers = [model.body(b).id for b, _, _ in FINGER_BODIES]
    chain = set(ids) | {hand} | set(fingers)
    xml = ['<?xml version="1.0"?>', '<robot name="robosuite_panda">']
    arm_qpos, arm_dof = [], []
    for i, body in enumerate(ids):
        # the link's own geoms and those of joint-free bodies under it, down to the next chain body
        own = [(b, fixed_pose(model, b, body)) for b in _descendants(model, body, chain | {hand})]
        xml.append(_link_xml(f"fr3_link{i}", _collisions_xml(model, own, out_dir)))
        if i == 0:
            continue
        if int(model.body_jntnum[body]) != 1:
            raise ValueError(f"{ARM_BODIES[i]}: expected one joint")
        j = int(model.body_jntadr[body])
        if np.any(np.abs(model.jnt_pos[j]) > 1e-12):
            raise ValueError(f"{model.joint(j).name}: joint not at the body origin")
        arm_qpos.append(int(model.jnt_qposadr[j]))
        arm_dof.append(int(model.jnt_dofadr[j]))
        xml.append(
            _joint_xml(
                f"fr3_joint{i}",
                "revolute",
                f"fr3_link{i - 1}",
                f"fr3_link{i}",
                body_local_pose(model, body),
                axis=model.jnt_axis[j],
                limits=tuple(model.jnt_range[j]),
            )
        )
    hand_parts = [(b, fixed_pose(model, b, hand)) for b in _descendants(model, hand, set(fingers))]
    hand_parts = [(b, p) for b, p in hand_parts if b == hand or not model.body_jntnum[b]]
    xml.append(_link_xml("fr3_hand", _collisions_xml(model, hand_parts, out_dir)))
    xml.append(
        _joint_xml("fr3_hand_joint", "fixed", "fr3_link7", "fr3_hand", fixed_pose(model, hand, ids[7]))
    )
    finger_qpos = []
    for (_, joint, sign), body, link in zip(
        FINGER_BODIES, fingers, ("fr3_leftfinger", "fr3_rightfinger"), strict=True
    ):
        parts = [
            (b, fixed_pose(model, b, body) if b != body else np.eye(4))
            for b in _descendants(model, body, set())
        ]
        xml.append(_link_xml(link, _collisions_xml(model, parts, out_dir)))
        j = model.joint(joint).id
        finger_qpos.append(int(model.jnt_qposadr[j]))
        xml.append(
            _joint_xml(
                f"fr3_finger_{link[4:]}",
                "prismatic",
                "fr3_hand",
                link,
                body_local_pose(model, body) @ np.eye(4),
                axis=sign * np.asarray(model.jnt_axis[j]),
                limits=(0.0, 0.04),
            )
        )
    site = model.site(GRIP_SITE).id
    site_body = int(model.site_bodyid[site])
    site_pose = fixed_pose(model, site_body, hand) @ _pose(
        model.site_pos[site], quat_to_rotation(model.site_quat[site])
    )
    xml.append(_link_xml("fr3_hand_tcp", []))
    xml.append(_joint_xml("fr3_hand_tcp_joint", "fixed", "fr3_hand", "fr3_hand_tcp", site_pose))
    xml.append("</robot>")
    path = out_dir / "panda.urdf"
    path.write_text("\n".join(xml) + "\n")
    return PandaModel(
        urdf_path=path,
        base_pose=body_world_pose(data, ids[0]),
        arm_qpos=np.array(arm_qpos),
        arm_dof=np.array(arm_dof),
        finger_qpos=np.array(finger_qpos),
    )


# -- occupancy ------------------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class GridSpec:
    """A regular grid: cell (i, j, k) centred at origin + spacing (i, j, k)."""

    origin: np.ndarray
    spacing_m: float
    shape: tuple[int, int, int]

    @staticmethod
    def from_box(lo: np.ndarray, hi: np.ndarray, spacing_m: float) -> GridSpec:
        n = np.ceil((np.asarray(hi) - np.asarray(lo)) / spacing_m).astype(int) + 1
        return GridSpec(
            origin=np.asarray(lo, dtype=float), spacing_m=float(spacing_m), shape=tuple(int(v) for v in n)
        )

    def centres(self, lo_idx: np.ndarray, hi_idx: np.ndarray) -> np.ndarray:
        axes = [self.origin[a] + self.spacing_m * np.arange(lo_idx[a], hi_idx[a]) for a in range(3)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)


def _inside(model: Any, g: int, local: np.ndarray, r: float, hulls: dict[int, np.ndarray]) -> np.ndarray:
    """bool (...): local points (geom frame) within r of geom g (planes: below it)."""
    kind, size = int(model.geom_type[g]), np.asarray(model.geom_size[g], dtype=float)
    x, y, z = local[..., 0], local[..., 1], local[..., 2]
    if kind == _BOX:
        return np.all(np.abs(local) <= size + r, axis=-1)
    if kind == _SPHERE:
        return np.linalg.norm(local, axis=-1) <= size[0] + r
    if kind == _ELLIPSOID:
        return np.linalg.norm(local / (size + r), axis=-1) <= 1.0
    if kind == _CYLINDER:
        return (np.hypot(x, y) <= size[0] + r) & (np.abs(z) <= size[1] + r)
    if kind == _CAPSULE:
        zc = np.clip(z, -size[1], size[1])
        return np.sqrt(x * x + y * y + (z - zc) ** 2) <= size[0] + r
    if kind == _PLANE:
        inside = z <= r
        if size[0] > 0:
            inside &= np.abs(x) <= size[0] + r
        if size[1] > 0:
            inside &= np.abs(y) <= size[1] + r
        return inside
    if kind == _MESH:
        eq = hulls.setdefault(g, ConvexHull(mesh_hull(model, int(model.geom_dataid[g]))[0]).equations)
        return np.all(local @ eq[:, :3].T + eq[:, 3] <= r, axis=-1)
    raise ValueError(f"geom {model.geom(g).name}: type {kind} cannot be voxelised")


def _geom_world_box(model: Any, data: Any, g: int, r: float, grid: GridSpec) -> tuple[np.ndarray, np.ndarray]:
    kind = int(model.geom_type[g])
    rot = np.asarray(data.geom_xmat[g]).reshape(3, 3)
    lo_grid = grid.origin - grid.spacing_m
    hi_grid = grid.origin + grid.spacing_m * np.asarray(grid.shape)
    if kind == _PLANE:  # a half-space: the whole grid, or below the plane when it faces up
        if rot[2, 2] > 1.0 - 1e-9:
            hi_grid = hi_grid.copy()
            hi_grid[2] = min(hi_grid[2], float(data.geom_xpos[g][2]) + r)
        return lo_grid, hi_grid
    centre = data.geom_xpos[g] + rot @ model.geom_aabb[g, :3]
    ext = np.abs(rot) @ model.geom_aabb[g, 3:] + r
    return centre - ext, centre + ext


def occupancy(
    model: Any,
    data: Any,
    grid: GridSpec,
    excluded_roots: set[int],
    cleared: Sequence[tuple[np.ndarray, np.ndarray, set[int]]] = (),
) -> np.ndarray:
    """(nx, ny, nz) bool: cells within spacing sqrt(3)/2 of a colliding geom of the scene.

    Robot geoms (bodies named robot0_ / gripper0_ / mount0_) and geoms whose root body is in
    `excluded_roots` are left out; so are the cells with centres in a `cleared` box (world lo, hi)
    of the geoms whose root body is in that box's set (a target's supports, `support_roots`).
    """
    occ = np.zeros(grid.shape, dtype=bool)
    r = 0.5 * math.sqrt(3.0) * grid.spacing_m
    hulls: dict[int, np.ndarray] = {}
    body_root = np.asarray(model.body_rootid)
    for g in range(model.ngeom):
        body = int(model.geom_bodyid[g])
        if not geom_collides(model, g) or int(body_root[body]) in excluded_roots:
            continue
        if model.body(body).name.startswith(ROBOT_PREFIXES):
            continue
        lo, hi = _geom_world_box(model, data, g, r, grid)
        lo_idx = np.clip(np.floor((lo - grid.origin) / grid.spacing_m).astype(int), 0, grid.shape)
        hi_idx = np.clip(np.ceil((hi - grid.origin) / grid.spacing_m).astype(int) + 1, 0, grid.shape)
        if np.any(hi_idx <= lo_idx):
            continue
        centres = grid.centres(lo_idx, hi_idx)
        rot = np.asarray(data.geom_xmat[g]).reshape(3, 3)
        local = (centres - data.geom_xpos[g]) @ rot
        sl = tuple(slice(int(a), int(b)) for a, b in zip(lo_idx, hi_idx, strict=True))
        inside = _inside(model, g, local, r, hulls)
        for box_lo, box_hi, roots in cleared:
            if int(body_root[body]) in roots:
                inside &= ~np.all((centres >= box_lo) & (centres <= box_hi), axis=-1)
        occ[sl] |= inside
    return occ


def support_roots(model: Any, data: Any, root: int, bottom_z: float, tol_m: float = 0.01) -> set[int]:
    """Root bodies the object with root body `root` rests on: those of geoms in contact with one of its
    geoms at a point within `tol_m` above its bottom `bottom_z` (world z, m); robot bodies excluded."""
    body_root = np.asarray(model.body_rootid)[np.asarray(model.geom_bodyid)]
    out = set()
    for c in data.contact[: data.ncon]:
        g1, g2 = int(c.geom1), int(c.geom2)
        for mine, other in ((g1, g2), (g2, g1)):
            other_root = int(body_root[other])
            if int(body_root[mine]) != root or other_root == root:
                continue
            if model.body(int(model.geom_bodyid[other])).name.startswith(ROBOT_PREFIXES):
                continue
            if float(c.pos[2]) <= bottom_z + tol_m:
                out.add(other_root)
    return out


def held_box(
    model: Any, data: Any, root_body: int, hand_body: int, points_fn: Any
) -> tuple[np.ndarray, np.ndarray]:
    """(pose (4, 4) in the hand frame, half extents (3,)) of the box round an object's collision geoms.

    The box is axis-aligned in the object's root-body frame; `points_fn(geoms, pos, mat)` gives the
    geoms' hull points in a frame (vlsa_arm.collision_points).
    """
    body_root = np.asarray(model.body_rootid)[np.asarray(model.geom_bodyid)]
    geoms = np.asarray([g for g in np.flatnonzero(body_root == root_body) if geom_collides(model, int(g))])
    obj = body_world_pose(data, root_body)
    pts = points_fn(geoms, obj[:3, 3], obj[:3, :3])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    box_in_world = obj @ _pose(0.5 * (lo + hi), np.eye(3))
    pose = np.linalg.solve(body_world_pose(data, hand_body), box_in_world)
    return pose, 0.5 * (hi - lo)
