"""The evaluation's retrieval on Ray actors.

Each :class:`RankingWorker` builds the evaluation's retrievers once (the scorer models, RAP's
encoders) and ranks every (task, repeat) query it is handed, under every memory protocol. A
task's repeats go to one actor together: their prompts share the task's rendered references.
With ``num_cpus`` per actor torch runs that many threads. On 2 cores the local scorer's small
matrix products gain only 1.4x from a second thread, and two one-thread actors ranked about 10%
more queries per second than one two-thread process (measured on the default pipeline's memory).

Rankings do not depend on which actor scored a query, nor in what order; scores agree with a
single process to float32 rounding (thread count and batch shapes change summation order).
"""

from __future__ import annotations

from dataclasses import dataclass

import ray
from ray.exceptions import RayTaskError

from ..config import EvaluateConfig
from ..console import progress
from ..errors import InputError
from ..ray_runtime import init_ray
from ..records import Task, Trajectory
from .retrievers import Query, Ranking


@dataclass(frozen=True)
class TaskQueries:
    """A task and its repeats' queries (None: that repeat has no o_1, its PA episode was an infra error)."""

    task: Task
    queries: list[Query | None]


def protocol_candidates(protocol: str, task: Task, memory: list[Trajectory]) -> list[Trajectory]:
    """``with_own``: the whole memory (the paper's); ``novel_task``: without the task's own trajectory."""
    if protocol == "novel_task":
        return [t for t in memory if t.task_id != task.task_id]
    return memory


@ray.remote
class RankingWorker:
    def __init__(self, cfg: EvaluateConfig, methods, probe_sr, probe_steps, memory: list[Trajectory]):
        import torch
        from transformers.utils import logging as hf_logging

        from .factory import build_retrievers

        torch.set_num_threads(max(1, int(cfg.retrieval.num_cpus)))
        # Ray forwards an actor's stderr to the driver seconds late, past the job's quiet logs:
        # the loading bars of its models would land under the results table
        hf_logging.disable_progress_bar()
        self.protocols, self.memory = cfg.protocols, memory
        self.retrievers = build_retrievers(cfg, methods, probe_sr, probe_steps)

    def rank(self, item: TaskQueries) -> dict[tuple[str, str, int], Ranking]:
        """(protocol, method, repeat) -> ranking of ``item``'s task."""
        out = {}
        for repeat, query in enumerate(item.queries):
            for protocol in self.protocols:
                candidates = protocol_candidates(protocol, item.task, self.memory)
                for name, retriever in self.retrievers.items():
                    out[(protocol, name, repeat)] = retriever.rank(query, candidates) if query else []
        return out


def rank_all(cfg: EvaluateConfig, methods: list[str], probe_sr, probe_steps, memory, items: list[TaskQueries]) -> dict:
    """protocol -> method -> (task, repeat) -> ranking, over Ray actors (a progress bar per query)."""
    init_ray(cfg.ray)
    memory_ref = ray.put(memory)
    n = max(1, min(cfg.retrieval.num_actors, len(items)))
    options = {"num_cpus": cfg.retrieval.num_cpus}
    actors = [RankingWorker.options(**options).remote(cfg, methods, probe_sr, probe_steps, memory_ref) for _ in range(n)]
    done: dict[int, dict] = {}
    todo, inflight = list(reversed(range(len(items)))), {}
    bar = progress(total=sum(len(i.queries) for i in items), desc="retrieval", unit="query")
    try:
        while todo or inflight:
            for a in actors:  # two tasks queued per actor: it never waits for the driver
                while todo and sum(1 for v in inflight.values() if v[0] is a) < 2:
                    i = todo.pop()
                    inflight[a.rank.remote(items[i])] = (a, i)
            ready, _ = ray.wait(list(inflight), num_returns=1)
            _, i = inflight.pop(ready[0])
            try:
                done[i] = ray.get(ready[0])
            except RayTaskError as e:
                if isinstance(e.cause, InputError):  # a config problem (e.g. RAP without images): exit 2, no traceback
                    raise e.cause from None
                raise
            bar.update(len(items[i].queries))
    finally:
        bar.close()
        for a in actors:
            ray.kill(a, no_restart=True)
    rankings: dict = {p: {m: {} for m in methods} for p in cfg.protocols}
    for i, item in enumerate(items):  # in task order, whichever actor finished first
        for (protocol, name, repeat), ranking in done[i].items():
            rankings[protocol][name][(item.task.task_id, repeat)] = ranking
    return rankings
