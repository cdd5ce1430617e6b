"""Surface samples: epsilon-cover of every FR3 link, cache, point Jacobians, motion, held objects.

Independent oracles: fresh dense samplings with other seeds for the cover
radius, finite differences for the Jacobians, and MuJoCo's forward kinematics
of franky-sim's MJCF (its own STL loading and body/geom poses) for the sample
motion.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
from scipy.spatial import cKDTree

from services.filter.collision_geometry import load_collision_geometry, read_stl
from services.filter.config import SurfaceSamplesConfig
from services.filter.surface_cover import (
    bisect_to_edge,
    box_surface_dense,
    build_link_covers,
    cover_radius,
    dense_vertices,
    epsilon_cover_of_box,
    sample_surface,
    surface_area,
)
from services.filter.surface_samples import SurfaceSampleSet
from vlpsa import fr3
from vlpsa.errors import ConfigError
from vlpsa.kinematics import HAND_FRAME, FR3Kinematics

EPS = 0.02
DENSE = 0.0015  # a coarser dense set than the default 1 mm keeps the build at a few seconds


@pytest.fixture(scope="module")
def config(tmp_path_factory: pytest.TempPathFactory) -> SurfaceSamplesConfig:
    return SurfaceSamplesConfig(
        epsilon_m=EPS, dense_radius_m=DENSE, cache_dir=tmp_path_factory.mktemp("samples")
    )


@pytest.fixture(scope="module")
def samples(config: SurfaceSamplesConfig) -> SurfaceSampleSet:
    return SurfaceSampleSet.from_config(config)


@pytest.fixture(scope="module")
def geometry() -> dict:
    return load_collision_geometry(fr3.urdf_path())


@pytest.fixture(scope="module")
def mj() -> tuple[mujoco.MjModel, mujoco.MjData]:
    spec = mujoco.MjSpec.from_file(str(fr3.mjcf_path()))
    spec.meshdir = str(fr3.mjcf_path().parent / "meshes")
    model = spec.compile()
    return model, mujoco.MjData(model)


def _random_q(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(fr3.Q_MIN, fr3.Q_MAX)


def test_every_link_is_sampled(samples: SurfaceSampleSet, geometry: dict) -> None:
    expected = {*(f"fr3_link{i}" for i in range(8)), "fr3_hand", "fr3_leftfinger", "fr3_rightfinger"}
    expected.discard("fr3_link8")  # a frame without geometry
    assert set(samples.group_names) == expected == set(geometry)
    assert samples.link_index.shape == (samples.count,)
    per_link = [len(c.points) for c in samples.link_covers.values()]
    assert np.array_equal(np.bincount(samples.link_index), per_link)
    assert np.array_equal(samples.group_starts, np.cumsum([0, *per_link[:-1]]))
    assert samples.cover_radius_m <= EPS


def test_cover_radius_holds_on_the_continuous_surface(samples: SurfaceSampleSet, geometry: dict) -> None:
    """Fresh dense random points (2e6 / m^2) on every link are all within epsilon of a sample.

    The reported radius is a proven bound (dense radius + FPS radius), so it is
    at least what any sampling measures; the cover is tight, not wasteful.
    """
    for number, (name, cover) in enumerate(samples.link_covers.items()):
        triangles = geometry[name].triangles
        count = max(20_000, math.ceil(surface_area(triangles) * 2e6))
        check = sample_surface(triangles, count, np.random.default_rng([1000, number]))
        measured = cover_radius(check, cover.points)
        assert measured <= cover.cover_radius_m <= EPS, (name, measured, cover.cover_radius_m)
        assert measured > 0.85 * EPS, (name, measured)


def test_dense_vertices_cover_a_sliver_within_their_radius() -> None:
    """Longest-edge bisection: every edge <= sqrt(3) delta, area kept, and every point within delta."""
    sliver = np.array([[[0.0, 0.0, 0.0], [0.3, 0.0, 0.0], [0.1, 0.004, 0.0]]])
    delta = 0.002
    pieces = bisect_to_edge(sliver, math.sqrt(3) * delta)
    edges = np.linalg.norm(pieces - np.roll(pieces, 1, axis=1), axis=2)
    assert edges.max() <= math.sqrt(3) * delta + 1e-15
    assert surface_area(pieces) == pytest.approx(surface_area(sliver), rel=1e-12)
    dense = dense_vertices(sliver, delta)
    assert len(np.unique(dense, axis=0)) == len(dense)
    check = sample_surface(sliver, 50_000, np.random.default_rng(0))
    assert cover_radius(check, dense) <= delta
    with pytest.raises(ValueError, match="max_edge_m"):
        bisect_to_edge(sliver, 0.0)
    with pytest.raises(ValueError, match="dense_radius_m"):
        dense_vertices(sliver, 1e-6)


def test_cache_round_trip_rebuild_on_new_config_and_version(tmp_path, monkeypatch) -> None:
    from services.filter import surface_cover

    coarse = SurfaceSamplesConfig(epsilon_m=0.05, dense_radius_m=0.005, cache_dir=tmp_path)
    first, cached_first = build_link_covers(coarse)
    second, cached_second = build_link_covers(coarse)
    assert not cached_first and cached_second
    for name in first:
        assert np.array_equal(first[name].points, second[name].points)
        assert first[name].cover_radius_m == second[name].cover_radius_m <= 0.05
    finer = SurfaceSamplesConfig(epsilon_m=0.04, dense_radius_m=0.005, cache_dir=tmp_path)
    third, cached_third = build_link_covers(finer)
    assert not cached_third
    assert sum(len(c.points) for c in third.values()) > sum(len(c.points) for c in first.values())
    monkeypatch.setattr(surface_cover, "CODE_VERSION", surface_cover.CODE_VERSION + 1)
    _, cached_bumped = build_link_covers(coarse)
    assert not cached_bumped  # a new code version never reads an old cache
    assert len(list(tmp_path.glob("*.npz"))) == 3


def test_samples_config_validation() -> None:
    with pytest.raises(ConfigError, match=r"samples\.dense_radius_m"):
        SurfaceSamplesConfig(epsilon_m=0.02, dense_radius_m=0.011)
    with pytest.raises(ConfigError, match=r"samples\.epsilon_m"):
        SurfaceSamplesConfig(epsilon_m=0.0)


def test_point_jacobians_match_finite_differences(samples: SurfaceSampleSet) -> None:
    samples.add_held_object(epsilon_cover_of_box(np.array([0.03, 0.02, 0.05]), EPS), "box")
    try:
        q = np.clip(_random_q(1), fr3.Q_MIN + 1e-3, fr3.Q_MAX - 1e-3)
        jac = samples.jacobians(q)
        assert jac.shape == (samples.count, 3, fr3.N_JOINTS)
        h = 1e-6
        for j in range(fr3.N_JOINTS):
            dq = np.zeros(fr3.N_JOINTS)
            dq[j] = h
            numeric = (samples.points_world(q + dq) - samples.points_world(q - dq)) / (2 * h)
            assert np.max(np.abs(numeric - jac[:, :, j])) < 1e-6, j
    finally:
        samples.clear_held_object()


def test_motion_on_a_moved_base_matches_frame_poses_and_finite_differences(
    samples: SurfaceSampleSet, geometry: dict
) -> None:
    """One pinocchio pass (joint frames + spatial Jacobian) against FR3Kinematics' per-frame poses."""
    from scipy.spatial.transform import Rotation

    base = np.eye(4)
    base[:3, :3] = Rotation.from_euler("xyz", [0.1, -0.2, 0.3]).as_matrix()
    base[:3, 3] = [0.3, -0.1, 0.2]
    kin = FR3Kinematics(base_pose=base)
    axes = {n: g.prismatic_axis for n, g in geometry.items() if g.prismatic_axis is not None}
    moved = SurfaceSampleSet(samples.link_covers, kin, epsilon_m=EPS, finger_axes=axes)
    moved.set_gripper_width(0.05)
    q = np.clip(_random_q(7), fr3.Q_MIN + 1e-3, fr3.Q_MAX - 1e-3)
    motion = moved.motion(q)
    for i, name in enumerate(moved.group_names):
        origin, rotation = kin.frame_pose(q, name)
        local = samples.link_covers[name].points + (0.025 * axes[name] if name in axes else 0.0)
        np.testing.assert_allclose(
            motion.points[moved.link_index == i], local @ rotation.T + origin, atol=1e-12
        )
    jac = motion.dense()
    step = 1e-6
    for j in range(fr3.N_JOINTS):
        dq = np.zeros(fr3.N_JOINTS)
        dq[j] = step
        numeric = (moved.points_world(q + dq) - moved.points_world(q - dq)) / (2 * step)
        assert np.max(np.abs(numeric - jac[:, :, j])) < 1e-6, j
    grad = np.random.default_rng(3).normal(size=(2, moved.count, 3))
    np.testing.assert_allclose(motion.project(grad), np.einsum("lnk,nkj->lnj", grad, jac), atol=1e-12)
    assert not jac[moved.link_index == 0].any()  # the base link does not move
    version = moved.layout_version
    moved.set_gripper_width(0.02)
    assert moved.layout_version != version
    with pytest.raises(ValueError, match="shape"):
        moved.motion(np.zeros(6))


def _dense_world(triangles_world: np.ndarray, seed: int) -> np.ndarray:
    area = surface_area(triangles_world)
    return sample_surface(triangles_world, max(4000, math.ceil(area * 1e6)), np.random.default_rng(seed))


def _set_q(mj: tuple[mujoco.MjModel, mujoco.MjData], q: np.ndarray, finger_m: float) -> None:
    model, data = mj
    data.qpos[:] = 0.0
    for name, value in zip(fr3.JOINT_NAMES, q, strict=True):
        data.qpos[model.joint(name).qposadr[0]] = value
    for name in fr3.FINGER_JOINTS:
        data.qpos[model.joint(name).qposadr[0]] = finger_m
    mujoco.mj_kinematics(model, data)


def _mujoco_mesh_triangles(mj: tuple[mujoco.MjModel, mujoco.MjData], mesh_name: str) -> np.ndarray:
    """World triangles of the geom using `mesh_name` (MuJoCo's own mesh frame and geom pose)."""
    model, data = mj
    mesh_id = model.mesh(mesh_name).id
    geom_id = int(np.flatnonzero(model.geom_dataid == mesh_id)[0])
    start, count = model.mesh_vertadr[mesh_id], model.mesh_vertnum[mesh_id]
    verts = model.mesh_vert[start : start + count]
    fstart, fcount = model.mesh_faceadr[mesh_id], model.mesh_facenum[mesh_id]
    faces = model.mesh_face[fstart : fstart + fcount]
    world = verts @ data.geom_xmat[geom_id].reshape(3, 3).T + data.geom_xpos[geom_id]
    return world[faces]


def test_samples_move_with_the_links(samples: SurfaceSampleSet, geometry: dict, mj) -> None:
    model, data = mj
    width = 0.06
    samples.set_gripper_width(width)
    try:
        for seed in (3, 4):
            q = _random_q(seed)
            _set_q(mj, q, width / 2)
            points = samples.points_world(q)
            for i, name in enumerate(samples.group_names):
                if name in ("fr3_leftfinger", "fr3_rightfinger"):
                    # MJCF fingers use other geometry: move the URDF boxes with MuJoCo's finger body.
                    body = "left_finger" if name == "fr3_leftfinger" else "right_finger"
                    body_id = model.body(body).id
                    rotation, origin = data.xmat[body_id].reshape(3, 3), data.xpos[body_id]
                    triangles = geometry[name].triangles @ rotation.T + origin
                else:
                    mesh = "hand_coll" if name == HAND_FRAME else name.removeprefix("fr3_") + "_coll"
                    triangles = _mujoco_mesh_triangles(mj, mesh)
                mine = points[samples.link_index == i]
                distances, _ = cKDTree(_dense_world(triangles, seed)).query(mine)
                assert distances.max() <= EPS + 1e-3, name
                # Dense reference at 1e6/m^2: a point on the surface is within ~2.5 mm of it.
                assert distances.max() <= 0.003, (name, distances.max())
    finally:
        samples.set_gripper_width(0.0)


def test_held_object_moves_with_the_hand(samples: SurfaceSampleSet) -> None:
    pose = np.eye(4)
    pose[:3, 3] = [0.0, 0.0, 0.15]
    held = epsilon_cover_of_box(np.array([0.02, 0.03, 0.04]), 0.01, pose)
    before = samples.count
    samples.add_held_object(held, "cup", cover_radius_m=0.01)
    try:
        assert samples.count == before + len(held)
        assert samples.group_names[-1] == "cup"
        kin = samples.kinematics
        for seed in (5, 6):
            q = _random_q(seed)
            origin, rotation = kin.frame_pose(q, HAND_FRAME)
            world = samples.points_world(q)[samples.link_index == len(samples.group_names) - 1]
            np.testing.assert_allclose(world, held @ rotation.T + origin, atol=1e-12)
    finally:
        samples.clear_held_object()
    assert samples.count == before and "cup" not in samples.group_names


@pytest.mark.parametrize("epsilon", [0.02, 0.01, 0.005])
def test_box_cover_radius(epsilon: float) -> None:
    half = np.array([0.045, 0.012, 0.07])
    cover = epsilon_cover_of_box(half, epsilon)
    assert np.all(np.abs(cover) <= half + 1e-12)
    dense = box_surface_dense(half, 100_000, seed=7)
    # Exact bound by construction (half a cell diagonal); random points cannot exceed it.
    assert cover_radius(dense, cover) <= epsilon
    assert cover_radius(dense, cover) > 0.5 * epsilon  # not wastefully dense


def test_stl_reader_reads_ascii(tmp_path) -> None:
    path = tmp_path / "tri.stl"
    path.write_text(
        "solid t\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\nvertex 0 1 0\n"
        "endloop\nendfacet\nendsolid t\n"
    )
    np.testing.assert_array_equal(read_stl(path), [[[0, 0, 0], [1, 0, 0], [0, 1, 0]]])
