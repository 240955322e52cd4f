"""Dry run of MLLM rollouts: how many requests, images and tokens they would need, before any.

Per episode of a task with n sub-tasks and per-sub-task limit H, steps lie between the task's
expert length (its memory trajectory; n when none; at most n * H) and n * H. The MLLM agent
sends one planning request per step (images: the current observation, the previous one after a
sub-task's first step, and up to ``max_images - 2`` of the reference's milestone images) and one
reflection request (the observations before and after the previous action) per step after a
sub-task's first; with ``success_detection: mllm`` one judge request per step (one image). With
``abstraction: mllm``, each distinct (reference, task) pair is abstracted once (at most
``ATTEMPTS`` times, when answers are unusable), with up to ``max_images`` of the reference's
stored images. Input tokens: rendered prompts at ~4 characters per token plus
``tokens_per_image`` per image; output tokens are bounded by ``max_tokens`` per request.
Milestone counts come from the deterministic abstraction.

The budget is accounted as the job spends it (:mod:`mart_dist.agents.mllm.budget`): the whole
job's requests against ``mllm.max_requests``, with every retry counted, and at most
``mllm.requests_per_s`` of them a second.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..abstraction import FullTrajectory, MilestoneAbstractor
from ..config import AgentSettings
from ..records import Task, Trajectory
from .base import Reference
from .mllm_abstraction import ATTEMPTS, abstraction_prompt, shown_steps
from .mllm_policy import planning_prompt, prompt, reference_image_limit

CHARS_PER_TOKEN = 4
FEEDBACK_TOKENS = 200  # two feedback texts in a reflection, or feedback + metadata for the judge


@dataclass
class Estimate:
    episodes: int
    requests: tuple[int, int]
    images: tuple[int, int]
    input_tokens: tuple[int, int]
    max_output_tokens: int

    def format(self, mllm) -> str:
        lo_hi = lambda p: f"{p[0]:,} .. {p[1]:,}"  # noqa: E731
        lines = [
            f"dry run for model {mllm.model}: nothing was sent",
            f"episodes            {self.episodes:,}",
            f"requests            {lo_hi(self.requests)}",
            f"images              {lo_hi(self.images)}",
            f"input tokens        {lo_hi(self.input_tokens)}",
            f"output tokens       <= {self.max_output_tokens:,}",
        ]
        if mllm.max_requests is not None:
            lo, hi = self.requests
            verdict = (
                "covers the upper bound"
                if mllm.max_requests >= hi
                else "below the lower bound: the last episodes will be infra errors (budget spent)"
                if mllm.max_requests < lo
                else "between the bounds: the last episodes may be infra errors (budget spent)"
            )
            lines.append(f"job-wide budget     {mllm.max_requests:,} requests (mllm.max_requests): {verdict}")
            lines.append(f"                    (the bounds are first attempts; each retry, up to {mllm.max_retries}, counts too)")
        if mllm.requests_per_s is not None:
            lo, hi = (n / mllm.requests_per_s for n in self.requests)
            lines.append(f"at the rate limit   >= {lo:,.0f} .. {hi:,.0f} s ({mllm.requests_per_s:g} requests/s, job-wide)")
        return "\n".join(lines)


class _Tally:
    def __init__(self):
        self.req, self.img, self.tok = [0, 0], [0, 0], [0, 0]

    def add(self, bound: int, requests: int, images: int, text_tokens: int, tokens_per_image: int) -> None:
        self.req[bound] += requests
        self.img[bound] += images
        self.tok[bound] += text_tokens + images * tokens_per_image


def _tokens(text: str) -> int:
    return len(text) // CHARS_PER_TOKEN


def estimate(
    plan, tasks: list[Task], memory: list[Trajectory], horizon: int, action_templates: list[str], agent: AgentSettings
) -> Estimate:
    by_task = {t.task_id: t for t in tasks}
    by_traj = {t.traj_id: t for t in memory}
    expert = {t.task_id: t.n_steps for t in memory}
    tpi, abstractor, tally = agent.mllm.tokens_per_image, MilestoneAbstractor(), _Tally()
    reflection_tokens = _tokens(prompt("reflection")) + FEEDBACK_TOKENS
    judge_tokens = _tokens(prompt("success")) + FEEDBACK_TOKENS
    abstracted: set[tuple[str, str]] = set()
    for ep in plan:
        task = by_task[ep.task_id]
        n = len(task.subtasks)
        ref = by_traj.get(ep.reference_id)
        milestones = (abstractor if ep.reference_form == "abstraction" else FullTrajectory())(ref, task) if ref else []
        reference = Reference.of(ref, milestones, reference_image_limit(agent.mllm.max_images)) if ref else None
        milestone_images = sum(1 for png in reference.images if png) if reference else 0
        if (
            agent.abstraction == "mllm"
            and ref
            and ep.reference_form == "abstraction"
            and (ref.traj_id, task.task_id) not in abstracted
        ):
            abstracted.add((ref.traj_id, task.task_id))
            images, text = len(shown_steps(ref, agent.mllm.max_images)), abstraction_prompt(ref, task, agent.mllm.max_images)
            for bound, attempts in enumerate((1, ATTEMPTS)):
                tally.add(bound, attempts, attempts * images, attempts * _tokens(text), tpi)
        if agent.policy != "mllm":
            continue
        feedback = ref.steps[0].feedback if ref else ""
        plan_tokens = _tokens(planning_prompt(task.subtasks[0], feedback, None, reference, "-", action_templates))
        for bound, steps in enumerate((min(max(expert.get(task.task_id, n), n), horizon * n), horizon * n)):
            tally.add(bound, steps, steps * (1 + milestone_images) + steps - n, steps * plan_tokens, tpi)
            tally.add(bound, steps - n, 2 * (steps - n), (steps - n) * reflection_tokens, tpi)
            if agent.mllm.success_detection == "mllm":
                tally.add(bound, steps, steps, steps * judge_tokens, tpi)
    return Estimate(len(plan), tuple(tally.req), tuple(tally.img), tuple(tally.tok), tally.req[1] * agent.mllm.max_tokens)
