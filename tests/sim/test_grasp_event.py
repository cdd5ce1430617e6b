"""Grasp events: the held object's inflated-box cover in the hand frame, its edges, and the bus path.

Oracles: the true box of the object in world (MuJoCo's pose), the analytic
surface of the box inflated by d, a dense sampling of that surface (cover
radius), and pinocchio's `fr3_hand` frame (what the filter moves the samples with).
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
from scipy.spatial import cKDTree

from services.filter.config import BarrierConfig, FilterConfig, FilterNodeConfig, SurfaceSamplesConfig
from services.filter.node import FilterService
from services.filter.surface_samples import SurfaceSampleSet
from services.sim import SimConfig, Simulation
from services.sim.codec import grasp_event
from services.sim.config import SimNodeConfig
from services.sim.grasp_event import GraspWatcher, held_object_event, object_bounding_box, release_event
from services.sim.grasp_start import grasp_in_hand
from services.sim.ground_truth import geom_signed_distance
from services.sim.node import SimService
from vlpsa import fr3
from vlpsa.kinematics import HAND_FRAME, FR3Kinematics
from vlpsa.runtime import topics
from vlpsa.runtime.bus import InMemoryBus, InMemoryHub
from vlpsa.runtime.clock import ClockConfig
from vlpsa.stack import StackConfig
from vlpsa.v1 import filter_pb2

D = 0.01  # inflation (m)
EPS_O = 0.015  # cover radius of the object (m)
BOX = int(mujoco.mjtGeom.mjGEOM_BOX)


@pytest.fixture(scope="module")
def held() -> Simulation:
    """barrier_wall's long box (half extents 0.08 x 0.0225 x 0.0225) held at the TCP."""
    sim = Simulation(SimConfig(scene="barrier_wall"))
    grasp_in_hand(sim)
    assert sim.is_grasped
    return sim


def _box_surface(half: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """(count, 3) points uniform in area on the surface of a centred box of half extents `half`."""
    areas = np.array([half[1] * half[2], half[0] * half[2], half[0] * half[1]]).repeat(2)
    faces = rng.choice(6, size=count, p=areas / areas.sum())
    points = rng.uniform(-1.0, 1.0, (count, 3)) * half
    axis, sign = faces // 2, np.where(faces % 2 == 0, -1.0, 1.0)
    points[np.arange(count), axis] = sign * half[axis]
    return points


def _world(sim: Simulation, body: str) -> tuple[np.ndarray, np.ndarray]:
    b = sim.model.body(body).id
    return sim.data.xpos[b].copy(), sim.data.xmat[b].reshape(3, 3).copy()


def test_mujoco_hand_body_is_pinocchio_fr3_hand_frame() -> None:
    sim = Simulation(SimConfig(scene="barrier_wall"))
    kin = FR3Kinematics()
    rng = np.random.default_rng(3)
    qpos = [sim.model.jnt_qposadr[sim.model.joint(n).id] for n in fr3.JOINT_NAMES]
    for _ in range(5):
        q = rng.uniform(fr3.Q_MIN + 0.2, fr3.Q_MAX - 0.2)
        sim.data.qpos[qpos] = q
        mujoco.mj_forward(sim.model, sim.data)
        position, rotation = _world(sim, fr3.HAND_BODY)
        origin, frame = kin.frame_pose(q, HAND_FRAME)
        np.testing.assert_allclose(position, origin, atol=1e-6)
        np.testing.assert_allclose(rotation, frame, atol=1e-6)


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory: pytest.TempPathFactory) -> object:
    return tmp_path_factory.mktemp("samples")


def _check_cover(sim: Simulation, cache_dir: object) -> np.ndarray:
    """Checks the event of the current state against the true box; returns the samples (hand frame)."""
    name = sim.scene.object.name
    ev = held_object_event(sim.model, sim.data, name, inflation_m=D, cover_epsilon_m=EPS_O)
    assert ev.grasped and ev.object_name == name and ev.cover_radius_m == EPS_O
    np.testing.assert_allclose(ev.half_extents_m, sim.scene.object.half_extents + D)
    hand_p, hand_R = _world(sim, fr3.HAND_BODY)
    obj_p, obj_R = _world(sim, name)
    world = ev.points_in_hand_m @ hand_R.T + hand_p
    in_object = (world - obj_p) @ obj_R
    on_inflated = geom_signed_distance(BOX, sim.scene.object.half_extents + D, in_object)
    assert np.abs(on_inflated).max() < 1e-9  # every sample on the inflated box's surface
    assert geom_signed_distance(BOX, sim.scene.object.half_extents, in_object).min() >= D - 1e-9
    dense = _box_surface(ev.half_extents_m, 20_000, np.random.default_rng(1))
    gap, _ = cKDTree(in_object).query(dense)
    assert gap.max() <= EPS_O  # the whole inflated surface is covered

    samples = SurfaceSampleSet.from_config(SurfaceSamplesConfig(epsilon_m=0.05, cache_dir=cache_dir))
    samples.add_held_object(ev.points_in_hand_m, name, ev.cover_radius_m)
    rows = samples.link_index == samples.group_names.index(name)
    np.testing.assert_allclose(samples.points_world(sim.q)[rows], world, atol=1e-6)  # the filter agrees
    return ev.points_in_hand_m


def test_grasp_samples_cover_the_inflated_object_box_in_the_hand_frame(
    held: Simulation, cache_dir: object
) -> None:
    centre, half = object_bounding_box(held.model, held.scene.object.name)
    np.testing.assert_allclose(centre, 0.0, atol=1e-12)
    np.testing.assert_allclose(half, held.scene.object.half_extents)
    points = _check_cover(held, cache_dir)
    # held across the fingers: the long axis along the hand's x
    assert np.ptp(points[:, 0]) == pytest.approx(2 * (0.08 + D), abs=1e-6)

    sim = Simulation(SimConfig(scene="barrier_wall"))  # any relative pose: a turned box, a bent arm
    m, d = sim.model, sim.data
    free = m.jnt_qposadr[m.body(sim.scene.object.name).jntadr[0]]
    d.qpos[free : free + 7] = [0.45, 0.1, 0.3, 0.9, 0.1, -0.3, 0.3]
    d.qpos[[m.jnt_qposadr[m.joint(n).id] for n in fr3.JOINT_NAMES]] = fr3.Q_HOME + 0.3
    mujoco.mj_normalizeQuat(m, d.qpos)
    mujoco.mj_forward(m, d)
    _check_cover(sim, cache_dir)


def test_bad_cover_parameters_are_rejected(held: Simulation) -> None:
    name = held.scene.object.name
    with pytest.raises(ValueError, match="inflation_m"):
        held_object_event(held.model, held.data, name, inflation_m=-0.01, cover_epsilon_m=EPS_O)
    with pytest.raises(ValueError, match="cover_epsilon_m"):
        GraspWatcher(name, inflation_m=D, cover_epsilon_m=0.0)
    with pytest.raises(ValueError, match="release_delay_s"):
        GraspWatcher(name, inflation_m=D, cover_epsilon_m=EPS_O, release_delay_s=float("nan"))


def test_watcher_reports_grasp_at_once_and_release_after_the_delay(held: Simulation) -> None:
    sim = held
    watcher = GraspWatcher(sim.scene.object.name, inflation_m=D, cover_epsilon_m=EPS_O, release_delay_s=0.05)
    t0 = sim.data.time

    def at(t: float, grasped: bool):
        sim.data.time = t0 + t
        return watcher.update(sim.model, sim.data, grasped)

    assert at(0.0, False) is None
    first = at(0.001, True)
    assert first is not None and first.grasped and len(first.points_in_hand_m) > 0
    assert at(0.002, True) is None and watcher.held
    assert at(0.003, False) is None and at(0.04, False) is None  # a flicker shorter than the delay
    assert at(0.041, True) is None and watcher.held
    assert at(0.05, False) is None
    release = at(0.1, False)
    assert release is not None and not release.grasped and release.points_in_hand_m.shape == (0, 3)
    assert release.time_s == pytest.approx(t0 + 0.1)
    assert at(0.2, False) is None and not watcher.held
    sim.data.time = t0


def test_codec_puts_the_samples_row_major_in_the_hand_frame(held: Simulation) -> None:
    ev = held_object_event(
        held.model, held.data, held.scene.object.name, inflation_m=D, cover_epsilon_m=EPS_O
    )
    msg = filter_pb2.GraspEvent.FromString(grasp_event(ev).SerializeToString())
    assert msg.grasped and msg.object_name == "long_box" and msg.samples.header.frame_id == HAND_FRAME
    assert msg.samples.body == fr3.HAND_BODY and msg.samples.cover_radius_m == EPS_O
    np.testing.assert_array_equal(np.asarray(msg.samples.points).reshape(-1, 3), ev.points_in_hand_m)
    release = filter_pb2.GraspEvent.FromString(
        grasp_event(release_event(1.0, "long_box")).SerializeToString()
    )
    assert not release.grasped and not release.HasField("samples")


def _stack(cache_dir: object) -> StackConfig:
    barrier = BarrierConfig(enabled=True, samples=SurfaceSamplesConfig(epsilon_m=0.05, cache_dir=cache_dir))
    return StackConfig(
        clock=ClockConfig(mode="realtime"),
        sim=SimNodeConfig(core=SimConfig(scene="barrier_wall"), grasp_cover_epsilon_m=EPS_O),
        filter=FilterNodeConfig(core=FilterConfig(barrier=barrier)),
    )


def _drain(service: FilterService) -> None:
    while service.node.pump(0.0):
        pass


def test_sim_node_grasp_reaches_the_filter_samples_and_release_clears_them(cache_dir: object) -> None:
    hub = InMemoryHub()
    stack = _stack(cache_dir)
    flt = FilterService(stack, InMemoryBus("filter", hub))
    flt.node.start()
    sim = SimService(stack, InMemoryBus("sim", hub))
    seen: list[filter_pb2.GraspEvent] = []
    InMemoryBus("probe", hub).subscribe(
        topics.GRASP_EVENT.key("fr3"), lambda d: seen.append(filter_pb2.GraspEvent.FromString(d.payload))
    )
    samples = flt.filter.field_barrier.samples  # type: ignore[union-attr]
    robot_count = samples.count

    sim._publish_outputs(0)
    assert seen == []  # nothing held yet
    grasp_in_hand(sim.sim)
    sim._publish_outputs(1)
    sim._publish_outputs(2)
    _drain(flt)
    assert len(seen) == 1 and seen[0].grasped
    expected = held_object_event(
        sim.sim.model,
        sim.sim.data,
        "long_box",
        inflation_m=stack.sim.grasp_inflation_m,
        cover_epsilon_m=EPS_O,
    )
    assert samples.group_names[-1] == "long_box"
    assert samples.count == robot_count + len(expected.points_in_hand_m)
    assert flt.node.counters["rx/grasp_event"] == 1 and flt.node.counters["rejected/grasp_event"] == 0

    sim.sim.command_gripper(fr3.GRIPPER_MAX_WIDTH_M, grasp=False)
    step = 3
    while len(seen) < 2 and sim.sim.time_s < 3.0:
        sim.sim.command(np.zeros(7))
        sim.sim.step()
        sim._publish_outputs(step)
        step += 1
    _drain(flt)
    assert len(seen) == 2 and not seen[1].grasped and not sim.sim.is_grasped
    assert samples.count == robot_count and "long_box" not in samples.group_names


def test_filter_node_rejects_malformed_grasp_events_and_counts_them(cache_dir: object) -> None:
    hub = InMemoryHub()
    flt = FilterService(_stack(cache_dir), InMemoryBus("filter", hub))
    flt.node.start()
    pub = InMemoryBus("sim", hub).publisher(topics.GRASP_EVENT.key("fr3"), topics.GRASP_EVENT.encoding)
    samples = flt.filter.field_barrier.samples  # type: ignore[union-attr]
    robot_count = samples.count

    def event(points: list[float], **kw: object) -> bytes:
        msg = filter_pb2.GraspEvent(grasped=True, object_name=str(kw.get("name", "box")))
        msg.samples.header.frame_id = str(kw.get("frame", HAND_FRAME))
        msg.samples.points.extend(points)
        msg.samples.cover_radius_m = float(kw.get("radius", 0.01))  # type: ignore[arg-type]
        return msg.SerializeToString()

    good = [0.0, 0.0, 0.1, 0.0, 0.02, 0.1]
    bad = [
        event([0.0, 0.0, float("nan")]),
        event([0.0, 0.0, 0.1, 0.2]),  # not (M, 3)
        event([]),
        event(good, frame="world"),
        event(good, name=""),
        event(good, name="fr3_link3"),  # a robot link's name
        event(good, radius=0.06),  # coarser than the filter's epsilon (0.05)
        event(good, radius=float("inf")),
    ]
    for seq, payload in enumerate(bad, start=1):
        pub.put(payload, seq)
    _drain(flt)
    assert flt.node.counters["rejected/grasp_event"] == len(bad)
    assert samples.count == robot_count
    pub.put(event(good), 20)
    pub.put(event([*good, 0.01, 0.0, 0.1], name="other"), 21)  # a new grasp replaces the old object
    _drain(flt)
    assert samples.count == robot_count + 3 and samples.group_names[-1] == "other"
    assert "box" not in samples.group_names
    pub.put(filter_pb2.GraspEvent(grasped=False, object_name="other").SerializeToString(), 22)
    _drain(flt)
    assert samples.count == robot_count and flt.node.counters["rejected/grasp_event"] == len(bad)
