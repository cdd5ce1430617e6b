"""Sim service node: the MuJoCo FR3 behind the robot gateway's topics, and the lockstep master.

Episodes: one runs at launch; while the process stays up, the episode control
queries (`topics.episode_control_key`) stop the running one (the arm brakes to
rest, end reason "stopped: <reason>") and, on the realtime clock, start the next
(optionally with `?seed=N`) on the same, still increasing, sim clock. The
lockstep clock runs one episode per launch (its participants start from step 0).
A start is refused while the e-stop is engaged.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from typing import TypeVar
from urllib.parse import parse_qs

import numpy as np

from services.robot_gateway.watchdog import StateTimes
from services.sim import codec
from services.sim.grasp_event import GraspEvent, GraspWatcher, release_event
from services.sim.sensors import ColorFrame, DepthFrame, LidarScan
from services.sim.simulation import Simulation, StepResult
from vlpsa.errors import LockstepError
from vlpsa.runtime import topics
from vlpsa.runtime.bus import Bus
from vlpsa.runtime.clock import timer_due
from vlpsa.runtime.codec import stamp_from_s
from vlpsa.runtime.config import to_dict
from vlpsa.runtime.control_reply import refusal, reply
from vlpsa.runtime.domain_codec import task_to_msg
from vlpsa.runtime.foxglove_scene import scene_update_from_bodies
from vlpsa.runtime.lockstep import LockstepMaster
from vlpsa.runtime.node import Node
from vlpsa.stack import StackConfig
from vlpsa.types import TaskSpec
from vlpsa.v1 import episode_pb2, robot_pb2

log = logging.getLogger(__name__)
Event = episode_pb2.EpisodeEvent
_Stamped = TypeVar("_Stamped", DepthFrame, ColorFrame, LidarScan, GraspEvent)


class SimService:
    """Runs one episode of the sim on the bus."""

    def __init__(self, stack: StackConfig, bus: Bus) -> None:
        self.stack, self.cfg = stack, stack.sim
        self.sim = Simulation(self.cfg.core)
        self.dt_s = stack.clock.control_dt_s
        self.substeps = max(1, round(self.dt_s / self.cfg.core.physics_dt_s))
        self.node = Node("sim", bus, robot=stack.robot, clock=stack.clock, config=to_dict(self.cfg))
        self.node.subscribe(topics.JOINT_COMMAND, self._on_command)
        self.node.subscribe(topics.GRIPPER_COMMAND, self._on_gripper)
        self.node.subscribe(topics.ESTOP, self._on_estop, immediate=True)
        self.master: LockstepMaster | None = None
        if stack.clock.lockstep:
            self.master = LockstepMaster(self.node, stack.participants, self.dt_s, self._on_lost)
        else:
            self.node.watch_health(self._on_health)
        self.alive: set[str] = set()
        self.collisions: list[episode_pb2.Collision] = []
        self.commands_applied = 0
        self.watchdog_brakes = 0
        self.min_clearance_m = float("inf")
        self.fault: str | None = None
        self._was_braking = True
        self._episode_running = False
        self._control = threading.Lock()  # episode state shared with the control queries' threads
        self.episodes = 0
        self.seed = self.cfg.core.seed
        self._stop_reason: str | None = None
        self._start_seed: int | None = None
        self._estop_engaged = False
        self._state_times = StateTimes()  # sim time of each recent joint state, by seq
        self.wall_stamps = self.master is None  # realtime: stamps on the wall clock, as the gateway's
        for action, handler in (("start", self._on_start_query), ("stop", self._on_stop_query)):
            bus.queryable(topics.episode_control_key(stack.robot, action), handler)
        self.grasp_watcher = GraspWatcher(
            self.sim.scene.object.name,
            inflation_m=self.cfg.grasp_inflation_m,
            cover_epsilon_m=self.cfg.grasp_cover_epsilon_m,
            release_delay_s=self.cfg.grasp_release_delay_s,
        )

    # --------------------------------------------------------------- inputs
    def _on_command(self, msg: robot_pb2.JointVelocityCommand) -> None:
        """A command, dated by the joint state it answers (`state_seq`; 0: at arrival).

        One that answers a state older than the watchdog's timeout is refused and
        counted (`rejected/stale_command`): delayed traffic never moves the arm.
        """
        if len(msg.velocity) != 7:
            raise ValueError(f"joint velocity command has {len(msg.velocity)} values, expected 7")
        issued = self._state_time_s(msg.state_seq)
        age = self.sim.time_s - issued if issued is not None else 0.0
        if age > self.cfg.core.watchdog_timeout_s:
            counters = self.node.counters
            counters["rejected/stale_command"] += 1
            if counters["rejected/stale_command"] in (1, 10, 100, 1000):
                log.warning("sim: command answers a state %.1f ms old: refused", 1e3 * age)
            return
        self.sim.command(np.asarray(msg.velocity, dtype=float), issued_at_s=issued)
        self.commands_applied += 1

    def _state_time_s(self, state_seq: int) -> float | None:
        """Sim time of joint state `state_seq`; None when unknown (0, or not yet published)."""
        return self._state_times.time_of(state_seq)

    def _publish_state(self) -> None:
        sim = self.sim
        msg = codec.joint_state(self._stamp(), sim.q, sim.qd, sim.tau)
        self.node.publish(topics.JOINT_STATE, msg)
        self._state_times.record(msg.header.seq, sim.time_s)

    def _on_gripper(self, msg: robot_pb2.GripperCommand) -> None:
        if msg.mode == robot_pb2.GripperCommand.MODE_UNSPECIFIED:
            raise ValueError("gripper command without mode")
        grasp = msg.mode == robot_pb2.GripperCommand.MODE_GRASP
        width = 0.0 if grasp else msg.width_m
        if msg.mode == robot_pb2.GripperCommand.MODE_RELEASE:
            width = 0.08
        self.sim.command_gripper(width, grasp)

    def _on_estop(self, msg: episode_pb2.EpisodeEvent) -> None:
        """An engaged e-stop latches the fault stop: commands are ignored, the arm brakes and holds."""
        with self._control:
            self._estop_engaged = msg.kind == Event.KIND_FAULT_STOP
        if msg.kind == Event.KIND_FAULT_STOP and self.fault is None:
            self.fault = msg.detail or "e-stop"
            self.sim.fault_stop(self.fault)
            event = codec.event(self._stamp(), Event.KIND_FAULT_STOP, self.fault)
            self.node.publish(topics.EPISODE_EVENT, event)

    # ------------------------------------------------------ episode control
    def _on_stop_query(self, params: str) -> bytes:
        """Bus thread: the running episode brakes to rest and ends (the loop acts on the next step)."""
        reason = (parse_qs(params).get("reason") or ["api"])[0][:200]
        with self._control:
            if not self._episode_running:
                return reply(running=False, episode=self.episodes)
            if self._stop_reason is None:
                self._stop_reason = reason
            return reply(running=True, stopping=True, episode=self.episodes, reason=self._stop_reason)

    def _on_start_query(self, params: str) -> bytes:
        """Bus thread: queues the next episode (realtime clock only, none running, e-stop released)."""
        seeds = parse_qs(params).get("seed")
        with self._control:
            if self.master is not None:
                return refusal(409, "the lockstep clock runs one episode per launch: relaunch the stack")
            if self._estop_engaged:
                return refusal(409, "the e-stop is engaged: resume first")
            if self._episode_running or self._start_seed is not None:
                return refusal(409, f"episode {self.episodes} is running: stop it first")
            try:
                seed = int(seeds[0]) if seeds else self.seed + 1
                if seed < 0:
                    raise ValueError
            except ValueError:
                return refusal(422, f"seed: expected an integer >= 0, got {seeds[0]!r}")
            self._start_seed = seed
            return reply(starting=True, episode=self.episodes + 1, seed=seed)

    def serve(self) -> None:
        """After the launch episode: runs the episodes the start query asks for, until stopped."""
        while not self.node.stopped:
            self.node.pump(0.05)
            with self._control:
                seed, self._start_seed = self._start_seed, None
            if seed is not None:
                self.run_episode(seed)

    def _on_health(self, service: str, alive: bool) -> None:
        if alive:
            self.alive.add(service)
        else:
            self.alive.discard(service)
            self._on_lost(service)

    def _wait_for_services(self, required: tuple[str, ...], timeout_s: float) -> None:
        """Realtime start: every service of the stack must be up before the episode starts."""
        deadline = time.monotonic() + timeout_s
        while missing := sorted(set(required) - self.alive):
            if time.monotonic() > deadline:
                raise LockstepError(f"sim: services not up after {timeout_s:.0f} s: {', '.join(missing)}")
            self.node.pump(0.05)

    def _on_lost(self, service: str, why: str = "lost") -> None:
        log.error("sim: service %r %s; stopping the arm", service, why)
        t = self._stamp()
        self.node.publish(topics.EPISODE_EVENT, codec.event(t, Event.KIND_SERVICE_LOST, service))
        if self._episode_running and self.fault is None:
            self.fault = f"service '{service}' {why}"
            self.sim.fault_stop(self.fault)
            self.node.publish(topics.EPISODE_EVENT, codec.event(t, Event.KIND_FAULT_STOP, self.fault))

    # -------------------------------------------------------------- stamps
    def _stamp(self, sim_time_s: float | None = None) -> float:
        """The header stamp of what happens at `sim_time_s` (now if None): that sim time in lockstep,
        the wall time it goes out on the realtime clock (where sim time may fall behind)."""
        if self.wall_stamps:
            return time.time()
        return self.sim.time_s if sim_time_s is None else sim_time_s

    def _restamped(self, item: _Stamped) -> _Stamped:
        """A frame or grasp event (sim-time `time_s`) with its stamp on the published clock."""
        return dataclasses.replace(item, time_s=time.time()) if self.wall_stamps else item

    # -------------------------------------------------------------- outputs
    def _due(self, step: int, rate_hz: float) -> bool:
        return timer_due(step, 1.0 / rate_hz, self.dt_s)

    def _publish_outputs(self, step: int) -> None:
        sim, cfg, node, t = self.sim, self.cfg, self.node, self._stamp()
        node.now_s = t
        grasp_event = self.grasp_watcher.update(sim.model, sim.data, sim.is_grasped)
        if grasp_event is not None:  # before the joint state: the filter has the samples on this tick
            node.publish(topics.GRASP_EVENT, codec.grasp_event(self._restamped(grasp_event)))
        self._publish_state()
        if self._due(step, cfg.gripper_rate_hz):
            node.publish(topics.GRIPPER_STATE, codec.gripper_state(t, sim.gripper_width_m, sim.is_grasped))
        if self._due(step, cfg.transforms_rate_hz):
            poses = sim.link_poses()
            tcp = sim.tcp_pose()
            poses["tcp"] = (tcp.position, tcp.quat_wxyz)
            node.publish(topics.TRANSFORMS, codec.transforms(t, poses))
        if self._due(step, cfg.scene_rate_hz):
            node.publish(topics.SCENE, scene_update_from_bodies(sim.obstacle_states(), t))
        if self._due(step, cfg.clearance_rate_hz):
            self.min_clearance_m = min(self.min_clearance_m, sim.min_clearance_m())
        if self._due(step, cfg.depth_rate_hz):
            for cam in sim.scene.cameras:
                frame = self._restamped(sim.render_depth(cam.name))
                node.publish(topics.depth_image(cam.name), codec.depth_image(frame, cam.max_range_m))
        if cfg.publish_color and self._due(step, cfg.color_rate_hz):
            for name in sim.color_camera_names:
                node.publish(
                    topics.color_image(name), codec.color_image(self._restamped(sim.render_color(name)))
                )
        lidar = sim.scene.lidar
        if lidar is not None and self._due(step, cfg.lidar_rate_hz):
            msg = codec.lidar_scan(
                self._restamped(sim.lidar_scan()),
                n_el=lidar.n_elevation,
                n_az=lidar.n_azimuth,
                el_min_deg=lidar.elevation_min_deg,
                el_max_deg=lidar.elevation_max_deg,
                max_range_m=lidar.max_range_m,
            )
            node.publish(topics.lidar_scan(lidar.name), msg)

    def _after_step(self, res: StepResult) -> None:
        for c in res.collisions:
            pb = codec.collision_pb(c)
            self.collisions.append(pb)
            ev = codec.event(self._stamp(res.time_s), Event.KIND_COLLISION, f"{c.body_a} <-> {c.body_b}")
            ev.collision.CopyFrom(pb)
            self.node.publish(topics.EPISODE_EVENT, ev)
        if res.braking and not self._was_braking and self.fault is None:
            self.watchdog_brakes += 1
            self.node.publish(
                topics.EPISODE_EVENT,
                codec.event(self._stamp(res.time_s), Event.KIND_WATCHDOG_BRAKE, res.brake_reason),
            )
        self._was_braking = res.braking

    # ----------------------------------------------------------------- loop
    def _wait_realtime(self, wall0: float, step: int) -> None:
        target = wall0 + step * self.dt_s
        while (left := target - time.monotonic()) > 0 and not self.node.stopped:
            self.node.pump(min(left, 0.005))
        while self.node.pump(0.0):
            pass

    def _end_reason(self, res: StepResult) -> str | None:
        if res.success:
            return "success"
        if res.timed_out:
            return "timeout"
        if self.fault and float(np.max(np.abs(self.sim.qd))) < self.cfg.rest_speed_rad_s:
            stopped = self._stop_reason
            if stopped is not None and self.fault == _stop_fault(stopped):
                return f"stopped: {stopped}"
            return f"fault stop: {self.fault}"
        return None

    def _check_stop_request(self) -> None:
        stopped = self._stop_reason
        if stopped is not None and self.fault is None:
            self.fault = _stop_fault(stopped)
            self.sim.fault_stop(self.fault)
            event = codec.event(self._stamp(), Event.KIND_FAULT_STOP, self.fault)
            self.node.publish(topics.EPISODE_EVENT, event)

    def _reset_episode(self, seed: int) -> TaskSpec:
        """A fresh episode on the running clock: the last one's held object released, counters zero."""
        sim, t = self.sim, self._stamp()
        if self.grasp_watcher.held:  # the filter and perception drop the last episode's held object
            release = release_event(t, sim.scene.object.name)
            self.node.publish(topics.GRASP_EVENT, codec.grasp_event(release))
        task = sim.reset(seed, start_time_s=sim.time_s if self.episodes else 0.0)
        self.grasp_watcher.reset()
        self.collisions, self.commands_applied, self.watchdog_brakes = [], 0, 0
        self.min_clearance_m, self.fault, self._was_braking = float("inf"), None, True
        with self._control:
            self.seed, self._stop_reason = seed, None
            self.episodes += 1
            self._episode_running = True
        return task

    def run_episode(self, seed: int | None = None) -> episode_pb2.EpisodeSummary:
        """One episode (the config's seed unless given), from reset to its end reason."""
        node, sim = self.node, self.sim
        node.start()
        required = tuple(s for s in self.stack.services if s != "sim")
        if self.master is not None:
            self.master.wait_ready(required, self.stack.clock.startup_timeout_s)
        else:
            self._wait_for_services(required, self.stack.clock.startup_timeout_s)
        task = self._reset_episode(self.cfg.core.seed if seed is None else seed)
        node.now_s = self._stamp()
        node.publish(topics.TASK, task_to_msg(task, node.now_s))
        node.publish(topics.EPISODE_EVENT, codec.event(node.now_s, Event.KIND_START, self.cfg.core.scene))
        wall0, step, reason = time.monotonic(), 0, None
        while reason is None:
            self._check_stop_request()
            self._publish_outputs(step)
            if self.master is not None:
                self.master.tick(step, sim.time_s)
            else:
                self._wait_realtime(wall0, step)
            if node.stopped:
                reason = "stopped"
                break
            for _ in range(self.substeps):
                res = sim.step()
                self._after_step(res)
            step += 1
            reason = self._end_reason(res)
        self.node.now_s = self._stamp()
        self._publish_state()
        with self._control:
            self._episode_running = False
        return self._summary(reason, step)

    def _summary(self, reason: str, steps: int) -> episode_pb2.EpisodeSummary:
        sim, node = self.sim, self.node
        t = self._stamp()
        node.now_s = t
        node.publish(topics.EPISODE_EVENT, codec.event(t, Event.KIND_END, reason))
        summary = episode_pb2.EpisodeSummary(
            success=reason == "success",
            min_clearance_m=self.min_clearance_m,
            sim_time_s=sim.time_s,
            scene=self.cfg.core.scene,
            seed=self.seed,
            end_reason=reason,
            commands_applied=self.commands_applied,
            watchdog_brakes=self.watchdog_brakes,
            steps=steps,
        )
        summary.collisions.extend(self.collisions)
        summary.header.stamp.CopyFrom(stamp_from_s(t))
        manifest = dict(self.master.manifest) if self.master else {}
        manifest.update(node.published_seqs())
        seq = node.published_seqs().get(("sim", topics.EPISODE_SUMMARY.key(node.robot)), 0) + 1
        manifest[("sim", topics.EPISODE_SUMMARY.key(node.robot))] = seq
        for (pub, key), s in sorted(manifest.items()):
            summary.final_manifest.add(key=key, seq=s, publisher=pub)
        node.publish(topics.EPISODE_SUMMARY, summary)
        log.info("sim: episode ended (%s) at t=%.2f s, %d collisions", reason, t, len(self.collisions))
        return summary


def run(stack: StackConfig, bus: Bus) -> int:
    service = SimService(stack, bus)
    try:
        service.run_episode()
        service.serve()  # stay up (episode control, admin queries, health) until stopped
    finally:
        service.sim.close()
    return 0


def _stop_fault(reason: str) -> str:
    return f"episode stopped: {reason}"
