"""Collection episodes/s for two or more commits, back to back, and whether their episodes are the same.

Each commit runs ``mart collect-preferences`` from its own git worktree on the same memory and
plan, ``--rounds`` times, the commits taking turns (this machine's speed drifts within minutes).
Episodes/s is the episodes over the rollouts' time: from ``plan.json`` written (before the actors
start) to the last episode shard written. The episode tables of the commits are compared on every
column but where and how long each ran (``worker_id``, ``wall_time_s``): the same episodes, the
same actions and outcomes.

Usage: python bench/rollout_speed.py [--commits df83bc9,HEAD] [--memory runs/pipeline] [--tasks 40]
                                     [--repeats 4] [--rounds 2] [--actors 2]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from contextlib import ExitStack
from pathlib import Path

import pyarrow.parquet as pq
import yaml
from pipeline_profile import mart, worktree

TIMING = ("worker_id", "wall_time_s")


def collect(tree: Path, memory: Path, out: Path, args) -> float:
    """One collection at ``tree``'s code into ``out``; its episodes/s."""
    cfg = {
        "memory_dir": str(memory),
        "output_dir": str(out),
        "plan": {"references_per_task": 8, "repeats": args.repeats, "max_tasks": args.tasks, "seed": 0},
        "ray": {"num_cpus": 2, "num_actors": args.actors, "actor_num_cpus": 2 / args.actors},
        "mlflow": {"enabled": False},
    }
    path = out.with_suffix(".yaml")
    path.write_text(yaml.safe_dump(cfg))
    mart(tree, ["collect-preferences", "--config", str(path)], str(tree))
    shards = sorted((out / "episodes").glob("*.parquet"), key=lambda p: p.stat().st_mtime)
    seconds = shards[-1].stat().st_mtime - (out / "plan.json").stat().st_mtime
    return pq.read_table(out / "episodes").num_rows / seconds


def episodes(out: Path):
    table = pq.read_table(out / "episodes")
    return table.drop_columns([c for c in TIMING if c in table.column_names]).sort_by("episode_id")


def main() -> None:
    from inputs import a_pipeline

    ap = argparse.ArgumentParser()
    ap.add_argument("--commits", default="df83bc9,HEAD")
    ap.add_argument("--memory", type=Path, default=Path("runs/pipeline"))
    ap.add_argument("--tasks", type=int, default=40)
    ap.add_argument("--repeats", type=int, default=4)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--actors", type=int, default=2)
    args = ap.parse_args()
    a_pipeline(args.memory, "tasks/train.parquet")
    commits, memory = args.commits.split(","), args.memory.resolve()
    rates: dict[str, list[float]] = {c: [] for c in commits}
    with tempfile.TemporaryDirectory() as d, ExitStack() as stack:
        trees = {c: stack.enter_context(worktree(c)) for c in commits}
        for r in range(args.rounds):
            for c in commits:
                rates[c].append(collect(trees[c], memory, Path(d) / f"{c}-{r}", args))
                print(f"round {r + 1}, {c}: {rates[c][-1]:.1f} episodes/s", flush=True)
        same = all(episodes(Path(d) / f"{c}-0").equals(episodes(Path(d) / f"{commits[0]}-0")) for c in commits)
    med = {c: statistics.median(v) for c, v in rates.items()}
    for c in commits:
        print(f"{c}: median {med[c]:.1f} episodes/s over {args.rounds} rounds")
    print(f"{commits[-1]} / {commits[0]} = {med[commits[-1]] / med[commits[0]]:.2f}x episodes/s (goal >= 1.5x)")
    print(f"episode tables identical (every column but {', '.join(TIMING)}): {same}")


if __name__ == "__main__":
    main()
