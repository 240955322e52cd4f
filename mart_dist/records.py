"""Plain records that flow between stages; their on-disk form is defined in :mod:`mart_dist.schemas`."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields
from enum import Enum
from functools import lru_cache
from typing import Any


@dataclass(frozen=True)
class Task:
    """One benchmark task. ``spec`` is the backend's own JSON (scene and verifier description)."""

    task_id: str
    split: str
    env: str
    scene_id: str
    instruction: str
    subtasks: list[str]
    family: str
    targets: list[str]
    spec: str

    @property
    def spec_dict(self) -> dict[str, Any]:
        return json.loads(self.spec)


@dataclass
class Step:
    """Observation ``index`` of a trajectory and the action taken from it ('' after the last one)."""

    index: int
    feedback: str
    action: str
    metadata: str
    image: bytes | None = None

    @property
    def meta(self) -> dict[str, Any]:
        return parse_metadata(self.metadata)


@lru_cache(maxsize=16384)  # bounded: a parsed step (with its map cells) can be tens of KB
def parse_metadata(text: str) -> dict[str, Any]:
    """Step metadata is parsed once per distinct string (abstractions read it per query); treat
    the result as read-only."""
    return json.loads(text)


@dataclass
class Milestone:
    """A kept step of an abstraction: what happened, where (image/step index) and how to go on."""

    description: str
    step_index: int
    feedback: str
    actions: str
    kind: str
    metadata: str = "{}"

    @property
    def meta(self) -> dict[str, Any]:
        return json.loads(self.metadata)


@dataclass
class Trajectory:
    traj_id: str
    task_id: str
    split: str
    scene_id: str
    instruction: str
    source: str
    steps: list[Step]
    abstraction: list[Milestone] = field(default_factory=list)

    @property
    def n_steps(self) -> int:
        """Number of actions taken (observations minus one)."""
        return max(len(self.steps) - 1, 0)

    @property
    def actions(self) -> list[str]:
        return [s.action for s in self.steps[:-1]]


class EpisodeStatus(str, Enum):
    SUCCESS = "success"
    FAILURE = "failure"
    INFRA_ERROR = "infra_error"  # no outcome: never a task failure, excluded from every rate


@dataclass
class MllmUsage:
    """An episode's share of its actor's MLLM requests and tokens (all attempts), and the success
    judge's calls and disagreements with the verifier (said done / not done against it)."""

    requests: int = 0
    retries: int = 0
    prompt_tokens: int = 0
    completion_tokens: int = 0
    judge_calls: int = 0
    judge_false_positives: int = 0
    judge_false_negatives: int = 0


@dataclass
class EpisodeRecord:
    """One rollout episode; the ``episodes`` Parquet table has exactly these columns, in order."""

    episode_id: str
    task_id: str
    subtask_index: int | None  # None: the whole task, sub-tasks in order
    reference_id: str | None  # None: no reference (the plain agent)
    repeat: int
    seed: int
    status: EpisodeStatus
    success: bool
    subtask_successes: list[bool]
    steps: int
    subtask_steps: list[int] | None  # steps spent on each sub-task reached
    actions: list[str]
    feedback: list[str]
    start_image: bytes | None  # PNG of the first observation (the retriever's o_1)
    images: list[bytes] | None  # PNG per observation, behind a flag
    policy: str
    env: str
    attempts: int
    error: str | None
    wall_time_s: float
    worker_id: str
    mllm: MllmUsage | None = None  # None for a policy that asks no model

    @property
    def valid(self) -> bool:
        """Has an outcome (not an infrastructure error)."""
        return self.status is not EpisodeStatus.INFRA_ERROR

    @property
    def n_subtasks(self) -> int:
        return len(self.subtask_successes)

    def steps_or_limit(self, horizon: int) -> int:
        """AS's rule: the steps taken if the task succeeded, else the limit n * H (paper 4.1)."""
        return self.steps if self.success else horizon * self.n_subtasks

    @classmethod
    def no_outcome(
        cls,
        planned: Any,
        n_subtasks: int,
        error: str,
        attempts: int,
        policy: str,
        env: str,
        worker_id: str,
        wall_time_s: float = 0.0,
        mllm: MllmUsage | None = None,
    ) -> EpisodeRecord:
        """An ``infra_error`` episode of ``planned`` (a planned episode: its id, task, reference,
        repeat and seed): no steps, no success, the errors of its attempts."""
        p = planned
        return cls(
            p.episode_id,
            p.task_id,
            None,
            p.reference_id,
            p.repeat,
            p.seed,
            EpisodeStatus.INFRA_ERROR,
            False,
            [False] * n_subtasks,
            0,
            [],
            [],
            [],
            None,
            None,
            policy,
            env,
            attempts,
            error,
            wall_time_s,
            worker_id,
            mllm,
        )


def to_row(record: Any) -> dict[str, Any]:
    row = asdict(record)
    if isinstance(record, Trajectory):
        row["n_steps"] = record.n_steps
    if isinstance(record, EpisodeRecord):
        row["status"] = record.status.value
    return row


def from_row(cls: type, row: dict[str, Any]) -> Any:
    names = {f.name for f in fields(cls)}
    kwargs = {k: v for k, v in row.items() if k in names}
    if cls is Trajectory:
        kwargs["steps"] = [Step(**s) for s in row["steps"]]
        kwargs["abstraction"] = [Milestone(**m) for m in row["abstraction"]]
    if cls is EpisodeRecord:
        kwargs["status"] = EpisodeStatus(row["status"])
        kwargs["mllm"] = MllmUsage(**row["mllm"]) if row.get("mllm") else None
    return cls(**kwargs)
