"""Distributed collection in Ray local mode: plan, resume, dead actors, simulator faults."""

import os
import signal
import subprocess
import sys
import time

import pytest
import yaml
from conftest import episode_record
from node_loss import run_drill

from mart_dist import schemas
from mart_dist.config import CollectConfig, FaultInjection, PlanConfig
from mart_dist.jobs.collect import collect_preferences, rollout_spec
from mart_dist.preferences import preference_pairs, sr_table
from mart_dist.records import Task
from mart_dist.rollout.plan import make_plan
from mart_dist.rollout.pool import PlanMismatch, RolloutPool, existing_episodes

PLAN = {"references_per_task": 4, "repeats": 2, "max_tasks": 3}


def _cfg(memory, out, **kw) -> CollectConfig:
    base = {
        "memory_dir": str(memory),
        "output_dir": str(out),
        "plan": PLAN,
        "ray": {"num_actors": 2, "actor_num_cpus": 0.5},
        "mlflow": {"enabled": False},
        "shard_episodes": 4,
    }
    base.update(kw)
    return CollectConfig.model_validate(base)


def _episodes(out):
    return existing_episodes(out / "episodes")


@pytest.fixture(scope="module")
def clean(small_memory, tmp_path_factory):
    out = tmp_path_factory.mktemp("clean") / "collect"
    collect_preferences(_cfg(small_memory, out))
    return {r.episode_id: r for r in _episodes(out)}


def test_plan_is_deterministic_and_mixes_scenes(small_memory):
    pool = RolloutPool(rollout_spec(_cfg(small_memory, "x")))
    tasks, memory = pool.tasks, pool.memory
    cfg = PlanConfig(**PLAN)
    plan = make_plan(tasks, memory, cfg)
    assert plan == make_plan(tasks, memory, cfg)
    assert len(plan) == 3 * 2 * (4 + 1) and len({e.episode_id for e in plan}) == len(plan)
    scene = {t.traj_id: t.scene_id for t in memory}
    task_scene = {t.task_id: t.scene_id for t in tasks}
    for task_id in {e.task_id for e in plan}:
        refs = {e.reference_id for e in plan if e.task_id == task_id} - {None}
        same = sum(scene[r] == task_scene[task_id] for r in refs)
        assert len(refs) == 4 and 0 < same < 4  # stratified: both kinds
        seeds = {(e.repeat, e.seed) for e in plan if e.task_id == task_id}
        assert len(seeds) == 2  # one start seed per repeat, shared by every reference
    uniform = make_plan(tasks, memory, cfg.model_copy(update={"strategy": "uniform"}))
    assert len(uniform) == len(plan) and uniform != plan


def test_sr_and_pairs_math():
    def ep(task, ref, ok, status=None):
        return episode_record(task, ref, ok, status)

    rows = [
        ep("t", "a", True),
        ep("t", "a", True),
        ep("t", "b", True),
        ep("t", "b", False),
        ep("t", "c", True),
        ep("t", "c", False),
        ep("t", "c", False, "infra_error"),
        ep("t", None, False),
        ep("t", None, True),
        ep("u", "a", False),
    ]
    srs = {(r["task_id"], r["reference_id"]): r for r in sr_table(rows)}
    assert srs[("t", "a")]["sr"] == 1.0 and srs[("t", "b")]["sr"] == 0.5
    assert srs[("t", "c")]["sr"] == 0.5 and srs[("t", "c")]["infra_errors"] == 1 and srs[("t", "c")]["episodes"] == 2
    assert srs[("t", None)]["sr"] == 0.5
    pairs = preference_pairs(sr_table(rows))
    # a > b, a > c; b == c is a tie; u has one reference; None never pairs
    assert sorted((p["chosen_id"], p["rejected_id"], p["margin"]) for p in pairs) == [("a", "b", 0.5), ("a", "c", 0.5)]


def test_collect_tracks_in_mlflow_and_rerun_skips_done(small_memory, tmp_path, clean):
    out = tmp_path / "run" / "collect"
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    cfg = _cfg(small_memory, out, mlflow={"enabled": True, "tracking_uri": uri, "experiment": "t"})
    s = collect_preferences(cfg)
    rows = _episodes(out)
    assert s.planned == s.episodes == len(rows) == len(clean) and s.ran == s.planned
    assert {r.episode_id: r.success for r in rows} == {k: v.success for k, v in clean.items()}  # deterministic
    assert s.pairs == len(schemas.read_table("pairs", out / "pairs.parquet"))
    assert schemas.read_table("sr", out / "sr.parquet").num_rows == 3 * 5

    import mlflow

    client = mlflow.MlflowClient(tracking_uri=uri)
    run = client.search_runs([client.get_experiment_by_name("t").experiment_id])[0]
    assert run.data.params["plan.references_per_task"] == "4" and run.data.metrics["episodes"] == s.episodes
    assert "sr_no_reference" in run.data.metrics and "infra_error_rate" in run.data.metrics
    artifacts = {a.path for a in client.list_artifacts(run.info.run_id)}
    assert {"sr.parquet", "pairs.parquet", "sr_spread.png"} <= artifacts

    again = collect_preferences(cfg.model_copy(update={"mlflow": cfg.mlflow.model_copy(update={"enabled": False})}))
    assert again.skipped == again.planned and again.ran == 0 and len(_episodes(out)) == len(rows)


def test_other_plan_in_same_output_dir_is_refused(small_memory, tmp_path):
    out = tmp_path / "collect"
    collect_preferences(_cfg(small_memory, out, plan={**PLAN, "max_tasks": 1}))
    with pytest.raises(PlanMismatch, match="another plan"):
        collect_preferences(_cfg(small_memory, out))


def test_killed_actor_is_replaced_and_its_episodes_rescheduled(small_memory, tmp_path, clean):
    victims = sorted(clean)[:3]
    out = tmp_path / "collect"
    s = collect_preferences(_cfg(small_memory, out, fault_injection={"kill_actor_once": victims}))
    rows = _episodes(out)
    ids = [r.episode_id for r in rows]
    assert len(ids) == len(set(ids)) == len(clean) and s.actor_replacements >= 1
    for v in victims:
        row = next(r for r in rows if r.episode_id == v)
        assert row.valid and row.success == clean[v].success


def test_injected_crashes_retry_or_become_infra_errors(small_memory, tmp_path, clean):
    ids = sorted(clean)
    once, always, hang = ids[:2], ids[2:4], ids[4:5]
    out = tmp_path / "collect"
    faults = FaultInjection(crash_once=once, crash_always=always, hang_once=hang, hang_s=30)
    collect_preferences(
        _cfg(small_memory, out, fault_injection=faults.model_dump(), faults={"step_timeout_s": 1.0, "max_attempts": 2})
    )
    rows = {r.episode_id: r for r in _episodes(out)}
    assert len(rows) == len(clean)
    for i in once + hang:
        assert rows[i].attempts == 2 and rows[i].valid
        assert rows[i].success == clean[i].success and rows[i].actions == clean[i].actions
    for i in always:
        assert not rows[i].valid and not rows[i].success
        assert "injected simulator crash" in rows[i].error
    assert "did not return within 1.0 s" in rows[hang[0]].error  # earlier attempts stay on record
    assert all("injected simulator crash" in rows[i].error for i in once)
    # success rates are those of the clean run without the lost episodes: infra errors change nothing
    expected = sr_table([r for k, r in clean.items() if k not in always])
    got = schemas.read_table("sr", out / "sr.parquet").to_pylist()
    strip = lambda rs: {(r["task_id"], r["reference_id"]): (r["episodes"], r["successes"], r["sr"]) for r in rs}  # noqa: E731
    assert strip(got) == strip(expected)
    assert sum(r["infra_errors"] for r in got) == len(always)


def test_interrupted_job_reruns_to_exactly_the_plan(small_memory, tmp_path, ray_local):
    out = tmp_path / "collect"
    cfg = _cfg(small_memory, out, fault_injection={"slow_step_s": 0.01}).model_dump(mode="json")
    path = tmp_path / "job.yaml"
    path.write_text(yaml.safe_dump(cfg))
    env = dict(os.environ, RAY_ADDRESS=ray_local.get_runtime_context().gcs_address)
    proc = subprocess.Popen(
        [sys.executable, "-m", "mart_dist", "collect-preferences", "--config", str(path)],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.time() + 120
    while time.time() < deadline and len(list((out / "episodes").glob("part-*.parquet"))) < 2:
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    partial = _episodes(out)
    total = 3 * 2 * 5
    assert 0 < len(partial) < total  # really interrupted mid-way
    s = collect_preferences(CollectConfig.model_validate(dict(cfg, fault_injection=None)))
    rows = _episodes(out)
    assert s.skipped == len(partial) and s.ran == total - len(partial)
    assert len(rows) == total and len({r.episode_id for r in rows}) == total


LONG_PLAN = {**PLAN, "repeats": 4}  # enough work left after the loss for a replacement to start and join


@pytest.fixture(scope="module")
def clean_long(small_memory, tmp_path_factory):
    out = tmp_path_factory.mktemp("clean_long") / "collect"
    collect_preferences(_cfg(small_memory, out, plan=LONG_PLAN))
    return {r.episode_id: r for r in _episodes(out)}


@pytest.mark.parametrize("node_returns", [False, True], ids=["no-capacity-returns", "a-node-returns"])
def test_a_lost_node_costs_speed_never_completion(small_memory, tmp_path, clean, clean_long, node_returns):
    """A worker node (and its actor) removed mid-collection on a 2-node cluster of 1 CPU each: the
    replacement actor cannot be placed while the survivor holds the head's CPU, so the survivor
    finishes the queue; when a node returns, the replacement joins. Same episodes either way."""
    out, plan = tmp_path / "collect", LONG_PLAN if node_returns else PLAN
    clean = clean_long if node_returns else clean
    cfg = _cfg(
        small_memory,
        out,
        plan=plan,
        ray={"num_actors": 2, "actor_num_cpus": 1.0},
        fault_injection={"slow_step_s": 0.02},
        shard_episodes=2,
        episodes_per_call=1,  # so that the lost actor has an episode in flight
    )
    # 2 s after the first shard: both actors have run episodes, and most of the plan is left
    drill = run_drill("collect-preferences", cfg.model_dump(mode="json"), "episodes/part-*.parquet+2", tmp_path, node_returns)
    rows = _episodes(out)
    assert "ray::EpisodeRunner.run_batch" in drill["lost"]  # an actor went with the node, mid-episode
    assert sorted(r.episode_id for r in rows) == sorted(clean)  # every episode, once
    assert {r.episode_id: (r.success, r.actions) for r in rows} == {k: (v.success, v.actions) for k, v in clean.items()}
    assert all(r.valid for r in rows)  # a lost node is never an episode's failure
    strip = lambda rs: sorted((r["task_id"], r["reference_id"] or "", r["episodes"], r["sr"]) for r in rs)  # noqa: E731
    assert strip(schemas.read_table("sr", out / "sr.parquet").to_pylist()) == strip(sr_table(list(clean.values())))
    workers = {r.worker_id for r in rows}
    assert len(workers) == (3 if node_returns else 2)  # the replacement ran episodes only when it could be placed


@pytest.mark.parametrize("in_thread", [False, True])
def test_guarded_env_times_out_a_hang_and_restarts(small_memory, in_thread):
    """Both timeout mechanisms: the interval timer (main thread) and the daemon-thread hand-off."""
    import threading

    from mart_dist.envs import make_env
    from mart_dist.envs.faults import Attempt, FaultInjectingEnv
    from mart_dist.rollout.guarded_env import GuardedEnv, SimulatorTimeout

    task = schemas.read_records("tasks", small_memory / "tasks" / "train.parquet", Task)[0]
    result = {}
    attempt = Attempt("e", 1, 0)

    def body():
        g = GuardedEnv(
            lambda: FaultInjectingEnv(make_env("babyai"), FaultInjection(hang_once=["e"], hang_s=20), attempt), 0.5, 60
        )
        result["mode"] = g.mode
        g.reset(task, 1)
        start = time.monotonic()
        try:
            for _ in range(5):
                g.step("RotateLeft_90")
        except SimulatorTimeout as e:
            result["error"], result["waited"] = str(e), time.monotonic() - start
        g.restart()
        attempt.number = 2
        g.reset(task, 1)
        result["after"] = [g.step("RotateLeft_90")[1].valid for _ in range(5)]

    if in_thread:
        t = threading.Thread(target=body)
        t.start()
        t.join(30)
    else:
        body()
    assert result["mode"] == ("thread" if in_thread else "alarm")
    assert "did not return within 0.5 s" in result["error"] and result["waited"] < 5
    assert result["after"] == [True] * 5


class _SlowStart:
    """A real babyai env whose reset takes ``delay`` seconds (like a simulator server starting)."""

    def __init__(self, delay):
        from mart_dist.envs import make_env

        self.inner, self.delay, self.name = make_env("babyai"), delay, "babyai"

    def reset(self, task, seed):
        time.sleep(self.delay)
        return self.inner.reset(task, seed)

    def step(self, action):
        return self.inner.step(action)

    def action_templates(self):
        return self.inner.action_templates()

    def close(self):
        self.inner.close()


def test_the_first_reset_after_a_start_gets_the_start_timeout(small_memory):
    from mart_dist.rollout.guarded_env import GuardedEnv, SimulatorTimeout

    task = schemas.read_records("tasks", small_memory / "tasks" / "train.parquet", Task)[0]
    g = GuardedEnv(lambda: _SlowStart(1.0), step_timeout_s=0.5, episode_timeout_s=60, start_timeout_s=5.0)
    g.reset(task, 1)  # 1 s: within the start timeout, over the step timeout
    with pytest.raises(SimulatorTimeout, match="within 0.5 s"):
        g.reset(task, 1)  # the simulator is up: a reset is a step now
    g.restart()
    g.reset(task, 1)  # a fresh simulator starts again


def test_stratified_similar_takes_the_most_similar_other_scene_instructions(small_memory):
    import difflib

    pool = RolloutPool(rollout_spec(_cfg(small_memory, "x")))
    tasks, memory = pool.tasks, pool.memory
    cfg = PlanConfig(references_per_task=6, repeats=1, strategy="stratified_similar")
    by_id = {t.traj_id: t for t in memory}
    for task in tasks:
        refs = {e.reference_id for e in make_plan([task], memory, cfg)} - {None}
        other = [t for t in memory if t.scene_id != task.scene_id]
        best = max(difflib.SequenceMatcher(None, t.instruction, task.instruction).ratio() for t in other)
        got = max(
            difflib.SequenceMatcher(None, by_id[r].instruction, task.instruction).ratio()
            for r in refs
            if by_id[r].scene_id != task.scene_id
        )
        assert got == best


def test_a_references_plan_runs_exactly_those_references_without_the_plain_agent():
    from mart_dist.config import PlanConfig
    from mart_dist.records import Task
    from mart_dist.rollout.plan import make_plan

    tasks = [
        Task(t, "train", "babyai", "s0", "go to the red ball", ["go to the red ball"], "goto", ["red ball"], "{}")
        for t in ("a", "b")
    ]
    full = make_plan(tasks, [], PlanConfig(repeats=2))
    plan = make_plan(tasks, [], PlanConfig(repeats=2), references={"a": ["m1", "m2"]})
    assert sorted((e.task_id, e.reference_id) for e in plan) == [("a", "m1"), ("a", "m1"), ("a", "m2"), ("a", "m2")]
    seeds = {(e.task_id, e.repeat): e.seed for e in full}
    assert all(e.seed == seeds[(e.task_id, e.repeat)] for e in plan)  # the same starts as the main collection


def test_a_time_limit_holds_when_its_first_alarm_is_swallowed():
    """A planner that drops the first timeout (as an exception raised inside a __del__ or a GC
    callback is dropped) is still stopped: the alarm fires again until the call returns, and none
    is left pending after it."""
    from mart_dist.rollout.guarded_env import SimulatorTimeout, time_limited

    swallowed, start = [], time.monotonic()

    def looping():
        while time.monotonic() - start < 3:  # then the test fails rather than hangs
            try:
                while time.monotonic() - start < 3:
                    time.sleep(0.01)
            except SimulatorTimeout:
                if swallowed:
                    raise
                swallowed.append(time.monotonic())

    with pytest.raises(SimulatorTimeout, match="within 0.3 s"):
        time_limited(0.3, looping)
    assert len(swallowed) == 1 and time.monotonic() - start < 3
    assert time_limited(0.3, lambda: "done") == "done"
    time.sleep(1.5)  # no stray alarm after the call: this test would die of it
