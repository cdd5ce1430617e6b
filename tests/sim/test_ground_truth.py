"""Ground-truth occupancy of sim geoms, and the Poisson field solved on it.

Oracles: analytic volumes of the primitives, points sampled inside / on the
true shapes (every one must fall in an occupied cell of the conservative
raster), and the distance bound of the conservative raster (no occupied cell
centre farther than half a cell diagonal from the shape).
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from services.poisson.config import DualGridConfig, PoissonConfig
from services.poisson.queries import query_dual
from services.sim import SimConfig, Simulation
from services.sim.ground_truth import VoxelGrid, geom_signed_distance, occupancy_grid
from services.sim.ground_truth_field import GroundTruthField

SPACING = 0.01
GRID = VoxelGrid(min_corner_m=(-0.2, -0.2, -0.2), size_m=(0.4, 0.4, 0.4), spacing_m=SPACING)
HALF_DIAGONAL = 0.5 * math.sqrt(3.0) * SPACING
ROT = np.array([[0.0, -0.6, 0.8], [1.0, 0.0, 0.0], [0.0, 0.8, 0.6]])  # a proper rotation (det +1)


def _model(kind: str, size: list[float], pos: list[float], rotation: np.ndarray) -> mujoco.MjModel:
    spec = mujoco.MjSpec()
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, rotation.ravel())
    body = spec.worldbody.add_body(name="thing", pos=pos, quat=list(quat))
    geom_type = getattr(mujoco.mjtGeom, f"mjGEOM_{kind.upper()}")
    body.add_geom(name="thing", type=geom_type, size=size + [0.0] * (3 - len(size)))
    return spec.compile()


def _raster(model: mujoco.MjModel, inflate_m: float | None) -> np.ndarray:
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    level = occupancy_grid(model, data, GRID, inflate_m=inflate_m, robot_root=None)
    assert level.values.dtype == np.bool_ and level.values.shape == (40, 40, 40)
    np.testing.assert_allclose(level.origin, [-0.195, -0.195, -0.195])
    return level.values


def _cell_index(points: np.ndarray) -> tuple[np.ndarray, ...]:
    idx = np.floor((points - np.asarray(GRID.min_corner_m)) / SPACING).astype(int)
    return idx[:, 0], idx[:, 1], idx[:, 2]


def _points_inside(kind: str, size: list[float], n: int, rng: np.random.Generator) -> np.ndarray:
    """n points uniform in the shape's local frame, from its own definition (rejection sampling)."""
    if kind == "box":
        return rng.uniform(-1.0, 1.0, (n, 3)) * np.asarray(size)
    r = size[0]
    half = 0.0 if kind == "sphere" else size[1]
    reach = np.array([r, r, half + (r if kind in ("sphere", "capsule") else 0.0)])
    out = np.zeros((0, 3))
    while len(out) < n:
        p = rng.uniform(-1.0, 1.0, (4 * n, 3)) * reach
        radial = np.hypot(p[:, 0], p[:, 1])
        if kind == "sphere":
            ok = np.linalg.norm(p, axis=1) <= r
        elif kind == "cylinder":
            ok = radial <= r
        else:
            z = np.abs(p[:, 2])
            ok = (radial <= r) & ((z <= half) | (np.hypot(radial, z - half) <= r))
        out = np.vstack([out, p[ok]])
    return out[:n]


SHAPES = {
    "box": ([0.06, 0.03, 0.045], 8 * 0.06 * 0.03 * 0.045),
    "sphere": ([0.07], 4.0 / 3.0 * math.pi * 0.07**3),
    "cylinder": ([0.04, 0.08], math.pi * 0.04**2 * 0.16),
    "capsule": ([0.03, 0.06], math.pi * 0.03**2 * 0.12 + 4.0 / 3.0 * math.pi * 0.03**3),
}


@pytest.mark.parametrize("kind", sorted(SHAPES))
def test_primitive_raster_matches_the_shape(kind: str) -> None:
    size, volume = SHAPES[kind]
    pos = np.array([0.013, -0.021, 0.008])
    model = _model(kind, size, list(pos), ROT)

    centre_cells = _raster(model, inflate_m=0.0)
    assert centre_cells.sum() * SPACING**3 == pytest.approx(volume, rel=0.06)

    conservative = _raster(model, inflate_m=None)
    rng = np.random.default_rng(1)
    inside_world = _points_inside(kind, size, 20_000, rng) @ ROT.T + pos
    assert conservative[_cell_index(inside_world)].all()  # nothing of the shape is missed
    assert (centre_cells <= conservative).all()
    centres = GRID.origin_m + SPACING * np.argwhere(conservative)
    geom_type = int(getattr(mujoco.mjtGeom, f"mjGEOM_{kind.upper()}"))
    distance = geom_signed_distance(geom_type, np.asarray(size), (centres - pos) @ ROT)
    assert distance.max() <= HALF_DIAGONAL + 1e-9  # and nothing far from it is marked


def test_signed_distance_of_each_primitive_at_known_points() -> None:
    box, sphere = int(mujoco.mjtGeom.mjGEOM_BOX), int(mujoco.mjtGeom.mjGEOM_SPHERE)
    capsule, cylinder = int(mujoco.mjtGeom.mjGEOM_CAPSULE), int(mujoco.mjtGeom.mjGEOM_CYLINDER)
    plane = int(mujoco.mjtGeom.mjGEOM_PLANE)
    p = np.array([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0], [0.3, 0.4, 0.0], [0.0, 0.0, 0.5]])
    np.testing.assert_allclose(
        geom_signed_distance(box, np.array([0.1, 0.2, 0.3]), p), [-0.1, 0.2, math.hypot(0.2, 0.2), 0.2]
    )
    np.testing.assert_allclose(geom_signed_distance(sphere, np.array([0.1]), p), [-0.1, 0.2, 0.4, 0.4])
    np.testing.assert_allclose(geom_signed_distance(capsule, np.array([0.1, 0.3]), p), [-0.1, 0.2, 0.4, 0.1])
    np.testing.assert_allclose(geom_signed_distance(cylinder, np.array([0.1, 0.3]), p), [-0.1, 0.2, 0.4, 0.2])
    np.testing.assert_allclose(geom_signed_distance(plane, np.zeros(3), p), [0.0, 0.0, 0.0, 0.5])


def test_bad_grid_excludes_and_geom_types_are_rejected() -> None:
    with pytest.raises(ValueError, match="spacing_m"):
        VoxelGrid(min_corner_m=(0.0, 0.0, 0.0), size_m=(1.0, 1.0, 1.0), spacing_m=0.0)
    with pytest.raises(ValueError, match="size_m"):
        VoxelGrid(min_corner_m=(0.0, 0.0, 0.0), size_m=(1.0, -1.0, 1.0), spacing_m=0.1)
    with pytest.raises(ValueError, match="min_corner_m"):
        VoxelGrid(min_corner_m=(0.0, math.nan, 0.0), size_m=(1.0, 1.0, 1.0), spacing_m=0.1)
    model = _model("ellipsoid", [0.05, 0.04, 0.03], [0.0, 0.0, 0.0], np.eye(3))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    with pytest.raises(ValueError, match=r"'thing'.*ELLIPSOID"):
        occupancy_grid(model, data, GRID, robot_root=None)
    with pytest.raises(ValueError, match=r"exclude_bodies.*nope"):
        occupancy_grid(model, data, GRID, exclude_bodies=("nope",), robot_root=None)
    with pytest.raises(ValueError, match="inflate_m"):
        occupancy_grid(model, data, GRID, exclude_bodies=("thing",), inflate_m=-0.1, robot_root=None)


SCENE_GRID = VoxelGrid(min_corner_m=(-0.3, -0.6, -0.1), size_m=(1.2, 1.2, 1.0), spacing_m=0.02)


def _occupied_at(values: np.ndarray, grid: VoxelGrid, point: np.ndarray) -> bool:
    i = np.floor((np.asarray(point) - np.asarray(grid.min_corner_m)) / grid.spacing_m).astype(int)
    return bool(values[tuple(i)])


def test_scene_raster_has_the_clutter_moving_ball_and_object_but_not_the_robot() -> None:
    sim = Simulation(SimConfig(scene="pick_place_clutter", seed=0))
    sim.reset(0)
    level = occupancy_grid(sim.model, sim.data, SCENE_GRID)
    occ = level.values
    assert _occupied_at(occ, SCENE_GRID, [0.5, 0.0, 0.15])  # the post
    assert _occupied_at(occ, SCENE_GRID, [0.3, 0.2, -0.03])  # the table
    assert _occupied_at(occ, SCENE_GRID, sim.task.object_pose.position)  # the cube
    for name, (position, _) in sim.link_poses().items():
        if name != sim.scene.object.name and position[2] > 0.1:
            assert not _occupied_at(occ, SCENE_GRID, position), name  # no robot link
    without = occupancy_grid(sim.model, sim.data, SCENE_GRID, exclude_bodies=("cube",)).values
    assert not _occupied_at(without, SCENE_GRID, sim.task.object_pose.position)
    assert (without <= occ).all() and without.sum() < occ.sum()

    ball = sim.model.body("ball").id
    before = sim.data.xpos[ball].copy()
    while np.linalg.norm(sim.data.xpos[ball] - before) < 0.12 and sim.time_s < 2.0:
        sim.command(np.zeros(7))
        sim.step()
    after = sim.data.xpos[ball].copy()
    assert np.linalg.norm(after - before) >= 0.12  # the ball moved more than its radius
    moved = occupancy_grid(sim.model, sim.data, SCENE_GRID).values
    assert _occupied_at(moved, SCENE_GRID, after) and not _occupied_at(moved, SCENE_GRID, before)


def test_ground_truth_field_is_converged_zero_on_obstacles_and_tracks_the_moving_ball() -> None:
    sim = Simulation(SimConfig(scene="pick_place_clutter", seed=0))
    sim.reset(0)
    truth = GroundTruthField(SCENE_GRID, poisson=PoissonConfig(epsilon_m=0.02, method="multigrid"))
    field = truth.solve(sim.model, sim.data, 0.0, exclude_bodies=("cube",))
    assert len(field.levels) == 1 and field.levels[0].converged
    coarse = field.coarse
    occupied = np.argwhere(truth.last_occupancy.values)
    centres = truth.last_occupancy.origin + SCENE_GRID.spacing_m * occupied
    h_occ = query_dual(coarse, None, centres)["h"]
    assert np.abs(h_occ).max() < 1e-6  # h = 0 on every occupied cell
    free_points = np.array([[0.3, -0.3, 0.4], [0.2, 0.3, 0.6]])
    assert (query_dual(coarse, None, free_points)["h"] > 1e-3).all()

    ball = sim.model.body("ball").id
    for _ in range(100):
        sim.command(np.zeros(7))
        sim.step()
    again = truth.solve(sim.model, sim.data, sim.time_s, exclude_bodies=("cube",))
    rate = query_dual(again.coarse, None, sim.data.xpos[ball][None] + [[0.0, 0.0, 0.08]])["dh_dt"]
    assert abs(float(rate[0])) > 1e-4  # the field changes where the ball moves

    dual = GroundTruthField(
        SCENE_GRID,
        poisson=PoissonConfig(epsilon_m=0.02, method="multigrid"),
        dual=DualGridConfig(
            coarsen_factor=2, fine_min_corner_m=(0.2, -0.3, 0.0), fine_size_m=(0.6, 0.6, 0.5)
        ),
    ).solve(sim.model, sim.data, sim.time_s)
    assert len(dual.levels) == 2 and all(level.converged for level in dual.levels)
    assert dual.levels[0].field.spacing_m == pytest.approx(0.04)
    assert dual.fine is not None and dual.fine.spacing_m == pytest.approx(0.02)
