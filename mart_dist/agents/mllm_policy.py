"""The paper's MLLM agent (appendix algorithm 1): action planning with the reference abstraction
and self-reflection on the previous action from step 2 on.

Prompts are files in ``agents/prompts/`` (planning, reflection, reference), filled with the
environment's own action list; the paper's success detection is :mod:`mart_dist.agents.success`. An
answer without a parsable ``Action:`` line becomes the action text ``<no action>``, which every
backend rejects as an invalid step with feedback — never a crash. An endpoint failure that
survives the client's retries raises, and the rollout worker records the episode as an
infrastructure error. Recorded success always comes from the environment's verifier.
"""

from __future__ import annotations

from functools import cache
from pathlib import Path

from .base import Decision, Reference, Turn
from .mllm import ChatClient, action_from_answer, user_message

PROMPT_DIR = Path(__file__).parent / "prompts"
NO_ACTION = "<no action>"


@cache
def prompt(name: str) -> str:
    return (PROMPT_DIR / f"{name}.txt").read_text().strip()


def reference_text(reference: Reference | None) -> str:
    if reference is None:
        return "No reference trajectory is available."
    lines = [
        f"{i + 1}. {m.description}{' (image)' if i < len(reference.images) and reference.images[i] else ''}; "
        f"feedback: {m.feedback}; actions: {m.actions or '-'}"
        for i, m in enumerate(reference.milestones)
    ]
    return prompt("reference").format(ref_task=reference.instruction, milestones="\n".join(lines))


def reference_image_limit(max_images: int) -> int:
    """Milestone images a planning request can carry: the current and previous observation come first."""
    return max_images - 2


def planning_images(observation, prev: Turn | None, reference: Reference | None) -> list:
    """As in the paper: the current observation first, then the previous one (from step 2 on),
    then the reference's milestone images in milestone order."""
    images = [observation.image] + ([prev.observation.image] if prev is not None else [])
    return images + [png for png in (reference.images if reference else ()) if png]


class MllmPolicy:
    name = "mllm"

    def __init__(self, client: ChatClient, action_templates: list[str]):
        self.client, self.actions = client, action_templates

    def reset(self, seed: int) -> None:
        self._reflection = "-"

    def act(self, instruction: str, observation, history: list[Turn], reference: Reference | None) -> Decision:
        prev = history[-1] if history else None
        if prev is not None:
            text = prompt("reflection").format(**_fields(instruction, observation.feedback, prev))
            self._reflection = self.client.chat([user_message(text, [prev.observation.image, observation.image])])
        text = planning_prompt(instruction, observation.feedback, prev, reference, self._reflection, self.actions)
        answer = self.client.chat([user_message(text, planning_images(observation, prev, reference))])
        return Decision(action_from_answer(answer) or NO_ACTION, answer)


def _fields(instruction: str, feedback: str, prev: Turn | None) -> dict[str, str]:
    return {
        "instruction": instruction,
        "feedback": feedback,
        "previous_action": prev.decision.action if prev else "-",
        "previous_reasoning": prev.decision.reasoning if prev else "-",
        "previous_feedback": prev.observation.feedback if prev else "-",
    }


def planning_prompt(
    instruction: str, feedback: str, prev: Turn | None, reference: Reference | None, reflection: str, actions: list[str]
) -> str:
    return prompt("planning").format(
        **_fields(instruction, feedback, prev),
        reference=reference_text(reference),
        reflection=reflection,
        actions="\n".join(actions),
    )
