"""The environment layer's one protocol. Nothing above ``mart_dist.envs`` imports a simulator.

An environment runs one task at a time. Sub-tasks are presented in order: the environment
verifies the current one with its own verifier and moves on to the next when it succeeds.
Every backend takes ``announce_subtasks`` (default true): whether the feedback says "Sub-task k
complete." when the verifier counts one. An agent that judges success itself runs without it,
or its judge would only be reading the verifier.
Actions are text in the paper's style (``MoveAhead``, ``Take red ball 1``); an unparsable or
impossible action is a failed step with a feedback message, never an exception. Exceptions
from ``reset``/``step`` therefore mean the simulator itself broke (an infrastructure error).
"""
from __future__ import annotations

import importlib
import json
import re
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ..records import Task


# Cell codes of ``metadata['cells']`` for grid-world backends: what a map-building policy
# needs, without simulator types.
FLOOR, WALL, DOOR_CLOSED, DOOR_OPEN, OBJECT = range(5)


def match_action(text: str, patterns: list[tuple[re.Pattern, str]]) -> tuple[str, tuple[str, ...]] | None:
    """(verb, arguments) of the first pattern a text action matches, after normalising case,
    spacing and trailing punctuation ('Rotate Left_90.' -> 'rotateleft_90'); ``None`` if none does."""
    t = re.sub(r"\s+", " ", str(text).strip().strip(".!;,'\"`").lower())
    t = re.sub(r"^(rotate|look) ?(left|right|up|down)", r"\1\2", t).replace("move ahead", "moveahead")
    for pattern, verb in patterns:
        m = pattern.match(t)
        if m:
            return verb, tuple(g for g in m.groups() if g is not None)
    return None


class SimulatorUnavailable(RuntimeError):
    """The simulator cannot start on this machine at all (no build, no display): a setup problem
    that retries cannot fix, so jobs stop with this message instead of recording infra errors."""


@dataclass
class Observation:
    image: np.ndarray  # HxWx3 uint8, egocentric
    feedback: str
    metadata: dict[str, Any] = field(default_factory=dict)

    def metadata_json(self) -> str:
        return json.dumps(self.metadata, sort_keys=True, separators=(",", ":"))


@dataclass
class StepInfo:
    valid: bool  # the action parsed and was possible
    error: str | None  # why not, when not valid
    subtask_index: int  # the sub-task this step worked on
    subtask_done: bool  # that sub-task was completed by this step
    subtasks_done: list[bool]  # progress over all sub-tasks after this step
    success: bool  # every sub-task done


@runtime_checkable
class Environment(Protocol):
    name: str

    def reset(self, task: Task, seed: int) -> Observation: ...

    def step(self, action: str) -> tuple[Observation, StepInfo]: ...

    def action_templates(self) -> list[str]: ...

    def close(self) -> None: ...


# Backends register lazily so that importing this module never imports a simulator.
_BACKENDS = {
    "babyai": "mart_dist.envs.babyai:BabyAIEnv",
    "ai2thor": "mart_dist.envs.ai2thor:ThorEnv",
}


def make_env(name: str, **kwargs: Any) -> Environment:
    try:
        target = _BACKENDS[name]
    except KeyError:
        raise ValueError(f"unknown environment backend '{name}'; known: {sorted(_BACKENDS)}") from None
    module, cls = target.split(":")
    return getattr(importlib.import_module(module), cls)(**kwargs)
