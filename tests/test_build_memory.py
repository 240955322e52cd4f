"""Build-memory on the rollout service: a driver kill and a lost node end in the memory an
uninterrupted build gives (same trajectory ids, same steps, same order)."""

import os
import re
import signal
import subprocess
import sys
import time
from dataclasses import asdict

import pytest
import yaml
from node_loss import run_drill

from mart_dist import schemas
from mart_dist.config import BuildMemoryConfig
from mart_dist.jobs.build_memory import ROLLOUTS, build_memory, write_memory_table
from mart_dist.records import Task, Trajectory
from mart_dist.rollout.pool import existing_episodes

BENCH = {"train_scenes": 3, "test_scenes": 2, "tasks_per_scene": 3}  # small_memory's


def _cfg(out, **kw) -> dict:
    base = {"output_dir": str(out), "benchmark": BENCH, "store_images": False, "ray": {"num_actors": 2, "actor_num_cpus": 0.5}}
    return BuildMemoryConfig.model_validate({**base, **kw}).model_dump(mode="json")


def _memory(root) -> dict[str, list[dict]]:
    return {
        s: [asdict(t) for t in schemas.read_records("memory", root / "memory" / f"{s}.parquet", Trajectory)]
        for s in ("train", "test")
    }


def test_a_driver_killed_mid_split_reruns_to_the_same_memory(small_memory, tmp_path, ray_local):
    out = tmp_path / "mem"
    cfg = _cfg(out, fault_injection={"slow_step_s": 0.01}, shard_episodes=1, episodes_per_call=1)
    path = tmp_path / "job.yaml"
    path.write_text(yaml.safe_dump(cfg))
    env = dict(os.environ, RAY_ADDRESS=ray_local.get_runtime_context().gcs_address)
    cmd = [sys.executable, "-m", "mart_dist", "build-memory", "--config", str(path)]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    shards = out / ROLLOUTS / "train" / "episodes"
    deadline = time.time() + 120
    while time.time() < deadline and len(list(shards.glob("part-*.parquet"))) < 3:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    partial = existing_episodes(shards)
    assert 0 < len(partial) < 9 and not (out / "memory" / "train.parquet").exists()  # killed mid-split
    build_memory(BuildMemoryConfig.model_validate(dict(cfg, fault_injection=None)))
    episodes = existing_episodes(shards)
    assert len(episodes) == 9 and len({e.episode_id for e in episodes}) == 9  # the rest ran, nothing twice
    assert {e.episode_id: e.worker_id for e in episodes if e.episode_id in {p.episode_id for p in partial}} == {
        p.episode_id: p.worker_id for p in partial
    }  # the killed run's episodes were kept, not rerun
    assert _memory(out) == _memory(small_memory)
    assert not (out / ROLLOUTS / "train" / "trajectories").exists()  # merged into the table, then removed


@pytest.mark.slow
def test_a_lost_node_mid_split_gives_the_same_memory(small_memory, tmp_path):
    """The worker node (and the actor on it, mid-episode) removed on a 2-node cluster of 1 CPU
    each: its tasks go back to the queue and the survivor finishes the split."""
    out = tmp_path / "mem"
    cfg = _cfg(out, ray={"num_actors": 2, "actor_num_cpus": 1.0}, fault_injection={"slow_step_s": 0.02})
    cfg.update(shard_episodes=1, episodes_per_call=1)
    drill = run_drill("build-memory", cfg, f"{ROLLOUTS}/train/episodes/part-*.parquet+0.5", tmp_path, node_returns=False)
    assert "ray::EpisodeRunner.run_batch" in drill["lost"]  # an actor went with the node, mid-episode
    episodes = existing_episodes(out / ROLLOUTS / "train" / "episodes")
    assert len(episodes) == 9 and all(e.valid for e in episodes)  # a lost node is no task's failure
    assert _memory(out) == _memory(small_memory)


def test_the_memory_table_is_written_in_task_order_from_shards_and_refuses_a_task_twice(small_memory, tmp_path):
    memory = schemas.read_records("memory", small_memory / "memory" / "train.parquet", Trajectory)
    order = [t.task_id for t in memory]
    shards = tmp_path / "shards"
    scrambled = [memory[5:], memory[2:5][::-1], memory[:2]]
    for i, part in enumerate(scrambled):
        schemas.write_records("memory", part, shards / f"part-{i}.parquet")
    path = tmp_path / "memory.parquet"
    assert write_memory_table(shards, order, path, window=2) == len(memory)  # windows smaller than a shard
    assert [asdict(t) for t in schemas.read_records("memory", path, Trajectory)] == [asdict(t) for t in memory]
    schemas.write_records("memory", memory[:1], shards / "part-9.parquet")
    with pytest.raises(schemas.SchemaError, match=f"more than one trajectory, e.g. {order[0]}"):
        write_memory_table(shards, order, tmp_path / "other.parquet")
    assert not (tmp_path / "other.parquet").exists()


def test_the_tasks_table_is_the_benchmark_written_and_read_a_row_group_at_a_time(small_memory, tmp_path, monkeypatch):
    """build-memory writes the generated tasks a group at a time and the rollout pool reads back
    only the groups a batch needs: the same tasks as the whole benchmark, in any order asked."""
    from mart_dist.config import BenchmarkConfig
    from mart_dist.envs.babyai.benchmark import generate_benchmark, scene_tasks
    from mart_dist.records import Task
    from mart_dist.rollout.task_table import TaskTable, task_groups

    cfg = BenchmarkConfig(**BENCH)
    train = generate_benchmark(cfg)["train"]
    assert schemas.read_records("tasks", small_memory / "tasks" / "train.parquet", Task) == train
    path = tmp_path / "tasks.parquet"
    assert schemas.write_batches("tasks", task_groups(scene_tasks(cfg, "train"), rows=4), path) == 9
    reads = []
    read = schemas.read_row_group
    monkeypatch.setattr(schemas, "read_row_group", lambda *a: reads.append(a[2]) or read(*a))
    table = TaskTable(path)
    assert table.ids == [t.task_id for t in train] and table.n_subtasks[train[0].task_id] == len(train[0].subtasks)
    assert table.take([train[i].task_id for i in (1, 0, 3)]) == [train[1], train[0], train[3]]
    assert reads == [0]  # rows 0-3 are the first group, read once
    assert table.take([train[8].task_id, train[4].task_id]) == [train[8], train[4]]
    assert reads == [0, 2, 1]


def _unknown_instruction(env, task, seed, max_steps):
    """Minigrid's real BabyAIBot on a level whose mission it cannot read: its own assert fails."""
    from minigrid.utils.baby_ai_bot import BabyAIBot

    env.reset(task, seed)
    env.level.instrs = object()
    BabyAIBot(env.level)


def test_an_exception_in_the_planners_code_drops_the_task_and_one_in_ours_stops_the_job(smoke_benchmark, tmp_path):
    """Told apart by where it was raised: minigrid's bot asserting inside its own code is that
    task's failure (dropped with the frame, the simulator rebuilt); the same assert is a bug when
    the backend does not name minigrid's bot as its planner's code, and so is an error raised in
    this project's code under the planner (the fault-injecting simulator's plain error)."""
    from mart_dist.config import BenchmarkConfig, PlannerConfig
    from mart_dist.envs.faults import FaultInjection, InjectedBug
    from mart_dist.jobs.build_memory import env_kwargs
    from mart_dist.rollout.plan import expert_plan
    from mart_dist.rollout.spec import RolloutSpec
    from mart_dist.rollout.worker import EpisodeRunner

    tasks = smoke_benchmark["train"][:3]
    first, second, third = expert_plan(t.task_id for t in tasks)
    spec = RolloutSpec(
        memory_dir=tmp_path, split="train", form="expert", planner=PlannerConfig(),
        fault_injection=FaultInjection(bug_once=[third.episode_id]),
    )  # fmt: skip
    runner = EpisodeRunner(spec, "babyai", env_kwargs(BenchmarkConfig()), [], 0)
    solve, runner.planner = runner.planner, _unknown_instruction
    record, traj = runner.run_expert(first, tasks[0])
    assert traj is None and record.status.value == "failure" and runner.env.restarts == 1
    assert record.error.startswith("planner error: AssertionError: unknown instruction type at minigrid.utils.baby_ai_bot:")
    assert record.error.endswith("in _process_instr")
    runner.planner = solve
    record, traj = runner.run_expert(second, tasks[1])  # the next task, on the rebuilt simulator
    assert record.success and traj is not None
    with pytest.raises(InjectedBug):
        runner.run_expert(third, tasks[2])
    runner.planner, runner.planner_code = _unknown_instruction, ()
    with pytest.raises(AssertionError, match="unknown instruction type"):
        runner.run_expert(first, tasks[0])


DRILL = {"train_scenes": 125, "test_scenes": 1, "tasks_per_scene": 4}  # 500 train tasks


def _drill(out, **faults) -> dict:
    return _cfg(out, benchmark=DRILL, fault_injection=faults)


def _files(out) -> dict:
    """The memory tables and the planner's episode shards, with their times (tasks/ is regenerated by every run)."""
    return {str(p): p.stat().st_mtime_ns for d in ("memory", ROLLOUTS) for p in sorted((out / d).rglob("*.parquet"))}


def test_drill_one_planner_failure_in_500_is_dropped_named_kept_and_retried_on_request(tmp_path, ray_local, capsys):
    """The build finishes with that task dropped and named; a rerun runs nothing and rewrites
    nothing; --retry-dropped (the planner fixed) solves it and merges it into the table in task order."""
    from mart_dist.cli import main
    from mart_dist.config import BenchmarkConfig
    from mart_dist.envs.babyai.benchmark import generate_benchmark

    out = tmp_path / "mem"
    bad = generate_benchmark(BenchmarkConfig(**DRILL))["train"][42].task_id
    path = tmp_path / "job.yaml"
    path.write_text(yaml.safe_dump(_drill(out, planner_error=[bad])))
    summaries = build_memory(BuildMemoryConfig.model_validate(yaml.safe_load(path.read_text())))
    train = summaries[0]
    assert (train.tasks, train.solved, train.dropped) == (500, 499, 1) and train.first_dropped[0][0] == bad
    episodes = existing_episodes(out / ROLLOUTS / "train" / "episodes")
    (dropped,) = [e for e in episodes if not e.success]
    assert dropped.task_id == bad and dropped.valid
    assert f"AssertionError: injected planner failure on {bad} at mart_dist.envs.planner_faults:" in dropped.error
    assert f"dropped {bad}: planner error: AssertionError" in capsys.readouterr().err  # logged as it happened
    memory = _memory(out)["train"]
    assert len(memory) == 499 and bad not in {t["task_id"] for t in memory}
    before = _files(out)
    assert main(["build-memory", "--config", str(path)]) == 0
    assert _files(out) == before  # a no-op: the dropped task is not run again
    assert f"dropped (train) {bad}: planner error: AssertionError" in capsys.readouterr().out  # named in the summary
    path.write_text(yaml.safe_dump(_drill(out)))  # the planner fixed
    assert main(["build-memory", "--config", str(path), "--retry-dropped"]) == 0
    order = [t.task_id for t in schemas.read_records("tasks", out / "tasks" / "train.parquet", Task)]
    assert [t["task_id"] for t in _memory(out)["train"]] == order
    assert all(e.success for e in existing_episodes(out / ROLLOUTS / "train" / "episodes"))


def test_drill_a_planner_failing_on_5_percent_stops_with_the_count_and_reasons(tmp_path, ray_local, capsys):
    """Past planner.max_dropped_share (1%) the job stops (exit 1) with a named error; the episodes
    so far are kept, and a rerun stops at once (nothing more run)."""
    from mart_dist.cli import main

    out = tmp_path / "mem"
    path = tmp_path / "job.yaml"
    path.write_text(yaml.safe_dump(_drill(out, planner_error_share=0.05)))
    assert main(["build-memory", "--config", str(path)]) == 1
    err = capsys.readouterr().err
    limit = r"more than planner.max_dropped_share = 0.01 allows \(5\)"
    assert re.search(rf"error: the planner dropped (6|7|8) of 500 tasks, {limit}", err)
    assert "AssertionError: injected planner failure on train-" in err and "--retry-dropped" in err
    kept = existing_episodes(out / ROLLOUTS / "train" / "episodes")
    assert sum(not e.success for e in kept) >= 6 and not (out / "memory" / "train.parquet").exists()
    before = _files(out)
    assert main(["build-memory", "--config", str(path)]) == 1
    assert "the planner dropped" in capsys.readouterr().err and _files(out) == before
