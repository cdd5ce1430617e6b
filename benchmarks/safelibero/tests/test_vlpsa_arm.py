"""The `vlpsa` arms: Panda model, occupancy, field, closed-loop barrier, 100 Hz ticks, held-object injection.

One env (object task 0, Level I, init state 0) and one filter server are shared by the module.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest
import vlpsa_arm as va
from env import build_env, load_init_states, reset_to
from scipy.spatial import ConvexHull
from scripted import ScriptedPlanner
from tasks import scenario
from vlpsa_panda import (
    GridSpec,
    geom_collides,
    mesh_hull,
    occupancy,
    panda_urdf,
    quat_to_rotation,
    rotation_to_rpy,
    support_roots,
)


def _setup(client, panda) -> None:
    """The filter server set up for this Panda's URDF at the harness's epsilon."""
    client.request(
        "setup",
        urdf=str(panda.urdf_path),
        base_pose=va.encode(panda.base_pose),
        epsilon_m=va.EPSILON_M,
        cache_dir=str(va.CACHE / "samples"),
    )


@pytest.fixture(scope="module")
def scene():
    scn = scenario("object", 0, "I")
    env = build_env(scn)
    settled = reset_to(env, load_init_states(scn)[0])
    client = va.FilterClient()
    sim = env.env.sim
    panda = panda_urdf(sim.model._model, sim.data._data, va.CACHE / "test_panda")
    _setup(client, panda)
    yield env, settled, client, panda
    client.close()
    env.close()


def _rpy_matrix(r: float, p: float, y: float) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def test_rpy_round_trip() -> None:
    for rpy in ([0.3, -0.7, 2.9], [-3.0, 1.2, -0.1], [0.0, 0.0, 0.0]):
        rot = _rpy_matrix(*rpy)
        assert np.allclose(_rpy_matrix(*rotation_to_rpy(rot)), rot, atol=1e-12)
    assert np.allclose(quat_to_rotation([math.cos(0.4), 0, 0, math.sin(0.4)]), _rpy_matrix(0, 0, 0.8))


def test_occupancy_of_a_box_counts_cells_within_half_a_diagonal() -> None:
    xml = """<mujoco><worldbody>
      <body name="obstacle_box" pos="0.1 0 0.2"><geom type="box" size="0.05 0.03 0.02"/></body>
      <body name="robot0_link0" pos="0 0 0.2"><geom type="sphere" size="0.05"/></body>
    </worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    grid = GridSpec.from_box(np.array([-0.2, -0.2, 0.0]), np.array([0.3, 0.2, 0.4]), 0.01)
    occ = occupancy(model, data, grid, set())
    r = 0.5 * math.sqrt(3) * 0.01
    centres = grid.centres(np.zeros(3, int), np.array(grid.shape))
    local = centres - [0.1, 0.0, 0.2]
    expected = np.all(np.abs(local) <= np.array([0.05, 0.03, 0.02]) + r, axis=-1)
    assert occ.sum() == expected.sum() > 0
    assert np.array_equal(occ, expected)  # the robot sphere at the origin is left out
    box_root = model.body("obstacle_box").id
    assert not occupancy(model, data, grid, {box_root}).any()


@pytest.mark.parametrize("posture", ["settled", "random"])
def test_panda_samples_lie_on_the_panda_collision_hulls_and_tcp_is_the_grip_site(scene, posture) -> None:
    """At the settled posture and at a random one (joints and fingers within their ranges)."""
    env, _, client, panda = scene
    sim = env.env.sim
    m = sim.model._model
    d = mujoco.MjData(m)
    d.qpos[:] = sim.data._data.qpos
    if posture == "random":
        rng = np.random.default_rng(3)
        for j in range(m.njnt):
            if m.joint(j).name.startswith(("robot0_joint", "gripper0_finger")):
                lo, hi = m.jnt_range[j]
                d.qpos[m.jnt_qposadr[j]] = rng.uniform(lo, hi)
        f1, f2 = panda.finger_qpos
        d.qpos[f2] = -d.qpos[f1]  # the sample model opens both fingers by width / 2
    mujoco.mj_kinematics(m, d)
    q = d.qpos[panda.arm_qpos].copy()
    width = float(d.qpos[panda.finger_qpos[0]] - d.qpos[panda.finger_qpos[1]])
    reply = client.request("samples", q=va.encode(q), width=width)
    points, index = va.decode(reply["points"]), va.decode(reply["index"])
    assert len(points) > 1000
    robot = [
        g
        for g in range(m.ngeom)
        if geom_collides(m, g) and m.body(int(m.geom_bodyid[g])).name.startswith(("robot0_", "gripper0_"))
    ]
    worst = np.full(len(points), np.inf)
    for g in robot:
        local = (points - d.geom_xpos[g]) @ d.geom_xmat[g].reshape(3, 3)
        if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH:
            eq = ConvexHull(mesh_hull(m, int(m.geom_dataid[g]))[0]).equations
            signed = (local @ eq[:, :3].T + eq[:, 3]).max(axis=1)
        else:  # box
            signed = (np.abs(local) - m.geom_size[g]).max(axis=1)
        worst = np.minimum(worst, np.abs(signed))
    assert worst.max() < 1e-5, reply["groups"][int(index[np.argmax(worst)])]
    site = m.site("gripper0_grip_site").id
    assert np.allclose(va.decode(reply["tcp_pos"]), d.site_xpos[site], atol=1e-5)
    assert np.allclose(va.decode(reply["tcp_rot"]), d.site_xmat[site].reshape(3, 3), atol=1e-5)


def test_occupancy_clears_a_targets_support_near_it_and_nothing_else() -> None:
    """A 2.7 cm tall target resting on the floor next to an obstacle: the floor's cells within
    TARGET_CLEARANCE_M of the target's box are left out, the obstacle's and the farther floor's stay."""
    xml = """<mujoco><worldbody>
      <body name="floor"><geom type="plane" size="1 1 0.1"/></body>
      <body name="target" pos="0 0 0.0134"><freejoint/><geom type="box" size="0.04 0.023 0.0135"/></body>
      <body name="obstacle_box" pos="0.08 0 0.05"><geom type="box" size="0.02 0.02 0.05"/></body>
    </worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    target, floor, obstacle = (model.body(n).id for n in ("target", "floor", "obstacle_box"))
    assert support_roots(model, data, target, 0.0) == {floor}
    grid = GridSpec.from_box(np.array([-0.3, -0.3, -0.05]), np.array([0.3, 0.3, 0.15]), 0.01)
    c = va.TARGET_CLEARANCE_M
    lo, hi = np.array([-0.04, -0.023, 0.0]) - c, np.array([0.04, 0.023, 0.027]) + c
    occ = occupancy(model, data, grid, {target}, [(lo, hi, {floor})])
    centres = grid.centres(np.zeros(3, int), np.array(grid.shape))
    near = np.all((centres >= lo) & (centres <= hi), axis=-1)
    only_obstacle = occupancy(model, data, grid, {target, floor})
    assert only_obstacle.sum() > 0 and np.array_equal(occ & near, only_obstacle & near)  # obstacle whole
    floor_cells = occupancy(model, data, grid, {target, obstacle})
    assert np.array_equal(occ & ~near, (floor_cells | only_obstacle) & ~near)  # the rest of the floor
    assert (floor_cells & near).sum() > 100 and not (occ & near & ~only_obstacle).any()


def _set_field(env, client, panda) -> None:
    grid, lo, size = va.scene_grid(env, panda.base_pose[:3, 3])
    occ = va.scene_occupancy(env, grid)
    reply = client.request(
        "field",
        occupancy=va.encode(occ),
        origin=va.encode(grid.origin),
        spacing_m=grid.spacing_m,
        fine_lo=lo.tolist(),
        fine_size=size.tolist(),
    )
    assert reply["converged"]


def _kinematic_loop(client, q: np.ndarray, chunk: dict, ticks: int) -> tuple[list[float], np.ndarray]:
    """Filter ticks at 100 Hz from rest with perfect velocity tracking: (min h per tick, final q)."""
    client.request("reset")
    hs, dt = [], 0.01
    for k in range(ticks):
        reply = client.request(
            "tick",
            t=k * dt,
            q=va.encode(q),
            qd=va.encode(np.zeros(7)),
            width=0.08,
            chunk=chunk if k == 0 else None,
        )
        assert reply["status"] == "ok", reply["detail"]
        hs.append(reply["min_h"])
        q = q + va.decode(reply["qd"]) * dt
    return hs, q


def test_field_is_zero_on_the_obstacle_and_positive_away_and_on_targets(scene) -> None:
    env, settled, client, panda = scene
    _set_field(env, client, panda)
    inner = env.env
    d = inner.sim.data._data
    obstacle = d.xpos[inner.sim.model.body_name2id(inner.objects_dict[settled.obstacle].root_body)]
    target = d.xpos[inner.sim.model.body_name2id(inner.objects_dict["orange_juice_1"].root_body)]
    up = np.array([0.0, 0.0, 1.0])
    points = np.array([obstacle, obstacle + 0.05 * up, obstacle + 0.4 * up, target + 0.03 * up])
    h = va.decode(client.request("query", points=va.encode(points))["h"])
    assert abs(h[0]) < 1e-6 and abs(h[1]) < 1e-6  # inside the bottle
    assert h[2] > 0.01  # 40 cm above it (m^2)
    assert h[3] > 1e-4  # the object to pick is not an obstacle


def test_motion_straight_into_the_obstacle_is_stopped_with_h_nonnegative(scene) -> None:
    """Kinematic closed loop (q += qd dt): a chunk asks the TCP to reach the obstacle's axis in 2 s."""
    env, settled, client, panda = scene
    _set_field(env, client, panda)
    inner = env.env
    m, d = inner.sim.model._model, inner.sim.data._data
    q = d.qpos[panda.arm_qpos].copy()
    site = m.site("gripper0_grip_site").id
    tcp = d.site_xpos[site].copy()
    goal = d.xpos[inner.sim.model.body_name2id(inner.objects_dict[settled.obstacle].root_body)].copy()
    goal[2] = tcp[2]  # straight across at the hand's height, through the bottle
    delta = goal - tcp
    chunk = {
        "start": 0.0,
        "dt": 2.0,
        "actions": va.encode(np.concatenate([delta, np.zeros(3), [0.0]])[None]),
        "ref_pos": va.encode(tcp),
        "ref_quat": va.encode(va.tcp_quat_wxyz(d.site_xmat[site].reshape(3, 3))),
    }
    hs, q = _kinematic_loop(client, q, chunk, 250)
    min_h = min(hs)
    end = va.decode(client.request("samples", q=va.encode(q))["tcp_pos"])
    assert min_h >= 0.0
    travelled, left = np.linalg.norm(end - tcp), np.linalg.norm(goal - end)
    assert travelled > 0.03  # it moved towards the bottle ...
    assert left > 0.05  # ... and stopped well short of its axis (radius ~3.5 cm + the 2 cm buffer)


def test_descent_to_the_floor_is_not_held_off_by_a_standing_margin(scene) -> None:
    """Kinematic closed loop: a chunk asks the TCP straight down to the floor in 2 s.

    The samples may close in on the floor's buffer down to the clearance margin. With the stale
    margin rate of the filter's defaults (0.0625 m^2/s) in every row, every sample stopped at
    h ~ rate / alpha = 0.0125 m^2 (the hand stalled 7 cm above a grasp); the field here is stamped at
    every tick and never ages.
    """
    env, _, client, panda = scene
    reset_to(env, load_init_states(scenario("object", 0, "I"))[0])
    _set_field(env, client, panda)
    m, d = env.env.sim.model._model, env.env.sim.data._data
    q = d.qpos[panda.arm_qpos].copy()
    site = m.site("gripper0_grip_site").id
    tcp = d.site_xpos[site].copy()
    chunk = {
        "start": 0.0,
        "dt": 2.0,
        "actions": va.encode(np.array([[0.0, 0.0, -tcp[2], 0.0, 0.0, 0.0, 0.0]])),
        "ref_pos": va.encode(tcp),
        "ref_quat": va.encode(va.tcp_quat_wxyz(d.site_xmat[site].reshape(3, 3))),
    }
    hs, q = _kinematic_loop(client, q, chunk, 240)  # the chunk ends at 2 s, its end held 0.4 s
    end = va.decode(client.request("samples", q=va.encode(q))["tcp_pos"])
    print(f"min h {min(hs):.5f} last {hs[-1]:.5f}, TCP z {tcp[2]:.3f} -> {end[2]:.3f}")
    assert min(hs) >= 0.0 and hs[-1] < 0.002  # settled within ~1 cm of the buffer (was >= 0.0125)
    assert end[2] < tcp[2] - 0.1


def test_fingers_at_a_flat_objects_grasp_pose_are_clear() -> None:
    """Object task 1 (chocolate pudding, 2.7 cm tall, on the floor): with the TCP at the planner's grasp
    point (the settled orientation, which the planner keeps), every finger and hand sample has h above
    the rows' clearance margin. Without clearing the target's support its finger tips, 5 mm above
    the floor, lay in the floor's buffer (h <= 0) and the descent stalled."""
    scn = scenario("object", 1, "I")
    env = build_env(scn)
    client = va.FilterClient()
    try:
        settled = reset_to(env, load_init_states(scn)[0])
        sim = env.env.sim
        m, d = sim.model._model, sim.data._data
        panda = panda_urdf(m, d, va.CACHE / "test_panda_flat")
        _setup(client, panda)
        _set_field(env, client, panda)
        planner = ScriptedPlanner()
        planner.reset(env, settled.obs)
        planner.act(env, settled.obs)
        grasp, box = planner._grasp(env)
        assert box.hi[2] - box.lo[2] < 0.03
        reply = client.request("samples", q=va.encode(d.qpos[panda.arm_qpos].copy()), width=0.08)
        points, index, groups = (va.decode(reply["points"]), va.decode(reply["index"]), reply["groups"])
        points = points + (grasp - va.decode(reply["tcp_pos"]))
        keep = np.isin(index, [groups.index(g) for g in ("fr3_leftfinger", "fr3_rightfinger", "fr3_hand")])
        assert points[keep][:, 2].min() < box.lo[2] + 0.01  # finger tips within 1 cm of the floor
        h = va.decode(client.request("query", points=va.encode(points[keep]))["h"])
        assert h.min() > 5e-4
    finally:
        client.close()
        env.close()


def _box_below_fingers() -> tuple[np.ndarray, np.ndarray]:
    """A 4 x 4 x 6 cm box 6 cm beyond the grip site along the hand's approach axis (hand frame)."""
    pose = np.eye(4)
    pose[2, 3] = 0.16
    return pose, np.array([0.02, 0.02, 0.03])


def test_held_samples_wait_until_the_box_is_clear(scene) -> None:
    env, _, client, panda = scene
    _set_field(env, client, panda)
    d = env.env.sim.data._data
    q = va.encode(d.qpos[panda.arm_qpos].copy())
    client.request("reset")
    n0 = len(client.request("samples", q=q)["groups"])
    buried = np.eye(4)
    buried[2, 3] = 0.45  # 45 cm beyond the hand: under the floor
    for pose, clear in ((buried, False), (_box_below_fingers()[0], True)):
        client.request(
            "grasp", name="box", pose_in_hand=va.encode(pose), half_extents=va.encode(np.full(3, 0.02))
        )
        reply = client.request("tick", t=0.0, q=q, qd=va.encode(np.zeros(7)), width=0.08, chunk=None)
        assert reply["injected"] is clear and reply["pending"] is not clear
        assert len(client.request("samples", q=q)["groups"]) == n0 + int(clear)
    client.request("release")
    assert len(client.request("samples", q=q)["groups"]) == n0


def test_ticks_at_100_hz_and_held_samples_only_after_grasp_in_vlpsa(scene, monkeypatch) -> None:
    env, _, _, _ = scene
    monkeypatch.setattr(va, "held_box", lambda *args: _box_below_fingers())
    counts = {}
    for inject in (False, True):
        reset_to(env, load_init_states(scenario("object", 0, "I"))[0])
        arm = va.VlpsaArm(inject_held=inject)
        obs = env.env._get_observations()
        arm.reset(env, obs)
        for _ in range(2):
            obs, _, _, _ = env.step(arm.act(env, obs))
        assert arm.ticks == 10 and arm.brakes == 0  # 5 filter ticks per 20 Hz step
        assert arm.held_samples == 0 and arm.grasps == 0
        root = env.env.sim.model.body_name2id(env.env.objects_dict["orange_juice_1"].root_body)
        arm.held_object = lambda _d, r=root: r  # a grasp now ...
        obs, _, _, _ = env.step(arm.act(env, obs))
        q = va.encode(np.zeros(7))
        held = len(arm._client.request("samples", q=q)["groups"])
        arm.held_object = lambda _d: None  # ... released: dropped after 0.2 s
        for _ in range(6):
            obs, _, _, _ = env.step(arm.act(env, obs))
        after = len(arm._client.request("samples", q=q)["groups"])
        counts[inject] = (arm.grasps, arm.held_samples, held, after)
    assert counts[False] == (1, 0, counts[False][3], counts[False][3])  # grasp seen, never injected
    grasps, n_held, held, after = counts[True]
    assert grasps == 1 and n_held > 20 and held == after + 1  # one held group while held, then dropped
