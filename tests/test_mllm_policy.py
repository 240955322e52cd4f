"""The MLLM policy end to end on the embedded benchmark, against a FAKE endpoint (tests/fake_openai.py:
a local HTTP server, no LLM) whose answers replay BabyAIBot's plan for the episode's start seed."""

import pytest
from fake_openai import FakeEndpoint

from mart_dist import schemas
from mart_dist.agents.mllm.openai_api import OpenAIChatClient
from mart_dist.agents.mllm_policy import NO_ACTION, MllmPolicy
from mart_dist.config import BenchmarkConfig, CollectConfig, MllmConfig
from mart_dist.envs import make_env
from mart_dist.envs.babyai.planner import run_bot
from mart_dist.episode import run_episode
from mart_dist.jobs.build_memory import env_kwargs
from mart_dist.jobs.collect import rollout_spec
from mart_dist.records import Task
from mart_dist.rollout.plan import PlannedEpisode, episode_id
from mart_dist.rollout.pool import RolloutPool

SEED = 11


def _expert_actions(task):
    env = make_env("babyai", **env_kwargs(BenchmarkConfig()))
    _, actions, success = run_bot(env, task, SEED, 200)
    assert success
    return actions


class Replay:
    """Planning prompts get the next expert action; reflection prompts a short remark."""

    def __init__(self, actions, garbage_first=False):
        self.actions, self.planning, self.reflection, self.garbage = list(actions), 0, 0, garbage_first

    def __call__(self, body):
        text = body["messages"][0]["content"][0]["text"]
        if text.startswith("[reflection]"):
            self.reflection += 1
            return 200, "The action did what was intended."
        self.planning += 1
        if self.garbage:
            self.garbage = False
            return 200, "I am not sure what to do."  # no Action line: an invalid step, not a crash
        return 200, f"Reasoning: following the plan.\nAction: {self.actions.pop(0)}"


def _task(small_memory) -> Task:
    tasks = schemas.read_records("tasks", small_memory / "tasks" / "test.parquet", Task)
    return max(tasks, key=lambda t: len(t.subtasks))


def test_mllm_policy_episode_reaches_success_through_the_real_env(small_memory, monkeypatch):
    task = _task(small_memory)
    replay = Replay(_expert_actions(task), garbage_first=True)
    ep = FakeEndpoint(responder=replay)
    try:
        cfg = MllmConfig(base_url=ep.url, model="fake-vlm", api_key_env=None)
        env = make_env("babyai", **env_kwargs(BenchmarkConfig()))
        policy = MllmPolicy(OpenAIChatClient(cfg), env.action_templates())
        result = run_episode(env, policy, task, SEED, 200)
    finally:
        ep.close()
    assert result.success and result.invalid_actions == 1 and result.actions[0] == NO_ACTION
    first = ep.requests[0]["body"]["messages"][0]["content"]
    assert "Put <object id> next to <object id>" in first[0]["text"]  # the environment's own action list
    assert first[1]["image_url"]["url"].startswith("data:image/png;base64,")
    assert replay.reflection == len(result.actions) - len(task.subtasks)  # from step 2 of each sub-task on
    images = lambda r: sum(p["type"] == "image_url" for p in r["body"]["messages"][0]["content"])  # noqa: E731
    kinds = [r["body"]["messages"][0]["content"][0]["text"][:12] for r in ep.requests]
    assert images(ep.requests[0]) == 1 and images(ep.requests[kinds.index("[reflection]")]) == 2  # before and after
    assert images(ep.requests[kinds.index("[reflection]") + 1]) == 2  # planning from step 2: current and previous


def _collect_cfg(small_memory, out, url):
    return CollectConfig.model_validate(
        {
            "memory_dir": str(small_memory),
            "output_dir": str(out),
            "split": "test",
            "policy": "mllm",
            "mllm": {"base_url": url, "model": "fake-vlm", "api_key_env": None, "max_retries": 1, "backoff_base_s": 0.0},
            "ray": {"num_actors": 1, "actor_num_cpus": 0.5},
            "mlflow": {"enabled": False},
            "max_in_flight_per_actor": 1,
            "episode": {"horizon_per_subtask": 200},
        }
    )


def test_mllm_episode_on_rollout_actors_and_endpoint_outage_is_infra(small_memory, tmp_path, ray_local):
    task = _task(small_memory)
    plan = [PlannedEpisode(episode_id(task.task_id, None, 0, SEED), task.task_id, None, 0, SEED)]
    ep = FakeEndpoint(responder=Replay(_expert_actions(task)))
    try:
        cfg = _collect_cfg(small_memory, tmp_path / "ok", ep.url)
        rows, _ = RolloutPool(rollout_spec(cfg)).run(plan, cfg.output_dir)
    finally:
        ep.close()
    assert [(r.status, r.policy) for r in rows] == [("success", "mllm")]
    down = FakeEndpoint(responder=lambda body: (503, "overloaded"))
    try:
        cfg = _collect_cfg(small_memory, tmp_path / "down", down.url)
        rows, _ = RolloutPool(rollout_spec(cfg)).run(plan, cfg.output_dir)
    finally:
        down.close()
    assert rows[0].status == "infra_error" and "MllmUnavailable" in rows[0].error  # never a task failure
    assert rows[0].attempts == 1  # an endpoint failure is not retried on a restarted simulator


def test_dry_run_counts_requests_without_sending_any(small_memory, tmp_path):
    from mart_dist.jobs.collect import dry_run
    from mart_dist.rollout.plan import make_plan

    cfg = CollectConfig.model_validate(
        {
            "memory_dir": str(small_memory),
            "output_dir": str(tmp_path / "out"),
            "policy": "mllm",
            "mllm": {"base_url": "http://127.0.0.1:9/v1", "api_key_env": None},
            "plan": {"references_per_task": 2, "repeats": 1},
        }
    )
    text = dry_run(cfg)
    assert "nothing was sent" in text and not (tmp_path / "out").exists()
    pool = RolloutPool(rollout_spec(cfg))
    tasks, memory = pool.tasks, pool.memory
    plan = make_plan(tasks, memory, cfg.plan)
    n_sub = {t.task_id: len(t.subtasks) for t in tasks}
    most = sum(2 * cfg.episode.horizon_per_subtask * n_sub[e.task_id] - n_sub[e.task_id] for e in plan)
    assert f"episodes            {len(plan):,}" in text and f".. {most:,}" in text.splitlines()[2]
    with pytest.raises(ValueError, match="policy is 'explorer'"):
        dry_run(cfg.model_copy(update={"policy": "explorer"}))
    lo = int(text.splitlines()[2].split()[1].replace(",", ""))
    limited = cfg.model_copy(update={"mllm": cfg.mllm.model_copy(update={"max_requests": lo - 1, "requests_per_s": 5.0})})
    lines = dry_run(limited).splitlines()
    assert f"job-wide budget     {lo - 1:,} requests" in lines[6] and "below the lower bound" in lines[6]
    assert lines[8] == f"at the rate limit   >= {lo / 5:,.0f} .. {most / 5:,.0f} s (5 requests/s, job-wide)"

    judged = cfg.model_copy(update={"abstraction": "mllm", "mllm": cfg.mllm.model_copy(update={"success_detection": "mllm"})})
    pairs = {(e.reference_id, e.task_id) for e in plan if e.reference_id}
    judge = sum(cfg.episode.horizon_per_subtask * n_sub[e.task_id] for e in plan)
    assert (
        f".. {most + judge + 2 * len(pairs):,}" in dry_run(judged).splitlines()[2]
    )  # + judge per step, abstraction <= 2 per pair
    short = judged.model_copy(update={"episode": cfg.episode.model_copy(update={"horizon_per_subtask": 1})})
    for line in dry_run(short).splitlines()[2:5]:  # experts longer than the limit: the lower bound is the limit
        lo, hi = (int(x.replace(",", "")) for x in line.split()[-3::2])
        assert lo <= hi, line


def test_evaluation_dry_run_counts_probe_and_method_rollouts(small_memory, tmp_path):
    from mart_dist.config import EvaluateConfig
    from mart_dist.jobs.evaluate import dry_run, probe_plan

    cfg = EvaluateConfig.model_validate(
        {
            "memory_dir": str(small_memory),
            "scorer_dir": str(tmp_path / "no-scorer"),
            "output_dir": str(tmp_path / "eval"),
            "policy": "mllm",
            "mllm": {"api_key_env": None},
            "repeats": 2,
            "methods": ["PA", "RAP", "MART one-stage"],
        }
    )
    text = dry_run(cfg)
    pool = RolloutPool(rollout_spec(CollectConfig(memory_dir=small_memory, output_dir=tmp_path / "x", split="test")))
    tasks, memory = pool.tasks, pool.memory
    episodes = len(probe_plan(cfg, tasks, memory)) + 2 * len(tasks) * 2  # probe (with PA) + RAP and MART x R
    assert f"episodes            {episodes:,}" in text and not (tmp_path / "eval").exists()
