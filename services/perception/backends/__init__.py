"""Occupancy backends by name (`OccupancyConfig.backend`), imported lazily so numpy never loads Warp."""

from __future__ import annotations

import importlib

from services.perception.backends.base import Exclusion, GridBackend, ScanStats
from services.perception.config import OccupancyConfig
from vlpsa.errors import ConfigError

_REGISTRY: dict[str, str] = {
    "numpy": "services.perception.backends.numpy_backend:NumpyBackend",
    "warp": "services.perception.backends.warp_backend:WarpBackend",
}


def known_backends() -> tuple[str, ...]:
    return tuple(_REGISTRY)


def make_backend(config: OccupancyConfig) -> GridBackend:
    """The backend `config.backend` names, holding an empty grid of `config`'s shape."""
    if config.backend not in _REGISTRY:
        known = ", ".join(_REGISTRY)
        raise ConfigError(f"OccupancyConfig.backend: unknown {config.backend!r}; known: {known}")
    module, name = _REGISTRY[config.backend].split(":")
    return getattr(importlib.import_module(module), name)(config)


__all__ = ["Exclusion", "GridBackend", "ScanStats", "known_backends", "make_backend"]
