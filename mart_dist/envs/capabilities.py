"""What each simulator backend can do, declared by the backend and read by everything above it.

A backend is a package ``mart_dist/envs/<backend>/`` whose ``capabilities`` module (which never
imports the simulator) holds a :class:`Capabilities`: where its environment and expert planner
live, the vocabulary its feedback and instructions use, which policies can act in it, and how
long its simulator may take to start. Prompting, the explorer, the rollout guard and config
validation read these instead of knowing any backend.
"""

from __future__ import annotations

import importlib
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from ..errors import InputError

BACKENDS = ("babyai", "ai2thor")


@dataclass(frozen=True)
class GridCells:
    """Cell codes of ``metadata['cells']`` (``[x, y, code]``) for grid-world backends."""

    floor: int = 0
    wall: int = 1
    door_closed: int = 2
    door_open: int = 3
    object: int = 4


@dataclass(frozen=True)
class Vocabulary:
    """How a backend's texts name objects: ``object_id`` an instance in feedback ('red ball 1',
    'mug 1'), ``object_name`` an object in an instruction whose groups are fused into one token
    ('the red ball' -> 'red_ball'; None where names are one word already)."""

    object_id: re.Pattern
    object_name: re.Pattern | None = None


@dataclass(frozen=True)
class Capabilities:
    backend: str
    env: str  # "module:Class" of the Environment
    planner: str  # "module:function" of the expert planner: (env, task, seed, max_steps) -> (obs, actions, success)
    planner_source: str  # the memory trajectories' ``source``
    # modules (or packages) of the planner's own code: an exception raised there is the planner
    # failing on that task, which drops it (:func:`planner_failure`); elsewhere in this project, a bug
    planner_code: tuple[str, ...]
    vocabulary: Vocabulary
    policies: tuple[str, ...]  # the policies that can act in it ("explorer", "mllm")
    start_timeout_s: Callable[[dict[str, Any]], float]  # env kwargs -> how long a (re)start may take
    # instruction -> goal kind ('goto', 'pickup', ...) with the targets as groups: the explorer's grammar
    instruction_grammar: tuple[tuple[re.Pattern, str], ...] = ()
    grid_cells: GridCells | None = None  # set by backends whose metadata carries a cell map
    notes: dict[str, str] = field(default_factory=dict)  # why a policy is unsupported, for the error

    def check_policy(self, policy: str, where: str) -> None:
        """An unsupported policy/backend pair is a config error, found before any actor starts."""
        if policy not in self.policies:
            why = self.notes.get(policy, "")
            raise InputError(
                f"{where}: policy '{policy}' cannot act in the '{self.backend}' backend"
                f"{' (' + why + ')' if why else ''}; supported: {list(self.policies)}"
            )


def capabilities(backend: str) -> Capabilities:
    if backend not in BACKENDS:
        raise InputError(f"unknown environment backend '{backend}'; known: {list(BACKENDS)}")
    return importlib.import_module(f"mart_dist.envs.{backend}.capabilities").CAPABILITIES


def load(target: str) -> Any:
    """The object a "module:name" target names (imports the simulator: only below this layer)."""
    module, name = target.split(":")
    return getattr(importlib.import_module(module), name)


PROJECT = __name__.split(".")[0]


def _within(module: str, prefixes: tuple[str, ...]) -> bool:
    return any(module == p or module.startswith(p + ".") for p in prefixes)


def planner_failure(exc: BaseException, planner_code: tuple[str, ...]) -> str | None:
    """The reason to drop the task when ``exc`` was raised inside the planner's own code, else
    None (a bug: it propagates).

    Where it was raised decides: from the innermost frame outwards, frames of libraries the code
    called (the standard library, numpy, the simulator's core) are passed over; the first frame
    in ``planner_code`` makes it the planner's failure, the first in this project's other code a
    bug. So minigrid's bot asserting inside its own search drops the task, while an error in the
    environment wrapper the bot drives, or in the job around it, stops the job."""
    frames = []
    tb = exc.__traceback__
    while tb is not None:
        frames.append(tb)
        tb = tb.tb_next
    for tb in reversed(frames):
        module = tb.tb_frame.f_globals.get("__name__", "")
        if _within(module, planner_code):
            code = tb.tb_frame.f_code
            message = str(exc) or "(no message)"
            return f"planner error: {type(exc).__name__}: {message} at {module}:{tb.tb_lineno} in {code.co_name}"
        if _within(module, (PROJECT,)):
            return None
    return None


def expert_planner(backend: str) -> tuple[Callable, str]:
    """(planner function, source name) of ``backend``."""
    caps = capabilities(backend)
    return load(caps.planner), caps.planner_source
