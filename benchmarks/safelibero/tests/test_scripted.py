"""The planner's grasp-point rule, the drawer-opening geometry, and one drawer episode."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scripted import (
    Box,
    Drawer,
    PlannerConfig,
    ScriptedPlanner,
    drawer_for_site,
    drawer_waypoints,
    front_rotation,
    grasp_point,
    rim_side,
)

CFG = PlannerConfig()
TOP_DOWN = Rotation.from_euler("x", 180, degrees=True)
"""Tool z axis pointing down, as the Panda's grip site after settling."""


def test_narrow_object_is_grasped_at_its_centre_below_the_top() -> None:
    box = Box(lo=np.array([0.0, 0.1, 0.9]), hi=np.array([0.06, 0.14, 1.1]))  # 6 cm wide, 20 cm tall
    assert grasp_point(box, 1, CFG) == pytest.approx([0.03, 0.12, 1.07])
    short = Box(lo=np.array([0.0, 0.0, 0.9]), hi=np.array([0.05, 0.05, 0.94]))  # 4 cm tall: half height
    assert grasp_point(short, 0, CFG)[2] == pytest.approx(0.92)


def test_wide_object_is_grasped_at_the_rim_on_the_robot_side() -> None:
    bowl = Box(lo=np.array([-0.31, -0.18, 0.93]), hi=np.array([-0.20, -0.07, 0.98]))  # 11 cm wide
    toward_plus = grasp_point(bowl, 1, CFG, robot_side=1.0)
    assert toward_plus == pytest.approx([-0.255, -0.07 - 0.012, 0.96])
    toward_minus = grasp_point(bowl, 1, CFG, robot_side=-1.0)
    assert toward_minus[1] == pytest.approx(-0.18 + 0.012)


def test_a_handle_on_the_robot_side_moves_the_rim_grasp_to_the_far_wall() -> None:
    # long/2's white-and-yellow mug: cup wall y 0.056-0.147, handle out to y 0.005 on the robot's side
    mug = Box(lo=np.array([-0.19, 0.005, 0.437]), hi=np.array([-0.09, 0.147, 0.54]))
    com = np.array([-0.137, 0.092, 0.488])
    assert rim_side(mug, com, 1, -1.0, CFG) == 1.0
    assert grasp_point(mug, 1, CFG, robot_side=rim_side(mug, com, 1, -1.0, CFG))[1] == pytest.approx(0.135)
    # a symmetric bowl keeps the robot's side, either way round
    bowl = Box(lo=np.array([-0.31, -0.18, 0.93]), hi=np.array([-0.20, -0.07, 0.98]))
    assert rim_side(bowl, bowl.centre, 1, -1.0, CFG) == -1.0
    assert rim_side(bowl, bowl.centre, 1, 1.0, CFG) == 1.0


def test_front_rotation_points_the_tool_at_the_handle_with_vertical_closing() -> None:
    closing = np.array([0.0, 1.0, 0.0])
    rot = front_rotation(TOP_DOWN, closing, np.array([0.0, -1.0, 0.0]))
    tool_down = TOP_DOWN.inv().apply([0.0, 0.0, -1.0])
    tool_closing = TOP_DOWN.inv().apply(closing)
    assert rot.apply(tool_down) == pytest.approx([0.0, -1.0, 0.0], abs=1e-9)
    assert abs(rot.apply(tool_closing)[2]) == pytest.approx(1.0)
    assert (rot * TOP_DOWN.inv()).magnitude() == pytest.approx(np.pi / 2)  # the nearer of the two senses


def test_drawer_waypoints_run_straight_along_the_opening_direction() -> None:
    handle = Box(lo=np.array([-0.002, -0.14, 1.081]), hi=np.array([0.087, -0.125, 1.097]))
    wp = drawer_waypoints(Drawer(handle=handle, direction=np.array([0.0, 1.0, 0.0]), travel_m=0.16), CFG)
    centre = np.array([0.0425, -0.1325, 1.089])
    assert wp["reach-handle"] == pytest.approx(centre)
    along_y = np.array([0.0, 1.0, 0.0])
    assert wp["pre-handle"] == pytest.approx(centre + CFG.handle_standoff_m * along_y)
    assert wp["pull"] == pytest.approx(centre + 0.16 * along_y)
    assert wp["back-off"] == pytest.approx(centre + (0.16 + CFG.handle_backoff_m) * along_y)


def test_goal_drawer_episode_finds_the_handle_and_opens_the_top_drawer() -> None:
    from env import build_env, load_init_states, reset_to
    from tasks import scenario

    scn = scenario("goal", "3", "I")
    env = build_env(scn)
    np.random.seed(1)
    settled = reset_to(env, load_init_states(scn)[1])
    drawer = drawer_for_site(env, "wooden_cabinet_1_top_region")
    assert drawer is not None
    assert drawer.direction == pytest.approx([0.0, 1.0, 0.0], abs=1e-6)  # the cabinet faces +y
    assert drawer.travel_m == pytest.approx(0.16, abs=0.005)  # to the far end of libero's open range
    assert drawer.handle.hi[2] - drawer.handle.lo[2] < 0.03  # the bar, not the drawer front
    assert drawer_for_site(env, "wooden_cabinet_1_top_side") is None  # no joint: nothing to open
    planner = ScriptedPlanner()
    obs = settled.obs
    planner.reset(env, obs)
    assert planner._goals[0] == ("", "wooden_cabinet_1_top_region")  # open before the bowl pick
    sim = env.env.sim
    addr = sim.model.get_joint_qpos_addr("wooden_cabinet_1_top_level")
    for _ in range(200):
        obs, _, _, _ = env.step(planner.act(env, obs))
        if planner.phase == "back-off":
            break
    assert planner.phase == "back-off"
    assert float(sim.data.qpos[addr]) < -0.14  # libero's WoodenCabinet.is_open threshold
