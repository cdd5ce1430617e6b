"""`vlpsa bench soak`: the full stack on the realtime clock for N minutes, watched from outside.

The stack (sim, policy, filter, perception, poisson, recorder) runs as `vlpsa up`
runs it, at the nominal rates of a robot cell: 1 kHz joint state and command,
30 Hz depth, 40 Hz occupancy and fields, 10 Hz chunks. A probe session counts,
per safety-critical key, the messages lost (publisher sequence gaps) and late
(more than twice the nominal period after the previous); the filter's own
counters give its deadline misses (ticks computing for more than 1 ms); /proc
gives each service's CPU share and memory growth (with its child processes, e.g. the
recorder's Rerun child). Each episode that ends is
followed by the next (the sim's episode start query), so the stack never idles.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import tempfile
import time
from collections import Counter
from dataclasses import asdict
from pathlib import Path
from typing import Any

from vlpsa.soak_stats import Stream, proc_cpu_ticks, proc_rss_kib, process_report, stream_report

NOMINAL = {  # key subject -> nominal rate (Hz)
    "robot/joint_state": 1000.0,
    "robot/joint_velocity_command": 1000.0,
    "perception/occupancy": 40.0,
    "poisson/safety_field": 40.0,
    "policy/action_chunk": 10.0,
    "sensors/depth/cam_front": 30.0,
}
RATES = (
    "clock.mode=realtime",
    "clock.control_dt_s=0.001",
    "clock.startup_timeout_s=120",
    "sim.depth_rate_hz=30",
    "perception.publish_rate_hz=40",
    "poisson.rate_hz=40",
    "policy.rate_hz=10",
)


def _process_tree(pid: int) -> list[int]:
    """pid and every process below it (the recorder's Rerun child, ...), from /proc's children lists."""
    found, todo = [], [pid]
    while todo:
        p = todo.pop()
        found.append(p)
        for listing in Path(f"/proc/{p}/task").glob("*/children"):
            try:
                todo += [int(c) for c in listing.read_text().split()]
            except (OSError, ValueError):
                continue
    return found


def _tree_usage(pid: int) -> tuple[int, int] | None:
    """(RSS KiB, CPU ticks) of a service with its child processes; None once the service is gone."""
    rss = ticks = 0
    for n, p in enumerate(_process_tree(pid)):
        try:
            status, stat = Path(f"/proc/{p}/status").read_text(), Path(f"/proc/{p}/stat").read_text()
        except OSError:
            if n == 0:
                return None
            continue  # a child that ended between the listing and the read
        rss, ticks = rss + proc_rss_kib(status), ticks + proc_cpu_ticks(stat)
    return rss, ticks


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _counters(bus: Any, key: str) -> dict[str, int]:
    replies = bus.query(key, 5.0)
    return json.loads(replies[0][1]).get("counters", {}) if replies else {}


def _end_reason(payload: bytes) -> str:
    from google.protobuf.message import DecodeError

    from vlpsa.v1 import episode_pb2

    try:
        return episode_pb2.EpisodeSummary.FromString(payload).end_reason[:80]
    except DecodeError:
        return "unreadable summary"


def run_soak(minutes: float, config: str | None, extra: list[str], sample_s: float = 5.0) -> dict[str, Any]:
    """Runs the stack for `minutes` (after it is up) and returns the report."""
    from vlpsa.launcher import Launcher
    from vlpsa.runtime import topics
    from vlpsa.runtime.bus import Delivery, ZenohBus
    from vlpsa.stack import load_stack

    port = _free_port()
    work = Path(tempfile.mkdtemp(prefix="vlpsa-soak-"))
    overrides = [
        *RATES,
        f"bus.hub_listen=tcp/127.0.0.1:{port}",
        f"bus.connect=[tcp/127.0.0.1:{port}]",
        "services=[sim,policy,filter,perception,poisson,recorder]",
        f"recorder.output_dir={work / 'recording'}",
        *extra,
    ]
    stack = load_stack(config, overrides)
    robot = stack.robot
    prefix = f"{topics.PREFIX}/{robot}/"
    streams: dict[str, Stream] = {}
    measuring = [False]
    ended: list[float] = []

    end_reasons: Counter[str] = Counter()

    def on_message(d: Delivery) -> None:
        subject = d.key.removeprefix(prefix)
        if subject == "episode/summary":
            ended.append(time.monotonic())
            if measuring[0]:
                end_reasons[_end_reason(d.payload)] += 1
        if not measuring[0] or subject not in NOMINAL:
            return
        stream = streams.setdefault(f"{subject} ({d.publisher})", Stream(NOMINAL[subject]))
        stream.add(time.monotonic(), d.seq)

    launcher = Launcher(stack, config, overrides, work / "logs")
    bus: ZenohBus | None = None
    samples: dict[str, dict[str, list]] = {}
    hz = os.sysconf("SC_CLK_TCK")
    episodes = 1
    try:
        launcher.start()
        bus = ZenohBus("soak", stack.bus)
        bus.subscribe(topics.all_keys(robot), on_message)
        deadline = time.monotonic() + stack.clock.startup_timeout_s
        measuring[0] = True
        while not any(s.startswith("robot/joint_state") for s in streams):
            if time.monotonic() > deadline:
                raise RuntimeError(f"soak: the stack did not start in time; logs in {work / 'logs'}")
            if any(c.process.poll() is not None for c in launcher.children):
                raise RuntimeError(f"soak: a service exited at start; logs in {work / 'logs'}")
            time.sleep(0.2)
        streams.clear()  # measure from the first state on
        t0 = time.monotonic()
        next_sample = t0
        while time.monotonic() - t0 < 60.0 * minutes:
            now = time.monotonic()
            if now >= next_sample:
                for child in launcher.children:
                    s = samples.setdefault(child.service, {"t": [], "rss": [], "cpu": []})
                    measured = _tree_usage(child.process.pid)
                    if measured is None:
                        continue
                    s["t"].append(now)
                    s["rss"].append(measured[0])
                    s["cpu"].append(measured[1])
                next_sample += sample_s
            if ended:
                ended.clear()
                bus.query(topics.episode_control_key(robot, "start"), 5.0)
                episodes += 1
            time.sleep(0.05)
        duration = time.monotonic() - t0
        service_counters = {name: _counters(bus, topics.admin_key(robot, name)) for name in ("filter", "sim")}
        counters = service_counters["filter"]
        recorder = _counters(bus, topics.admin_key(robot, "recorder"))
    finally:
        measuring[0] = False
        if bus is not None:
            bus.close()
        launcher.stop()
    exited = [c.service for c in launcher.children if c.process.returncode not in (0, -15)]
    return {
        "minutes": duration / 60.0,
        "episodes": episodes,
        "cores": os.cpu_count(),
        "load_average": os.getloadavg()[0],
        "streams": {k: asdict(stream_report(s)) for k, s in sorted(streams.items())},
        "filter_deadline": {
            "ticks": counters.get("deadline/ticks", 0),
            "missed_over_1ms": counters.get("deadline/missed", 0),
            "max_ms": counters.get("deadline/max_us", 0) / 1e3,
        },
        "refusals": {  # every staleness and input refusal of the robot's two ends
            f"{name} {key}": n
            for name, c in service_counters.items()
            for key, n in sorted(c.items())
            if key.startswith("rejected/")
        },
        "episode_ends": dict(end_reasons.most_common()),
        "recorder": {  # its backlog (messages waiting to be written) and the views it shed for it
            name: recorder.get(key, 0)
            for name, key in (
                ("recorded", "recorded"),
                ("backlog_messages", "inbox/messages"),
                ("backlog_peak_messages", "inbox/peak_messages"),
                ("backlog_peak_bytes", "inbox/peak_bytes"),
                ("views_shed", "views_shed"),
            )
        },
        "processes": {
            name: asdict(process_report(s["t"], s["rss"], s["cpu"], hz))
            for name, s in sorted(samples.items())
            if len(s["t"]) >= 2
        },
        "exited_with_error": exited,
        "logs": str(work / "logs"),
    }


def print_report(report: dict[str, Any]) -> None:
    print(
        f"soak: {report['minutes']:.1f} min, {report['episodes']} episodes, {report['cores']} cores, "
        f"load {report['load_average']:.1f}"
    )
    print(f"  {'stream':<48} {'Hz':>8} {'lost':>7} {'late':>7} {'gap p99':>9} {'gap max':>9}")
    for name, s in report["streams"].items():
        print(
            f"  {name:<48} {s['rate_hz']:8.1f} {s['lost']:7d} {s['late']:7d} "
            f"{s['gap_p99_ms']:7.1f}ms {s['gap_max_ms']:7.1f}ms"
        )
    d = report["filter_deadline"]
    share = 100.0 * d["missed_over_1ms"] / d["ticks"] if d["ticks"] else 0.0
    print(
        f"  filter ticks {d['ticks']}, over 1 ms {d['missed_over_1ms']} ({share:.2f} %),"
        f" max {d['max_ms']:.2f} ms"
    )
    refusals = ", ".join(f"{k} {n}" for k, n in report["refusals"].items()) or "none"
    print(f"  refused: {refusals}")
    ends = ", ".join(f"{k} x{n}" for k, n in report["episode_ends"].items()) or "none"
    print(f"  episodes ended: {ends}")
    r = report["recorder"]
    print(
        f"  recorder: {r['recorded']} messages recorded, backlog at the end {r['backlog_messages']}, "
        f"peak {r['backlog_peak_messages']} ({r['backlog_peak_bytes'] / 2**20:.1f} MiB), "
        f"views shed for {r['views_shed']} messages"
    )
    print(f"  {'service':<12} {'CPU %':>7} {'RSS MiB':>9} {'growth MiB/h':>13}")
    for name, p in report["processes"].items():
        print(
            f"  {name:<12} {p['cpu_percent']:7.1f} {p['rss_end_mib']:9.1f} {p['rss_growth_mib_per_h']:13.1f}"
        )
    if report["exited_with_error"]:
        print(f"  exited with an error: {', '.join(report['exited_with_error'])} (logs: {report['logs']})")


def main(args: argparse.Namespace) -> int:
    report = run_soak(args.minutes, args.config, list(args.overrides or []))
    print_report(report)
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2))
    return 1 if report["exited_with_error"] else 0


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Adds `soak` to a `bench` subcommand group."""
    p = subparsers.add_parser("soak", help="the full realtime stack for N minutes: losses, deadlines, memory")
    p.add_argument("--minutes", type=float, default=10.0, help="measured time, after the stack is up")
    p.add_argument("--config", default="deploy/sim.yaml" if Path("deploy/sim.yaml").exists() else None)
    p.add_argument("--set", dest="overrides", action="append", metavar="SECTION.FIELD=VALUE", default=[])
    p.add_argument("--json", default=None, help="write the report as JSON to this file")
    p.set_defaults(func=main)
    return p
