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

import time
from collections import Counter
from dataclasses import dataclass

import ray
from ray.exceptions import RayActorError, RayTaskError

from ..config import EvaluateConfig
from ..console import progress
from ..errors import InputError, JobFailed
from ..profiling import add
from ..ray_runtime import ActorSlots, init_ray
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
    def __init__(self, cfg: EvaluateConfig, methods, probe_sr, probe_steps, memory: list[Trajectory], calibration=None):
        t0 = time.perf_counter()  # the imports below are part of an actor's start-up
        import torch
        from transformers.utils import logging as hf_logging

        from .factory import build_retrievers

        torch.set_num_threads(max(1, int(cfg.retrieval.num_cpus)))
        # Ray forwards an actor's stderr to the driver seconds late, past the job's quiet logs:
        # the loading bars of its models would land under the results table
        hf_logging.disable_progress_bar()
        self.protocols, self.memory, self.keep = cfg.protocols, memory, cfg.keep_ranks
        self.retrievers = build_retrievers(cfg, methods, probe_sr, probe_steps, calibration)
        self.seconds = {"actor start-up": time.perf_counter() - t0}  # handed over with the first task ranked

    def ready(self) -> bool:
        return True

    def rank(self, item: TaskQueries) -> tuple[dict[tuple[str, str, int], Ranking], dict[str, float]]:
        """(protocol, method, repeat) -> ranking of ``item``'s task, and the seconds each retriever
        took (a retriever that reuses another's memoised scores is charged only its own work)."""
        out, seconds = {}, self.seconds
        self.seconds = {}
        for repeat, query in enumerate(item.queries):
            for protocol in self.protocols:
                candidates = protocol_candidates(protocol, item.task, self.memory)
                for name, retriever in self.retrievers.items():
                    t0 = time.perf_counter()
                    out[(protocol, name, repeat)] = retriever.rank(query, candidates)[: self.keep] if query else []
                    seconds[name] = seconds.get(name, 0.0) + time.perf_counter() - t0
        return out, seconds


def rank_all(
    cfg: EvaluateConfig, methods: list[str], probe_sr, probe_steps, memory, items: list[TaskQueries], calibration=None
) -> dict:
    """protocol -> method -> (task, repeat) -> ranking, over Ray actors (a progress bar per query);
    ``calibration``: MART+Abstain's threshold, calibrated once by the caller.

    A task whose actor died (its process or its node lost) goes back to the queue; the actor's
    replacement is asked for, not waited on (:class:`~mart_dist.ray_runtime.ActorSlots`).

    Each retriever's seconds, summed over the actors (which run side by side), are added to the
    open profiling phase as ``actors: <retriever>``."""
    init_ray(cfg.ray)
    memory_ref = ray.put(memory)
    options = {"num_cpus": cfg.retrieval.num_cpus}

    def spawn(_: int):
        return RankingWorker.options(**options).remote(cfg, methods, probe_sr, probe_steps, memory_ref, calibration)

    n = max(1, min(cfg.retrieval.num_actors, len(items)))
    slots = ActorSlots(spawn, n, cfg.faults.max_actor_deaths, cfg.faults.no_capacity_timeout_s)
    done: dict[int, dict] = {}
    deaths: Counter = Counter()
    todo, inflight = list(reversed(range(len(items)))), {}  # ObjectRef -> (slot, generation, item)
    bar = progress(total=sum(len(i.queries) for i in items), desc="retrieval", unit="query")
    try:
        while todo or inflight:
            live = slots.live()
            if todo and not live and not inflight:
                slots.check_capacity(f"{len(todo)} of {len(items)} tasks were not ranked; nothing was written")
            for s in live:  # two tasks queued per actor: it never waits for the driver
                actor, gen = slots.actors[s]
                while todo and sum(1 for v in inflight.values() if v[0] == s) < 2:
                    i = todo.pop()
                    inflight[actor.rank.remote(items[i])] = (s, gen, i)
            ready, _ = ray.wait(list(inflight) + slots.starting(), num_returns=1, timeout=1.0)
            for ref in ready:
                if ref not in inflight:
                    slots.started(ref)
                    continue
                s, gen, i = inflight.pop(ref)
                try:
                    done[i], seconds = ray.get(ref)
                except RayActorError as e:
                    slots.died(s, gen)
                    deaths[i] += 1
                    if deaths[i] >= cfg.faults.max_actor_deaths:  # e.g. out of memory on this task, every time
                        raise JobFailed(f"ranking task {items[i].task.task_id} lost its actor {deaths[i]} times: {e}") from None
                    todo.append(i)
                    continue
                except RayTaskError as e:
                    if isinstance(e.cause, InputError):  # a config problem (e.g. RAP without images): exit 2, no traceback
                        raise e.cause from None
                    raise
                for name, sec in seconds.items():
                    add(f"actors: {name}", sec)
                bar.update(len(items[i].queries))
    finally:
        bar.close()
        slots.kill_all()
    rankings: dict = {p: {m: {} for m in methods} for p in cfg.protocols}
    for i, item in enumerate(items):  # in task order, whichever actor finished first
        for (protocol, name, repeat), ranking in done[i].items():
            rankings[protocol][name][(item.task.task_id, repeat)] = ranking
    return rankings
