"""Errors by kind (mart_dist.errors), each path end to end: a simulator crash is retried, an
endpoint failure is an infra error without a restart, a bug stops the job with its traceback,
bad input exits 2 naming the file, and an unsupported policy/backend pair is a config error."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from mart_dist import schemas
from mart_dist.cli import main
from mart_dist.config import CollectConfig
from mart_dist.errors import InputError
from mart_dist.jobs.collect import collect_preferences, rollout_spec
from mart_dist.rollout.plan import make_plan
from mart_dist.rollout.pool import RolloutPool, existing_episodes

PLAN = {"references_per_task": 2, "repeats": 1, "seed": 0, "max_tasks": 2}


def _cfg(memory, out, **kw) -> CollectConfig:
    return CollectConfig.model_validate(
        {
            "memory_dir": str(memory),
            "output_dir": str(out),
            "plan": PLAN,
            "ray": {"num_actors": 1},
            "mlflow": {"enabled": False},
            "shard_episodes": 1,
            **kw,
        }
    )


def _first_ids(memory, n):
    pool = RolloutPool(rollout_spec(_cfg(memory, "x")))
    return [e.episode_id for e in make_plan(pool.tasks, pool.memory, _cfg(memory, "x").plan)][:n]


@pytest.mark.slow
def test_a_bug_in_an_episode_stops_the_job_and_keeps_what_was_done(small_memory, tmp_path, ray_local):
    plan_ids = _first_ids(small_memory, 6)
    out = tmp_path / "collect"
    one_at_a_time = {"max_in_flight_per_actor": 1, "episodes_per_call": 4}  # batches [0..3], [4, 5]
    cfg = _cfg(small_memory, out, fault_injection={"bug_once": [plan_ids[5]]}, **one_at_a_time)
    with pytest.raises(RuntimeError, match="injected bug") as e:
        collect_preferences(cfg)
    assert "envs/faults.py" in str(e.value)  # the worker's own traceback comes with it
    kept = existing_episodes(out / "episodes")
    assert {r.episode_id for r in kept} == set(plan_ids[:4])  # the batches done are kept; the bug is never data
    s = collect_preferences(_cfg(small_memory, out, **one_at_a_time))  # the rerun finishes the plan
    assert s.skipped == len(kept) and s.infra_error_rate == 0.0


@pytest.mark.slow
def test_a_bug_exits_1_with_a_traceback_from_the_cli(small_memory, tmp_path):
    plan_ids = _first_ids(small_memory, 1)
    path = tmp_path / "collect.yaml"
    path.write_text(
        json.dumps(
            {
                "memory_dir": str(small_memory),
                "output_dir": str(tmp_path / "out"),
                "plan": PLAN,
                "ray": {"num_actors": 1, "num_cpus": 1},
                "mlflow": {"enabled": False},
                "fault_injection": {"bug_once": plan_ids},
            }
        )
    )
    done = subprocess.run(
        [sys.executable, "-m", "mart_dist", "collect-preferences", "--config", str(path)],
        capture_output=True,
        text=True,
        timeout=300,
        env={"RAY_USAGE_STATS_ENABLED": "0", "PATH": "/usr/bin:/bin"},
    )
    assert done.returncode == 1 and "Traceback" in done.stderr and "InjectedBug" in done.stderr


def _ai2thor_memory(root):
    """A memory folder as build-memory writes it for the ai2thor backend (no tasks solved)."""
    root.mkdir()
    (root / "manifest.json").write_text(json.dumps({"env": "ai2thor", "env_kwargs": {}}))
    for split in ("train", "test"):
        schemas.write_records("tasks", [], root / "tasks" / f"{split}.parquet")
        schemas.write_records("memory", [], root / "memory" / f"{split}.parquet")
    return root


def test_the_explorer_on_an_ai2thor_memory_is_a_config_error(tmp_path, capsys):
    memory = _ai2thor_memory(tmp_path / "thor")
    with pytest.raises(
        InputError, match=r"manifest.json \(env 'ai2thor'\): policy 'explorer' cannot act in the 'ai2thor' backend"
    ):
        RolloutPool(rollout_spec(_cfg(memory, tmp_path / "out")))
    path = tmp_path / "c.yaml"
    path.write_text(json.dumps({"memory_dir": str(memory), "output_dir": str(tmp_path / "out")}))
    assert main(["collect-preferences", "--config", str(path)]) == 2
    assert "supported: ['mllm']" in capsys.readouterr().err and not (tmp_path / "out").exists()


def test_bad_input_data_exits_2_naming_the_file(tmp_path, capsys):
    (tmp_path / "memory").mkdir()
    path = tmp_path / "c.yaml"
    path.write_text(json.dumps({"memory_dir": str(tmp_path / "memory"), "output_dir": str(tmp_path / "out")}))
    assert main(["collect-preferences", "--config", str(path)]) == 2
    assert f"{tmp_path / 'memory' / 'manifest.json'}: no such file" in capsys.readouterr().err


def test_a_failed_training_names_the_worker_cause():
    from ray.train import WorkerGroupError

    from mart_dist.jobs.train import worker_cause
    from mart_dist.train.loop import NonFiniteLoss

    cause = NonFiniteLoss("non-finite loss at epoch 2, step 5")
    assert worker_cause(WorkerGroupError("rank 1 failed", {1: cause, 0: ValueError("first")})).args == ("first",)
    assert worker_cause(WorkerGroupError("rank 1 failed", {1: cause})) is cause
    assert worker_cause(RuntimeError("not from Ray Train")) is None
