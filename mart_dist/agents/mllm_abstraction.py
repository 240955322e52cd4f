"""The MLLM trajectory abstraction (paper 3.4 and its appendix prompt): the model reads a memory
trajectory (its images, feedback and actions) and the current task, and names the milestones.

Its numbered answer (``1. <description>: <Image a>. <Feedback a>. Actions: ...``) is parsed into
the memory schema's :class:`~mart_dist.records.Milestone`; a milestone whose image index is not a
step of the trajectory is dropped (and counted), and each milestone's feedback and metadata are the
recorded ones of its step, never the model's paraphrase. An answer with no valid milestone is asked
again; if it stays unusable the reference cannot be delivered, which is an infrastructure error for
the episode (:class:`AbstractionUnparsable`), never the agent's failure, and later episodes of
the same actor with that (trajectory, task) fail the same way without asking again. Results are cached per
(model, prompt, trajectory, current task): in memory, and as one JSON file per key under
``cache_dir`` (written atomically), so repeated episodes and other actors do not ask again.
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import asdict
from pathlib import Path

from ..abstraction import milestone_at
from ..records import Milestone, Task, Trajectory
from ..storage import atomic_path
from .base import evenly
from .mllm import ChatClient, MllmUnavailable, user_message
from .mllm_policy import prompt

_ITEM = re.compile(r"^\s*\**\s*(\d+)\s*[.)]\s*(.+?)\s*$", re.MULTILINE)
_IMAGE = re.compile(r"<\s*image\s*(\d+)\s*>", re.IGNORECASE)
_ACTIONS = re.compile(r"\bactions?\s*:\s*(.*)$", re.IGNORECASE)


ATTEMPTS = 2  # an answer with no usable milestone is asked once more


class AbstractionUnparsable(MllmUnavailable):
    """The model's answers named no milestone of the trajectory: the reference cannot be given."""


def shown_steps(trajectory: Trajectory, max_images: int | None) -> list[int]:
    """The steps whose images the abstraction request attaches (evenly spaced beyond the limit)."""
    return evenly([s.index for s in trajectory.steps if s.image], max_images)


def abstraction_prompt(trajectory: Trajectory, current_task: Task, max_images: int | None = None) -> str:
    shown, lines = set(shown_steps(trajectory, max_images)), []
    for s in trajectory.steps:
        image = f"<Image {s.index}>" if s.index in shown else f"<Image {s.index}> (not shown)"
        lines.append(f"{image}, <Feedback {s.index}>: {s.feedback}, <Action {s.index}>: {s.action or '(end)'};")
    return prompt("abstraction").format(
        trajectory_task=trajectory.instruction,
        current_task=current_task.instruction,
        steps="\n".join(lines),
        last=len(trajectory.steps) - 1,
    )


def parse_milestones(answer: str, trajectory: Trajectory) -> tuple[list[Milestone], int]:
    """(milestones in trajectory order, number of items dropped for a missing or invalid image index)."""
    steps, by_index, dropped = trajectory.steps, {}, 0
    for _, body in _ITEM.findall(answer or ""):
        image = _IMAGE.search(body)
        if image is None or not 0 <= int(image.group(1)) < len(steps):
            dropped += 1
            continue
        index = int(image.group(1))
        description = body[: image.start()].strip().rstrip(":-–— ").strip("*").strip() or f"Step {index}"
        actions = _ACTIONS.search(body[image.end() :])
        by_index.setdefault(index, (description, actions.group(1).strip().rstrip(".") if actions else ""))
    milestones = [milestone_at(steps, i, d, a, "mllm") for i, (d, a) in sorted(by_index.items())]
    return milestones, dropped


class MllmAbstractor:
    """:class:`~mart_dist.abstraction.Abstractor` over an MLLM, cached per (trajectory, task)."""

    name = "mllm"

    def __init__(
        self,
        client: ChatClient,
        model: str,
        cache_dir: Path | None = None,
        attempts: int = ATTEMPTS,
        max_images: int | None = None,
    ):
        self.client, self.model, self.attempts, self.max_images = client, model, attempts, max_images
        self.cache_dir = Path(cache_dir) if cache_dir else None
        self._memo: dict[str, list[Milestone]] = {}
        self._failed: dict[str, str] = {}  # unusable in this process; a rerun of the job asks again
        self.requests = self.dropped = 0

    def __call__(self, trajectory: Trajectory, current_task: Task) -> list[Milestone]:
        text = abstraction_prompt(trajectory, current_task, self.max_images)
        key = hashlib.blake2b(f"{self.model}\x1f{trajectory.traj_id}\x1f{text}".encode(), digest_size=12).hexdigest()
        if key in self._failed:  # same prompt, same model: asking again in this run would repeat the spend
            raise AbstractionUnparsable(self._failed[key])
        if key not in self._memo:
            try:
                self._memo[key] = self._read(key) or self._ask(key, text, trajectory, current_task)
            except AbstractionUnparsable as e:
                self._failed[key] = str(e)
                raise
        return self._memo[key]

    def _ask(self, key: str, text: str, trajectory: Trajectory, task: Task) -> list[Milestone]:
        images = [trajectory.steps[i].image for i in shown_steps(trajectory, self.max_images)]
        answer = ""
        for _ in range(self.attempts):
            self.requests += 1
            answer = self.client.chat([user_message(text, images)])
            milestones, dropped = parse_milestones(answer, trajectory)
            self.dropped += dropped
            if milestones:
                self._write(key, trajectory, task, answer, milestones)
                return milestones
        raise AbstractionUnparsable(
            f"abstraction of {trajectory.traj_id} for task {task.task_id}: {self.attempts} answers named no milestone "
            f"<Image x> with x in 0..{len(trajectory.steps) - 1}; last answer began {answer[:160]!r}"
        )

    def _path(self, key: str) -> Path | None:
        return self.cache_dir / f"{key}.json" if self.cache_dir else None

    def _read(self, key: str) -> list[Milestone] | None:
        path = self._path(key)
        if path is None or not path.exists():
            return None
        return [Milestone(**m) for m in json.loads(path.read_text())["milestones"]]

    def _write(self, key: str, trajectory: Trajectory, task: Task, answer: str, milestones: list[Milestone]) -> None:
        path = self._path(key)
        if path is None:
            return
        record = {
            "traj_id": trajectory.traj_id,
            "task_id": task.task_id,
            "model": self.model,
            "answer": answer,
            "milestones": [asdict(m) for m in milestones],
        }
        with atomic_path(path) as tmp:  # another actor reading the cache sees no file or the whole one
            Path(tmp).write_text(json.dumps(record))
