"""An expert planner that fails on chosen tasks, for drills (a stand-in, not a planner).

It stands in for what cannot be provoked on demand: minigrid's ``BabyAIBot`` raising
``AssertionError`` inside its own search on one task in 13,000 of a generated benchmark. It
wraps the backend's real planner, lets it take a few real steps (so the simulator is left
mid-episode, as a planner that fails is), then raises from this module, which the rollout actor
counts as planner code while the drill runs (:class:`~mart_dist.envs.faults.FaultInjection`'s
``planner_error`` and ``planner_error_share``).
"""

from __future__ import annotations

from collections.abc import Callable

from ..records import Task
from ..seeds import stable_seed
from .faults import FaultInjection

STEPS_BEFORE = 3  # real planner steps before the injected failure


class FailingPlanner:
    def __init__(self, planner: Callable, faults: FaultInjection):
        self.planner, self.faults = planner, faults

    def fails(self, task_id: str) -> bool:
        share = self.faults.planner_error_share
        by_share = share > 0 and stable_seed("planner-fault", task_id) % 10_000 < share * 10_000
        return task_id in self.faults.planner_error or by_share

    def __call__(self, env, task: Task, seed: int, max_steps: int):
        if not self.fails(task.task_id):
            return self.planner(env, task, seed, max_steps)
        self.planner(env, task, seed, STEPS_BEFORE)
        raise AssertionError(f"injected planner failure on {task.task_id}")
