"""The jobs end to end in Ray local mode (the real actors, the real Parquet files)."""

import json

from mart_dist import schemas
from mart_dist.cli import main
from mart_dist.config import ReferenceEffectConfig, load_config
from mart_dist.images import decode_png
from mart_dist.jobs.reference_effect import CONDITIONS, run_reference_effect, save_results
from mart_dist.records import Task, Trajectory


def test_build_memory_and_reference_effect(ray_local, tmp_path, capsys):
    out = tmp_path / "run"
    cfg = tmp_path / "mem.yaml"
    cfg.write_text(
        f"output_dir: {out}\nbenchmark:\n  train_scenes: 3\n  test_scenes: 2\n  tasks_per_scene: 3\n"
        "ray:\n  num_actors: 2\n  actor_num_cpus: 0.5\n"
    )
    assert main(["build-memory", "--config", str(cfg)]) == 0
    printed = capsys.readouterr().out
    assert "planner SR" in printed and "milestones" in printed
    for split, n in (("train", 9), ("test", 6)):
        tasks = schemas.read_records("tasks", out / "tasks" / f"{split}.parquet", Task)
        memory = schemas.read_records("memory", out / "memory" / f"{split}.parquet", Trajectory)
        assert len(tasks) == n and [m.task_id for m in memory] == [t.task_id for t in tasks]
        for traj in memory:
            assert traj.source == "babyai_bot" and traj.abstraction and traj.steps[-1].action == ""
            assert decode_png(traj.steps[0].image).shape == (112, 112, 3)
    manifest = json.loads((out / "manifest.json").read_text())
    assert all(s["planner_success"] == 1.0 for s in manifest["summary"])

    eff = tmp_path / "eff.yaml"
    eff.write_text(f"memory_dir: {out}\nrepeats: 2\nmax_tasks: 4\n")
    results = run_reference_effect(load_config(eff, ReferenceEffectConfig))
    assert [r.condition for r in results] == list(CONDITIONS)
    assert all(r.episodes == 8 for r in results)  # 4 tasks x 2 repeats, one row per episode
    assert all(0 <= r.sr <= 1 and 0 <= r.sr_sub <= 1 for r in results)
    plot = save_results(results, tmp_path / "eff")
    assert plot.stat().st_size > 1000
    assert [r["condition"] for r in json.loads((tmp_path / "eff" / "reference_effect.json").read_text())] == list(CONDITIONS)


def test_reference_effect_on_missing_memory_fails_cleanly(tmp_path, capsys):
    eff = tmp_path / "eff.yaml"
    (tmp_path / "m").mkdir()
    (tmp_path / "m" / "manifest.json").write_text('{"env": "babyai", "env_kwargs": {}}')
    eff.write_text(f"memory_dir: {tmp_path / 'm'}\n")
    assert main(["reference-effect", "--config", str(eff)]) == 2
    assert "no such file" in capsys.readouterr().err


def test_a_looping_planner_drops_its_task_and_the_runner_goes_on(smoke_benchmark, tmp_path):
    """A planner that never returns (BabyAIBot's drop-position search once looped for minutes) is
    stopped at planner.timeout_s: that task is dropped (a failure with its reason, not an infra
    error), the next one is solved on a fresh simulator."""
    import time

    from mart_dist.config import BenchmarkConfig, PlannerConfig
    from mart_dist.jobs.build_memory import env_kwargs
    from mart_dist.rollout.plan import expert_plan
    from mart_dist.rollout.spec import RolloutSpec
    from mart_dist.rollout.worker import EpisodeRunner

    tasks = smoke_benchmark["train"][:2]
    spec = RolloutSpec(memory_dir=tmp_path, split="train", form="expert", planner=PlannerConfig(timeout_s=0.3))
    runner = EpisodeRunner(spec, "babyai", env_kwargs(BenchmarkConfig()), [], 0)
    solve, stuck = runner.planner, lambda *a: time.sleep(30)
    runner.planner = stuck
    first, second = expert_plan(t.task_id for t in tasks)
    t0 = time.monotonic()
    record, traj = runner.run_expert(first, tasks[0])
    assert traj is None and record.status.value == "failure" and "planner.timeout_s" in record.error
    assert time.monotonic() - t0 < 5 and runner.env.restarts == 1
    runner.planner = solve
    record, traj = runner.run_expert(second, tasks[1])
    assert record.success and traj is not None and traj.task_id == second.task_id and traj.abstraction
