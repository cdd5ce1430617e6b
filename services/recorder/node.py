"""Recorder service node: every `vlpsa/<robot>/**` message into MCAP, and the episode into rerun.

It observes and never gates the lockstep clock; on stop it first waits (bounded)
until it has every message the episode summary's final manifest lists, so the
recording of an episode is complete.

MCAP recording starts with the service and is started and stopped by a Zenoh
query on `control_key(robot)` (parameters "start", "stop" or "status"; the reply
is JSON, see `RecorderService.control`); `recorder_control` is the client side.
A stopped recording is a finished file; each later start opens a new file
(episode.mcap, episode-2.mcap, ...).
"""

from __future__ import annotations

import json
import logging
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from google.protobuf.message import Message

from services.filter.surface_samples import SurfaceSampleSet
from services.recorder.foxglove_server import FoxgloveServer
from services.recorder.foxglove_views import foxglove_views
from services.recorder.inbox import Inbox
from services.recorder.mcap_writer import McapRecorder
from services.recorder.rerun_logger import RerunLogger
from services.recorder.rerun_process import RerunProcess, open_rerun
from vlpsa.errors import DecodeError
from vlpsa.runtime import topics
from vlpsa.runtime.bus import Bus, Delivery
from vlpsa.runtime.codec import first_non_finite, stamp_to_ns, stamp_to_s
from vlpsa.runtime.config import to_dict
from vlpsa.runtime.node import Node
from vlpsa.stack import StackConfig
from vlpsa.v1 import episode_pb2, policy_pb2

log = logging.getLogger(__name__)
FLUSH_TIMEOUT_S = 20.0
CONTROL_ACTIONS = ("start", "stop", "status")
MAX_LOG_TIME_NS = 2**64 - 1  # MCAP log times are unsigned 64-bit nanoseconds


def control_key(robot: str) -> str:
    """The recorder's control queryable (parameters: start, stop or status)."""
    return f"{topics.PREFIX}/{robot}/recorder/control"


def recorder_control(bus: Bus, robot: str, action: str, timeout_s: float = 2.0) -> dict[str, Any]:
    """Asks the recorder over the bus to start or stop recording, or for its status.

    Returns the recorder's reply: {"recording": bool, "path": str | None,
    "messages": int (in the current or last file), "files": [paths written so far]}.

    Raises:
        ValueError: `action` is not one of CONTROL_ACTIONS.
        TimeoutError: no recorder answered within timeout_s.
    """
    if action not in CONTROL_ACTIONS:
        raise ValueError(f"recorder control: action must be one of {CONTROL_ACTIONS}, got {action!r}")
    replies = bus.query(f"{control_key(robot)}?{action}", timeout_s=timeout_s)
    if not replies:
        raise TimeoutError(f"recorder control: no recorder answered on {control_key(robot)} in {timeout_s} s")
    return json.loads(replies[0][1])


def message_stamp_ns(msg: Message) -> int | None:
    """The data time of a message: its header, or the first foxglove timestamp it has."""
    if hasattr(msg, "header") and msg.header.HasField("stamp"):
        return stamp_to_ns(msg.header.stamp)
    for items in ("transforms", "entities"):
        seq = getattr(msg, items, None)
        if seq:
            return stamp_to_ns(seq[0].timestamp)
    return None


class RecorderService:
    """Writes episode.mcap and episode.rrd into the configured output directory."""

    def __init__(self, stack: StackConfig, bus: Bus) -> None:
        self.cfg = stack.recorder
        self.robot = stack.robot
        self.out = Path(self.cfg.output_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.node = Node("recorder", bus, robot=stack.robot, clock=stack.clock, config=to_dict(self.cfg))
        self._lock = threading.Lock()  # the MCAP file is shared with the control query's thread
        self.files: list[Path] = []
        self.file_messages = 0
        self.mcap: McapRecorder | None = None
        self._open_next()
        bus.queryable(control_key(stack.robot), self._on_control)
        # In a child process by default (config.RerunConfig.process): see services.recorder.rerun_process.
        self.rerun: RerunLogger | RerunProcess = open_rerun(
            self.out / "episode.rrd", self.cfg.rerun, self.node.counters
        )
        self.foxglove = FoxgloveServer(self.cfg.foxglove) if self.cfg.foxglove.enabled else None
        barrier = stack.filter.core.barrier
        self.samples = SurfaceSampleSet.from_config(barrier.samples) if barrier.enabled else None
        self.inbox = Inbox(int(self.cfg.shed_views_above_mb * 2**20))
        self.seen: dict[tuple[str, str], int] = {}
        self.final: dict[tuple[str, str], int] | None = None
        self.last_ns = 0
        bus.subscribe(topics.all_keys(stack.robot), self.inbox.put)
        self._keys = {t.key(stack.robot): t for t in topics.FIXED_TOPICS}
        self._key_types = {key: t.type_name for key, t in self._keys.items()}

    def _handle(self, d: Delivery) -> None:
        """One delivery: checked, written to MCAP, then shown (views and Rerun) unless shed."""
        type_name = d.encoding.partition(";")[2]
        cls = topics.message_class(type_name)
        if cls is None:
            self.node.counters["rejected/unknown_type"] += 1
            return
        msg = cls()
        try:
            msg.ParseFromString(d.payload)
        except Exception:
            self.node.counters["rejected/unparseable"] += 1
            return
        expected = self._key_types.setdefault(d.key, self._sensor_type(d.key) or type_name)
        if expected != type_name:  # one key, one type: what real traffic on it carries
            self.node.counters["rejected/wrong_type"] += 1
            log.warning("recorder: rejected %s on %s, which carries %s", type_name, d.key, expected)
            return
        mark = (d.publisher, d.key)
        self.seen[mark] = max(self.seen.get(mark, 0), d.seq)
        if self._keys.get(d.key) is topics.EPISODE_SUMMARY:
            self.final = {(e.publisher, e.key): e.seq for e in msg.final_manifest}  # type: ignore[attr-defined]
        stamp_ns = message_stamp_ns(msg)
        if stamp_ns is not None and not 0 <= stamp_ns <= MAX_LOG_TIME_NS:
            self.node.counters["stamp_out_of_range"] += 1  # recorded at the last good data time
            stamp_ns = None
        self.last_ns = stamp_ns or self.last_ns
        # Views and Rerun are best effort: a value they cannot show must not stop the recording, and
        # a recorder that has fallen behind writes the messages alone until it has caught up.
        shed = self.inbox.shedding
        finite = not shed and first_non_finite(msg) is None
        if shed:
            self.node.counters["views_shed"] += 1
        elif not finite:
            self.node.counters["views_skipped/non_finite"] += 1
        views = self._views(d.key, msg) if finite and self.cfg.foxglove_views else []
        with self._lock:
            if self.mcap is not None:
                now_ns = time.time_ns()
                self.mcap.write_raw(d.key, type_name, d.payload, self.last_ns, now_ns)
                for key, view in views:
                    self.mcap.write(key, view, self.last_ns, now_ns)
                self.file_messages += 1
                self.node.counters["recorded"] += 1
            else:
                self.node.counters["not_recording"] += 1
        if shed:
            return
        if self.foxglove is not None:
            self.foxglove.publish(d.key, type_name, d.payload, self.last_ns)
            for key, view in views:
                self.foxglove.publish(key, view.DESCRIPTOR.full_name, view.SerializeToString(), self.last_ns)
        if finite:
            try:
                self._view(d.key, msg)
            except (ValueError, OverflowError, DecodeError) as err:  # bad chunk rows, grids, times
                self._view_error(d.key, err)

    def _sensor_type(self, key: str) -> str | None:
        """The message type of a camera / LiDAR key (`sensors/<kind>/<name>`), None for other keys."""
        for stream in (topics.depth_image, topics.lidar_scan, topics.color_image):
            if key.startswith(stream("").key(self.robot)):
                return stream("").type_name
        return None

    def _views(self, key: str, msg: Message) -> list[tuple[str, Message]]:
        try:
            return foxglove_views(self.robot, key, msg)
        except (ValueError, OverflowError, DecodeError) as err:  # e.g. a size a uint32 step cannot hold
            self._view_error(key, err)
            return []

    def _view_error(self, key: str, err: Exception) -> None:
        self.node.counters["view_errors"] += 1
        log.warning("recorder: no view of a message on %s: %s", key, err)

    def _view(self, key: str, msg: Message) -> None:
        topic = self._keys.get(key)
        t = self.last_ns * 1e-9
        if topic is topics.TRANSFORMS:
            poses = {
                tf.child_frame_id: (
                    np.array([tf.translation.x, tf.translation.y, tf.translation.z]),
                    np.array([tf.rotation.w, tf.rotation.x, tf.rotation.y, tf.rotation.z]),
                )
                for tf in msg.transforms  # type: ignore[attr-defined]
            }
            tcp = poses.pop("tcp", None)
            self.rerun.log_robot(t, poses)
            if tcp is not None:
                self.rerun.log_executed(t, tcp[0])
        elif topic is topics.SCENE:
            self.rerun.log_scene(t, msg)  # type: ignore[arg-type]
        elif topic is topics.ACTION_CHUNK:
            actions = np.asarray(msg.actions).reshape(msg.horizon, msg.action_dim)  # type: ignore[attr-defined]
            if msg.space == policy_pb2.ActionChunk.ACTION_SPACE_EE_POSE_ABS:  # type: ignore[attr-defined]
                self.rerun.log_action_chunk(stamp_to_s(msg.header.stamp), actions[:, :3])  # type: ignore[attr-defined]
        elif topic is topics.EPISODE_EVENT and msg.kind == episode_pb2.EpisodeEvent.KIND_COLLISION:  # type: ignore[attr-defined]
            self.rerun.log_collision(t, msg.detail)  # type: ignore[attr-defined]
        elif topic in (topics.OCCUPANCY, topics.SAFETY_FIELD, topics.FILTER_DIAGNOSTICS, topics.GRASP_EVENT):
            self.rerun.log_message(msg)
        elif topic is topics.JOINT_STATE and self.samples is not None:
            q = np.asarray(msg.position)  # type: ignore[attr-defined]
            samples = self.samples
            self.rerun.log_samples(t, lambda: samples.points_world(q))

    def _open_next(self) -> None:
        name = "episode.mcap" if not self.files else f"episode-{len(self.files) + 1}.mcap"
        self.mcap = McapRecorder(self.out / name, self.cfg.mcap)
        self.files.append(self.out / name)
        self.file_messages = 0

    def control(self, action: str) -> dict[str, Any]:
        """Starts a new MCAP file, finishes the current one, or reports; idempotent.

        Raises:
            ValueError: `action` is not one of CONTROL_ACTIONS.
        """
        if action not in CONTROL_ACTIONS:
            raise ValueError(f"recorder control: action must be one of {CONTROL_ACTIONS}, got {action!r}")
        with self._lock:
            if action == "start" and self.mcap is None:
                self._open_next()
                self.node.counters["control/start"] += 1
            elif action == "stop" and self.mcap is not None:
                self.mcap.close()
                self.mcap = None
                self.node.counters["control/stop"] += 1
            return {
                "recording": self.mcap is not None,
                "path": str(self.files[-1]) if self.mcap is not None else None,
                "messages": self.file_messages,
                "files": [str(f) for f in self.files],
            }

    def _on_control(self, params: str) -> bytes:
        return json.dumps(self.control(params.strip() or "status")).encode()

    def _complete(self) -> bool:
        return self.final is not None and all(self.seen.get(m, 0) >= s for m, s in self.final.items())

    def _next(self, timeout_s: float) -> bool:
        """Handles the next delivery (waiting up to timeout_s); False when none came."""
        item = self.inbox.get(timeout_s)
        if item is None:
            return False
        self._handle(item)
        counters = self.node.counters
        counters["inbox/messages"], counters["inbox/bytes"] = len(self.inbox), self.inbox.bytes
        counters["inbox/peak_messages"] = self.inbox.peak_messages
        counters["inbox/peak_bytes"] = self.inbox.peak_bytes
        return True

    def run(self) -> None:
        self.node.start()
        while not self.node.stopped:
            self._next(0.05)
            self.node.pump(0.0)
            if isinstance(self.rerun, RerunProcess):
                self.rerun.poll()  # the child's counters; a dead or grown child is replaced
        deadline = time.monotonic() + FLUSH_TIMEOUT_S
        while self.final is not None and not self._complete() and time.monotonic() < deadline:
            self._next(0.05)
        while self._next(0.0):
            pass
        if self.final is not None and not self._complete():
            log.error("recorder: closing with messages of the episode missing")
        with self._lock:
            if self.mcap is not None:
                self.mcap.close()
                self.mcap = None
        self.rerun.close()
        if self.foxglove is not None:
            self.foxglove.close()
        log.info("recorder: wrote %d messages to %s", self.node.counters["recorded"], self.cfg.output_dir)


def run(stack: StackConfig, bus: Bus) -> int:
    RecorderService(stack, bus).run()
    return 0
