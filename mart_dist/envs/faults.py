"""Deterministic simulator faults, for tests and failure drills (not a simulator).

``FaultInjectingEnv`` wraps a real backend and, for the episode ids named in a
:class:`~mart_dist.config.FaultInjection`, raises mid-episode, hangs inside ``step`` or kills
the whole actor process, on the first attempt only or on every attempt. It stands in for what
cannot be provoked on demand here: a Unity build that crashes, hangs or segfaults.
"""
from __future__ import annotations

import os
import time

from ..config import FaultInjection
from ..records import Task
from .base import Environment, Observation, StepInfo


class InjectedCrash(RuntimeError):
    """The simulator 'crashed' (injected)."""


class FaultInjectingEnv:
    def __init__(self, inner: Environment, faults: FaultInjection):
        self.inner, self.faults = inner, faults
        self.name = inner.name
        self._mode: str | None = None
        self._steps = 0

    def arm(self, episode_id: str, attempt: int, actor_deaths: int) -> None:
        """Choose the fault for the next episode (called by the rollout worker before reset)."""
        f, first = self.faults, attempt == 1
        if episode_id in f.kill_actor_once and actor_deaths == 0:
            self._mode = "kill"
        elif episode_id in f.crash_always or (first and episode_id in f.crash_once):
            self._mode = "crash"
        elif first and episode_id in f.hang_once:
            self._mode = "hang"
        else:
            self._mode = None

    def reset(self, task: Task, seed: int) -> Observation:
        self._steps = 0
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
        return self.inner.step(action)

    def action_templates(self) -> list[str]:
        return self.inner.action_templates()

    def close(self) -> None:
        self.inner.close()
