"""Start an episode with the object already in the hand (closed-loop tests, carry benchmarks).

`grasp_in_hand(sim)` puts the object's free body between the open fingers,
centred on the TCP with its axes along the hand's (its y width across the
fingers), closes the gripper with the grasp command while holding the arm at
rest and the object pinned at that pose, and lets go of the object once both
fingers touch it (`Simulation.is_grasped`); then it steps `settle_s` more
with the grasp held so the object settles in the fingers. Sim time advances
(about 0.4 s for a 4.5 cm wide object: the fingers close at 0.1 m/s).
"""

from __future__ import annotations

import mujoco
import numpy as np

from services.sim.simulation import Simulation
from vlpsa import fr3


def grasp_in_hand(
    sim: Simulation,
    *,
    offset_in_tcp_m: np.ndarray | None = None,
    settle_s: float = 0.1,
    timeout_s: float = 1.5,
) -> None:
    """Close the gripper on the object placed at the TCP (see module docstring).

    Args:
        sim: a freshly reset Simulation (arm at rest).
        offset_in_tcp_m: (3,) object centre in the TCP frame (m); zeros when None.
        settle_s: steps after the grasp is detected, object free (s).
        timeout_s: give up when no grasp after this long (s).

    Raises:
        RuntimeError: the fingers did not close on the object within timeout_s.
    """
    m, d = sim.model, sim.data
    body = m.body(sim.scene.object.name)
    qpos = int(m.jnt_qposadr[body.jntadr[0]])
    dof = int(m.jnt_dofadr[body.jntadr[0]])
    tcp = sim.tcp_pose()
    hand = d.xquat[m.body(fr3.HAND_BODY).id].copy()
    rotation = np.zeros(9)
    mujoco.mju_quat2Mat(rotation, tcp.quat_wxyz)
    offset = np.zeros(3) if offset_in_tcp_m is None else np.asarray(offset_in_tcp_m, dtype=float)
    centre = tcp.position + rotation.reshape(3, 3) @ offset
    sim.command_gripper(0.0, grasp=True)
    start, q_hold = sim.time_s, sim.q
    while not sim.is_grasped:
        if sim.time_s - start > timeout_s:
            raise RuntimeError(f"grasp_in_hand: no grasp of {sim.scene.object.name!r} after {timeout_s} s")
        d.qpos[qpos : qpos + 3], d.qpos[qpos + 3 : qpos + 7] = centre, hand
        d.qvel[dof : dof + 6] = 0.0
        _hold(sim, q_hold)
    settle_end = sim.time_s + settle_s
    while sim.time_s < settle_end:
        _hold(sim, q_hold)


def _hold(sim: Simulation, q_hold: np.ndarray) -> None:
    """One step commanding the arm back towards q_hold (a weak P hold, rad/s)."""
    sim.command(2.0 * (q_hold - sim.q))
    sim.step()
