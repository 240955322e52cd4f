"""Expert planners, one per environment backend; they may use the simulator's internals.

``expert_rollout(env_name)`` imports the backend's planner lazily, so code above the
environment layer never imports a simulator itself.
"""
from __future__ import annotations

import importlib
from typing import Callable

_PLANNERS = {
    "babyai": ("mart_dist.planners.babyai_bot", "run_bot", "SOURCE"),
    "ai2thor": ("mart_dist.planners.thor_planner", "run_planner", "SOURCE"),
}


def expert_rollout(env_name: str) -> tuple[Callable, str]:
    """(rollout function, source name) for ``env_name``."""
    try:
        module, fn, source = _PLANNERS[env_name]
    except KeyError:
        raise ValueError(f"no expert planner for environment '{env_name}'; known: {sorted(_PLANNERS)}") from None
    mod = importlib.import_module(module)
    return getattr(mod, fn), getattr(mod, source)
