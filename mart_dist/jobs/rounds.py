"""One round of the paper's interactive loop (its section 3.3): the current scorer retrieves over
the whole train memory, its top-k are rolled out, their pairs join the data, and the scorer is
trained on, warm-started from itself.

Per round r (a pipeline stage ``round<r>``, resumable like every stage; its collection and its
training are each an MLflow run)::

    collect_round<r>/references.json   per train task, the scorer's top-k not rolled out before
    collect_round<r>/                  their episodes (collect-preferences with references_file)
    retriever_round<r>/                training on the union of all collections so far, warm
                                       started from the previous round's scorer (model.warm_start)
"""

from __future__ import annotations

import json
from pathlib import Path

from pydantic import Field

from .. import schemas
from ..config import CollectConfig, TrainRetrieverConfig, _Strict
from ..records import Task, Trajectory


class RoundConfig(_Strict):
    """A round: the scorer that retrieves, its top-k, the collection and the training it feeds."""

    scorer_dir: Path
    top_k: int = Field(2, ge=1, le=64)
    collect: CollectConfig
    train: TrainRetrieverConfig


def run_round(cfg: RoundConfig) -> dict:
    from .collect import collect_preferences
    from .train import train_retriever

    refs_path = Path(cfg.collect.references_file)
    if not refs_path.exists():
        refs_path.parent.mkdir(parents=True, exist_ok=True)
        refs_path.write_text(json.dumps(top_k_references(cfg), indent=1, sort_keys=True))
    collect_preferences(cfg.collect)
    return train_retriever(cfg.train)


def top_k_references(cfg: RoundConfig) -> dict[str, list[str]]:
    """Per train task, the scorer's k best-ranked trajectories of the whole train memory that no
    earlier collection rolled out for that task."""
    from ..console import progress
    from ..retrieval.data import start_observations
    from ..retrieval.retrievers import MartRetriever, Query

    memory_dir = Path(cfg.collect.memory_dir)
    tasks = schemas.read_records("tasks", memory_dir / "tasks" / "train.parquet", Task)
    memory = schemas.read_records("memory", memory_dir / "memory" / "train.parquet", Trajectory)
    done: dict[str, set] = {}
    for d in [cfg.train.collect_dir, *cfg.train.extra_collect_dirs]:
        if (Path(d) / "episodes").exists():
            for r in schemas.read_table("episodes", Path(d) / "episodes").select(["task_id", "reference_id"]).to_pylist():
                done.setdefault(r["task_id"], set()).add(r["reference_id"])
    starts = start_observations(Path(cfg.train.collect_dir))
    mart = MartRetriever(cfg.scorer_dir)
    out = {}
    for task in progress([t for t in tasks if t.task_id in starts], desc="round: retrieval over the train memory", unit="task"):
        ranking = mart.rank(Query(task, *starts[task.task_id]), memory)
        out[task.task_id] = [i for i, _ in ranking if i not in done.get(task.task_id, set())][: cfg.top_k]
    return out
