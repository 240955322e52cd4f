"""Dry run of an MLLM collection: how many requests, images and tokens it would need, before any.

Per episode of a task with n sub-tasks and per-sub-task limit H, the agent makes one planning
request per step and one reflection request per step after a sub-task's first. Steps lie between
the task's expert length (the memory trajectory; n when none) and n * H. Input tokens: the rendered
first planning prompt (with its reference) and a reflection prompt at ~4 characters per token, plus
``tokens_per_image`` per image (2 per planning request, 1 on a sub-task's first step); output tokens
are bounded by ``max_tokens`` per request.
"""
from __future__ import annotations

from dataclasses import dataclass

from ..abstraction import MilestoneAbstractor
from ..records import Task, Trajectory
from .base import Reference
from .mllm_policy import planning_prompt, prompt

CHARS_PER_TOKEN = 4


@dataclass
class Estimate:
    episodes: int
    requests: tuple[int, int]
    images: tuple[int, int]
    input_tokens: tuple[int, int]
    max_output_tokens: int

    def format(self, model: str) -> str:
        lo_hi = lambda p: f"{p[0]:,} .. {p[1]:,}"  # noqa: E731
        return "\n".join([
            f"dry run for model {model}: nothing was sent",
            f"episodes            {self.episodes:,}",
            f"requests            {lo_hi(self.requests)}",
            f"images              {lo_hi(self.images)}",
            f"input tokens        {lo_hi(self.input_tokens)}",
            f"output tokens       <= {self.max_output_tokens:,}",
        ])  # fmt: skip


def estimate(plan, tasks: list[Task], memory: list[Trajectory], horizon: int, action_templates: list[str],
             tokens_per_image: int, max_tokens: int) -> Estimate:  # fmt: skip
    by_task = {t.task_id: t for t in tasks}
    by_traj = {t.traj_id: t for t in memory}
    expert = {t.task_id: t.n_steps for t in memory}
    abstractor = MilestoneAbstractor()
    reflection_tokens = len(prompt("reflection")) // CHARS_PER_TOKEN + 200  # + the two feedbacks
    req, img, tok = [0, 0], [0, 0], [0, 0]
    for ep in plan:
        task = by_task[ep.task_id]
        n = len(task.subtasks)
        ref = by_traj.get(ep.reference_id)
        reference = Reference.of(ref, abstractor(ref, task)) if ref else None
        feedback = ref.steps[0].feedback if ref else ""
        plan_tokens = len(planning_prompt(task.subtasks[0], feedback, None, reference, "-", action_templates)) // CHARS_PER_TOKEN
        for i, steps in enumerate((max(expert.get(task.task_id, n), n), horizon * n)):
            planning, reflections = steps, steps - n
            images = 2 * steps - n
            req[i] += planning + reflections
            img[i] += images
            tok[i] += planning * plan_tokens + reflections * reflection_tokens + images * tokens_per_image
    return Estimate(len(plan), tuple(req), tuple(img), tuple(tok), req[1] * max_tokens)
