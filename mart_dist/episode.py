"""The single-process episode runner: sub-tasks presented one at a time, horizon per sub-task.

As in the paper's AI2-THOR protocol, the agent gets sub-task k only after sub-task k-1 is done
(as the verifier says, or as the agent's own success detector judges), and a retrieval hook
may pick a new reference for each sub-task (given the observation at the moment the sub-task
starts). A sub-task that runs out of steps ends the episode.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from .agents.base import Policy, Reference, SuccessDetector, Turn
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
    judge: JudgeCounts | None = None  # set when a success detector steered the episode


@dataclass
class JudgeCounts:
    """Success-detector calls and where they disagreed with the verifier (per call, on the
    sub-task the agent was working on): said done but not done, said not done but done."""

    calls: int = 0
    false_positives: int = 0
    false_negatives: int = 0


def run_episode(
    env: Environment,
    policy: Policy,
    task: Task,
    seed: int,
    horizon_per_subtask: int,
    retrieve: Retrieve | None = None,
    detector: SuccessDetector | None = None,
) -> EpisodeResult:
    """One episode. Without ``detector`` the agent moves on when the verifier says the sub-task is
    done; with one (the paper's agent) it moves on when the detector says so, while the verifier
    keeps its own account. Either way the recorded success is the verifier's, and the episode
    ends when the agent exhausts a sub-task's horizon or the environment's task is complete."""
    obs = env.reset(task, seed)
    policy.reset(seed)
    n = len(task.subtasks)
    result = EpisodeResult(False, [False] * n, 0, [], feedback=[obs.feedback], judge=JudgeCounts() if detector else None)
    verified = [False] * n
    for k, instruction in enumerate(task.subtasks):
        reference = retrieve(task, k, obs) if retrieve else None
        result.references.append(reference.traj_id if reference else None)
        history: list[Turn] = []
        moved_on = finished = False
        for _ in range(horizon_per_subtask):
            decision = policy.act(instruction, obs, history, reference)
            new_obs, info = env.step(decision.action)
            history.append(Turn(obs, decision, info))
            obs = new_obs
            result.actions.append(decision.action)
            result.feedback.append(obs.feedback)
            result.invalid_actions += not info.valid
            verified, finished = list(info.subtasks_done), info.success
            if detector is None:
                if info.subtask_index != k:
                    raise RuntimeError(f"{task.task_id}: environment is on sub-task {info.subtask_index}, runner on {k}")
                moved_on = info.subtask_done
            else:
                moved_on = _judge(detector, instruction, obs, verified[k], result.judge)
            if moved_on or finished:
                break
        result.subtask_steps.append(len(history))
        result.steps += len(history)
        if not moved_on or finished:
            break
    result.subtask_successes = verified
    result.success = all(verified)
    return result


def _judge(detector: SuccessDetector, instruction: str, obs: Observation, verified: bool, counts: JudgeCounts) -> bool:
    judged = detector(instruction, obs)
    counts.calls += 1
    counts.false_positives += judged and not verified
    counts.false_negatives += verified and not judged
    return judged
