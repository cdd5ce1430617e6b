"""RerunProcess: the recorder's RerunLogger in child processes, fed over pipes.

The Rerun SDK's memory grows with the chunks it writes to a file (issue 10), in
the recorder's process (there with Zenoh's threads) and in one of its own alike;
it is given back only when the process ends. So the logging runs in a child
started with multiprocessing's "spawn" method (a fresh interpreter), which builds
the RerunLogger and applies the calls the node sends: a method name and picklable
arguments, protobuf messages as (type name, bytes). When the child's RSS exceeds
`RerunConfig.child_rotate_mb` a new child takes over on the next part of the file
(episode-part2.rrd, ...; the same recording id, so the viewer opens the parts as
one recording) and the old one finishes its part in the background.

Nothing is lost silently and the node is never blocked: a call that does not fit
in the bytes in flight (`RerunConfig.child_queue_mb`) is dropped and counted
(`rerun/dropped`); a child that dies is counted (`rerun/child_died`, the calls it
had not applied as dropped), logged, and replaced on the next part up to
`RerunConfig.child_restarts` times, after which the recorder goes on without
Rerun (its calls counted as dropped). What a child counts (`view_errors`,
`rerun/errors`) reaches the node's counters through `poll`, `sync` and `flush`.

Scripts that use it must guard their entry point (`if __name__ == "__main__":`),
as every "spawn" user must: the child imports the parent's main module.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import pickle
import signal
import sys
import threading
import time
import uuid
from collections import Counter, deque
from collections.abc import Callable, Mapping, MutableMapping
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np
from google.protobuf.message import Message

from services.recorder.config import RerunConfig, RerunViews
from services.recorder.rerun_logger import LinkPose, RerunLogger, _RateGate
from vlpsa import fr3
from vlpsa.errors import DecodeError
from vlpsa.runtime import topics
from vlpsa.runtime.codec import stamp_to_s
from vlpsa.v1 import filter_pb2

log = logging.getLogger(__name__)

# The RerunLogger methods a node may call through the child.
CALLS = frozenset(
    (
        "log_robot",
        "log_executed",
        "log_scene",
        "log_action_chunk",
        "log_collision",
        "log_message",
        "log_samples",
    )
)
_SYNC, _CLOSE = "__sync__", "__close__"
PUSH_PERIOD_S = 1.0  # how often a child reports counters that changed, unasked
POLL_PERIOD_S = 0.5  # how often `poll` looks at the children
STOP_TIMEOUT_S = 5.0  # after terminate(), before kill()
MIN_PART_S = 60.0  # a child runs this long at least before its RSS may start a new part
VIEWER_URL = "rerun+http://127.0.0.1:9876/proxy"  # the viewer `spawn_viewer` starts (Rerun's default)


class _Proto(tuple):
    """A protobuf message in transit: (full type name, serialized bytes)."""


def _pack(arg: Any) -> Any:
    if isinstance(arg, Message):
        return _Proto((arg.DESCRIPTOR.full_name, arg.SerializeToString()))
    return arg


def _unpack(arg: Any) -> Any:
    if isinstance(arg, _Proto):
        cls = topics.message_class(arg[0])
        if cls is None:
            raise DecodeError(f"rerun child: unknown message type {arg[0]!r}")
        msg = cls()
        msg.ParseFromString(arg[1])
        return msg
    return arg


def part_path(path: Path, part: int) -> Path:
    """The file of a recording's part: episode.rrd (part 1), episode-part2.rrd, ..."""
    return path if part <= 1 else path.with_name(f"{path.stem}-part{part}{path.suffix}")


def _rss_mb(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return None


class _Child:
    """One child process: its pipes, a sender thread, and what it has applied of what was sent."""

    def __init__(self, ctx: Any, path: Path, serve_args: tuple[Any, ...]) -> None:
        calls_r, self.calls = ctx.Pipe(duplex=False)
        self.replies, replies_w = ctx.Pipe(duplex=False)
        self.done = ctx.RawArray("q", 2)  # calls and bytes the child has applied
        self.path = path
        self.sent_calls = self.sent_bytes = 0
        self.seen: Counter[str] = Counter()  # its counters merged so far
        self._pending: deque[bytes] = deque()
        self._wake = threading.Condition()
        self.proc = ctx.Process(
            target=_serve,
            args=(path, *serve_args, calls_r, replies_w, self.done, log.getEffectiveLevel()),
            name="rerun-logger",
            daemon=True,  # at interpreter exit without close(), do not wait for it
        )
        self.proc.start()
        calls_r.close()  # the child holds them now: a dead child breaks the pipe, a dead parent ends it
        replies_w.close()
        self.close_by = float("inf")  # when retiring: the deadline for its file
        self.started_s = time.monotonic()
        self._sender = threading.Thread(target=self._send_loop, name="rerun-sender", daemon=True)
        self._sender.start()

    def _send_loop(self) -> None:
        """Writes queued calls to the child; ends when the pipe breaks (child gone) or on b""."""
        while True:
            with self._wake:
                while not self._pending:
                    self._wake.wait()
                blob = self._pending.popleft()
            if not blob:
                return
            try:
                self.calls.send_bytes(blob)
            except OSError:
                return

    @property
    def dead(self) -> bool:
        return self.proc.exitcode is not None

    def in_flight_bytes(self) -> int:
        return self.sent_bytes - self.done[1]

    def lost_calls(self) -> int:
        return self.sent_calls - self.done[0]

    def put(self, blob: bytes) -> None:
        self.sent_calls += 1
        self.sent_bytes += len(blob)
        with self._wake:
            self._pending.append(blob)
            self._wake.notify()

    def drain(
        self, merge: Callable[[_Child, Mapping[str, int]], None], timeout_s: float, token: int | None
    ) -> bool:
        """Merges the replies waiting (up to timeout_s for the one of `token`); whether it came."""
        deadline = time.monotonic() + timeout_s
        while True:
            wait = max(0.0, deadline - time.monotonic())
            try:
                if not self.replies.poll(min(wait, 0.1)):
                    if token is None or wait <= 0.0 or self.dead:
                        return False
                    continue
                got, counts = self.replies.recv()
            except (EOFError, OSError):
                return False
            merge(self, counts)
            if token is not None and got == token:
                return True

    def wait(self, timeout_s: float) -> bool:
        """Waits up to timeout_s for the child to exit, else stops it (SIGTERM, then SIGKILL).

        Returns whether it exited by itself."""
        self.proc.join(max(0.0, timeout_s))
        if not self.proc.is_alive():
            return True
        self.proc.terminate()  # the child finishes its file on SIGTERM
        self.proc.join(STOP_TIMEOUT_S)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(STOP_TIMEOUT_S)
        return False

    def release(self) -> None:
        """Ends the sender thread and closes the pipes (the child is gone)."""
        with self._wake:
            self._pending.clear()
            self._pending.append(b"")
            self._wake.notify()
        self._sender.join(STOP_TIMEOUT_S)  # a sender blocked on a full pipe ends when the child is gone
        self.calls.close()
        self.replies.close()


class RerunProcess:
    """The RerunLogger calls the recorder node makes, applied by a spawned child process.

    Calls return at once. The decimation gates of robot, executed path, action
    chunks, samples and filter diagnostics run here too (same rates as the child's),
    so calls the child would skip are not sent. `counters` is the node's: this adds
    `rerun/dropped`, `rerun/child_died`, `rerun/restarts`, `rerun/parts`,
    `rerun/sync_timeouts`, `rerun/close_timeouts` and what the child counts
    (`view_errors`, `rerun/errors`).
    """

    def __init__(
        self,
        path_rrd: str | Path,
        config: RerunConfig,
        *,
        counters: MutableMapping[str, int],
        urdf_path: Path | None = None,
        views: RerunViews | None = None,
        spawn: bool = False,
        connect_url: str | None = None,
    ) -> None:
        self.config = config
        self.views = views or RerunViews()
        self.counters = counters
        self._urdf_path, self._spawn, self._connect_url = urdf_path, spawn, connect_url
        self._max_bytes = int(config.child_queue_mb * 2**20)
        self._gates = {
            "log_robot": _RateGate(config.robot_rate_hz),
            "log_executed": _RateGate(config.executed_rate_hz),
            "log_action_chunk": _RateGate(config.action_chunk_rate_hz),
            "log_samples": _RateGate(self.views.samples_rate_hz),
            "diagnostics": _RateGate(self.views.diagnostics_rate_hz),
        }
        self._ctx = mp.get_context("spawn")
        self._restarts = 0
        self._next_poll = 0.0
        self._token = 0
        self._retiring: list[_Child] = []
        self._child: _Child | None = None
        self.new_recording(Path(path_rrd))

    # -- the children -----------------------------------------------------------------------------------

    def new_recording(self, path_rrd: Path) -> None:
        """Finishes the current recording (in the background) and starts one on `path_rrd`."""
        self.path = Path(path_rrd)
        self._recording_id = str(uuid.uuid4())
        self._part = 0
        self._next_part()

    def _next_part(self) -> None:
        if self._child is not None and not self._child.dead:
            self._retire(self._child)
        self._part += 1
        spawn = self._spawn and self._part == 1 and self._child is None  # one viewer, started once
        connect_url = self._connect_url or (VIEWER_URL if self._spawn and not spawn else None)
        serve_args = (self.config, self._recording_id, self._urdf_path, self.views, spawn, connect_url)
        self._child = _Child(self._ctx, part_path(self.path, self._part), serve_args)
        if self._part > 1:
            self.counters["rerun/parts"] += 1

    def _retire(self, child: _Child) -> None:
        """Asks the child to finish its file; `poll` and `close` collect it."""
        self._token += 1
        child.put(pickle.dumps((_CLOSE, (self._token,))))
        child.close_by = time.monotonic() + self.config.close_timeout_s
        self._retiring.append(child)

    def _reap(self, child: _Child, timeout_s: float) -> None:
        exited = child.wait(timeout_s)
        child.drain(self._merge, 0.0, None)  # its last counters
        child.release()
        if not exited:
            self.counters["rerun/close_timeouts"] += 1
            self.counters["rerun/dropped"] += child.lost_calls()
            log.error("recorder: the Rerun child did not finish %s in time; stopped", child.path)
        elif child.proc.exitcode != 0:
            self._died(child)

    def _died(self, child: _Child) -> None:
        lost = child.lost_calls()
        self.counters["rerun/child_died"] += 1
        self.counters["rerun/dropped"] += lost
        log.error(
            "recorder: the Rerun child of %s exited (code %s), %d calls not applied",
            child.path,
            child.proc.exitcode,
            lost,
        )

    def _check(self) -> bool:
        """Whether a child is running; a dead one is counted, logged and replaced (or given up)."""
        child = self._child
        if child is None:
            return False
        if not child.dead:
            return True
        child.drain(self._merge, 0.0, None)
        child.release()
        self._died(child)
        if self._restarts < self.config.child_restarts:
            self._restarts += 1
            self.counters["rerun/restarts"] += 1
            self._next_part()
            log.error("recorder: Rerun goes on in %s", self._child.path)
            return True
        log.error("recorder: %d Rerun restarts used; recording goes on without Rerun", self._restarts)
        self._child = None
        return False

    def _put(self, method: str, args: tuple[Any, ...], *, bounded: bool = True) -> bool:
        if not self._check():
            self.counters["rerun/dropped"] += 1  # no child (given up, or closed)
            return False
        child = self._child
        assert child is not None
        blob = pickle.dumps((method, tuple(_pack(a) for a in args)), protocol=pickle.HIGHEST_PROTOCOL)
        if bounded and child.in_flight_bytes() + len(blob) > self._max_bytes:
            self.counters["rerun/dropped"] += 1
            return False
        child.put(blob)
        return True

    def _merge(self, child: _Child, counts: Mapping[str, int]) -> None:
        for name, n in counts.items():
            self.counters[name] += n - child.seen[name]
            child.seen[name] = n

    def poll(self) -> None:
        """Takes in the children's counters, replaces a dead or grown child, collects retired ones.

        Cheap unless there is something to do; call it often (it looks every POLL_PERIOD_S)."""
        now = time.monotonic()
        if now < self._next_poll:
            return
        self._next_poll = now + POLL_PERIOD_S
        for child in list(self._retiring):
            if child.dead or now >= child.close_by:
                self._retiring.remove(child)
                self._reap(child, 0.0)
            else:
                child.drain(self._merge, 0.0, None)
        if not self._check():
            return
        child = self._child
        assert child is not None
        child.drain(self._merge, 0.0, None)
        limit = self.config.child_rotate_mb
        rss = _rss_mb(child.proc.pid) if limit is not None else None
        grown = rss is not None and limit is not None and rss > limit
        if grown and now - child.started_s >= MIN_PART_S:
            log.info("recorder: the Rerun child's RSS is %.0f MiB; a new one takes over", rss)
            self._next_part()

    def sync(self, timeout_s: float = 30.0, *, flush: bool = False) -> bool:
        """Waits until the child has applied every call sent so far (and, with `flush`, written
        them to its file); its counters are then in the node's. False on timeout or no child."""
        if not self._check():
            return False
        child = self._child
        assert child is not None
        self._token += 1
        self._put(_SYNC, (self._token, flush), bounded=False)
        if child.drain(self._merge, timeout_s, self._token):
            return True
        if child.dead:
            self._check()  # died meanwhile: counted, replaced
        else:
            self.counters["rerun/sync_timeouts"] += 1
        return False

    def flush(self, timeout_s: float = 30.0) -> bool:
        """`sync` and the SDK's flush of everything logged to the .rrd (and a live viewer)."""
        return self.sync(timeout_s, flush=True)

    def close(self) -> None:
        """Lets the children write and close their files (waiting up to `close_timeout_s`); idempotent."""
        child, self._child = self._child, None
        if child is not None:
            if child.dead:
                self._reap(child, 0.0)
            else:
                self._retire(child)
        for old in self._retiring:
            old.drain(
                self._merge, max(0.0, old.close_by - time.monotonic()), self._token if old is child else None
            )
            self._reap(old, old.close_by - time.monotonic())
        self._retiring.clear()

    @property
    def pid(self) -> int | None:
        """The current child's process id (None without one)."""
        return None if self._child is None else self._child.proc.pid

    # -- RerunLogger's calls ----------------------------------------------------------------------------

    def log_robot(self, time_s: float, link_poses: Mapping[str, LinkPose]) -> None:
        if self._gates["log_robot"].ready(time_s):
            self._put("log_robot", (time_s, dict(link_poses)))

    def log_executed(self, time_s: float, tcp_position: np.ndarray) -> None:
        if self._gates["log_executed"].ready(time_s):
            self._put("log_executed", (time_s, tcp_position))

    def log_scene(self, time_s: float, scene_update: Message) -> None:
        self._put("log_scene", (time_s, scene_update))

    def log_action_chunk(self, time_s: float, positions: np.ndarray) -> None:
        if self._gates["log_action_chunk"].ready(time_s):
            self._put("log_action_chunk", (time_s, positions))

    def log_collision(self, time_s: float, description: str, position: np.ndarray | None = None) -> None:
        self._put("log_collision", (time_s, description, position))

    def log_message(self, msg: Message) -> None:
        diagnostics = isinstance(msg, filter_pb2.FilterDiagnostics)
        if diagnostics and not self._gates["diagnostics"].ready(stamp_to_s(msg.header.stamp)):  # type: ignore[attr-defined]
            return
        self._put("log_message", (msg,))

    def log_samples(
        self, time_s: float, points: np.ndarray | Callable[[], np.ndarray], h: np.ndarray | None = None
    ) -> None:
        """As RerunLogger.log_samples; a `points` function is called here, only when a view is due."""
        if self._gates["log_samples"].ready(time_s):
            pts = np.asarray(points() if callable(points) else points, dtype=np.float64)
            self._put("log_samples", (time_s, pts, h))


def open_rerun(
    path_rrd: Path, config: RerunConfig, counters: MutableMapping[str, int]
) -> RerunLogger | RerunProcess:
    """The recorder's Rerun view: in a child process (`config.process == "child"`) or inline."""
    kw: dict[str, Any] = {
        "urdf_path": fr3.urdf_path(),
        "views": config.views,
        "spawn": config.spawn_viewer,
        "connect_url": config.connect_url,
    }
    if config.enabled and config.process == "child":
        return RerunProcess(path_rrd, config, counters=counters, **kw)
    return RerunLogger(path_rrd, config, **kw)


# -- the child ------------------------------------------------------------------------------------------


def _serve(
    path: Path,
    config: RerunConfig,
    recording_id: str,
    urdf_path: Path | None,
    views: RerunViews,
    spawn: bool,
    connect_url: str | None,
    calls: Connection,
    replies: Connection,
    done: Any,
    log_level: int,
) -> None:
    """The child's loop: builds the RerunLogger, applies calls until close (or the parent is gone).

    Ctrl-C (SIGINT to the process group) is the parent's to handle; SIGTERM ends the child with
    its file finished."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    parent = os.getppid()
    logging.basicConfig(
        level=log_level, format="%(asctime)s %(levelname)s [rerun child] %(name)s: %(message)s"
    )
    logger = RerunLogger(
        path,
        config,
        urdf_path=urdf_path,
        views=views,
        spawn=spawn,
        connect_url=connect_url,
        recording_id=recording_id,
    )
    counts: Counter[str] = Counter()
    pushed: dict[str, int] = {}
    next_push = time.monotonic() + PUSH_PERIOD_S
    try:
        while True:
            if time.monotonic() >= next_push:
                next_push = time.monotonic() + PUSH_PERIOD_S
                if counts != pushed:
                    replies.send((None, dict(counts)))
                    pushed = dict(counts)
            if not calls.poll(PUSH_PERIOD_S):
                if os.getppid() != parent:  # orphaned
                    return
                continue
            try:
                blob = calls.recv_bytes()
            except (EOFError, OSError):  # the parent is gone: finish the file
                return
            method, args = pickle.loads(blob)
            done[0] += 1
            done[1] += len(blob)
            if method == _SYNC:
                if args[1]:
                    logger.flush()
                replies.send((args[0], dict(counts)))
                pushed = dict(counts)
            elif method == _CLOSE:
                logger.close()
                replies.send((args[0], dict(counts)))
                return
            else:
                _apply(logger, method, args, counts)
    finally:
        logger.close()


def _apply(logger: RerunLogger, method: str, args: tuple[Any, ...], counts: Counter[str]) -> None:
    """One call, its errors counted as the node counts them inline (`view_errors`), others apart."""
    if method not in CALLS:
        counts["rerun/errors"] += 1
        log.error("rerun child: no such call %r", method)
        return
    try:
        getattr(logger, method)(*(_unpack(a) for a in args))
    except (ValueError, OverflowError, DecodeError) as err:  # bad chunk rows, grids, times
        counts["view_errors"] += 1
        log.warning("recorder: no view of a %s call: %s", method, err)
    except Exception:
        counts["rerun/errors"] += 1
        log.exception("rerun child: %s failed", method)
