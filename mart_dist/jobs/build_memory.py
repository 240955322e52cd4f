"""Stage 1: the benchmark's task tables and the planner-driven expert memory, per split.

Layout of ``output_dir``::

    tasks/{train,test}.parquet     the tasks table (row groups of 1,024 tasks: read a batch at a time)
    memory/{train,test}.parquet    the memory table (one expert trajectory per solved task, in task order)
    expert/{train,test}/           the planner's episodes through the rollout pool: plan.json,
                                   episodes/ (each task's outcome, a dropped task's reason)
    manifest.json                  the backend and its settings (first), then the summary figures

The planner is a policy of the rollout service (``RolloutSpec.form: expert``): episodes land in
shards as they finish, a rerun after a driver kill runs only the missing tasks, and a lost actor's
or node's tasks go back to the queue. When a split's episodes are all in, its memory table is
written from the trajectory shards in task order (a window at a time) and the shards removed.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from .. import schemas
from ..config import BenchmarkConfig, BuildMemoryConfig
from ..envs.babyai.benchmark import instruction_overlap, scene_tasks
from ..profiling import phase
from ..records import EpisodeStatus, Task
from ..rollout.plan import expert_plan
from ..rollout.pool import RolloutPool
from ..rollout.spec import RolloutSpec
from ..rollout.task_table import task_groups
from ..storage import atomic_path

SPLITS = ("train", "test")
ROLLOUTS = "expert"  # <output_dir>/expert/<split>/: the planner's episodes (the rollout pool's layout)


def env_kwargs(bench: BenchmarkConfig) -> dict:
    return {"tile_size": bench.tile_size, "first_observation": bench.first_observation, "view_size": bench.view_size}


@dataclass
class SplitSummary:
    split: str
    tasks: int
    solved: int
    dropped: int
    mean_steps: float
    mean_milestones: float
    instruction_overlap: float
    first_dropped: list[tuple[str, str]] = field(default_factory=list)  # (task id, reason), the first 10 in task order

    @property
    def planner_success(self) -> float:
        return self.solved / self.tasks if self.tasks else 0.0


def backend(cfg: BuildMemoryConfig) -> tuple[str, dict, Callable[[str], Iterable[list[Task]]]]:
    """(env name, env kwargs, the tasks of a split as an iterable of lists) of the configured backend."""
    if cfg.env == "ai2thor":
        from ..envs.ai2thor.tasks import load_tasks

        tasks = load_tasks(cfg.ai2thor.tasks_file)
        return "ai2thor", cfg.ai2thor.env_kwargs(), lambda split: [[t for t in tasks if t.split == split]]
    return "babyai", env_kwargs(cfg.benchmark), partial(scene_tasks, cfg.benchmark)


def build_memory(cfg: BuildMemoryConfig, retry_dropped: bool = False) -> list[SplitSummary]:
    """Both splits' memories; ``retry_dropped``: run the tasks the planner dropped again (they are
    kept as episodes, so a plain resume never does)."""
    out = Path(cfg.output_dir)
    env_name, kwargs, split_tasks = backend(cfg)
    manifest = {
        "benchmark": cfg.benchmark.model_dump(mode="json") if env_name == "babyai" else None,
        "env": env_name,
        "env_kwargs": kwargs,
    }
    _write_manifest(out, manifest)  # the rollout pool reads the backend from it
    with phase("tasks"):
        for split in SPLITS:  # generated and written a row group at a time: the driver never holds a split
            schemas.write_batches("tasks", task_groups(split_tasks(split)), out / "tasks" / f"{split}.parquet")
    summaries = [_build_split(cfg, out, split, retry_dropped) for split in SPLITS]
    _write_manifest(out, {**manifest, "summary": [dict(s.__dict__, planner_success=s.planner_success) for s in summaries]})
    return summaries


def _write_manifest(out: Path, manifest: dict) -> None:
    with atomic_path(out / "manifest.json") as tmp:
        Path(tmp).write_text(json.dumps(manifest, indent=2))


def _build_split(cfg: BuildMemoryConfig, out: Path, split: str, retry_dropped: bool) -> SplitSummary:
    """The split's expert episodes through the rollout pool (resumable, node-proof), then its
    memory table from their trajectory shards, in task order."""
    rollouts, table = out / ROLLOUTS / split, out / "memory" / f"{split}.parquet"
    spec = RolloutSpec(
        memory_dir=out,
        split=split,
        form="expert",
        planner=cfg.planner,
        faults=cfg.faults,
        ray=cfg.ray,
        store_images=cfg.store_images,
        **cfg.pool_settings(),
    )
    pool = RolloutPool(spec)
    task_ids = pool.task_table.ids
    if retry_dropped:
        forget_dropped(rollouts / "episodes")
    pool.run(expert_plan(task_ids), rollouts, desc=f"expert memory ({split})", records=False)
    shards = rollouts / "trajectories"
    if any(shards.glob("*.parquet")) or not table.exists():  # else: written by an earlier run, shards removed
        with phase("memory table"):
            write_memory_table(shards, task_ids, table)
        shutil.rmtree(shards, ignore_errors=True)
    outcomes = schemas.read_columns("episodes", rollouts / "episodes", ["task_id", "success", "error", "steps"])
    failed = outcomes.filter(pc.invert(outcomes.column("success")))
    dropped = sorted(zip(failed.column("task_id").to_pylist(), failed.column("error").to_pylist()))
    solved = outcomes.filter(outcomes.column("success"))
    steps, milestones = 0.0, 0.0
    if len(solved):
        steps = pc.mean(solved.column("steps")).as_py()
        milestones = _mean_milestones(table)
    text = schemas.read_columns("tasks", pool.task_table.path, ["instruction", "scene_id"])
    overlap = instruction_overlap(text.column("instruction").to_pylist(), text.column("scene_id").to_pylist())
    return SplitSummary(split, len(task_ids), len(solved), len(dropped), steps, milestones, overlap, dropped[:10])


def forget_dropped(episodes: Path) -> int:
    """Remove the dropped tasks' records from the episode shards of ``episodes`` (each shard
    rewritten atomically), so that the next run plans them again; returns how many."""
    removed = 0
    for shard in sorted(episodes.glob("*.parquet")):
        table = schemas.read_table("episodes", shard)
        kept = table.filter(pc.not_equal(table.column("status"), EpisodeStatus.FAILURE.value))
        if len(kept) == len(table):
            continue
        removed += len(table) - len(kept)
        if len(kept):
            schemas.write_table("episodes", kept, shard)
        else:  # only dropped tasks: no trajectory shard was written beside it
            shard.unlink()
    if removed:
        print(f"{episodes}: {removed} dropped tasks will be run again")
    return removed


def _mean_milestones(table: Path) -> float:
    """Milestones per trajectory of the memory table, 1,024 rows at a time: the abstraction column
    of 10^5 trajectories alone is 0.5 GB in memory."""
    total = rows = 0
    for batch in pq.ParquetFile(table).iter_batches(batch_size=1024, columns=["abstraction"]):
        total += pc.sum(pc.list_value_length(batch.column(0))).as_py() or 0
        rows += batch.num_rows
    return total / rows if rows else 0.0


def write_memory_table(shards: Path, order: list[str], path: Path, window: int = 256) -> int:
    """The memory table ``path`` (atomically) from the trajectory shards of ``shards``, in the
    order of ``order`` (task ids), ``window`` rows at a time: the driver never holds a whole
    split. Returns the rows written.

    A table already at ``path`` is a source too: its shards were removed once it was written, so
    a resume that solved more tasks (``--retry-dropped``) merges its new trajectories into it, and
    a run killed between writing the table and removing the shards writes the same table again
    (a task in both keeps the shard's trajectory; a task in two shards is refused).

    Each window's Arrow memory is handed back to the OS before the next one: Arrow's allocator
    keeps freed pages, and with 2,048-row windows of image trajectories (about 23 KB a row) the
    driver's RSS rose from 0.29 to 0.89 GB in the merge of 4,000 tasks."""
    sources = [_Rows(f) for f in sorted(shards.glob("*.parquet"))]
    position = {task_id: i for i, task_id in enumerate(order)}
    where = sorted((position[task_id], s, row) for s, src in enumerate(sources) for row, task_id in enumerate(src.task_ids()))
    repeated = [order[a] for (a, _, _), (b, _, _) in zip(where, where[1:]) if a == b]
    if repeated:
        raise schemas.SchemaError(f"{shards}: {len(repeated)} tasks have more than one trajectory, e.g. {repeated[0]}")
    if path.exists():
        sources.append(_Rows(path))
        have = {a for a, _, _ in where}
        table = len(sources) - 1
        ids = sources[table].task_ids()
        where = sorted(where + [(position[t], table, row) for row, t in enumerate(ids) if position[t] not in have])

    def windows():
        for a in range(0, len(where), window):
            part = where[a : a + window]
            used = sorted({s for _, s, _ in part})
            taken = [sources[s].take([r for _, g, r in part if g == s]) for s in used]
            offset = dict(zip(used, np.cumsum([0] + [len(t) for t in taken[:-1]])))
            seen: dict[int, int] = {}
            index = []
            for _, s, _ in part:  # each row's place in the concatenation, in task order
                index.append(offset[s] + seen.get(s, 0))
                seen[s] = seen.get(s, 0) + 1
            yield pa.concat_tables(taken).take(index)
            del taken
            pa.default_memory_pool().release_unused()

    return schemas.write_batches("memory", windows(), path)


class _Rows:
    """Rows of one memory file by index, read a row group at a time (a table of 10^5 image
    trajectories is GBs; its rows are asked for in increasing order, so each group is read once)."""

    def __init__(self, path: Path):
        self.path = path
        meta = pq.ParquetFile(path).metadata
        self.starts = np.cumsum([0] + [meta.row_group(g).num_rows for g in range(meta.num_row_groups)])
        self.group: tuple[int, pa.Table] | None = None

    def task_ids(self) -> list[str]:
        return schemas.read_columns("memory", self.path, ["task_id"]).column(0).to_pylist()

    def take(self, rows: list[int]) -> pa.Table:
        """``rows`` in the order asked."""
        groups = (np.searchsorted(self.starts, rows, side="right") - 1).tolist()
        parts, placed = [], []
        for g in dict.fromkeys(groups):
            if self.group is None or self.group[0] != g:
                self.group = (g, schemas.read_row_group("memory", self.path, g))
            asked = [i for i, h in enumerate(groups) if h == g]
            parts.append(self.group[1].take([rows[i] - self.starts[g] for i in asked]))
            placed += asked
        return pa.concat_tables(parts).take(np.argsort(placed))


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
