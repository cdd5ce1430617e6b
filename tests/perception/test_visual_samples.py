"""Perception's samples of the robot as the cameras see it: visual meshes, placed like the collision ones."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from scipy.spatial import cKDTree

from services.filter.collision_geometry import LinkGeometry
from services.filter.config import SurfaceSamplesConfig
from services.filter.surface_cover import LinkCover, dense_vertices
from services.filter.surface_samples import SurfaceSampleSet
from services.perception import SelfFilterConfig
from services.perception.self_filter import camera_exclusion
from services.perception.visual_samples import (
    MJCF_TO_URDF,
    join_covers,
    load_visual_geometry,
    self_filter_samples,
)
from services.sim import SimConfig, Simulation
from tests.perception.sim_frames import depth_frame, set_arm
from vlpsa import fr3

# 1 cm covers (dense set at 2 mm): what deploy/sim.yaml uses; built once, then cached.
SAMPLES = SurfaceSamplesConfig(epsilon_m=0.01, dense_radius_m=0.002)
STRIDE = 5  # every 5th triangle corner (~140k points) keeps the checks fast
POSES = [fr3.Q_HOME, fr3.Q_HOME + np.array([0.4, 0.3, -0.3, 0.4, 0.6, -0.3, 0.9])]


@pytest.fixture(scope="module")
def geometry() -> dict[str, LinkGeometry]:
    return load_visual_geometry()


@pytest.fixture(scope="module")
def collision() -> SurfaceSampleSet:
    return SurfaceSampleSet.from_config(SAMPLES)


def point_set(points: dict[str, np.ndarray], reference: SurfaceSampleSet) -> SurfaceSampleSet:
    """Points (link frame) per link as a sample set moving like `reference` (same kinematics, finger axes)."""
    covers = {n: LinkCover(link=n, points=p, cover_radius_m=0.0, dense_count=0) for n, p in points.items()}
    order = [n for n in reference.group_names if n in covers]
    axes = {n: reference._finger_axes[n] for n in order if n in reference._finger_axes}
    return SurfaceSampleSet(
        {n: covers[n] for n in order}, reference.kinematics, epsilon_m=0.0, finger_axes=axes
    )


def vertices(geometry: dict[str, LinkGeometry]) -> dict[str, np.ndarray]:
    return {n: g.triangles.reshape(-1, 3)[::STRIDE] for n, g in geometry.items()}


def test_visual_meshes_are_placed_where_mujoco_renders_them(geometry, collision) -> None:
    """MJCF body frames are the URDF link frames: pinocchio places every visual vertex as MuJoCo does."""
    sim = Simulation(SimConfig(seed=0))
    ours = point_set(vertices(geometry), collision)
    try:
        sim.reset(0)
        m, d = sim.model, sim.data
        for q, width in zip(POSES, (0.08, 0.03), strict=True):
            set_arm(sim, q)
            for joint in fr3.FINGER_JOINTS:
                d.qpos[m.jnt_qposadr[m.joint(joint).id]] = width / 2
            mujoco.mj_forward(m, d)
            ours.set_gripper_width(width)
            placed = ours.points_world(q)
            expected = []
            for name in ours.group_names:
                body = next((b for b, u in MJCF_TO_URDF.items() if u == name), name)
                b = m.body(body).id
                local = geometry[name].triangles.reshape(-1, 3)[::STRIDE]
                expected.append(local @ d.xmat[b].reshape(3, 3).T + d.xpos[b])
            np.testing.assert_allclose(
                placed, np.concatenate(expected), atol=1e-7
            )  # float32-stored MuJoCo poses
    finally:
        sim.close()


def test_visual_meshes_reach_outside_the_collision_cover_and_the_joined_set_covers_both(
    geometry, collision
) -> None:
    joined = self_filter_samples(
        SelfFilterConfig(samples=SAMPLES, visual_geometry=True), collision.kinematics
    )
    assert joined.group_names == collision.group_names  # one group per link, chain order
    assert joined.count > 1.5 * collision.count
    assert 0.009 < joined.cover_radius_m <= SAMPLES.epsilon_m
    mesh = point_set(vertices(geometry), collision)
    for s in (mesh, joined, collision):
        s.set_gripper_width(0.08)
    for q in POSES:
        dense = mesh.points_world(q)
        to_joined, _ = cKDTree(joined.points_world(q)).query(dense)
        to_collision, _ = cKDTree(collision.points_world(q)).query(dense)
        assert to_joined.max() <= SAMPLES.epsilon_m  # the proven bound, on the mesh vertices
        assert to_collision.max() > 0.02  # link6's buttons, link7, the hand: 2.2-2.3 cm out


def test_join_covers_keeps_both_point_sets_and_the_larger_radius() -> None:
    a = {"l1": LinkCover(link="l1", points=np.zeros((2, 3)), cover_radius_m=0.01, dense_count=5)}
    b = {
        "l1": LinkCover(link="l1", points=np.ones((3, 3)), cover_radius_m=0.012, dense_count=7),
        "l2": LinkCover(link="l2", points=np.ones((1, 3)), cover_radius_m=0.005, dense_count=1),
    }
    out = join_covers(a, b)
    assert list(out) == ["l1", "l2"] and len(out["l1"].points) == 5
    assert out["l1"].cover_radius_m == 0.012 and out["l1"].dense_count == 12


@pytest.mark.parametrize("visual", [True, False], ids=["visual_and_collision", "collision_only"])
def test_every_robot_pixel_of_the_real_cameras_lies_within_r_e_of_a_sample(
    visual: bool, geometry, collision
) -> None:
    """Rendered robot pixels (within 4 mm of the visual meshes, densified to 2 mm) vs a 1.2 cm ball.

    With the visual covers every one is excluded (the farthest is ~8 mm from a
    sample, the proven bound 1 cm); the collision cover alone leaves the
    visual parts outside it (link6's buttons, link7, the hand) in the map.
    """
    samples = self_filter_samples(
        SelfFilterConfig(samples=SAMPLES, visual_geometry=visual), collision.kinematics
    )
    surface = point_set({n: dense_vertices(g.triangles, 0.002) for n, g in geometry.items()}, collision)
    sim = Simulation(SimConfig(seed=0))
    kept_robot = 0
    try:
        sim.reset(0)
        for q in POSES:
            set_arm(sim, q)
            for s in (samples, surface):
                s.set_gripper_width(sim.gripper_width_m)
            tree = cKDTree(surface.points_world(q))
            for camera in sim.camera_names:
                frame = depth_frame(sim, camera)
                excluded = camera_exclusion(frame, samples.points_world(q), 0.012, 0.012)
                v, u = np.nonzero(frame.valid & ~excluded)
                z = frame.depth[v, u].astype(float)
                K, T = frame.K, frame.world_T_camera
                cam = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=1)
                distance, _ = tree.query(cam @ T[:3, :3].T + T[:3, 3], distance_upper_bound=0.004)
                kept_robot += int(np.count_nonzero(distance < 0.004))
    finally:
        sim.close()
    if visual:
        assert kept_robot == 0
    else:
        assert kept_robot > 50
