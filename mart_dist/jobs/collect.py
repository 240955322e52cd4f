"""Stage 2: K-reference rollouts on Ray actors -> episodes, SR table and preference pairs.

Layout of ``output_dir``::

    plan.json                   size and identity of the plan (a rerun must match it)
    episodes/part-*.parquet     episode rows, written atomically as work completes
    sr.parquet                  success rate per (task, reference); reference null = no reference
    pairs.parquet               preference pairs (ties dropped)
    sr_spread.png               histogram of per-task SR spread over references

Episodes run on the rollout service (:mod:`mart_dist.rollout.pool`): resumable, with dead-actor
replacement and infrastructure errors kept apart from task failures.
"""

from __future__ import annotations

import json
import re
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .. import schemas
from ..config import CollectConfig
from ..errors import InputError
from ..preferences import preference_pairs, sr_spread, sr_table
from ..profiling import phase
from ..records import EpisodeRecord
from ..rollout.plan import make_plan
from ..rollout.pool import RolloutPool, RunStats, usage_totals
from ..rollout.spec import RolloutSpec
from ..tracking import mlflow_run


@dataclass
class CollectSummary:
    planned: int
    skipped: int  # already on disk when the job started
    ran: int
    episodes: int  # rows on disk at the end
    sr_no_reference: float
    sr_with_reference: float
    infra_error_rate: float
    pairs: int
    tasks: int
    tasks_with_spread: float  # fraction of tasks whose references' SR differ
    episodes_per_s: float
    env_steps_per_s: float
    actor_replacements: int
    extra: dict = field(default_factory=dict)
    # MLLM totals over the episodes on disk (zero for the explorer): spend, and the success judge
    # against the verifier, per judge call.
    mllm_requests: int = 0
    mllm_prompt_tokens: int = 0
    mllm_completion_tokens: int = 0
    judge_calls: int = 0
    judge_false_positives: int = 0
    judge_false_negatives: int = 0

    @property
    def judge_disagreement_rate(self) -> float:
        return (self.judge_false_positives + self.judge_false_negatives) / self.judge_calls if self.judge_calls else float("nan")


def rollout_spec(cfg: CollectConfig) -> RolloutSpec:
    return RolloutSpec.of_job(cfg, store_images=cfg.store_images, **cfg.pool_settings())


def dry_run(cfg: CollectConfig) -> str:
    """What an MLLM collection would cost (requests, images, tokens); runs nothing."""
    pool = RolloutPool(rollout_spec(cfg))
    return pool.estimate(plan_of(cfg, pool)).format(cfg.mllm)


def plan_of(cfg: CollectConfig, pool: RolloutPool):
    if cfg.references_file is not None:
        return make_plan(pool.tasks, pool.memory, cfg.plan, _references(cfg))
    if cfg.plan.strategy == "stage1":
        return make_plan(pool.tasks, pool.memory, cfg.plan, stage1_candidates(cfg, pool), with_no_reference=True)
    return make_plan(pool.tasks, pool.memory, cfg.plan)


def stage1_candidates(cfg: CollectConfig, pool: RolloutPool) -> dict[str, list[str]]:
    """Stage 1's candidates per task, through the memory index when one is given. The query image
    is the start panorama of the task's own expert trajectory (the start room, as o_1 shows it):
    the plan is made before any rollout."""
    from ..images import decode_png
    from ..records import Trajectory
    from ..retrieval.retrievers import Query
    from ..retrieval.stage1.encoder import SceneEncoderRetriever, load_stage1
    from ..retrieval.stage1.index import load_for
    from ..rollout.plan import stage1_references

    # the pool's memory has no images (the explorer reads none): stage 1 reads them from the table
    memory = schemas.read_records("memory", Path(cfg.memory_dir) / "memory" / f"{cfg.split}.parquet", Trajectory)
    index = load_for(cfg.memory_index, [t.traj_id for t in memory]) if cfg.memory_index else None
    stage1 = SceneEncoderRetriever(load_stage1(cfg.scene_encoder), index, cfg.stage1_candidates)
    own = {t.task_id: t for t in memory}
    rank = lambda task, trajs: stage1.rank(Query(task, "", decode_png(own[task.task_id].steps[0].image)), trajs)  # noqa: E731
    return {t.task_id: stage1_references(t, memory, cfg.plan, rank) for t in pool.tasks if t.task_id in own}


def _references(cfg: CollectConfig) -> dict[str, list[str]] | None:
    if cfg.references_file is None:
        return None
    path = Path(cfg.references_file)
    try:
        refs = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise InputError(f"{path}: references_file is not a readable JSON file ({e})") from None
    if not isinstance(refs, dict) or not all(isinstance(v, list) for v in refs.values()):
        raise InputError(f"{path}: references_file must map task ids to lists of reference ids")
    return refs


def collect_preferences(cfg: CollectConfig) -> CollectSummary:
    pool = RolloutPool(rollout_spec(cfg))
    with phase("plan"):  # stage 1's candidates for strategy stage1
        plan = plan_of(cfg, pool)
    out = Path(cfg.output_dir)
    with mlflow_run(cfg.mlflow, out.parent, cfg.model_dump(mode="json"), default_name=f"collect-{out.parent.name}") as run:
        records, stats = pool.run(plan, out)
        summary = _summarise(records, stats)
        _write_tables(records, out)
        if run is not None:
            _log_to_mlflow(summary, out)
    return summary


def _summarise(rows: list[EpisodeRecord], stats: RunStats) -> CollectSummary:
    valid = [r for r in rows if r.valid]
    plain = [r.success for r in valid if r.reference_id is None]
    with_ref = [r.success for r in valid if r.reference_id is not None]
    srs = sr_table(rows)
    spread = sr_spread(srs)
    return CollectSummary(
        planned=stats.planned,
        skipped=stats.skipped,
        ran=stats.ran,
        episodes=len(rows),
        sr_no_reference=float(np.mean(plain)) if plain else float("nan"),
        sr_with_reference=float(np.mean(with_ref)) if with_ref else float("nan"),
        infra_error_rate=(len(rows) - len(valid)) / len(rows) if rows else 0.0,
        pairs=len(preference_pairs(srs)),
        tasks=len(spread),
        tasks_with_spread=float(np.mean([v > 0 for v in spread.values()])) if spread else 0.0,
        episodes_per_s=stats.ran / stats.seconds if stats.seconds else 0.0,
        env_steps_per_s=stats.env_steps / stats.seconds if stats.seconds else 0.0,
        actor_replacements=stats.replacements,
        extra={"infra_causes": infra_causes(rows)},
        **usage_totals(rows),
    )


def infra_causes(rows: list[EpisodeRecord]) -> dict[str, int]:
    """Infra-error episodes by the exception (or driver event) of their last attempt, most common first."""
    causes = Counter()
    for r in rows:
        if not r.valid:
            found = re.findall(r"attempt \d+: (\w+)", r.error or "")
            causes[found[-1] if found else (r.error or "unknown").split(":")[0][:60]] += 1
    return dict(causes.most_common())


def _write_tables(rows: list[EpisodeRecord], out: Path) -> None:
    srs = sr_table(rows)
    schemas.write_table("sr", srs, out / "sr.parquet")
    schemas.write_table("pairs", preference_pairs(srs), out / "pairs.parquet")
    _plot_spread(sr_spread(srs), out / "sr_spread.png")


def _plot_spread(spread: dict[str, float], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.hist(list(spread.values()), bins=np.linspace(0, 1, 11), color="tab:blue", edgecolor="white")
    ax.set_xlabel("max - min SR over a task's references")
    ax.set_ylabel("tasks")
    ax.set_title("Does the reference change the success rate?")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _log_to_mlflow(summary: CollectSummary, out: Path) -> None:
    import mlflow

    values = {**summary.__dict__, "judge_disagreement_rate": summary.judge_disagreement_rate}
    metrics = {k: v for k, v in values.items() if isinstance(v, (int, float)) and np.isfinite(v)}
    metrics.update({f"infra_errors.{cause}": n for cause, n in summary.extra.get("infra_causes", {}).items()})
    mlflow.log_metrics({k: float(v) for k, v in metrics.items()})
    for name in ("sr.parquet", "pairs.parquet", "sr_spread.png", "plan.json"):
        mlflow.log_artifact(str(out / name))


def format_summary(s: CollectSummary) -> str:
    more = []
    if s.extra.get("infra_causes"):
        more.append("infra error causes     " + ", ".join(f"{k} x{v}" for k, v in s.extra["infra_causes"].items()))
    if s.mllm_requests:
        more.append(
            f"MLLM requests          {s.mllm_requests:,} ({s.mllm_prompt_tokens:,} input, "
            f"{s.mllm_completion_tokens:,} output tokens)"
        )
    if s.judge_calls:
        more.append(
            f"judge vs verifier      {s.judge_disagreement_rate:.3f} of {s.judge_calls:,} judgements disagree "
            f"({s.judge_false_positives:,} said done too early, {s.judge_false_negatives:,} missed a done sub-task)"
        )
    return "\n".join(
        [
            f"episodes on disk       {s.episodes} / {s.planned} planned ({s.skipped} skipped as done, {s.ran} run now)",
            f"SR without reference   {s.sr_no_reference:.3f}",
            f"SR with reference      {s.sr_with_reference:.3f}",
            f"infra error rate       {s.infra_error_rate:.4f}",
            f"preference pairs       {s.pairs} over {s.tasks} tasks",
            f"tasks with SR spread   {s.tasks_with_spread:.3f} (references' SR differ)",
            f"throughput             {s.episodes_per_s:.1f} episodes/s, {s.env_steps_per_s:.0f} env steps/s",
            f"actor replacements     {s.actor_replacements}",
            *more,
        ]
    )
