"""Every config dataclass of the simulation service (defaults live here only)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from vlpsa.errors import ConfigError
from vlpsa.validation import require_positive

GL_BACKENDS = ("egl", "osmesa", "glfw")


@dataclass(frozen=True, kw_only=True)
class SuccessConfig:
    """When a placed object counts as a success.

    The object's centre must lie inside the container's inner box (shrunk by
    `inner_margin_m`), the gripper must not hold it, and it must move slower
    than both speed bounds for `settle_time_s` in a row.
    """

    max_linear_speed_m_s: float = 0.02
    max_angular_speed_rad_s: float = 0.5
    settle_time_s: float = 0.25
    inner_margin_m: float = 0.0


@dataclass(frozen=True, kw_only=True)
class SimConfig:
    """The simulation core's settings.

    Attributes:
        scene: Scene name (a file in services/sim/scenes/) or a path to a YAML file.
        seed: Seed of the first episode's randomization.
        physics_dt_s: Physics step (s); one `Simulation.step()` advances this much.
        watchdog_timeout_s: Brake when no fresh command for this long (robot time, s).
        episode_timeout_s: Episode length after which `StepResult.timed_out` is set (s).
        max_reference_lead_rad: How far the joint reference may run ahead of the
            measured position (rad) before it is held back, e.g. while blocked.
        collision_rearm_s: A contact pair that broke counts as a new collision onset
            only after being apart this long (s); absorbs contact chatter.
        success: Task success rule.
        gl_backends: OpenGL backends tried in order for depth rendering
            ("egl", "osmesa", "glfw"); chosen explicitly, not via MUJOCO_GL.
    """

    scene: str = "pick_place_clutter"
    seed: int = 0
    physics_dt_s: float = 0.001
    watchdog_timeout_s: float = 0.02
    episode_timeout_s: float = 25.0
    max_reference_lead_rad: float = 0.05
    collision_rearm_s: float = 0.01
    success: SuccessConfig = field(default_factory=SuccessConfig)
    gl_backends: tuple[str, ...] = ("egl", "osmesa")

    def __post_init__(self) -> None:
        for name in ("physics_dt_s", "watchdog_timeout_s", "episode_timeout_s", "max_reference_lead_rad"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and value > 0):
                raise ValueError(f"SimConfig.{name}: expected a positive number, got {value!r}")
        unknown = [b for b in self.gl_backends if b not in GL_BACKENDS]
        if unknown:
            raise ValueError(f"SimConfig.gl_backends: unknown {unknown}; known {list(GL_BACKENDS)}")


@dataclass(frozen=True, kw_only=True)
class SimNodeConfig:
    """The sim service: the core plus what it publishes and how often (sim-time rates).

    Grasp events (services.sim.grasp_event): on grasp, the held object's
    bounding box inflated by `grasp_inflation_m` (d, m) is covered with radius
    `grasp_cover_epsilon_m` (epsilon_O, m), which must not exceed the filter's
    sample epsilon (`filter.core.barrier.samples.epsilon_m`) for Proposition 1.
    The release event waits until the grasp flag has been off for
    `grasp_release_delay_s` (contact chatter makes it flicker).
    """

    core: SimConfig = field(default_factory=SimConfig)
    gripper_rate_hz: float = 100.0
    transforms_rate_hz: float = 50.0
    scene_rate_hz: float = 10.0
    depth_rate_hz: float = 30.0
    lidar_rate_hz: float = 10.0
    clearance_rate_hz: float = 50.0
    rest_speed_rad_s: float = 1e-3
    grasp_inflation_m: float = 0.01
    grasp_cover_epsilon_m: float = 0.02
    grasp_release_delay_s: float = 0.05

    def __post_init__(self) -> None:
        require_positive(
            self,
            "gripper_rate_hz",
            "transforms_rate_hz",
            "scene_rate_hz",
            "depth_rate_hz",
            "lidar_rate_hz",
            "clearance_rate_hz",
            "rest_speed_rad_s",
            "grasp_cover_epsilon_m",
            "grasp_release_delay_s",
        )
        d = self.grasp_inflation_m
        if not (isinstance(d, int | float) and math.isfinite(d) and d >= 0.0):
            raise ConfigError(f"grasp_inflation_m: must be a finite number >= 0, got {d!r}")
