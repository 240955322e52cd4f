"""The paper's MLLM agent (appendix algorithm 1): action planning with the reference abstraction
and self-reflection on the previous action from step 2 on.

Prompts are files in ``agents/prompts/`` (planning, reflection, reference), filled with the
environment's own action list. (The paper's success detection is not wired in yet.) An
answer without a parsable ``Action:`` line becomes the action text ``<no action>``, which every
backend rejects as an invalid step with feedback — never a crash. An endpoint failure that
survives the client's retries raises, and the rollout worker records the episode as an
infrastructure error. Recorded success always comes from the environment's verifier.
"""
from __future__ import annotations

from functools import cache
from pathlib import Path

from .base import Decision, Reference, Turn
from .mllm_client import MllmClient, action_from_answer, user_message

PROMPT_DIR = Path(__file__).parent / "prompts"
NO_ACTION = "<no action>"


@cache
def prompt(name: str) -> str:
    return (PROMPT_DIR / f"{name}.txt").read_text().strip()


def reference_text(reference: Reference | None) -> str:
    if reference is None:
        return "No reference trajectory is available."
    lines = [f"{i + 1}. {m.description}; feedback: {m.feedback}; actions: {m.actions or '-'}" for i, m in enumerate(reference.milestones)]
    return prompt("reference").format(ref_task=reference.instruction, milestones="\n".join(lines))


class MllmPolicy:
    name = "mllm"

    def __init__(self, client: MllmClient, action_templates: list[str]):
        self.client, self.actions = client, action_templates

    def reset(self, seed: int) -> None:
        self._reflection = "-"

    def act(self, instruction: str, observation, history: list[Turn], reference: Reference | None) -> Decision:
        prev = history[-1] if history else None
        if prev is not None:
            self._reflection = self.client.chat([user_message(prompt("reflection").format(**_fields(instruction, observation.feedback, prev)))])
        text = planning_prompt(instruction, observation.feedback, prev, reference, self._reflection, self.actions)
        images = ([prev.observation.image] if prev is not None else []) + [observation.image]
        answer = self.client.chat([user_message(text, images)])
        return Decision(action_from_answer(answer) or NO_ACTION, answer)



def _fields(instruction: str, feedback: str, prev: Turn | None) -> dict[str, str]:
    return {
        "instruction": instruction,
        "feedback": feedback,
        "previous_action": prev.decision.action if prev else "-",
        "previous_reasoning": prev.decision.reasoning if prev else "-",
        "previous_feedback": prev.observation.feedback if prev else "-",
    }


def planning_prompt(instruction: str, feedback: str, prev: Turn | None, reference: Reference | None, reflection: str,
                    actions: list[str]) -> str:  # fmt: skip
    return prompt("planning").format(
        **_fields(instruction, feedback, prev), reference=reference_text(reference), reflection=reflection, actions="\n".join(actions)
    )
