"""RerunProcess: the recorder's Rerun view logged by a spawned child, nothing lost silently."""

from __future__ import annotations

import os
import signal
import warnings
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from services.recorder import rerun_process
from services.recorder.config import RerunConfig
from services.recorder.rerun_logger import RerunLogger
from services.recorder.rerun_process import RerunProcess, open_rerun, part_path
from vlpsa.errors import ConfigError
from vlpsa.runtime.foxglove_scene import scene_update_from_bodies
from vlpsa.v1 import filter_pb2

IDENTITY = (np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))


def entity_rows(path: Path) -> dict[str, int]:
    rows: dict[str, int] = {}
    for chunk in rr.chunk.RrdReader(path).stream():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    return rows


def _skeleton(**kw: object) -> RerunConfig:
    return RerunConfig(robot_meshes=False, **kw)  # type: ignore[arg-type]


def _wait_dead(proc: RerunProcess) -> None:
    child = proc._child
    assert child is not None
    child.proc.join(30.0)
    assert child.dead


@dataclass
class Box:
    name: str = "table"
    kind: str = "box"
    size: tuple[float, ...] = (0.5, 0.5, 0.02)
    position: tuple[float, float, float] = (0.5, 0.0, -0.02)
    quat_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    role: str = "obstacle"


def test_the_child_writes_every_view_and_close_finishes_the_file(tmp_path: Path) -> None:
    path = tmp_path / "episode.rrd"
    counters: Counter[str] = Counter()
    config = RerunConfig(robot_rate_hz=10.0, robot_batch_ticks=100, action_chunk_rate_hz=None)
    proc = RerunProcess(path, config, counters=counters)
    for k in range(6):
        t = 0.05 * k  # robot at 10 Hz: t = 0, 0.1, 0.2 pass
        proc.log_robot(t, {"fr3_link0": IDENTITY, "fr3_link1": (np.array([0, 0, 0.333]), IDENTITY[1])})
        proc.log_action_chunk(t, np.linspace([0.3, 0, 0.3], [0.5, 0.1, 0.2], 8))
    proc.log_scene(0.0, scene_update_from_bodies([Box()], 0.0))  # a protobuf message, as bytes
    diag = filter_pb2.FilterDiagnostics(nominal_velocity=[0.1] * 7, command_velocity=[0.0] * 7)
    proc.log_message(diag)
    proc.log_collision(0.3, "fr3_hand vs table", np.array([0.5, 0.0, 0.0]))
    proc.log_samples(0.3, lambda: np.zeros((4, 3)), h=np.ones(4))
    proc.log_samples(0.31, lambda: np.zeros((4, 3)), h=np.ones(3))  # decimated: 10 Hz
    proc.log_samples(0.5, np.zeros((4, 3)), h=np.ones(3))  # 4 points, 3 h: the child's ValueError
    assert proc.sync()
    assert counters["view_errors"] == 1 and counters["rerun/dropped"] == 0
    proc.close()  # the link transforms (batches of 100 ticks) are written only now
    assert proc.pid is None
    proc.close()  # idempotent

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a file not closed has no footer (a RerunWarning on reading)
        rows = entity_rows(path)
    assert rows["/robot/tf/fr3_link0"] == 3 and rows["/robot/tf/fr3_link1"] == 3
    assert any(p.startswith("/robot/fr3/visual_geometries/fr3_link3") for p in rows)
    assert rows["/world/action_chunk/path"] == 6
    assert rows["/world/scene/table"] == 1
    assert rows["/filter/qd_nominal/j7"] == 1 and rows["/filter/intervention_norm"] == 1
    assert rows["/events"] == 1 and rows["/world/collisions"] == 1
    assert rows["/world/samples"] == 1


def test_calls_beyond_the_bytes_in_flight_are_counted_not_queued(tmp_path: Path) -> None:
    """A stopped child reads nothing: the calls that fit are kept, the rest counted; none vanish."""
    path = tmp_path / "full.rrd"
    counters: Counter[str] = Counter()
    proc = RerunProcess(path, _skeleton(child_queue_mb=0.01), counters=counters)  # ~10 kB in flight
    os.kill(proc.pid, signal.SIGSTOP)
    try:
        calls = 400  # ~100 B each: ~4x what fits
        for k in range(calls):
            proc.log_collision(k * 0.01, f"c{k}")
        dropped = counters["rerun/dropped"]
        assert 0 < dropped < calls
    finally:
        os.kill(proc.pid, signal.SIGCONT)
    assert proc.sync()  # the child caught up: room again
    proc.log_collision(99.0, "after")
    assert proc.sync()
    assert counters["rerun/dropped"] == dropped
    proc.close()
    assert entity_rows(path)["/events"] == calls - dropped + 1


@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # a killed child's file
def test_a_killed_child_is_counted_and_restarted_on_a_new_file(tmp_path: Path) -> None:
    path = tmp_path / "episode.rrd"
    counters: Counter[str] = Counter()
    proc = RerunProcess(path, _skeleton(child_restarts=1), counters=counters)
    proc.log_collision(0.0, "before")
    assert proc.sync()
    first = proc.pid
    os.kill(first, signal.SIGKILL)
    _wait_dead(proc)
    proc.log_collision(1.0, "after")  # notices the death, restarts, sends to the new child
    assert counters["rerun/child_died"] == 1 and counters["rerun/restarts"] == 1
    assert proc.pid not in (None, first)
    assert proc.flush()  # "after" is in the new file
    os.kill(proc.pid, signal.SIGKILL)  # no restarts left: the recorder goes on without Rerun
    _wait_dead(proc)
    proc.log_collision(2.0, "lost")
    proc.poll()
    assert counters["rerun/child_died"] == 2 and counters["rerun/restarts"] == 1
    assert counters["rerun/dropped"] == 1  # the call no child was there for
    assert proc.pid is None and not proc.sync()
    proc.close()

    second = part_path(path, 2)
    assert second.name == "episode-part2.rrd"
    assert entity_rows(second)["/events"] == 1


def test_a_grown_child_hands_over_to_a_new_part(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Over `child_rotate_mb` of RSS, a new child writes the next part; the old one finishes its own."""
    monkeypatch.setattr(rerun_process, "MIN_PART_S", 0.0)
    path = tmp_path / "episode.rrd"
    counters: Counter[str] = Counter()
    proc = RerunProcess(path, _skeleton(child_rotate_mb=1.0), counters=counters)  # any child is bigger
    proc.log_collision(0.0, "first")
    assert proc.sync()
    first = proc.pid
    proc.poll()
    assert proc.pid != first and counters["rerun/parts"] == 1
    proc.log_collision(1.0, "second")
    proc.log_collision(2.0, "second")
    proc.close()
    assert counters["rerun/dropped"] == 0 and counters["rerun/child_died"] == 0
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # both parts finished
        assert entity_rows(path)["/events"] == 1
        assert entity_rows(part_path(path, 2))["/events"] == 2


def test_a_dead_child_does_not_stop_the_recorder(tmp_path: Path) -> None:
    """The node's view: its counters get the death; MCAP recording goes on."""
    from services.recorder.config import RecorderConfig
    from services.recorder.node import RecorderService
    from vlpsa.runtime import topics
    from vlpsa.runtime.bus import Delivery, InMemoryBus, InMemoryHub
    from vlpsa.runtime.clock import ClockConfig
    from vlpsa.stack import StackConfig
    from vlpsa.v1 import episode_pb2

    cfg = RecorderConfig(output_dir=str(tmp_path), rerun=_skeleton(child_restarts=0))
    svc = RecorderService(
        StackConfig(clock=ClockConfig(mode="realtime"), recorder=cfg), InMemoryBus("r", InMemoryHub())
    )
    assert isinstance(svc.rerun, RerunProcess)
    os.kill(svc.rerun.pid, signal.SIGKILL)
    _wait_dead(svc.rerun)
    event = episode_pb2.EpisodeEvent(kind=episode_pb2.EpisodeEvent.KIND_COLLISION, detail="x")
    key = topics.EPISODE_EVENT.key(svc.robot)
    for seq in (1, 2):
        svc._handle(Delivery(key, event.SerializeToString(), topics.EPISODE_EVENT.encoding, "p", seq))
    assert svc.node.counters["recorded"] == 2 and svc.node.counters["rerun/child_died"] == 1
    assert svc.node.counters["rerun/dropped"] == 2  # both collisions' views (no restarts allowed)
    svc.mcap.close()
    svc.rerun.close()


def test_inline_and_disabled_stay_in_process(tmp_path: Path) -> None:
    counters: Counter[str] = Counter()
    assert isinstance(open_rerun(tmp_path / "a.rrd", RerunConfig(process="inline"), counters), RerunLogger)
    assert isinstance(open_rerun(tmp_path / "b.rrd", RerunConfig(enabled=False), counters), RerunLogger)
    with pytest.raises(ConfigError):
        RerunConfig(process="thread")
