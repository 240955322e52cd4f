"""The agent's protocol: pi(a | current (sub-)task, observation, history, reference abstraction)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

from ..envs.base import Observation, StepInfo
from ..records import Milestone, Trajectory


@dataclass(frozen=True)
class Reference:
    """A retrieved trajectory as the agent sees it: its task, its abstraction and the PNG of each
    milestone's observation (``None`` where the memory stored no image)."""

    traj_id: str
    instruction: str
    milestones: list[Milestone] = field(default_factory=list)
    images: tuple[bytes | None, ...] = ()

    @classmethod
    def of(cls, trajectory: Trajectory, milestones: list[Milestone], max_images: int | None = None) -> Reference:
        """The reference with its milestones' images; beyond ``max_images``, an evenly spaced
        subset keeps theirs (first and last included) and the others go without."""
        steps = trajectory.steps
        images = [steps[m.step_index].image if 0 <= m.step_index < len(steps) else None for m in milestones]
        keep = set(evenly([i for i, png in enumerate(images) if png], max_images))
        return cls(
            trajectory.traj_id,
            trajectory.instruction,
            milestones,
            tuple(png if i in keep else None for i, png in enumerate(images)),
        )


def evenly(items: list, k: int | None) -> list:
    """At most ``k`` of ``items``, evenly spaced, first and last kept; all of them when k is None."""
    if k is None or len(items) <= k:
        return list(items)
    if k <= 1:
        return list(items[:k])
    return [items[round(j * (len(items) - 1) / (k - 1))] for j in range(k)]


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


class SuccessDetector(Protocol):
    """The agent's own judgement that ``instruction`` is done (paper appendix: success detection).

    It steers only the agent's control flow (when to move on to the next sub-task); recorded
    success always comes from the environment's verifier.
    """

    def __call__(self, instruction: str, observation: Observation) -> bool: ...
