"""Deterministic simulator faults, for tests and failure drills (not a simulator).

``FaultInjectingEnv`` wraps a real backend and, for the episode ids named in a
:class:`FaultInjection`, crashes mid-episode, hangs inside ``step``, kills the whole actor
process or raises a plain error (a bug), on the first attempt only or on every attempt. It stands in for what cannot be
provoked on demand here: a Unity build that crashes, hangs or segfaults. Which episode and
attempt is running it reads from an :class:`Attempt` that the rollout actor keeps current.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass

from pydantic import Field

from ..errors import SimulatorError
from ..records import Task
from ..strict import Strict
from .base import Environment, Observation, StepInfo


class FaultInjection(Strict):
    """Deterministic simulator faults for tests and drills."""

    crash_once: list[str] = []  # episode ids whose first attempt raises mid-episode
    crash_always: list[str] = []  # episode ids whose every attempt raises
    hang_once: list[str] = []  # episode ids whose first attempt hangs in step()
    hang_s: float = Field(3600.0, gt=0)  # how long an injected hang lasts
    kill_actor_once: list[str] = []  # episode ids whose first attempt kills the actor process
    bug_once: list[str] = []  # episode ids whose first attempt raises a plain error: a bug, which stops the job
    slow_step_s: float = Field(0.0, ge=0)  # added to every step (to interrupt jobs mid-way)
    # form expert: the planner raises an AssertionError inside its own code on every attempt, as
    # minigrid's bot did on one task of 13,000
    planner_error: list[str] = []  # task ids whose planner fails (form expert)
    planner_error_share: float = Field(0.0, ge=0, le=1)  # the share of all tasks whose planner fails (by a stable hash)

    def fails_planner(self) -> bool:
        return bool(self.planner_error) or self.planner_error_share > 0


@dataclass
class Attempt:
    """The attempt a rollout actor is running: its episode, attempt number (from 1) and how many
    actors that episode has killed before."""

    episode_id: str = ""
    number: int = 1
    actor_deaths: int = 0


class InjectedCrash(SimulatorError):
    """The simulator 'crashed' (injected)."""


class InjectedBug(RuntimeError):
    """A plain error inside an episode (injected): no infrastructure kind, so a bug."""


class FaultInjectingEnv:
    def __init__(self, inner: Environment, faults: FaultInjection, attempt: Attempt):
        self.inner, self.faults, self.attempt = inner, faults, attempt
        self.name = inner.name
        self._mode: str | None = None
        self._steps = 0

    def __getattr__(self, name: str):  # an expert planner reads its simulator's own state (level, controller)
        if name == "inner":  # not set yet (unpickling): no recursion
            raise AttributeError(name)
        return getattr(self.inner, name)

    def _choose(self) -> str | None:
        f, a = self.faults, self.attempt
        first = a.number == 1
        if a.episode_id in f.kill_actor_once and a.actor_deaths == 0:
            return "kill"
        if a.episode_id in f.crash_always or (first and a.episode_id in f.crash_once):
            return "crash"
        if first and a.episode_id in f.hang_once:
            return "hang"
        if first and a.episode_id in f.bug_once:
            return "bug"
        return None

    def reset(self, task: Task, seed: int) -> Observation:
        self._steps, self._mode = 0, self._choose()
        return self.inner.reset(task, seed)

    def step(self, action: str) -> tuple[Observation, StepInfo]:
        self._steps += 1
        if self.faults.slow_step_s:
            time.sleep(self.faults.slow_step_s)
        if self._mode and self._steps == 3:  # mid-episode, after some real steps
            if self._mode == "kill":
                os._exit(17)  # like a segfault or the OOM killer: no cleanup, no exception
            if self._mode == "crash":
                raise InjectedCrash("injected simulator crash")
            if self._mode == "hang":
                time.sleep(self.faults.hang_s)
            if self._mode == "bug":
                raise InjectedBug("injected bug (not a simulator failure)")
        return self.inner.step(action)

    def action_templates(self) -> list[str]:
        return self.inner.action_templates()

    def close(self) -> None:
        self.inner.close()
