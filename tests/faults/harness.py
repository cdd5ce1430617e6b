"""Builds each service node over the in-memory bus and delivers payloads to it as real traffic arrives.

A payload goes out on an `InMemoryBus` publisher of its key (a `Delivery` with the
encoding and the fuzzer's sequence number, as Zenoh hands it over), then the
service's own loop step runs (`Node.pump`, the recorder's inbox). Which keys a
service listens on is read off the hub after its node started, so a subscription
added later is fuzzed without touching this file.
"""

from __future__ import annotations

import logging
import tempfile
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vlpsa.runtime import topics
from vlpsa.runtime.bus import InMemoryBus, InMemoryHub, _matches
from vlpsa.runtime.clock import ClockConfig
from vlpsa.stack import StackConfig

ROBOT = "fr3"
FUZZ_CAMERA = "fuzzcam"  # what a wildcard camera / LiDAR key is filled with
# Counters that mean "handled as valid": the node's rx/<subject>, the recorder's recorded/not_recording.
ACCEPT_COUNTERS = ("rx/", "recorded", "not_recording")
# The filter's surface-sample cache, shared by every build (computing it takes seconds).
SAMPLES_CACHE = Path(tempfile.gettempdir()) / "vlpsa-fuzz-samples"
_CONTROL_PREFIXES = (topics.LOCKSTEP_TICK.key(ROBOT), topics.health_key(ROBOT, ""))


@dataclass(frozen=True)
class Target:
    """One key a service listens on, with the message type real traffic carries there.

    counted: the service counts each message on it (rx/..., recorded, rejected/...);
        False for views that only note traffic (the API's rate table).
    """

    key: str
    topic: topics.Topic
    counted: bool


class RejectionLog(logging.Handler):
    """Collects the reasons nodes log for their rejections ("<svc>: rejected message on <key>: <why>")."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.reasons: Counter[str] = Counter()

    def emit(self, record: logging.LogRecord) -> None:
        if record.args and len(record.args) == 3 and "rejected" in str(record.msg):
            self.reasons[reason_class(str(record.args[2]))] += 1


def reason_class(text: str) -> str:
    """A rejection reason without its numbers and values: "grid: absurd shape NxNxN" and the like."""
    parts = text.split(": ")
    head = ": ".join(parts[:2]) if len(parts[0]) < 22 else parts[0]  # "grid: absurd shape ..."
    head = head.split(",")[0].split(" got")[0].split("[")[0].split(" expected")[0]
    out = "".join("N" if c.isdigit() else c for c in head)
    while "NN" in out:
        out = out.replace("NN", "N")
    return out.strip(" :")[:70]


@dataclass
class ServiceUnderTest:
    """One service on its own hub, with the fuzzer's bus beside it."""

    name: str
    hub: InMemoryHub
    bus: InMemoryBus
    counters: Counter[str]
    step: Callable[[], None]  # runs the service's loop until its queues are empty
    service: Any
    raw_counted: bool = False  # whether the raw (all-keys) subscription counts what it gets
    close: Callable[[], None] = lambda: None
    quiesce: Callable[[], None] = lambda: None  # waits until the service's own threads are idle
    _seq: int = 0
    _pubs: dict[tuple[str, str], Any] = field(default_factory=dict)

    def targets(self) -> list[Target]:
        """Every (key, topic) this service's bus subscribed to, wildcards filled in."""
        node = self.service.node
        own = {s.key: s.topic for s in node._subs}
        known = [*topics.FIXED_TOPICS, *(_concrete(t) for t in own.values())]
        known += [topics.depth_image(FUZZ_CAMERA), topics.lidar_scan(FUZZ_CAMERA)]
        known += [topics.color_image(FUZZ_CAMERA), topics.ESTOP]
        # The hub is the service's own (the fuzzer only publishes), so every subscriber is the service's.
        exprs = [expr for expr, _ in self.hub.subscribers]
        out: dict[str, Target] = {}
        for expr in exprs:
            if expr.startswith(_CONTROL_PREFIXES):
                continue
            for topic in known:
                key = topic.key(ROBOT)
                if key in out or not _matches(expr, key):
                    continue
                is_own = any(_matches(k, key) for k in own)
                out[key] = Target(key, topic, counted=is_own or self.raw_counted)
        return sorted(out.values(), key=lambda t: t.key)

    def deliver(self, key: str, payload: bytes, encoding: str) -> None:
        """Puts one payload on `key` as a remote publisher would, then lets the service handle it."""
        pub = self._pubs.get((key, encoding))
        if pub is None:
            pub = self._pubs[(key, encoding)] = self.bus.publisher(key, encoding)
        self._seq += 1
        pub.put(payload, self._seq)
        self.step()

    def feed(self, target: Target, payload: bytes, encoding: str) -> str:
        """Delivers one payload; "accepted", "rejected", "uncounted" (a counted key that counted
        nothing: a bug) or "observed" (a view that does not count). Handler exceptions propagate."""
        before = self._tally()
        self.deliver(target.key, payload, encoding)
        accepted, rejected = (a - b for a, b in zip(self._tally(), before, strict=True))
        if rejected:
            return "rejected"
        if accepted:
            return "accepted"
        return "uncounted" if target.counted else "observed"

    def _tally(self) -> tuple[int, int]:
        acc = rej = 0
        for name, n in self.counters.items():
            if name.startswith("rejected/"):
                rej += n
            elif name.startswith(ACCEPT_COUNTERS):
                acc += n
        return acc, rej

    def run_timers(self) -> None:
        """Runs each of the node's periodic callbacks once, as its loop would (their errors propagate)."""
        for timer in self.service.node._timers:
            timer.callback()


def _concrete(topic: topics.Topic) -> topics.Topic:
    return topics.Topic(topic.subject.replace("*", FUZZ_CAMERA), topic.message)


def _drain(node: Any) -> Callable[[], None]:
    def step() -> None:
        while node.pump(0.0):
            pass

    return step


def _realtime(**sections: Any) -> StackConfig:
    return StackConfig(clock=ClockConfig(mode="realtime"), **sections)


def _wrap(name: str, hub: InMemoryHub, service: Any, step: Callable[[], None], **kw: Any) -> ServiceUnderTest:
    service.node.start()
    return ServiceUnderTest(name, hub, InMemoryBus("fuzzer", hub), service.node.counters, step, service, **kw)


def build_filter(workdir: Path) -> ServiceUnderTest:
    """The filter with its field barrier on (the grasp and gripper keys exist only then) and no age
    limit on the joint states, so that fuzzed states, whatever their stamps, reach the core."""
    from services.filter.config import BarrierConfig, FilterConfig, FilterNodeConfig, SurfaceSamplesConfig
    from services.filter.node import FilterService
    from services.sim.config import SimNodeConfig

    samples = SurfaceSamplesConfig(epsilon_m=0.05, cache_dir=SAMPLES_CACHE)
    stack = _realtime(
        filter=FilterNodeConfig(core=FilterConfig(barrier=BarrierConfig(enabled=True, samples=samples))),
        sim=SimNodeConfig(state_max_age_s=None),
    )
    hub = InMemoryHub()
    svc = FilterService(stack, InMemoryBus("filter", hub))
    return _wrap("filter", hub, svc, _drain(svc.node))


def build_poisson(workdir: Path) -> ServiceUnderTest:
    """Poisson on warp's CPU device (multigrid), the dual grid on."""
    from services.poisson.config import DualGridConfig, PoissonConfig, PoissonNodeConfig
    from services.poisson.node import PoissonService

    cfg = PoissonNodeConfig(
        core=PoissonConfig(method="multigrid"),
        grid=DualGridConfig(
            coarsen_factor=2, fine_min_corner_m=(0.2, -0.3, 0.0), fine_size_m=(0.6, 0.6, 0.6)
        ),
        device="cpu",
    )
    hub = InMemoryHub()
    svc = PoissonService(_realtime(poisson=cfg), InMemoryBus("poisson", hub))
    return _wrap("poisson", hub, svc, _drain(svc.node))


def build_perception(workdir: Path) -> ServiceUnderTest:
    from services.perception.node import PerceptionService

    hub = InMemoryHub()
    svc = PerceptionService(_realtime(), InMemoryBus("perception", hub))
    return _wrap("perception", hub, svc, _drain(svc.node))


def build_policy(workdir: Path) -> ServiceUnderTest:
    """The policy with its configured (scripted) backend."""
    from services.policy.node import PolicyService

    hub = InMemoryHub()
    svc = PolicyService(_realtime(services=("policy",)), InMemoryBus("policy", hub))
    return _wrap("policy", hub, svc, _drain(svc.node))


def build_sim(workdir: Path) -> ServiceUnderTest:
    from services.sim.node import SimService

    hub = InMemoryHub()
    svc = SimService(_realtime(services=("sim",)), InMemoryBus("sim", hub))
    return _wrap("sim", hub, svc, _drain(svc.node))


def build_recorder(workdir: Path) -> ServiceUnderTest:
    """The recorder writing MCAP and Rerun files under `workdir` (no viewer, no Foxglove server)."""
    from services.recorder.config import RecorderConfig
    from services.recorder.node import RecorderService

    hub = InMemoryHub()
    svc = RecorderService(
        _realtime(recorder=RecorderConfig(output_dir=str(workdir / "rec"))), InMemoryBus("recorder", hub)
    )

    def step() -> None:
        while svc._next(0.0):
            pass
        svc.rerun.sync()  # the Rerun child's counters (view_errors) into the node's
        _drain(svc.node)()

    def quiesce() -> None:
        svc.rerun.flush()  # Rerun's batcher thread allocates without the GIL while it works

    def close() -> None:
        if svc.mcap is not None:
            svc.mcap.close()
            svc.mcap = None
        svc.rerun.close()

    return _wrap("recorder", hub, svc, step, raw_counted=True, close=close, quiesce=quiesce)


def build_api(workdir: Path) -> ServiceUnderTest:
    """The API's bus node and views (the HTTP server is not started)."""
    from services.api.node import ApiService

    hub = InMemoryHub()
    svc = ApiService(_realtime(services=("sim", "api")), InMemoryBus("api", hub), "fuzz-token")
    return _wrap("api", hub, svc, _drain(svc.node))


def build_gateway(workdir: Path) -> ServiceUnderTest:
    """The gateway's node and mailbox; its Franka loop is built but never started (no robot)."""
    from services.robot_gateway.franka_loop import FrankaLoopConfig
    from services.robot_gateway.node import GatewayNodeConfig, GatewayService

    gateway = GatewayNodeConfig(loop=FrankaLoopConfig(robot_ip="127.0.0.1", realtime="ignore"))
    hub = InMemoryHub()
    svc = GatewayService(_realtime(services=("gateway",), gateway=gateway), InMemoryBus("gateway", hub))
    return _wrap("gateway", hub, svc, _drain(svc.node))


BUILDERS: dict[str, Callable[[Path], ServiceUnderTest]] = {
    "filter": build_filter,
    "poisson": build_poisson,
    "perception": build_perception,
    "policy": build_policy,
    "sim": build_sim,
    "recorder": build_recorder,
    "api": build_api,
    "gateway": build_gateway,
}


def build(name: str, workdir: Path | None = None) -> ServiceUnderTest:
    """Builds service `name` (see BUILDERS) with its files under `workdir` (a temp dir if None)."""
    return BUILDERS[name](Path(workdir or tempfile.mkdtemp(prefix=f"fuzz-{name}-")))
