"""Stage 2: K-reference rollouts on Ray actors -> episodes, SR table and preference pairs.

Layout of ``output_dir``::

    plan.json                   size and identity of the plan (a rerun must match it)
    episodes/part-*.parquet     episode rows, written atomically as work completes
    sr.parquet                  success rate per (task, reference); reference null = no reference
    pairs.parquet               preference pairs (ties dropped)
    sr_spread.png               histogram of per-task SR spread over references

Rerunning with the same ``output_dir`` skips every episode already on disk, so a job killed at
any point and rerun ends with exactly one row per planned episode. A dead actor is replaced and
its in-flight episodes are rescheduled; an episode that keeps killing actors ends as
``infra_error``.
"""
from __future__ import annotations

import json
import re
import time
from collections import Counter, deque
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import ray
from ray.exceptions import RayActorError, RayTaskError
from tqdm import tqdm

from .. import schemas
from ..config import CollectConfig
from ..envs.base import SimulatorUnavailable
from ..errors import JobFailed
from ..preferences import INFRA, preference_pairs, sr_spread, sr_table
from ..ray_runtime import actor_count, actor_options, init_ray
from ..records import Task, Trajectory
from ..tracking import mlflow_run
from .plan import PlannedEpisode, make_plan
from .worker import RolloutWorker, episode_row

FLUSH_SECONDS = 30.0


class PlanMismatch(ValueError):
    """The output directory holds episodes of another plan."""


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


def load_inputs(cfg: CollectConfig) -> tuple[dict, list[Task], list[Trajectory]]:
    root = Path(cfg.memory_dir)
    manifest_path = root / "manifest.json"
    if not manifest_path.exists():
        raise schemas.SchemaError(f"{manifest_path}: no such file (run build-memory first)")
    manifest = json.loads(manifest_path.read_text())
    tasks = schemas.read_records("tasks", root / "tasks" / f"{cfg.split}.parquet", Task)
    memory = schemas.read_records("memory", root / "memory" / f"{cfg.split}.parquet", Trajectory)
    if not cfg.uses_mllm():  # the explorer needs poses and feedback, not pixels; the MLLM sees milestone images
        for traj in memory:
            for s in traj.steps:
                s.image = None
    solved = {t.task_id for t in memory}
    return manifest, [t for t in tasks if t.task_id in solved], memory


class ShardWriter:
    """Buffers episode rows and writes them as atomic Parquet shards."""

    def __init__(self, directory: Path, every: int):
        self.dir, self.every = directory, every
        self.rows: list[dict] = []
        self.last = time.monotonic()
        self.dir.mkdir(parents=True, exist_ok=True)
        for stale in self.dir.glob(".*.tmp"):  # left by a job killed mid-write
            stale.unlink()

    def add(self, row: dict) -> None:
        self.rows.append(row)
        if len(self.rows) >= self.every or time.monotonic() - self.last > FLUSH_SECONDS:
            self.flush()

    def flush(self) -> None:
        if self.rows:
            schemas.write_table("episodes", self.rows, self.dir / f"part-{time.time_ns()}.parquet")
            self.rows = []
        self.last = time.monotonic()


def existing_episodes(directory: Path) -> list[dict]:
    if not directory.exists() or not any(directory.glob("*.parquet")):
        return []
    return schemas.read_table("episodes", directory).to_pylist()


@dataclass
class RunStats:
    planned: int
    skipped: int
    ran: int
    replacements: int
    env_steps: int
    seconds: float


def run_plan(cfg: CollectConfig, manifest: dict, tasks: list[Task], memory: list[Trajectory], plan: list[PlannedEpisode]):
    """Run the episodes of ``plan`` not yet in ``cfg.output_dir``; returns (all rows on disk, stats)."""
    out = Path(cfg.output_dir)
    _check_plan(out, plan, cfg)
    done_ids = {r["episode_id"] for r in existing_episodes(out / "episodes")}
    strangers = done_ids - {e.episode_id for e in plan}
    if strangers:
        raise PlanMismatch(f"{out / 'episodes'}: {len(strangers)} episodes are not in this plan (another config wrote here)")
    todo = [e for e in plan if e.episode_id not in done_ids]
    used = {e.task_id for e in plan}
    tasks = [t for t in tasks if t.task_id in used]
    ran, replacements, steps, seconds = _run(cfg, manifest, tasks, memory, todo, out, len(plan), len(done_ids))
    stats = RunStats(len(plan), len(done_ids), ran, replacements, steps, seconds)
    return existing_episodes(out / "episodes"), stats


def dry_run(cfg: CollectConfig) -> str:
    """What an MLLM collection would cost (requests, images, tokens); runs nothing."""
    manifest, tasks, memory = load_inputs(cfg)
    return estimate_plan(cfg, manifest, tasks, memory, make_plan(tasks, memory, cfg.plan)).format(cfg.mllm.model)


def estimate_plan(cfg: CollectConfig, manifest: dict, tasks: list[Task], memory: list[Trajectory], plan: list[PlannedEpisode]):
    """The :class:`~mart_dist.agents.cost.Estimate` of ``plan`` with this config's agent; sends nothing."""
    from ..agents.cost import estimate
    from ..envs import make_env

    if not cfg.uses_mllm():
        raise ValueError(f"--dry-run estimates MLLM requests; this config's policy is '{cfg.policy}' and its abstraction "
                         f"'{cfg.abstraction}' (set policy: mllm or abstraction: mllm)")  # fmt: skip
    env = make_env(manifest["env"], **manifest["env_kwargs"])  # only for its action list; never reset
    templates = env.action_templates()
    env.close()
    return estimate(plan, tasks, memory, cfg.episode.horizon_per_subtask, templates, cfg)


def _references(cfg: CollectConfig) -> dict[str, list[str]] | None:
    if cfg.references_file is None:
        return None
    path = Path(cfg.references_file)
    try:
        refs = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"{path}: references_file is not a readable JSON file ({e})") from None
    if not isinstance(refs, dict) or not all(isinstance(v, list) for v in refs.values()):
        raise ValueError(f"{path}: references_file must map task ids to lists of reference ids")
    return refs


def collect_preferences(cfg: CollectConfig) -> CollectSummary:
    manifest, tasks, memory = load_inputs(cfg)
    plan = make_plan(tasks, memory, cfg.plan, _references(cfg))
    out = Path(cfg.output_dir)
    with mlflow_run(cfg.mlflow, out.parent, cfg.model_dump(mode="json"), default_name=f"collect-{out.parent.name}") as run:
        rows, stats = run_plan(cfg, manifest, tasks, memory, plan)
        summary = _summarise(rows, stats)
        _write_tables(rows, out)
        if run is not None:
            _log_to_mlflow(summary, out)
    return summary


def _check_plan(out: Path, plan: list[PlannedEpisode], cfg: CollectConfig) -> None:
    """Episodes on disk are reused only for the same plan and the same episode-shaping settings."""
    ident = {
        "episodes": len(plan),
        "first": plan[0].episode_id if plan else None,
        "last": plan[-1].episode_id if plan else None,
        "split": cfg.split,
        "memory_dir": str(cfg.memory_dir),
        "episode": cfg.episode.model_dump(mode="json"),
        "explorer": cfg.explorer.model_dump(mode="json"),
    }
    if cfg.uses_mllm():  # explorer plans keep the identity they always had; budgets and retries may change
        shaping = cfg.mllm.model_dump(mode="json", include={"backend", "model_path", "base_url", "model", "temperature", "max_tokens",
                                                            "success_detection", "max_images", "image_detail"})  # fmt: skip
        ident["policy"] = {"name": cfg.policy, "abstraction": cfg.abstraction, "mllm": shaping}
    path = out / "plan.json"
    if path.exists():
        old = json.loads(path.read_text())
        changed = sorted(k for k in ident if old.get(k) != ident[k])
        if changed:
            raise PlanMismatch(f"{path}: output_dir holds another plan (differs in: {', '.join(changed)}); use a new output_dir")
        return
    out.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(ident, indent=2))


def _run(cfg, manifest, tasks, memory, todo, out, planned, skipped) -> tuple[int, int, int, float]:
    """Run ``todo``; returns (episodes run, actor replacements, env steps, seconds since the actors were up)."""
    if not todo:
        return 0, 0, 0, 0.0
    init_ray(cfg.ray)
    tasks_ref, memory_ref = ray.put(tasks), ray.put(memory)
    n = actor_count(cfg.ray, len(todo))

    def spawn(i: int):
        return RolloutWorker.options(**actor_options(cfg.ray)).remote(
            cfg, manifest["env"], manifest["env_kwargs"], tasks_ref, memory_ref, i
        )

    actors = {i: (spawn(i), 0) for i in range(n)}
    ray.get([a.ready.remote() for a, _ in actors.values()])
    inflight: dict = {}  # ObjectRef -> (actor index, generation, episode)
    queue: deque[PlannedEpisode] = deque(todo)
    deaths: Counter = Counter()
    writer = ShardWriter(out / "episodes", cfg.shard_episodes)
    replacements = ran = steps = successes = infra = valid = 0
    bar = tqdm(total=planned, initial=skipped, desc="rollouts", unit="ep", smoothing=0.05)
    t0 = time.monotonic()
    try:
        while queue or inflight:
            for i, (actor, gen) in actors.items():
                while queue and sum(1 for v in inflight.values() if v[0] == i) < cfg.max_in_flight_per_actor:
                    ep = queue.popleft()
                    inflight[actor.run.remote(ep, deaths[ep.episode_id])] = (i, gen, ep)
            ready, _ = ray.wait(list(inflight), num_returns=1, timeout=1.0)
            for ref in ready:
                i, gen, ep = inflight.pop(ref)
                try:
                    row = ray.get(ref)
                except RayActorError as e:
                    deaths[ep.episode_id] += 1
                    if actors[i][1] == gen:  # first news of this death: replace the actor once
                        ray.kill(actors[i][0], no_restart=True)
                        actors[i] = (spawn(i), gen + 1)
                        replacements += 1
                    if deaths[ep.episode_id] < cfg.faults.max_actor_deaths:
                        queue.appendleft(ep)
                        continue
                    row = _infra_row(ep, tasks, manifest["env"], f"actor died {deaths[ep.episode_id]} times: {type(e).__name__}", cfg.policy)  # the policy names are the config values
                except RayTaskError as e:  # a bug in the worker, not the agent's failure
                    if isinstance(e.cause, SimulatorUnavailable):
                        raise JobFailed(f"{manifest['env']}: {e.cause} (episodes so far are kept in {out})") from None
                    row = _infra_row(ep, tasks, manifest["env"], f"worker error: {e}", cfg.policy)  # the policy names are the config values
                writer.add(row)
                ran += 1
                steps += row["steps"]
                if row["status"] == INFRA:
                    infra += 1
                else:
                    valid += 1
                    successes += row["success"]
                bar.update(1)
                bar.set_postfix(
                    sr=f"{successes / max(valid, 1):.2f}", infra=infra, eps=f"{ran / (time.monotonic() - t0):.1f}/s", refresh=False
                )
    finally:
        writer.flush()  # whatever completed is kept, also on Ctrl-C
        bar.close()
        for actor, _ in actors.values():
            ray.kill(actor, no_restart=True)
    return ran, replacements, steps, time.monotonic() - t0


def _infra_row(ep: PlannedEpisode, tasks: list[Task], env: str, error: str, policy: str) -> dict:
    n_sub = next(len(t.subtasks) for t in tasks if t.task_id == ep.task_id)
    return episode_row(ep, n_sub, INFRA, None, 0, error, 0.0, "driver", env, policy=policy)


def _summarise(rows: list[dict], stats: RunStats) -> CollectSummary:
    valid = [r for r in rows if r["status"] != INFRA]
    plain = [r["success"] for r in valid if r["reference_id"] is None]
    with_ref = [r["success"] for r in valid if r["reference_id"] is not None]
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
        **mllm_totals(rows),
    )


def infra_causes(rows: list[dict]) -> dict[str, int]:
    """Infra-error episodes by the exception (or driver event) of their last attempt, most common first."""
    causes = Counter()
    for r in rows:
        if r["status"] == INFRA:
            found = re.findall(r"attempt \d+: (\w+)", r["error"] or "")
            causes[found[-1] if found else (r["error"] or "unknown").split(":")[0][:60]] += 1
    return dict(causes.most_common())


def mllm_totals(rows: list[dict]) -> dict[str, int]:
    used = [r["mllm"] for r in rows if r.get("mllm")]
    total = lambda k: int(sum(u[k] for u in used))  # noqa: E731
    return {
        "mllm_requests": total("requests"), "mllm_prompt_tokens": total("prompt_tokens"),
        "mllm_completion_tokens": total("completion_tokens"), "judge_calls": total("judge_calls"),
        "judge_false_positives": total("judge_false_positives"), "judge_false_negatives": total("judge_false_negatives"),
    }  # fmt: skip


def _write_tables(rows: list[dict], out: Path) -> None:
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
        more.append(f"MLLM requests          {s.mllm_requests:,} ({s.mllm_prompt_tokens:,} input, {s.mllm_completion_tokens:,} output tokens)")
    if s.judge_calls:
        more.append(f"judge vs verifier      {s.judge_disagreement_rate:.3f} of {s.judge_calls:,} judgements disagree "
                    f"({s.judge_false_positives:,} said done too early, {s.judge_false_negatives:,} missed a done sub-task)")  # fmt: skip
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
