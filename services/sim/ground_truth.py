"""Ground-truth occupancy of a sim scene: every non-robot geom rasterised into a boolean voxel grid.

The grid is `VoxelGrid`: cells of edge `spacing_m` from `min_corner_m`, cell
(i, j, k) centred at min_corner + spacing (i + 1/2, j + 1/2, k + 1/2); the
result is a `GridLevel` whose `origin` is the centre of cell (0, 0, 0), the
layout services.poisson reads.

A cell is occupied when the signed distance from its centre to a geom is at
most `inflate_m`. With the default `inflate_m = None` that is half the cell
diagonal (sqrt(3) / 2 * spacing), so every cell the geom touches is marked
(a conservative superset, never a miss); `inflate_m = 0` marks the cells whose
centre lies inside. Geoms are read at their current pose in `data`
(`geom_xpos`, `geom_xmat`), so moving (mocap) obstacles are where the last
step put them. Shapes: box, sphere, capsule, cylinder, and plane (the solid
half-space below it); any other type of a non-robot geom raises ValueError.

What the sensors observe (`observed_cells`): the cells that hold a return of
an exact (noise-free) depth image or LiDAR sweep, i.e. the cells the visible
surface passes through at a sampled ray. A truth cell that holds none is
inside an object, behind another one, or on a face turned away from every
sensor: no map can know it, so map-versus-truth comparisons leave it out.

The robot's halo (`RobotSurface`): every robot geom (visual and collision
meshes, finger boxes) at its current pose; `near` flags the points within a
distance of one, by its convex hull (a mesh lies inside its hull, so a point
within d of the mesh is within d of the hull, and the largest signed distance
to the hull's face planes is at most that: a conservative test).
"""

from __future__ import annotations

import math
from collections.abc import Collection
from dataclasses import dataclass

import mujoco
import numpy as np
from scipy.spatial import ConvexHull

from vlpsa.types import GridLevel

_BOX = int(mujoco.mjtGeom.mjGEOM_BOX)
_SPHERE = int(mujoco.mjtGeom.mjGEOM_SPHERE)
_CAPSULE = int(mujoco.mjtGeom.mjGEOM_CAPSULE)
_CYLINDER = int(mujoco.mjtGeom.mjGEOM_CYLINDER)
_PLANE = int(mujoco.mjtGeom.mjGEOM_PLANE)
SUPPORTED_TYPES = (_BOX, _SPHERE, _CAPSULE, _CYLINDER, _PLANE)


@dataclass(frozen=True, kw_only=True)
class VoxelGrid:
    """A box of cubic cells.

    Attributes:
        min_corner_m: (3,) world min corner of cell (0, 0, 0).
        size_m: (3,) extent (m); the cell count per axis is round(size / spacing), >= 1.
        spacing_m: cell edge (m).
    """

    min_corner_m: tuple[float, float, float]
    size_m: tuple[float, float, float]
    spacing_m: float

    def __post_init__(self) -> None:
        corner, size = np.asarray(self.min_corner_m, float), np.asarray(self.size_m, float)
        if corner.shape != (3,) or not np.all(np.isfinite(corner)):
            raise ValueError(f"VoxelGrid.min_corner_m: expected 3 finite numbers, got {self.min_corner_m!r}")
        if size.shape != (3,) or not np.all(np.isfinite(size)) or np.any(size <= 0):
            raise ValueError(f"VoxelGrid.size_m: expected 3 finite numbers > 0, got {self.size_m!r}")
        if not (math.isfinite(self.spacing_m) and self.spacing_m > 0):
            raise ValueError(f"VoxelGrid.spacing_m: expected a finite number > 0, got {self.spacing_m!r}")

    @property
    def shape(self) -> tuple[int, int, int]:
        n = [max(1, round(s / self.spacing_m)) for s in self.size_m]
        return n[0], n[1], n[2]

    @property
    def origin_m(self) -> np.ndarray:
        """(3,) centre of cell (0, 0, 0)."""
        return np.asarray(self.min_corner_m, dtype=float) + 0.5 * self.spacing_m

    def axis_centres(self, axis: int) -> np.ndarray:
        """(n,) cell-centre coordinates along one axis (m)."""
        return self.origin_m[axis] + self.spacing_m * np.arange(self.shape[axis])


def geom_signed_distance(geom_type: int, size: np.ndarray, points_local: np.ndarray) -> np.ndarray:
    """(P,) signed distance (m, < 0 inside) of points (P, 3) in the geom frame to a MuJoCo primitive.

    `size` is MuJoCo's geom_size: box half extents; sphere radius; capsule and
    cylinder radius and half length along local z; plane: ignored (solid z <= 0).
    """
    p = np.asarray(points_local, dtype=float)
    if geom_type == _BOX:
        q = np.abs(p) - size[:3]
        return np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)
    if geom_type == _SPHERE:
        return np.linalg.norm(p, axis=1) - size[0]
    if geom_type == _CAPSULE:
        axis_point = np.zeros_like(p)
        axis_point[:, 2] = np.clip(p[:, 2], -size[1], size[1])
        return np.linalg.norm(p - axis_point, axis=1) - size[0]
    if geom_type == _CYLINDER:
        d = np.stack([np.hypot(p[:, 0], p[:, 1]) - size[0], np.abs(p[:, 2]) - size[1]], axis=1)
        return np.linalg.norm(np.maximum(d, 0.0), axis=1) + np.minimum(d.max(axis=1), 0.0)
    if geom_type == _PLANE:
        return p[:, 2].copy()
    raise ValueError(f"geom type {mujoco.mjtGeom(geom_type).name} has no signed distance here")


def geom_local_half_extents(geom_type: int, size: np.ndarray) -> np.ndarray:
    """(3,) half extents of the geom's bounding box in its own frame."""
    if geom_type == _BOX:
        return size[:3].copy()
    if geom_type == _SPHERE:
        return np.full(3, size[0])
    return np.array([size[0], size[0], size[1] + (size[0] if geom_type == _CAPSULE else 0.0)])


def geom_collides(model: mujoco.MjModel, geom: int) -> bool:
    """Whether the geom takes part in contacts (contype or conaffinity set)."""
    return bool(model.geom_contype[geom] != 0 or model.geom_conaffinity[geom] != 0)


def robot_bodies(model: mujoco.MjModel, root: str = "base") -> set[int]:
    """Ids of `root` and every body below it (the robot)."""
    root_id = model.body(root).id
    out = set()
    for b in range(model.nbody):
        a = b
        while a > 0 and a != root_id:
            a = int(model.body_parentid[a])
        if a == root_id:
            out.add(b)
    return out


def obstacle_geoms(
    model: mujoco.MjModel, exclude_bodies: Collection[str] = (), robot_root: str | None = "base"
) -> list[int]:
    """Colliding geoms outside the robot (None: no robot) and the excluded bodies (by name), in id order.

    Raises:
        ValueError: an excluded name is no body of the model, or a geom has an unsupported type.
    """
    names = {model.body(i).name for i in range(model.nbody)}
    unknown = sorted(set(exclude_bodies) - names)
    if unknown:
        raise ValueError(f"exclude_bodies: no body named {unknown} in the model")
    robot = robot_bodies(model, robot_root) if robot_root is not None else set()
    skip = robot | {model.body(n).id for n in exclude_bodies}
    geoms = []
    for g in range(model.ngeom):
        if int(model.geom_bodyid[g]) in skip or not geom_collides(model, g):
            continue
        if int(model.geom_type[g]) not in SUPPORTED_TYPES:
            kind = mujoco.mjtGeom(int(model.geom_type[g])).name
            raise ValueError(f"geom {model.geom(g).name!r}: type {kind} cannot be rasterised")
        geoms.append(g)
    return geoms


def rasterise_geom(
    occupied: np.ndarray,
    grid: VoxelGrid,
    geom_type: int,
    size: np.ndarray,
    position: np.ndarray,
    rotation: np.ndarray,
    inflate_m: float,
) -> None:
    """Mark (in place) the cells of `occupied` (grid.shape) within inflate_m of one geom at a world pose.

    Only the cells inside the geom's world bounding box (grown by inflate_m)
    are evaluated; a plane is evaluated over the whole grid.
    """
    lo_idx, hi_idx = np.zeros(3, int), np.array(grid.shape)
    if geom_type != _PLANE:
        half_world = np.abs(rotation) @ geom_local_half_extents(geom_type, size) + inflate_m
        lo = (position - half_world - grid.origin_m) / grid.spacing_m
        hi = (position + half_world - grid.origin_m) / grid.spacing_m
        lo_idx = np.clip(np.floor(lo).astype(int), 0, grid.shape)
        hi_idx = np.clip(np.ceil(hi).astype(int) + 1, 0, grid.shape)
        if np.any(hi_idx <= lo_idx):
            return
    axes = [grid.axis_centres(a)[lo_idx[a] : hi_idx[a]] for a in range(3)]
    centres = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    local = (centres - position) @ rotation  # R^T (c - p), row-wise
    inside = geom_signed_distance(geom_type, size, local) <= inflate_m
    block = tuple(slice(lo_idx[a], hi_idx[a]) for a in range(3))
    occupied[block] |= inside.reshape(occupied[block].shape)


def occupancy_grid(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    grid: VoxelGrid,
    *,
    exclude_bodies: Collection[str] = (),
    inflate_m: float | None = None,
    robot_root: str | None = "base",
) -> GridLevel:
    """The occupancy of every non-robot geom at its current pose.

    Args:
        model, data: the MuJoCo model and a state whose kinematics are current
            (after mj_step or mj_forward).
        grid: where to rasterise.
        exclude_bodies: body names left out (e.g. the object while it is held).
        inflate_m: a cell is occupied when its centre is within this distance
            of a geom (m, >= 0); None: half the cell diagonal (conservative).
        robot_root: the robot's root body; it and everything below are left out (None: no robot).

    Returns:
        GridLevel of bool values (grid.shape), origin = centre of cell (0, 0, 0).

    Raises:
        ValueError: bad inflate_m, unknown excluded body, unsupported geom type.
    """
    inflate = 0.5 * math.sqrt(3.0) * grid.spacing_m if inflate_m is None else float(inflate_m)
    if not (math.isfinite(inflate) and inflate >= 0.0):
        raise ValueError(f"inflate_m: expected a finite number >= 0, got {inflate_m!r}")
    occupied = np.zeros(grid.shape, dtype=bool)
    for g in obstacle_geoms(model, exclude_bodies, robot_root):
        rotation = data.geom_xmat[g].reshape(3, 3)
        rasterise_geom(
            occupied, grid, int(model.geom_type[g]), model.geom_size[g], data.geom_xpos[g], rotation, inflate
        )
    return GridLevel(origin=grid.origin_m, spacing_m=grid.spacing_m, values=occupied)


def observed_cells(points_world: np.ndarray, grid: VoxelGrid) -> np.ndarray:
    """(grid.shape) bool: the cells holding any of the points (N, 3) m (half-open cells, floor rounding)."""
    points = np.asarray(points_world, dtype=float).reshape(-1, 3)
    points = points[np.all(np.isfinite(points), axis=1)]
    cells = np.floor((points - np.asarray(grid.min_corner_m, dtype=float)) / grid.spacing_m).astype(np.int64)
    inside = np.all((cells >= 0) & (cells < np.asarray(grid.shape)), axis=1)
    out = np.zeros(grid.shape, dtype=bool)
    out[tuple(cells[inside].T)] = True
    return out


def depth_points_world(depth: np.ndarray, K: np.ndarray, world_T_camera: np.ndarray) -> np.ndarray:
    """(M, 3) world points of a z-depth image's returns (> 0), pixel centres at integer (u, v)."""
    v, u = np.nonzero(np.asarray(depth) > 0.0)
    z = np.asarray(depth, dtype=float)[v, u]
    cam = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=1)
    return cam @ world_T_camera[:3, :3].T + world_T_camera[:3, 3]


class RobotSurface:
    """The robot's geoms (`robot_bodies`) as convex hulls in their geom frames, posed from `data`.

    Args:
        model: the MuJoCo model.
        robot_root: the robot's root body.
        extra_bodies: more bodies to count as the robot (e.g. a held object).
    """

    def __init__(
        self, model: mujoco.MjModel, robot_root: str = "base", extra_bodies: Collection[str] = ()
    ) -> None:
        bodies = robot_bodies(model, robot_root) | {model.body(n).id for n in extra_bodies}
        self.geoms: list[int] = []
        self._planes: list[np.ndarray] = []  # (F, 4): n . x + c, <= 0 inside, |n| = 1
        for g in range(model.ngeom):
            if int(model.geom_bodyid[g]) not in bodies:
                continue
            kind = int(model.geom_type[g])
            if kind == int(mujoco.mjtGeom.mjGEOM_MESH):
                mesh = int(model.geom_dataid[g])
                start, count = int(model.mesh_vertadr[mesh]), int(model.mesh_vertnum[mesh])
                vertices = np.asarray(model.mesh_vert[start : start + count], dtype=float)
                planes = ConvexHull(vertices, qhull_options="QJ").equations
            elif kind == _BOX:
                h = model.geom_size[g][:3]
                normals = np.vstack([np.eye(3), -np.eye(3)])
                planes = np.column_stack([normals, -np.concatenate([h, h])])
            else:
                raise ValueError(
                    f"robot geom {model.geom(g).name!r}: type {mujoco.mjtGeom(kind).name} unsupported"
                )
            self.geoms.append(g)
            self._planes.append(planes)
        self._rbound = np.array([model.geom_rbound[g] for g in self.geoms])

    def near(self, data: mujoco.MjData, points_world: np.ndarray, distance_m: float) -> np.ndarray:
        """(P,) bool: points (P, 3) m inside a geom's hull or within `distance_m` of one (a superset)."""
        points = np.asarray(points_world, dtype=float).reshape(-1, 3)
        out = np.zeros(len(points), dtype=bool)
        if len(points) == 0:
            return out
        centres = data.geom_xpos[self.geoms]
        gap = np.linalg.norm(points[:, None, :] - centres[None, :, :], axis=2)
        candidates = gap <= self._rbound[None, :] + distance_m
        for column in np.flatnonzero(candidates.any(axis=0)):
            g, rows = self.geoms[column], np.flatnonzero(candidates[:, column])
            local = (points[rows] - data.geom_xpos[g]) @ data.geom_xmat[g].reshape(3, 3)
            planes = self._planes[column]
            signed = (local @ planes[:, :3].T + planes[:, 3]).max(axis=1)
            out[rows[signed <= distance_m]] = True
        return out
