"""Plain records that flow between stages; their on-disk form is defined in :mod:`mart_dist.schemas`."""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields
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


def to_row(record: Any) -> dict[str, Any]:
    row = asdict(record)
    if isinstance(record, Trajectory):
        row["n_steps"] = record.n_steps
    return row


def from_row(cls: type, row: dict[str, Any]) -> Any:
    names = {f.name for f in fields(cls)}
    kwargs = {k: v for k, v in row.items() if k in names}
    if cls is Trajectory:
        kwargs["steps"] = [Step(**s) for s in row["steps"]]
        kwargs["abstraction"] = [Milestone(**m) for m in row["abstraction"]]
    return cls(**kwargs)
