"""`vlpsa demo`: one episode of the full stack, recorded, with a summary."""

from __future__ import annotations

import json
import logging
import queue
import time
from pathlib import Path
from typing import Any

from vlpsa.launcher import Launcher
from vlpsa.runtime import codec, topics
from vlpsa.runtime.bus import Delivery
from vlpsa.runtime.config import to_dict
from vlpsa.stack import StackConfig
from vlpsa.v1 import episode_pb2, filter_pb2

log = logging.getLogger(__name__)


def new_run_dir(runs_dir: Path, seed: int, filtered: bool) -> Path:
    """runs/<YYYYmmdd-HHMMSS>-seed<N>[-nofilter][-k], never an existing one."""
    base = f"{time.strftime('%Y%m%d-%H%M%S')}-seed{seed}{'' if filtered else '-nofilter'}"
    path, k = runs_dir / base, 1
    while path.exists():
        k += 1
        path = runs_dir / f"{base}-{k}"
    path.mkdir(parents=True)
    return path


def filter_stats(diag: filter_pb2.FilterDiagnostics | None) -> dict[str, Any]:
    """The filter's run-long figures from its latest diagnostics (every new min h is published)."""
    if diag is None:
        return {"min_h": None, "filter_ticks": 0, "barrier_ticks": 0}
    min_h = diag.min_h_since_start if diag.HasField("min_h_since_start") else None
    return {"min_h": min_h, "filter_ticks": diag.ticks, "barrier_ticks": diag.barrier_ticks}


def summary_dict(
    summary: episode_pb2.EpisodeSummary,
    stack: StackConfig,
    wall_time_s: float,
    filtered: bool,
    diagnostics: filter_pb2.FilterDiagnostics | None = None,
) -> dict[str, Any]:
    """summary.json: deterministic fields first, wall-clock ones prefixed `wall`.

    `min_h` is the least composed h over every surface sample on every tick whose
    barrier rows were built (`barrier_ticks` of `filter_ticks`); None without the barrier.
    """
    config = to_dict(stack)
    config["recorder"]["output_dir"] = "<this run's folder>"
    sim_time = summary.sim_time_s
    return {
        "success": summary.success,
        "collisions": [
            {"time": round(c.time_s, 6), "bodies": [c.body_a, c.body_b], "penetration_m": c.penetration_m}
            for c in summary.collisions
        ],
        "min_clearance_m": summary.min_clearance_m if summary.min_clearance_m < 1e30 else None,
        "sim_time_s": round(sim_time, 6),
        "filter_rate_hz": summary.commands_applied / sim_time if sim_time > 0 else 0.0,
        "filter": "on" if filtered else "off (--no-filter)",
        **filter_stats(diagnostics),
        "end_reason": summary.end_reason,
        "scene": summary.scene,
        "seed": summary.seed,
        "steps": summary.steps,
        "commands_applied": summary.commands_applied,
        "watchdog_brakes": summary.watchdog_brakes,
        "config": config,
        "wall_time_s": wall_time_s,
        "wall_realtime_factor": sim_time / wall_time_s if wall_time_s > 0 else 0.0,
        "wall_filter_rate_hz": summary.commands_applied / wall_time_s if wall_time_s > 0 else 0.0,
    }


def human_summary(run_dir: Path, s: dict[str, Any]) -> str:
    lines = [
        f"VLPSA demo: {'SUCCESS' if s['success'] else 'no success'} ({s['end_reason']}), "
        f"filter {s['filter']}",
        f"  scene {s['scene']} seed {s['seed']}: "
        f"{s['sim_time_s']:.2f} s simulated in {s['wall_time_s']:.1f} s wall",
        f"  collisions: {len(s['collisions'])}"
        + "".join(
            f"\n    t={c['time']:.3f} s  {c['bodies'][0]} <-> {c['bodies'][1]}" for c in s["collisions"][:5]
        )
        + (f"\n    ... {len(s['collisions']) - 5} more" if len(s["collisions"]) > 5 else ""),
        f"  min clearance: {s['min_clearance_m']} m; filter rate {s['filter_rate_hz']:.0f} Hz (sim time)",
        f"  min h over every sample and tick: {s['min_h']} ({s['barrier_ticks']} of {s['filter_ticks']}"
        " ticks with barrier rows)",
        f"  recorded: {run_dir / 'episode.mcap'}, {run_dir / 'episode.rrd'}, {run_dir / 'summary.json'}",
    ]
    return "\n".join(lines)


def _next(inbox: queue.SimpleQueue[Delivery], timeout_s: float) -> Delivery | None:
    try:
        return inbox.get(timeout=timeout_s)
    except queue.Empty:
        return None


def run_demo(
    stack: StackConfig,
    config_path: str | None,
    overrides: list[str],
    run_dir: Path,
    *,
    filtered: bool,
    timeout_s: float,
) -> tuple[int, dict[str, Any] | None]:
    """Launches the stack, waits for the episode summary, stops everything, writes summary.json."""
    launcher = Launcher(stack, config_path, overrides, run_dir / "logs")
    inbox: queue.SimpleQueue[Delivery] = queue.SimpleQueue()
    result: dict[str, Any] | None = None
    code = 1
    try:
        launcher.start()
        assert launcher.hub is not None
        launcher.hub.subscribe(topics.EPISODE_SUMMARY.key(stack.robot), inbox.put)
        launcher.hub.subscribe(topics.EPISODE_EVENT.key(stack.robot), inbox.put)
        diag_key = topics.FILTER_DIAGNOSTICS.key(stack.robot)
        launcher.hub.subscribe(diag_key, inbox.put)
        latest_diag: filter_pb2.FilterDiagnostics | None = None

        def take_diag(d: Delivery) -> None:
            nonlocal latest_diag
            diag = codec.decode(topics.FILTER_DIAGNOSTICS, d.payload, d.encoding)
            if latest_diag is None or diag.ticks >= latest_diag.ticks:
                latest_diag = diag

        started: float | None = None
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for child in launcher.crashed():
                print(launcher.report(child), flush=True)
                if child.service == "sim" or started is None:
                    return 1, None
            d = _next(inbox, 0.2)
            if d is None:
                continue
            if d.key == diag_key:
                take_diag(d)
                continue
            if d.key == topics.EPISODE_EVENT.key(stack.robot):
                ev = codec.decode(topics.EPISODE_EVENT, d.payload, d.encoding)
                if ev.kind == episode_pb2.EpisodeEvent.KIND_START:
                    started = time.monotonic()
                continue
            summary = codec.decode(topics.EPISODE_SUMMARY, d.payload, d.encoding)
            wall = time.monotonic() - (started or deadline - timeout_s)
            drain_until = time.monotonic() + 0.3  # diagnostics of the last ticks still in flight
            while time.monotonic() < drain_until:
                late = _next(inbox, 0.05)
                if late is not None and late.key == diag_key:
                    take_diag(late)
            result = summary_dict(summary, stack, wall, filtered, latest_diag)
            code = 0
            break
        else:
            print(
                f"vlpsa demo: no episode summary within {timeout_s:.0f} s; see {run_dir / 'logs'}", flush=True
            )
    finally:
        launcher.stop()
    if result is not None:
        (run_dir / "summary.json").write_text(json.dumps(result, indent=2) + "\n")
    return code, result
