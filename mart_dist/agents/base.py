"""The agent's protocol: pi(a | current (sub-)task, observation, history, reference abstraction)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

from ..envs.base import Observation, StepInfo
from ..records import Milestone


@dataclass(frozen=True)
class Reference:
    """A retrieved trajectory as the agent sees it: its task and its abstraction."""

    traj_id: str
    instruction: str
    milestones: list[Milestone] = field(default_factory=list)


@dataclass(frozen=True)
class Decision:
    action: str
    reasoning: str = ""


@dataclass(frozen=True)
class Turn:
    observation: Observation
    decision: Decision
    info: StepInfo


class Policy(Protocol):
    name: str

    def reset(self, seed: int) -> None:
        """Start an episode; ``seed`` drives any randomness of the policy."""

    def act(
        self,
        instruction: str,
        observation: Observation,
        history: list[Turn],
        reference: Reference | None,
    ) -> Decision: ...
