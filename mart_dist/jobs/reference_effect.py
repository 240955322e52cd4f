"""Does the reference matter? The explorer's SR and steps with no reference, the best same-scene
reference and the most similar-sounding reference from another scene (paper Fig. 2's point).

(b) "best same-scene": among trajectories of the task's own scene whose abstraction for this
task shows a target, the one that sees it earliest (chosen a priori, not by measured SR).
(c) "similar text, other scene": the other-scene trajectory whose instruction is most similar
(difflib ratio; ties by traj_id). The figures are the paper's metrics (:mod:`mart_dist.metrics`):
means over tasks of per-task means, AS counting failed episodes at the step limit.
"""

from __future__ import annotations

import difflib
import json
from dataclasses import dataclass
from pathlib import Path

from ..abstraction import MilestoneAbstractor
from ..config import AgentSettings, ReferenceEffectConfig
from ..metrics import bootstrap_mean, per_task, summarise
from ..records import EpisodeRecord, Task, Trajectory
from ..rollout.plan import PlannedEpisode, episode_id
from ..rollout.pool import RolloutPool
from ..rollout.spec import RolloutSpec
from ..seeds import stable_seed

CONDITIONS = ("no reference", "same scene (best)", "similar text, other scene")


def same_scene_reference(
    task: Task, memory: list[Trajectory], abstractor: MilestoneAbstractor | None = None
) -> Trajectory | None:
    abstractor = abstractor or MilestoneAbstractor()
    best, best_step = None, None
    for traj in memory:
        if traj.scene_id != task.scene_id:
            continue
        seen = [m.step_index for m in abstractor(traj, task) if "target_seen" in m.kind]
        if seen and (best_step is None or (min(seen), traj.traj_id) < best_step):
            best, best_step = traj, (min(seen), traj.traj_id)
    return best


def similar_text_reference(task: Task, memory: list[Trajectory]) -> Trajectory | None:
    others = [t for t in memory if t.scene_id != task.scene_id]
    if not others:
        return None
    ratio = lambda t: difflib.SequenceMatcher(None, t.instruction, task.instruction).ratio()  # noqa: E731
    return max(others, key=lambda t: (ratio(t), t.traj_id))


@dataclass
class ConditionResult:
    condition: str
    episodes: int
    sr: float
    avg_steps: float
    sr_sub: float
    per_task_sr: dict[str, float]


def contrast(a: ConditionResult, b: ConditionResult, resamples: int = 2000, seed: int = 0) -> tuple[float, float, float]:
    """SR(a) - SR(b) over the tasks both ran, with a 95% task-level paired bootstrap interval."""
    tasks = sorted(a.per_task_sr.keys() & b.per_task_sr.keys())
    return bootstrap_mean([a.per_task_sr[t] - b.per_task_sr[t] for t in tasks], resamples, seed)


def output_dir(cfg: ReferenceEffectConfig) -> Path:
    return cfg.output_dir or Path(cfg.memory_dir) / "reference_effect" / cfg.split


def run_reference_effect(cfg: ReferenceEffectConfig) -> list[ConditionResult]:
    """Runs on the rollout service (same fault handling; episodes kept on disk)."""
    spec = RolloutSpec(
        memory_dir=cfg.memory_dir, split=cfg.split, agent=AgentSettings(explorer=cfg.explorer), episode=cfg.episode, ray=cfg.ray
    )
    pool = RolloutPool(spec)
    plan, condition_of = [], {}
    for task in pool.tasks[: cfg.max_tasks]:
        refs = (None, same_scene_reference(task, pool.memory), similar_text_reference(task, pool.memory))
        for condition, traj in zip(CONDITIONS, refs):
            if condition != CONDITIONS[0] and traj is None:
                continue
            for r in range(cfg.repeats):
                seed = stable_seed(cfg.seed, task.task_id, r)
                ep = PlannedEpisode(
                    episode_id(task.task_id, traj and traj.traj_id, r, seed), task.task_id, traj and traj.traj_id, r, seed
                )
                plan.append(ep)
                condition_of[ep.episode_id] = condition
    rows, _ = pool.run(plan, output_dir(cfg))
    outcomes: dict[str, list[EpisodeRecord]] = {c: [] for c in CONDITIONS}
    for row in rows:
        outcomes[condition_of[row.episode_id]].append(row)
    horizon = cfg.episode.horizon_per_subtask
    return [_summarise(c, outcomes[c], horizon) for c in CONDITIONS if any(r.valid for r in outcomes[c])]


def _summarise(condition: str, rows: list[EpisodeRecord], horizon: int) -> ConditionResult:
    s = summarise(rows, horizon)  # infra errors excluded, never task failures
    tasks = per_task(rows, horizon)
    return ConditionResult(condition, int(s["n_episodes"]), s["sr"], s["as"], s["sr_sub"], {t: m["sr"] for t, m in tasks.items()})


def save_results(results: list[ConditionResult], out_dir: Path) -> Path:
    """``reference_effect.json`` and a bar chart ``reference_effect.png`` (SR and AS per condition)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "reference_effect.json").write_text(json.dumps([r.__dict__ for r in results], indent=2))
    # the table as printed, contrasts included
    (out_dir / "reference_effect.txt").write_text(format_results(results) + "\n")
    fig, (ax_sr, ax_as) = plt.subplots(1, 2, figsize=(9, 3.2))
    names = [r.condition.replace(", ", ",\n") for r in results]
    ax_sr.bar(names, [r.sr for r in results], color=["grey", "tab:green", "tab:red"][: len(results)])
    ax_sr.set_ylabel("SR")
    ax_sr.set_ylim(0, 1)
    ax_as.bar(names, [r.avg_steps for r in results], color=["grey", "tab:green", "tab:red"][: len(results)])
    ax_as.set_ylabel("AS (failures at the limit)")
    for ax in (ax_sr, ax_as):
        ax.tick_params(axis="x", labelsize=8)
    fig.suptitle("Reference-following explorer: does the reference matter?")
    fig.tight_layout()
    path = out_dir / "reference_effect.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def format_results(results: list[ConditionResult]) -> str:
    head = f"{'reference':<28} {'episodes':>9} {'SR':>7} {'SR-Sub':>7} {'AS':>7}"
    rows = [f"{r.condition:<28} {r.episodes:>9} {r.sr:>7.3f} {r.sr_sub:>7.3f} {r.avg_steps:>7.1f}" for r in results]
    lines = [head, *rows]
    by_name = {r.condition: r for r in results}
    none, same, other = (by_name.get(c) for c in CONDITIONS)
    for label, a, b in (("same scene - none", same, none), ("none - other scene", none, other)):
        if a and b:
            d, lo, hi = contrast(a, b)
            lines.append(f"SR {label}: {d:+.3f} (95% task bootstrap {lo:+.3f} .. {hi:+.3f})")
    return "\n".join(lines)
