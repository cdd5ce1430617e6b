"""Depth cameras (back-projection geometry) and LiDAR (ranges to known faces)."""

from __future__ import annotations

import numpy as np
import pytest

from services.sim import SimConfig, Simulation
from services.sim.sensors import intrinsics


@pytest.fixture(scope="module")
def sim() -> Simulation:
    s = Simulation(SimConfig(seed=0))
    yield s
    s.close()


def _render(sim: Simulation, camera: str):
    try:
        return sim.render_depth(camera)
    except RuntimeError as exc:  # no OpenGL backend on this machine
        pytest.skip(str(exc))


def _back_project(frame, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """World points (N, 3) of pixels (rows, cols) of a depth frame."""
    z = frame.depth[rows, cols].astype(float)
    K = frame.K
    x = (cols - K[0, 2]) / K[0, 0] * z
    y = (rows - K[1, 2]) / K[1, 1] * z
    p_cam = np.stack([x, y, z, np.ones_like(z)], axis=1)
    return (frame.world_T_camera @ p_cam.T).T[:, :3]


def _project(frame, p_world: np.ndarray) -> tuple[int, int]:
    p = np.linalg.inv(frame.world_T_camera) @ np.append(p_world, 1.0)
    uv = frame.K @ (p[:3] / p[2])
    return round(uv[1]), round(uv[0])


def test_intrinsics_from_fovy() -> None:
    K = intrinsics(320, 240, 90.0)
    assert K[0, 0] == pytest.approx(120.0) and K[1, 1] == pytest.approx(120.0)
    assert (K[0, 2], K[1, 2]) == (159.5, 119.5)


def test_depth_back_projects_onto_post_face_and_table(sim: Simulation) -> None:
    sim.reset(0)
    frame = _render(sim, "cam_front")
    assert frame.depth.shape == (240, 320) and frame.depth.dtype == np.float32
    R = frame.world_T_camera[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
    look = np.array([0.5, 0.0, 0.05]) - frame.world_T_camera[:3, 3]
    assert R[:, 2] @ look / np.linalg.norm(look) > 0.999  # optical z looks at the target
    assert R[:, 1][2] < 0  # image y points (mostly) down
    post = next(b for b in sim.scene.bodies if b.name == "post")
    face_x = post.pos[0] + post.shape.size[0]
    r0, c0 = _project(frame, np.array([face_x, 0.0, 0.12]))
    rows, cols = np.mgrid[r0 - 3 : r0 + 4, c0 - 2 : c0 + 3]
    pts = _back_project(frame, rows.ravel(), cols.ravel())
    assert np.all(np.abs(pts[:, 0] - face_x) < 0.01)
    assert np.all(np.abs(pts[:, 1]) < post.shape.size[1] + 0.01)
    # A patch of bare table in front of the post.
    r1, c1 = _project(frame, np.array([0.9, -0.3, 0.0]))
    rows, cols = np.mgrid[r1 - 2 : r1 + 3, c1 - 2 : c1 + 3]
    pts = _back_project(frame, rows.ravel(), cols.ravel())
    assert np.all(np.abs(pts[:, 2] - sim.scene.table_top_z_m) < 0.01)


def test_depth_zero_beyond_range_and_second_camera(sim: Simulation) -> None:
    frame = _render(sim, "cam_left")
    assert frame.camera == "cam_left"
    valid = frame.depth[frame.depth > 0]
    assert valid.size > 0.5 * frame.depth.size
    assert valid.max() < sim.scene.cameras[1].max_range_m
    with pytest.raises(KeyError, match="known"):
        sim.render_depth("nope")


def test_lidar_sees_post_and_table(sim: Simulation) -> None:
    sim.reset(0)
    scan = sim.lidar_scan()
    lidar = sim.scene.lidar
    assert scan.ranges.shape == (lidar.n_elevation, lidar.n_azimuth) and scan.ranges.dtype == np.float32
    assert scan.points.dtype == np.float32 and scan.points.shape == (int(np.sum(scan.ranges > 0)), 3)
    el = np.linspace(lidar.elevation_min_deg, lidar.elevation_max_deg, lidar.n_elevation)
    az_back = lidar.n_azimuth // 2  # pointing along world -x, at the post
    post = next(b for b in sim.scene.bodies if b.name == "post")
    run = lidar.pos[0] - (post.pos[0] + post.shape.size[0])  # horizontal distance to the post's face
    hit_z = lidar.pos[2] + run * np.tan(np.radians(el))
    on_face = np.flatnonzero((hit_z > 0.02) & (hit_z < post.pos[2] + post.shape.size[2] - 0.02))
    assert on_face.size >= 1  # some beams of the sweep meet the post's face
    for i in on_face:
        assert scan.ranges[i, az_back] == pytest.approx(run / np.cos(np.radians(el[i])), abs=0.01)
    # Lowest beam towards the robot lands on the table top.
    down = np.radians(-el[0])
    assert scan.ranges[0, az_back] == pytest.approx(
        (lidar.pos[2] - sim.scene.table_top_z_m) / np.sin(down), abs=0.01
    )
    # Points are in the sensor frame: world = T @ p.
    p_world = scan.world_T_sensor[:3, :3] @ scan.points.T + scan.world_T_sensor[:3, 3:4]
    assert np.min(p_world[2]) > sim.scene.table_top_z_m - 0.8  # nothing below the floor
