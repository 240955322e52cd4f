"""Trajectory abstraction A(tau, current task): keep the milestones, drop the rest (paper 3.4).

The deterministic abstraction keeps the start, every interaction (take/put/open/close), every
sub-task completion, the first step whose feedback mentions one of the *current* task's targets,
and the last step. Each milestone carries its image index, feedback and the overarching actions
until the next milestone, compressed as ``MoveAhead x3, RotateLeft_90``. The MLLM abstraction
(the paper's prompt, :mod:`mart_dist.agents.mllm_abstraction`) implements the same
:class:`Abstractor` protocol.
"""

from __future__ import annotations

import json
import re
from typing import Protocol

from .records import Milestone, Task, Trajectory

_INTERACTIONS = ("take ", "put ", "open ", "close ")


class Abstractor(Protocol):
    name: str

    def __call__(self, trajectory: Trajectory, current_task: Task) -> list[Milestone]: ...


def compress_actions(actions: list[str]) -> str:
    """Run-length encode consecutive repeats: ['MoveAhead']*3 + ['RotateLeft_90'] -> 'MoveAhead x3, RotateLeft_90'."""
    out: list[str] = []
    run, prev = 0, None
    for a in actions + [None]:
        if a == prev:
            run += 1
            continue
        if prev is not None:
            out.append(prev if run == 1 else f"{prev} x{run}")
        prev, run = a, 1
    return ", ".join(out)


def mentions(feedback: str, target: str) -> bool:
    """True when the feedback names an instance of ``target`` ('red ball' -> 'red ball 2')."""
    return re.search(rf"\b{re.escape(target)} \d+\b", feedback, flags=re.IGNORECASE) is not None


class MilestoneAbstractor:
    """The deterministic abstraction (no model); a function of (trajectory, current task)."""

    name = "milestones"

    def __call__(self, trajectory: Trajectory, current_task: Task) -> list[Milestone]:
        steps = trajectory.steps
        if not steps:
            return []
        marks: dict[int, list[tuple[str, str]]] = {}

        def mark(i: int, kind: str, text: str) -> None:
            marks.setdefault(i, []).append((kind, text))

        mark(0, "start", f"Start of '{trajectory.instruction}'")
        seen_target: set[str] = set()
        prev_done = 0
        for step in steps:
            if step.action.lower().startswith(_INTERACTIONS):
                mark(step.index, "interaction", step.action)
            done = sum(bool(d) for d in step.meta.get("subtasks_done", []))
            if done > prev_done:
                mark(step.index, "subtask", f"Sub-task {done} of the reference complete")
            prev_done = done
            for target in current_task.targets:
                if target not in seen_target and mentions(step.feedback, target):
                    seen_target.add(target)
                    mark(step.index, "target_seen", f"The {target} comes into view")
        mark(steps[-1].index, "end", "End of the reference trajectory")
        order = sorted(marks)
        milestones = []
        for n, i in enumerate(order):
            nxt = order[n + 1] if n + 1 < len(order) else i
            kinds = [k for k, _ in marks[i]]
            actions = compress_actions([s.action for s in steps[i:nxt]])
            milestones.append(milestone_at(steps, i, "; ".join(t for _, t in marks[i]), actions, "+".join(dict.fromkeys(kinds))))
        return milestones


class FullTrajectory:
    """No abstraction (the paper's "w/o Abstraction" ablation): every step of the reference is a milestone."""

    name = "full"

    def __call__(self, trajectory: Trajectory, current_task: Task) -> list[Milestone]:
        steps = trajectory.steps
        return [milestone_at(steps, s.index, f"Step {s.index}", s.action, "step") for s in steps]


ABSTRACTORS: dict[str, Abstractor] = {"abstraction": MilestoneAbstractor(), "full": FullTrajectory()}


def milestone_at(steps, index: int, description: str, actions: str, kind: str) -> Milestone:
    """Milestone at step ``index``: its recorded feedback, and the pose and objects of its metadata."""
    meta = steps[index].meta
    kept = {k: meta[k] for k in ("agent", "room", "visible", "carrying", "held") if k in meta}
    return Milestone(description, index, steps[index].feedback, actions, kind, json.dumps(kept, sort_keys=True))


def compression(trajectories: list[Trajectory], abstractor: Abstractor, tasks: dict[str, Task]) -> tuple[float, float]:
    """Mean steps and mean milestones over trajectories, each abstracted for its own task."""
    if not trajectories:
        return 0.0, 0.0
    steps = [t.n_steps for t in trajectories]
    kept = [len(abstractor(t, tasks[t.task_id])) for t in trajectories]
    return sum(steps) / len(steps), sum(kept) / len(kept)
