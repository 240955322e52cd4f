"""The environment layer's one protocol. Nothing above ``mart_dist.envs`` imports a simulator.

An environment runs one task at a time. Sub-tasks are presented in order: the environment
verifies the current one with its own verifier and moves on to the next when it succeeds.
Every backend takes ``announce_subtasks`` (default true): whether the feedback says "Sub-task k
complete." when the verifier counts one. An agent that judges success itself runs without it,
or its judge would only be reading the verifier.
Actions are text in the paper's style (``MoveAhead``, ``Take red ball 1``); an unparsable or
impossible action is a failed step with a feedback message, never an exception. A backend
raises :class:`~mart_dist.errors.SimulatorError` when its simulator broke (crashed, hung, lost
its connection) and :class:`~mart_dist.errors.SimulatorUnavailable` when it cannot start on this
machine at all; any other exception is a bug. What each backend can do is in its
``capabilities`` module (:mod:`mart_dist.envs.capabilities`).
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ..errors import SimulatorError, SimulatorUnavailable
from ..records import Task
from .capabilities import capabilities, load

__all__ = ["Environment", "Observation", "SimulatorError", "SimulatorUnavailable", "StepInfo", "make_env", "match_action"]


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


@dataclass
class Observation:
    image: np.ndarray  # HxWx3 uint8, egocentric
    feedback: str
    metadata: dict[str, Any] = field(default_factory=dict)

    def metadata_json(self) -> str:
        return json.dumps(self.metadata, sort_keys=True, separators=(",", ":"))


class DeferredObservation(Observation):
    """An observation whose image is drawn on first use. A rollout keeps o_1's image and, unless
    it stores every frame or shows them to an MLLM, reads no other one. ``draw`` must depend
    only on what it captured when the observation was made, not on the simulator's later state."""

    def __init__(self, draw: Callable[[], np.ndarray], feedback: str, metadata: dict[str, Any]):
        self._draw, self._image = draw, None
        self.feedback, self.metadata = feedback, metadata

    @property
    def image(self) -> np.ndarray:
        if self._image is None:
            self._image, self._draw = self._draw(), None
        return self._image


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


def make_env(name: str, **kwargs: Any) -> Environment:
    """A fresh environment of backend ``name`` (the simulator is imported here, lazily)."""
    return load(capabilities(name).env)(**kwargs)
