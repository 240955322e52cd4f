"""The rollout plan: for each task, K references x R repeats plus R no-reference episodes.

Episode identity is a pure function of (task, reference, repeat, seed), so the same config
always yields the same plan and a rerun can tell done episodes from missing ones. Repeat r
uses the same start seed for every reference of a task (common random numbers): differences
between references are then not blurred by different start poses.
"""

from __future__ import annotations

import difflib
import hashlib
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from ..config import PlanConfig
from ..records import Task, Trajectory
from ..seeds import stable_seed


@dataclass(frozen=True)
class PlannedEpisode:
    episode_id: str
    task_id: str
    reference_id: str | None
    repeat: int
    seed: int
    reference_form: str = "abstraction"  # what the agent is handed: "abstraction" | "full" (the ablation)


def episode_id(task_id: str, reference_id: str | None, repeat: int, seed: int, reference_form: str = "abstraction") -> str:
    key = f"{task_id}\x1f{reference_id or '<none>'}\x1f{repeat}\x1f{seed}"
    if reference_form != "abstraction":  # the default form keeps the ids of earlier collections
        key += f"\x1f{reference_form}"
    return hashlib.blake2b(key.encode(), digest_size=10).hexdigest()


def choose_references(task: Task, memory: list[Trajectory], cfg: PlanConfig) -> list[str]:
    """K distinct memory trajectories for ``task``.

    uniform: K drawn uniformly from the memory. stratified: round(K * same_scene_fraction) from the
    task's own scene (as many as exist), the rest from other scenes, so that the success rates of a
    task's references differ and yield preference pairs. stratified_similar: as stratified, but half
    of the other-scene references are those whose instruction is most similar to the task's (the
    references text similarity would pick: the pairs that teach scene identity).

    retrieval (training data shaped like retrieval's candidates): the same-scene siblings, the
    own trajectory only in every other task (retrieval may or may not have it), the other scenes'
    trajectories with the identical and then the most similar instructions (the traps) for a
    quarter of K, and the rest uniform over the whole memory. coverage (the evaluation's probe):
    every same-scene trajectory (own included), up to half of K of the other scenes'
    trajectories with the identical or most similar instruction, random others up to K; it
    covers the candidates that matter under either memory protocol.
    """
    if cfg.strategy == "stage1":
        raise ValueError("strategy stage1 picks references with a stage-1 encoder: use stage1_references")
    k = min(cfg.references_per_task, len(memory))
    rng = np.random.default_rng(stable_seed(cfg.seed, "references", task.task_id))
    ids = sorted(t.traj_id for t in memory)
    if cfg.strategy == "uniform":
        return sorted(rng.choice(ids, size=k, replace=False).tolist())
    if cfg.strategy in ("retrieval", "coverage"):
        return _retrieval_shaped(task, memory, k, rng, cfg.strategy)
    same = sorted(t.traj_id for t in memory if t.scene_id == task.scene_id)
    other = sorted(t.traj_id for t in memory if t.scene_id != task.scene_id)
    n_same = min(len(same), round(k * cfg.same_scene_fraction))
    n_other = min(len(other), k - n_same)
    n_same = min(len(same), k - n_other)  # top up from the same scene when other scenes run short
    picked = rng.choice(same, size=n_same, replace=False).tolist() if n_same else []
    if cfg.strategy == "stratified_similar" and n_other:
        by_id = {t.traj_id: t for t in memory}
        ratio = lambda i: difflib.SequenceMatcher(None, by_id[i].instruction, task.instruction).ratio()  # noqa: E731
        similar = sorted(other, key=lambda i: (-ratio(i), i))[: n_other // 2]
        rest = [i for i in other if i not in similar]
        picked += similar + rng.choice(rest, size=n_other - len(similar), replace=False).tolist()
    elif n_other:
        picked += rng.choice(other, size=n_other, replace=False).tolist()
    return sorted(picked)


def _similar_first(task: Task, trajs: list[Trajectory]) -> list[str]:
    ratio = lambda t: difflib.SequenceMatcher(None, t.instruction, task.instruction).ratio()  # noqa: E731
    return [t.traj_id for t in sorted(trajs, key=lambda t: (-ratio(t), t.traj_id))]


def _retrieval_shaped(task: Task, memory: list[Trajectory], k: int, rng, strategy: str) -> list[str]:
    same = sorted((t for t in memory if t.scene_id == task.scene_id), key=lambda t: t.traj_id)
    own = [t.traj_id for t in same if t.task_id == task.task_id]
    siblings = [t.traj_id for t in same if t.task_id != task.task_id]
    keep_own = strategy == "coverage" or rng.random() < 0.5
    picked = siblings + (own if keep_own else [])
    traps = _similar_first(task, [t for t in memory if t.scene_id != task.scene_id])
    n_traps = max(1, k // 2) if strategy == "coverage" else max(1, k // 4)
    picked += traps[:n_traps]
    rest = sorted(set(t.traj_id for t in memory) - set(picked) - set(own))
    n_rest = max(0, k - len(picked))
    picked += rng.choice(rest, size=min(n_rest, len(rest)), replace=False).tolist() if n_rest and rest else []
    return sorted(picked)


def stage1_references(task: Task, memory: list[Trajectory], cfg: PlanConfig, rank) -> list[str]:
    """Strategy stage1: the candidates retrieval's first stage would hand the re-ranker.
    ``rank(task, trajectories)`` is stage 1's ranking (best first) for the task; its top
    K - random_references, plus random_references drawn from the rest. The task's own trajectory
    is a candidate for half of the tasks (the with_own and novel_task protocols)."""
    k = min(cfg.references_per_task, len(memory))
    rng = np.random.default_rng(stable_seed(cfg.seed, "references", task.task_id))
    own = {t.traj_id for t in memory if t.task_id == task.task_id}
    pool = memory if rng.random() < 0.5 else [t for t in memory if t.traj_id not in own]
    top = [i for i, _ in rank(task, pool)[: max(0, k - cfg.random_references)]]
    rest = sorted({t.traj_id for t in memory} - set(top) - own)
    n_rest = min(k - len(top), len(rest))
    return sorted(top + (rng.choice(rest, size=n_rest, replace=False).tolist() if n_rest else []))


def make_plan(
    tasks: list[Task],
    memory: list[Trajectory],
    cfg: PlanConfig,
    references: dict[str, list[str]] | None = None,
    with_no_reference: bool = False,
) -> list[PlannedEpisode]:
    """The plan; with ``references`` (task -> reference ids: a scorer's top-k in a round of the
    interactive loop, stage 1's candidates) exactly those, and no-reference episodes only when
    ``with_no_reference`` (a round's collection shares them with the main one, same ids)."""
    plan = []
    for task in tasks[: cfg.max_tasks]:
        if references is not None:
            refs: list[str | None] = [None] * with_no_reference + list(references.get(task.task_id, []))
        else:
            refs = [None, *choose_references(task, memory, cfg)]
        for repeat in range(cfg.repeats):
            seed = stable_seed(cfg.seed, "start", task.task_id, repeat)
            for ref in refs:
                plan.append(PlannedEpisode(episode_id(task.task_id, ref, repeat, seed), task.task_id, ref, repeat, seed))
    return plan


def expert_plan(task_ids: Iterable[str]) -> list[PlannedEpisode]:
    """Build-memory's plan: one expert-planner episode per task, at the task's own seed."""
    seeds = [(i, stable_seed(i, "expert")) for i in task_ids]
    return [PlannedEpisode(episode_id(i, None, 0, s, "expert"), i, None, 0, s, "expert") for i, s in seeds]
