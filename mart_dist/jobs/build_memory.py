"""Stage 1: the benchmark's task tables and the planner-driven expert memory, per split.

Layout of ``output_dir``::

    tasks/{train,test}.parquet     the tasks table
    memory/{train,test}.parquet    the memory table (one expert trajectory per solved task)
    manifest.json                  the benchmark config and the summary figures
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import ray
from ray.util import ActorPool

from .. import schemas
from ..abstraction import MilestoneAbstractor, compression
from ..config import BenchmarkConfig, BuildMemoryConfig
from ..console import progress
from ..envs import make_env
from ..envs.babyai.benchmark import generate_benchmark, instruction_overlap
from ..envs.capabilities import expert_planner
from ..errors import PlannerGaveUp, SimulatorError, SimulatorUnavailable
from ..images import encode_png
from ..ray_runtime import actor_count, actor_options, init_ray
from ..records import Step, Task, Trajectory
from ..rollout.guarded_env import SimulatorTimeout, time_limited
from ..seeds import stable_seed

SPLITS = ("train", "test")


def env_kwargs(bench: BenchmarkConfig) -> dict:
    return {"tile_size": bench.tile_size, "first_observation": bench.first_observation, "view_size": bench.view_size}


class ExpertRunner:
    """Holds one simulator and rolls the expert planner out on the tasks it is given."""

    def __init__(self, env_name: str, kwargs: dict, max_steps: int, store_images: bool, timeout_s: float = 60.0):
        self.env_name, self.env_kwargs = env_name, kwargs
        self.env = make_env(env_name, **kwargs)
        self.rollout, self.source = expert_planner(env_name)
        self.max_steps, self.store_images, self.timeout_s = max_steps, store_images, timeout_s
        self.abstractor = MilestoneAbstractor()

    def collect(self, task: Task) -> tuple[str, Trajectory | None, str | None]:
        seed = stable_seed(task.task_id, "expert")
        try:
            observations, actions, success = time_limited(self.timeout_s, self.rollout, self.env, task, seed, self.max_steps)
        except SimulatorTimeout as e:  # the planner looping: its simulator state is unknown, so a fresh one
            self.env.close()
            self.env = make_env(self.env_name, **self.env_kwargs)
            return task.task_id, None, f"planner ran past planner.timeout_s: {e}"
        except (PlannerGaveUp, SimulatorError) as e:  # reported per task, counted as dropped; anything else is a bug
            return task.task_id, None, f"{type(e).__name__}: {e}"
        if not success:
            return task.task_id, None, f"planner did not finish within {self.max_steps} steps"
        steps = [
            Step(
                index=i,
                feedback=obs.feedback,
                action=actions[i] if i < len(actions) else "",
                metadata=obs.metadata_json(),
                image=encode_png(obs.image) if self.store_images else None,
            )
            for i, obs in enumerate(observations)
        ]
        traj = Trajectory(
            traj_id=f"{task.task_id}-{self.source}",
            task_id=task.task_id,
            split=task.split,
            scene_id=task.scene_id,
            instruction=task.instruction,
            source=self.source,
            steps=steps,
        )
        traj.abstraction = self.abstractor(traj, task)
        return task.task_id, traj, None


PlannerWorker = ray.remote(ExpertRunner)  # the same, as a Ray actor


@dataclass
class SplitSummary:
    split: str
    tasks: int
    solved: int
    dropped: int
    mean_steps: float
    mean_milestones: float
    instruction_overlap: float

    @property
    def planner_success(self) -> float:
        return self.solved / self.tasks if self.tasks else 0.0


def backend(cfg: BuildMemoryConfig) -> tuple[str, dict, dict[str, list[Task]]]:
    """(env name, env kwargs, tasks per split) of the configured backend."""
    if cfg.env == "ai2thor":
        from ..envs.ai2thor.tasks import load_tasks

        tasks = load_tasks(cfg.ai2thor.tasks_file)
        return "ai2thor", cfg.ai2thor.env_kwargs(), {s: [t for t in tasks if t.split == s] for s in SPLITS}
    return "babyai", env_kwargs(cfg.benchmark), generate_benchmark(cfg.benchmark)


def build_memory(cfg: BuildMemoryConfig) -> list[SplitSummary]:
    out = Path(cfg.output_dir)
    env_name, kwargs, benchmark = backend(cfg)
    init_ray(cfg.ray)
    summaries = []
    for split in SPLITS:
        tasks = benchmark[split]
        schemas.write_records("tasks", tasks, out / "tasks" / f"{split}.parquet")
        trajectories, errors = _collect(cfg, env_name, kwargs, tasks, split)
        schemas.write_records("memory", trajectories, out / "memory" / f"{split}.parquet")
        by_id = {t.task_id: t for t in tasks}
        steps, milestones = compression(trajectories, MilestoneAbstractor(), by_id)
        summaries.append(
            SplitSummary(split, len(tasks), len(trajectories), len(errors), steps, milestones, instruction_overlap(tasks))
        )
        for task_id, err in sorted(errors.items())[:10]:
            print(f"dropped {task_id}: {err}")
    manifest = {
        "benchmark": cfg.benchmark.model_dump(mode="json") if env_name == "babyai" else None,
        "env": env_name,
        "env_kwargs": kwargs,
        "summary": [dict(s.__dict__, planner_success=s.planner_success) for s in summaries],
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2))
    return summaries


def _collect(
    cfg: BuildMemoryConfig, env_name: str, kwargs: dict, tasks: list[Task], split: str
) -> tuple[list[Trajectory], dict[str, str]]:
    if not tasks:
        return [], {}
    n = actor_count(cfg.ray, len(tasks))
    workers = [
        PlannerWorker.options(**actor_options(cfg.ray)).remote(
            env_name, kwargs, cfg.planner.max_steps, cfg.store_images, cfg.planner.timeout_s
        )
        for _ in range(n)
    ]
    pool = ActorPool(workers)
    results: dict[str, Trajectory] = {}
    errors: dict[str, str] = {}
    bar = progress(total=len(tasks), desc=f"expert memory ({split})", unit="task")
    try:
        for task_id, traj, err in pool.map_unordered(lambda w, t: w.collect.remote(t), tasks):
            if traj is None:
                errors[task_id] = err
            else:
                results[task_id] = traj
            bar.update(1)
            bar.set_postfix(solved=len(results), dropped=len(errors), refresh=False)
    except ray.exceptions.RayTaskError as e:
        if isinstance(e.cause, SimulatorUnavailable):  # a setup problem: its message says what to do
            raise type(e.cause)(f"{env_name}: {e.cause}") from None
        raise
    finally:
        bar.close()
        for w in workers:
            ray.kill(w)
    order = [t.task_id for t in tasks if t.task_id in results]
    return [results[i] for i in order], errors


def format_summary(summaries: list[SplitSummary]) -> str:
    head = (
        f"{'split':<6} {'tasks':>6} {'solved':>7} {'dropped':>8} {'planner SR':>11} {'steps':>7} {'milestones':>11} "
        f"{'shared instr':>13}"
    )
    rows = [
        f"{s.split:<6} {s.tasks:>6} {s.solved:>7} {s.dropped:>8} {s.planner_success:>11.3f} "
        f"{s.mean_steps:>7.2f} {s.mean_milestones:>11.2f} {s.instruction_overlap:>13.2f}"
        for s in summaries
    ]
    return "\n".join([head, *rows])
