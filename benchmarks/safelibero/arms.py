"""The arms an evaluation can run, by name. Each factory returns a fresh per-episode policy.

`nominal` is the scripted planner, unfiltered; `vlsa` wraps it with the VLSA-style ellipsoid CBF-QP
(vlsa_arm.py); `vlpsa-ni` and `vlpsa` drive it through the project's safety filter at 100 Hz, without
and with held-object sample injection (vlpsa_arm.py).
"""

from __future__ import annotations

from collections.abc import Callable

from episode import Policy
from scripted import ScriptedPlanner
from vlpsa_arm import vlpsa_full, vlpsa_ni
from vlsa_arm import VlsaArm

ARMS: dict[str, Callable[[], Policy]] = {
    "nominal": ScriptedPlanner,
    "vlsa": VlsaArm,
    "vlpsa-ni": vlpsa_ni,
    "vlpsa": vlpsa_full,
}


def make_policy(arm: str) -> Policy:
    """A new policy for one episode of `arm`; ValueError names the arms that exist."""
    if arm not in ARMS:
        raise ValueError(f"arm: {arm!r}; available: {sorted(ARMS)}")
    return ARMS[arm]()
