"""MLLM success detection (paper appendix, success-detection prompt): after each step the model
judges from the image, the feedback and the metadata whether the current sub-task is done.

The judgement steers only the agent's control flow (``mllm.success_detection: mllm``); recorded
success is always the environment verifier's, and the episode runner counts where the two
disagree. The judge never sees the verifier's own progress fields (``subtasks_done``,
``subtask_index``): they would make the judgement a copy of the verifier.
"""

from __future__ import annotations

import json
import re

from ..envs.base import Observation
from .mllm import ChatClient, user_message
from .mllm_policy import prompt

# The verifier's progress must not reach the judge; grid cells are a map, far too long for a prompt.
_HIDDEN = frozenset({"subtasks_done", "subtask_index", "cells", "grid"})
_ANSWER = re.compile(r"answer\s*\**\s*[:：]\s*\**\s*(true|false|yes|no)\b", re.IGNORECASE)


def judge_metadata(metadata: dict) -> dict:
    return {k: v for k, v in metadata.items() if k not in _HIDDEN}


def inventory(metadata: dict) -> str:
    held = metadata.get("held") or ([metadata["carrying"]] if metadata.get("carrying") else [])
    return ", ".join(held) if held else "nothing"


def judged_success(answer: str) -> bool | None:
    """The verdict of the last ``Answer:`` line (True/False or Yes/No); ``None`` when there is none."""
    found = _ANSWER.findall(answer or "")
    return found[-1].lower() in ("true", "yes") if found else None


def success_prompt(instruction: str, observation: Observation) -> str:
    meta = observation.metadata
    return prompt("success").format(
        instruction=instruction,
        metadata=json.dumps(judge_metadata(meta), sort_keys=True, separators=(",", ":")),
        feedback=observation.feedback,
        inventory=inventory(meta),
    )


class MllmSuccessDetector:
    """:class:`~mart_dist.agents.base.SuccessDetector` over an MLLM; an answer without a verdict
    counts as not done (and in ``unparsable``), so the agent keeps working on the sub-task."""

    def __init__(self, client: ChatClient):
        self.client, self.unparsable = client, 0

    def __call__(self, instruction: str, observation: Observation) -> bool:
        answer = self.client.chat([user_message(success_prompt(instruction, observation), [observation.image])])
        verdict = judged_success(answer)
        self.unparsable += verdict is None
        return bool(verdict)
