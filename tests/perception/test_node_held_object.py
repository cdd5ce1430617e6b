"""The perception node's held-object handling: the grasp fills the box, the release keeps it free."""

from __future__ import annotations

import numpy as np

from services.perception import PerceptionNodeConfig
from services.perception.node import PerceptionService
from services.sim import SimConfig, Simulation
from tests.perception.test_live_map_sim import GRID
from tests.perception.test_perception_node import _grasp_msg
from vlpsa import fr3
from vlpsa.runtime.bus import InMemoryBus, InMemoryHub
from vlpsa.runtime.clock import ClockConfig
from vlpsa.runtime.codec import stamp_from_s
from vlpsa.runtime.domain_codec import task_to_msg
from vlpsa.stack import StackConfig
from vlpsa.v1 import episode_pb2, filter_pb2


def test_a_grasp_fills_the_held_box_and_its_release_keeps_the_box_free() -> None:
    sim = Simulation(SimConfig(seed=0))
    task = sim.reset(0)
    sim.close()
    stack = StackConfig(clock=ClockConfig(mode="realtime"), perception=PerceptionNodeConfig(core=GRID))
    service = PerceptionService(stack, InMemoryBus("perception", InMemoryHub()))
    live = service.live
    service._on_task(episode_pb2.TaskSpec.FromString(task_to_msg(task, 0.0).SerializeToString()))
    for t in (0.0, 1.0):
        live.add_joint_state(t, fr3.Q_HOME)
    robot = live.samples.count
    grasp = _grasp_msg(0.0)
    surface = len(grasp.samples.points) // 3
    service._on_grasp(grasp)
    # the 6.5 cm box's surface cover plus a 6 x 6 x 6 grid inside it join the exclusion
    assert live.samples.count == robot + surface + 6**3
    before = live.map.keep_free.copy()
    release = filter_pb2.GraspEvent(grasped=False, object_name="cube")
    release.header.stamp.CopyFrom(stamp_from_s(1.0))
    service._on_grasp(release)
    assert live.samples.count == robot
    box = live.targets[-1]
    assert box.name == "released: cube" and len(live.targets) == 3
    hand = live.hand_pose(fr3.Q_HOME)
    np.testing.assert_allclose(box.centre, hand[:3, :3] @ [0.0, 0.0, 0.11] + hand[:3, 3], atol=1e-9)
    np.testing.assert_allclose(box.half_extents, np.full(3, 0.0325), atol=1e-9)
    # every cell whose centre the box holds now takes no hits, and the task's boxes still do
    inside = box.contains(live.map.cell_centres().reshape(-1, 3)).reshape(GRID.shape)
    assert inside.sum() >= 27 and live.map.keep_free[inside].all() and not before[inside].any()
    assert live.map.keep_free[before].all()
