"""The single-process episode runner: sub-tasks presented one at a time, horizon per sub-task.

As in the paper's AI2-THOR protocol, the agent gets sub-task k only after sub-task k-1 is done,
and a retrieval hook may pick a new reference for each sub-task (given the observation at the
moment the sub-task starts). A sub-task that runs out of steps ends the episode.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

from .agents.base import Policy, Reference, Turn
from .envs.base import Environment, Observation
from .records import Task

Retrieve = Callable[[Task, int, Observation], Reference | None]


@dataclass
class EpisodeResult:
    success: bool
    subtask_successes: list[bool]
    steps: int
    subtask_steps: list[int]
    actions: list[str] = field(default_factory=list)
    feedback: list[str] = field(default_factory=list)
    references: list[str | None] = field(default_factory=list)
    invalid_actions: int = 0


def run_episode(
    env: Environment,
    policy: Policy,
    task: Task,
    seed: int,
    horizon_per_subtask: int,
    retrieve: Retrieve | None = None,
) -> EpisodeResult:
    obs = env.reset(task, seed)
    policy.reset(seed)
    result = EpisodeResult(False, [False] * len(task.subtasks), 0, [], feedback=[obs.feedback])
    for k, instruction in enumerate(task.subtasks):
        reference = retrieve(task, k, obs) if retrieve else None
        result.references.append(reference.traj_id if reference else None)
        history: list[Turn] = []
        done = False
        for _ in range(horizon_per_subtask):
            decision = policy.act(instruction, obs, history, reference)
            new_obs, info = env.step(decision.action)
            history.append(Turn(obs, decision, info))
            obs = new_obs
            result.actions.append(decision.action)
            result.feedback.append(obs.feedback)
            result.invalid_actions += not info.valid
            if info.subtask_index != k:
                raise RuntimeError(f"{task.task_id}: environment is on sub-task {info.subtask_index}, runner on {k}")
            if info.subtask_done:
                done = True
                break
        result.subtask_steps.append(len(history))
        result.steps += len(history)
        result.subtask_successes[k] = done
        if not done:
            break
    result.success = all(result.subtask_successes)
    return result
