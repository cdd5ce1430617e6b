"""Configuration of the recorder service: where and how MCAP and Rerun recordings are written."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from services.recorder.foxglove_server import FoxgloveServerConfig
from vlpsa.errors import ConfigError

MCAP_COMPRESSIONS: tuple[str, ...] = ("zstd", "lz4", "none")
RERUN_PROCESSES: tuple[str, ...] = ("child", "inline")


def _check_rate(owner: str, name: str, rate_hz: float | None) -> None:
    if rate_hz is not None and not rate_hz > 0.0:
        raise ConfigError(f"{owner}.{name}: must be > 0 Hz or None (no decimation), got {rate_hz!r}")


@dataclass(frozen=True, kw_only=True)
class McapConfig:
    """How the MCAP file is chunked and compressed.

    A chunk is written to disk once it holds `chunk_size_bytes` of messages, so a
    crash loses at most the last, unfinished chunk.
    """

    chunk_size_bytes: int = 1024 * 1024
    compression: str = "zstd"  # one of MCAP_COMPRESSIONS

    def __post_init__(self) -> None:
        if self.compression not in MCAP_COMPRESSIONS:
            raise ConfigError(
                f"McapConfig.compression: expected one of {MCAP_COMPRESSIONS}, got {self.compression!r}"
            )
        if self.chunk_size_bytes <= 0:
            raise ConfigError(f"McapConfig.chunk_size_bytes: must be > 0, got {self.chunk_size_bytes!r}")


@dataclass(frozen=True, kw_only=True)
class RerunViews:
    """Rates (Hz of sim time, None: every call) and look of the perception/field/filter views.

    `field_slice_z_m` is the world height of the horizontal slice drawn of each
    field level; `h_color_range` the h at which the colour map saturates.
    """

    occupancy_rate_hz: float | None = 2.0
    field_rate_hz: float | None = 2.0
    samples_rate_hz: float | None = 10.0
    diagnostics_rate_hz: float | None = 50.0
    field_slice_z_m: float = 0.15
    h_color_range: float = 0.1

    def __post_init__(self) -> None:
        for name in ("occupancy_rate_hz", "field_rate_hz", "samples_rate_hz", "diagnostics_rate_hz"):
            rate = getattr(self, name)
            if rate is not None and not (math.isfinite(rate) and rate > 0.0):
                raise ConfigError(f"RerunViews.{name}: must be > 0 Hz or None, got {rate!r}")
        if not math.isfinite(self.field_slice_z_m):
            raise ConfigError(f"RerunViews.field_slice_z_m: must be finite, got {self.field_slice_z_m!r}")
        if not (math.isfinite(self.h_color_range) and self.h_color_range > 0.0):
            raise ConfigError(f"RerunViews.h_color_range: must be > 0, got {self.h_color_range!r}")


@dataclass(frozen=True, kw_only=True)
class RerunConfig:
    """What the Rerun view logs and how often (rates on sim time; None logs every call).

    `executed_segment_points` bounds the size of each re-logged piece of the
    executed TCP path, so the cost per call stays constant over an episode.
    `flush_tick_s`: the Rerun SDK's batching period when only the file is
    written (fewer, larger chunks: the SDK's memory grows with the chunks it
    has written to a file); None, or a live viewer, keeps Rerun's default.

    `process`: "child" (default) logs in a child process started with the "spawn"
    method (services.recorder.rerun_process); "inline" in the recorder's process.
    The SDK's memory grows with the chunks it writes and is given back only when its
    process ends: a child whose RSS exceeds `child_rotate_mb` (None: never) hands
    over to a new one, which writes the next part of the file (episode-part2.rrd,
    ...; one recording id). A child gets at most `child_queue_mb` of calls in
    flight (more are dropped, counted as `rerun/dropped`); one that dies is
    replaced on the next part up to `child_restarts` times (then the recorder goes
    on without Rerun); on close the recorder waits up to `close_timeout_s` for the
    children to finish their files.
    """

    enabled: bool = True
    application_id: str = "vlpsa"
    robot_meshes: bool = True  # False: link skeleton (points + line strip) only
    robot_rate_hz: float | None = 30.0
    robot_batch_ticks: int = 30  # link transforms are sent in columns of this many ticks
    scene_rate_hz: float | None = 10.0
    action_chunk_rate_hz: float | None = 10.0
    executed_rate_hz: float | None = 20.0
    executed_segment_points: int = 200
    views: RerunViews = field(default_factory=RerunViews)
    spawn_viewer: bool = False  # start a Rerun viewer and stream to it live (needs a display)
    connect_url: str | None = None  # stream live to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy
    flush_tick_s: float | None = 2.0
    process: str = "child"  # one of RERUN_PROCESSES
    child_queue_mb: float = 64.0
    child_rotate_mb: float | None = 1024.0
    child_restarts: int = 3
    close_timeout_s: float = 60.0

    def __post_init__(self) -> None:
        if self.process not in RERUN_PROCESSES:
            raise ConfigError(f"RerunConfig.process: expected one of {RERUN_PROCESSES}, got {self.process!r}")
        if not (math.isfinite(self.child_queue_mb) and self.child_queue_mb > 0.0):
            raise ConfigError(f"RerunConfig.child_queue_mb: must be > 0, got {self.child_queue_mb!r}")
        rotate = self.child_rotate_mb
        if rotate is not None and not (math.isfinite(rotate) and rotate > 0.0):
            raise ConfigError(f"RerunConfig.child_rotate_mb: must be > 0 or None, got {rotate!r}")
        if self.child_restarts < 0:
            raise ConfigError(f"RerunConfig.child_restarts: must be >= 0, got {self.child_restarts!r}")
        if not (math.isfinite(self.close_timeout_s) and self.close_timeout_s > 0.0):
            raise ConfigError(f"RerunConfig.close_timeout_s: must be > 0, got {self.close_timeout_s!r}")
        for name in ("robot_rate_hz", "scene_rate_hz", "action_chunk_rate_hz", "executed_rate_hz"):
            _check_rate("RerunConfig", name, getattr(self, name))
        tick = self.flush_tick_s
        if tick is not None and not (math.isfinite(tick) and tick > 0.0):
            raise ConfigError(f"RerunConfig.flush_tick_s: must be a finite number > 0 or None, got {tick!r}")
        if self.robot_batch_ticks < 1:
            raise ConfigError(f"RerunConfig.robot_batch_ticks: must be >= 1, got {self.robot_batch_ticks!r}")
        if self.executed_segment_points < 2:
            raise ConfigError(
                f"RerunConfig.executed_segment_points: must be >= 2, got {self.executed_segment_points!r}"
            )


@dataclass(frozen=True, kw_only=True)
class RecorderConfig:
    """The recorder service: output directory, MCAP settings and the Rerun view.

    `foxglove_views` also records (and serves live) Foxglove's well-known types
    derived from the sensor messages (services.recorder.foxglove_views): the depth
    and colour images a second time, as Foxglove's panels read them.

    `shed_views_above_mb`: when the messages waiting to be written exceed this
    (the recorder has fallen behind), it writes them to MCAP without their views
    (Foxglove views, live server, Rerun) until the backlog is below half of it;
    the messages themselves are never dropped (counted: `views_shed`).
    """

    output_dir: str = "recordings"
    mcap: McapConfig = field(default_factory=McapConfig)
    rerun: RerunConfig = field(default_factory=RerunConfig)
    foxglove: FoxgloveServerConfig = field(default_factory=FoxgloveServerConfig)
    foxglove_views: bool = True
    shed_views_above_mb: float = 32.0

    def __post_init__(self) -> None:
        if not self.output_dir:
            raise ConfigError("RecorderConfig.output_dir: must not be empty")
        if not (math.isfinite(self.shed_views_above_mb) and self.shed_views_above_mb > 0):
            raise ConfigError(
                "RecorderConfig.shed_views_above_mb: must be a finite number > 0, "
                f"got {self.shed_views_above_mb!r}"
            )
