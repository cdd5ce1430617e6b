"""The recorder's inbox and what a backlog does: views shed, every message still recorded."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from services.recorder.inbox import Inbox
from services.recorder.mcap_writer import read_summary
from services.recorder.node import RecorderService
from services.sim import codec
from services.sim.sensors import DepthFrame
from tests.conftest import free_port
from vlpsa.errors import ConfigError
from vlpsa.runtime import topics
from vlpsa.runtime.bus import BusConfig, Delivery, ZenohBus
from vlpsa.stack import load_stack
from vlpsa.v1 import episode_pb2

ROBOT = "fr3"
DEPTH_KEY = topics.depth_image("cam_front").key(ROBOT)
IMAGE_VIEW = f"foxglove/{ROBOT}/sensors/depth/cam_front/image"


def _delivery(payload_bytes: int, seq: int = 1) -> Delivery:
    return Delivery(key="k", payload=b"x" * payload_bytes, encoding="protobuf;t", publisher="p", seq=seq)


def test_inbox_is_fifo_and_counts_its_bytes_and_peaks() -> None:
    inbox = Inbox(shed_above_bytes=1000)
    for seq, size in enumerate((100, 300, 50), start=1):
        inbox.put(_delivery(size, seq))
    assert (len(inbox), inbox.bytes, inbox.peak_bytes, inbox.peak_messages) == (3, 450, 450, 3)
    assert [inbox.get(0.0).seq for _ in range(3)] == [1, 2, 3]  # type: ignore[union-attr]
    assert inbox.get(0.0) is None and inbox.get(0.01) is None  # empty: None, after the wait
    assert (len(inbox), inbox.bytes, inbox.peak_bytes) == (0, 0, 450)


def test_inbox_sheds_above_its_limit_until_below_half_of_it() -> None:
    inbox = Inbox(shed_above_bytes=1000)
    inbox.put(_delivery(1000))
    assert not inbox.shedding  # at the limit, not above it
    inbox.put(_delivery(1))
    assert inbox.shedding
    inbox.get(0.0)  # the 1000-byte one: 1 byte left
    assert not inbox.shedding  # 1 < 500
    for _ in range(3):
        inbox.put(_delivery(400))  # 1201
    assert inbox.shedding
    inbox.get(0.0)  # the 1-byte one: 1200
    inbox.get(0.0)  # 800: between half and the limit, still shedding (hysteresis)
    assert inbox.bytes == 800 and inbox.shedding
    inbox.get(0.0)  # 400 < 500
    assert not inbox.shedding
    with pytest.raises(ValueError, match="shed_above_bytes"):
        Inbox(shed_above_bytes=0)


def _depth_payload(k: int) -> bytes:
    depth = np.full((60, 80), 0.5 + 0.001 * k, dtype=np.float32)  # 19.2 kB of depth
    K = np.array([[50.0, 0.0, 40.0], [0.0, 50.0, 30.0], [0.0, 0.0, 1.0]])
    frame = DepthFrame(camera="cam_front", time_s=1.0 + 0.01 * k, depth=depth, K=K, world_T_camera=np.eye(4))
    return codec.depth_image(frame, max_range_m=2.0).SerializeToString()


@pytest.fixture
def recorder(tmp_path: Path) -> Iterator[RecorderService]:
    """A recorder (views on, Rerun off) shedding above 0.25 MB, on a Zenoh session of its own."""
    overrides = [
        f"recorder.output_dir={tmp_path}",
        "recorder.shed_views_above_mb=0.25",
        "recorder.rerun.enabled=false",
    ]
    bus = ZenohBus("test-recorder", BusConfig(connect=(), listen=(f"tcp/127.0.0.1:{free_port()}",)))
    try:
        yield RecorderService(load_stack(None, overrides), bus)
    finally:
        bus.close()


def test_a_backlog_sheds_the_views_but_records_every_message(
    recorder: RecorderService, tmp_path: Path
) -> None:
    """50 depth images queued at once (about 1 MB) against a 0.25 MB limit: the first ones are
    written without their Foxglove views until the backlog is below 0.125 MB, then with them; every
    image and the episode summary (whose final manifest the recorder must still read) are recorded."""
    payloads = [_depth_payload(k) for k in range(50)]
    encoding = topics.depth_image("cam_front").encoding
    for seq, payload in enumerate(payloads, start=1):
        recorder.inbox.put(Delivery(DEPTH_KEY, payload, encoding, "sim", seq))
    summary = episode_pb2.EpisodeSummary(end_reason="test")
    summary.final_manifest.add(publisher="sim", key=DEPTH_KEY, seq=len(payloads))
    final = summary.SerializeToString()
    recorder.inbox.put(
        Delivery(topics.EPISODE_SUMMARY.key(ROBOT), final, topics.EPISODE_SUMMARY.encoding, "sim", 1)
    )
    while recorder._next(0.0):
        pass
    limit, size = 0.25 * 2**20, len(payloads[0])
    # Image k is handled with 50 - k images and the summary still waiting: shed from the first (far
    # above the limit) until that backlog is below half the limit.
    shed = next(k for k in range(1, 51) if (50 - k) * size + len(final) < limit / 2) - 1
    counters = recorder.node.counters
    assert counters["views_shed"] == shed
    assert counters["recorded"] == 51 and counters["inbox/peak_messages"] == 51
    assert counters["inbox/messages"] == 0 and counters["inbox/bytes"] == 0
    assert recorder._complete()  # the manifest was read while shedding and every image is in
    recorder.mcap.close()  # type: ignore[union-attr]
    counts = read_summary(tmp_path / "episode.mcap").message_count_by_topic
    assert counts[DEPTH_KEY] == 50
    assert counts[IMAGE_VIEW] == 50 - shed  # the views of the images handled after the catch-up
    assert 0 < shed < 50


def test_the_shedding_limit_must_be_positive_and_finite() -> None:
    for bad in ("0", "-1", "nan", "inf"):
        with pytest.raises(ConfigError, match="shed_views_above_mb"):
            load_stack(None, [f"recorder.shed_views_above_mb={bad}"])
