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


def test_a_looping_planner_drops_its_task_and_the_runner_goes_on(smoke_benchmark):
    """A planner that never returns (BabyAIBot's drop-position search once looped for minutes) is
    stopped at planner.timeout_s: that task is dropped, the next one is solved on a fresh simulator."""
    import time

    from mart_dist.config import BenchmarkConfig
    from mart_dist.jobs.build_memory import ExpertRunner, env_kwargs

    runner = ExpertRunner("babyai", env_kwargs(BenchmarkConfig()), 256, False, timeout_s=0.3)
    solve, stuck = runner.rollout, lambda *a: time.sleep(30)
    runner.rollout = stuck
    t0 = time.monotonic()
    task_id, traj, err = runner.collect(smoke_benchmark["train"][0])
    assert traj is None and "planner.timeout_s" in err and time.monotonic() - t0 < 5
    runner.rollout = solve
    assert runner.collect(smoke_benchmark["train"][1])[1] is not None
