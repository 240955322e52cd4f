"""Success detection (the agent's judge vs the environment's verifier) and the MLLM trajectory
abstraction. Model answers come from a FAKE endpoint (tests/fake_openai.py: a local HTTP server,
no LLM) or from the scripted detectors below; environments, runner and actors are the real ones."""

import dataclasses
import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import episode_record
from fake_openai import FakeEndpoint

from mart_dist import schemas
from mart_dist.agents.mllm.openai_api import OpenAIChatClient
from mart_dist.agents.mllm_abstraction import AbstractionUnparsable, MllmAbstractor, abstraction_prompt, parse_milestones
from mart_dist.agents.success import judged_success, success_prompt
from mart_dist.config import BenchmarkConfig, CollectConfig, ConfigError, MllmConfig, load_config
from mart_dist.envs import make_env
from mart_dist.envs.babyai.planner import run_bot
from mart_dist.envs.base import Observation
from mart_dist.episode import run_episode
from mart_dist.images import encode_png
from mart_dist.jobs.build_memory import env_kwargs
from mart_dist.jobs.collect import rollout_spec
from mart_dist.records import Step, Task, Trajectory
from mart_dist.rollout.plan import PlannedEpisode, episode_id
from mart_dist.rollout.pool import RolloutPool, usage_totals

SEED = 11


def _task(small_memory) -> Task:
    """The train task with the most sub-tasks (3 in the small memory)."""
    tasks = schemas.read_records("tasks", small_memory / "tasks" / "train.parquet", Task)
    return max(tasks, key=lambda t: len(t.subtasks))


def _expert(task, with_observations=False):
    env = make_env("babyai", **env_kwargs(BenchmarkConfig()))
    observations, actions, success = run_bot(env, task, SEED, 200)
    assert success
    return (env, actions, observations) if with_observations else (env, actions)


class Replay:
    """A scripted stand-in policy: replays the expert's actions whatever the instruction."""

    name = "replay"

    def __init__(self, actions):
        self.actions = list(actions)

    def reset(self, seed):
        pass

    def act(self, instruction, observation, history, reference):
        from mart_dist.agents.base import Decision

        return Decision(self.actions.pop(0) if self.actions else "MoveAhead")


class ScriptedJudge:
    """A stand-in success detector that peeks at the verifier's own progress (no model): it says
    done ``delay`` judgements after the verifier, or always ('eager')."""

    def __init__(self, task, delay=0, eager=False):
        self.task, self.delay, self.eager, self.seen = task, delay, eager, {}

    def __call__(self, instruction, observation):
        if self.eager:
            return True
        done = observation.metadata["subtasks_done"][self.task.subtasks.index(instruction)]
        self.seen[instruction] = self.seen.get(instruction, -1) + 1 if done else -1
        return done and self.seen[instruction] >= self.delay


@pytest.mark.parametrize(
    "answer, verdict",
    [
        ("Answer: True", True),
        ("answer: false.", False),
        ("**Answer:** Yes", True),
        ("Answer: False\nAnswer: True", True),
        ("Answer:True", True),
        ("I think it worked", None),
        ("", None),
    ],
)
def test_judge_verdict_parsing(answer, verdict):
    assert judged_success(answer) is verdict


def test_judge_prompt_shows_feedback_and_inventory_but_not_the_verifier(small_memory):
    env, _ = _expert(_task(small_memory))
    obs = env.reset(_task(small_memory), SEED)
    text = success_prompt("pick up the red ball", obs)
    assert obs.feedback in text and "Current inventory: nothing" in text and '"agent"' in text
    for hidden in ("subtasks_done", "subtask_index", "cells"):
        assert hidden in obs.metadata and hidden not in text
    held = Observation(obs.image, "You hold it.", {"carrying": "red ball 1", "subtasks_done": [True]})
    assert "Current inventory: red ball 1" in success_prompt("pick up the red ball", held)


def test_judge_steers_the_agent_and_the_verifier_keeps_the_record(small_memory):
    task = _task(small_memory)
    env, actions = _expert(task)
    n = len(task.subtasks)
    assert n >= 2
    truthful = run_episode(env, Replay(actions), task, SEED, 200, detector=ScriptedJudge(task))
    assert truthful.success and truthful.steps == len(actions)
    assert sum("complete." in f for f in truthful.feedback) == n  # the default environment announces sub-tasks
    quiet = make_env("babyai", **env_kwargs(BenchmarkConfig()), announce_subtasks=False)
    silent = run_episode(quiet, Replay(actions), task, SEED, 200, detector=ScriptedJudge(task))
    assert silent.success and not any("complete." in f for f in silent.feedback)
    assert (truthful.judge.calls, truthful.judge.false_positives, truthful.judge.false_negatives) == (len(actions), 0, 0)

    late = run_episode(env, Replay(actions), task, SEED, 200, detector=ScriptedJudge(task, delay=1))
    assert late.success  # the agent noticed one step late, the verifier had already counted it
    assert late.judge.false_negatives == n and late.judge.false_positives == 0
    # the agent's sub-task 1 took one step more (the late judgement); the replayed plan is the same
    assert late.subtask_steps[0] == truthful.subtask_steps[0] + 1 and late.steps == truthful.steps

    eager = run_episode(env, Replay(actions), task, SEED, 200, detector=ScriptedJudge(task, eager=True))
    assert eager.steps == n and eager.subtask_steps == [1] * n  # moved on after every single step
    assert not eager.success and eager.judge.calls == n and eager.judge.false_positives >= n - 1


def test_success_detection_needs_the_mllm_agent(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text(json.dumps({"memory_dir": "m", "output_dir": "o", "mllm": {"success_detection": "mllm"}}))
    with pytest.raises(ConfigError, match="mllm.success_detection 'mllm' steers the MLLM agent; policy is 'explorer'"):
        load_config(path, CollectConfig)


# -- MLLM trajectory abstraction ---------------------------------------------------------------


def _trajectory(n=4, images=True) -> Trajectory:
    rng = np.random.default_rng(0)
    steps = [
        Step(
            i,
            f"feedback {i}: you see box {i}",
            "MoveAhead" if i < n - 1 else "",
            json.dumps({"agent": {"x": i}}),
            encode_png(rng.integers(0, 255, (8, 8, 3), dtype=np.uint8)) if images else None,
        )
        for i in range(n)
    ]
    return Trajectory("traj-a", "task-a", "test", "scene-0", "go to the box", "planner", steps)


def _current(task_id="task-b", instruction="pick up the grey box") -> Task:
    return Task(task_id, "test", "babyai", "scene-1", instruction, [instruction], "pickup", ["grey box"], "{}")


GOOD = """Here you go:
2. **The box comes into view**: <Image 2>. <Feedback 2>. Actions: MoveAhead x1.
1. Start of the task: <Image 0>. <Feedback 0>. Actions: MoveAhead, MoveAhead
3. Made-up step: <Image 9>. <Feedback 9>. Actions: -
4) End - <image 3>."""


def test_parse_milestones_validates_indices_and_keeps_recorded_feedback():
    traj = _trajectory()
    milestones, dropped = parse_milestones(GOOD, traj)
    assert [m.step_index for m in milestones] == [0, 2, 3] and dropped == 1
    assert milestones[0].description == "Start of the task" and milestones[0].actions == "MoveAhead, MoveAhead"
    assert milestones[1].description == "The box comes into view" and milestones[1].actions == "MoveAhead x1"
    assert milestones[2].description == "End" and milestones[2].actions == ""
    assert [m.feedback for m in milestones] == [traj.steps[i].feedback for i in (0, 2, 3)]  # never the model's words
    assert all(m.kind == "mllm" for m in milestones) and milestones[1].meta == {"agent": {"x": 2}}
    assert parse_milestones("no list here", traj) == ([], 0)


def test_mllm_abstraction_asks_once_per_trajectory_and_task(tmp_path):
    traj = _trajectory()
    ep = FakeEndpoint(script=[(200, "I cannot tell."), (200, GOOD), (200, GOOD)])
    try:
        client = OpenAIChatClient(MllmConfig(base_url=ep.url, model="fake-vlm", api_key_env=None))
        abstractor = MllmAbstractor(client, "fake-vlm", tmp_path / "cache")
        first = abstractor(traj, _current())
        assert [m.step_index for m in first] == [0, 2, 3] and len(ep.requests) == 2  # the unusable answer asked again
        assert abstractor(traj, _current()) == first and len(ep.requests) == 2  # memo
        again = MllmAbstractor(client, "fake-vlm", tmp_path / "cache")(traj, _current())
        assert again == first and len(ep.requests) == 2  # another actor: read from the cache folder
        assert abstractor(traj, _current("task-c")) == first and len(ep.requests) == 2  # same prompt, same answer
        other_task = abstractor(traj, _current("task-d", "go to the red ball"))
        assert len(ep.requests) == 3 and [m.step_index for m in other_task] == [0, 2, 3]
    finally:
        ep.close()
    content = ep.requests[0]["body"]["messages"][0]["content"]
    assert content[0]["text"] == abstraction_prompt(traj, _current()) and "pick up the grey box" in content[0]["text"]
    assert sum(part["type"] == "image_url" for part in content) == len(traj.steps)
    assert len(list((tmp_path / "cache").glob("*.json"))) == 2 and not list((tmp_path / "cache").glob(".*"))


def test_mllm_abstraction_that_stays_unusable_is_an_infra_error(tmp_path):
    ep = FakeEndpoint(script=[(200, "1. Somewhere: <Image 7>."), (200, "nothing useful")])
    try:
        client = OpenAIChatClient(MllmConfig(base_url=ep.url, model="fake-vlm", api_key_env=None))
        abstractor = MllmAbstractor(client, "fake-vlm", tmp_path / "cache")
        for _ in range(2):  # the second episode with this pair fails alike, without asking again
            with pytest.raises(AbstractionUnparsable, match=r"traj-a for task task-b: 2 answers .* 0\.\.3"):
                abstractor(_trajectory(), _current())
    finally:
        ep.close()
    assert len(ep.requests) == 2 and abstractor.dropped == 1
    assert not (tmp_path / "cache").exists()  # nothing cached


# -- the whole MLLM agent on the rollout actors --------------------------------------------------


class Agent:
    """Fake model answers by prompt kind: planning replays the expert, the judge says True right
    after the expert's actions that completed a sub-task, the abstraction names steps 0 and 2."""

    def __init__(self, actions, completing: set[int]):
        self.plan, self.completing, self.step, self.kinds, self.judged = list(actions), completing, -1, [], []

    def __call__(self, body):
        text = body["messages"][0]["content"][0]["text"]
        kind = text[1 : text.index("]")]
        self.kinds.append(kind)
        if kind == "planning":
            self.step += 1
            return 200, f"Reasoning: as planned.\nAction: {self.plan[self.step % len(self.plan)]}"
        if kind == "success":
            self.judged.append(text)
            return 200, f"Answer: {self.step % len(self.plan) in self.completing}"
        if kind == "abstraction":
            return 200, "1. Start: <Image 0>. <Feedback 0>. Actions: MoveAhead\n2. Turn: <Image 2>. <Feedback 2>. Actions: Take"
        return 200, "It worked."


def test_mllm_agent_with_judge_and_abstraction_on_actors(small_memory, tmp_path, ray_local):
    task = _task(small_memory)
    _, actions, observations = _expert(task, with_observations=True)
    progress = [sum(o.metadata["subtasks_done"]) for o in observations]
    completing = {i for i in range(len(actions)) if progress[i + 1] > progress[i]}
    assert len(completing) == len(task.subtasks)
    memory = schemas.read_records("memory", small_memory / "memory" / "train.parquet", Trajectory)
    ref = next(t.traj_id for t in memory if t.task_id == task.task_id)
    plan = [PlannedEpisode(episode_id(task.task_id, ref, r, SEED), task.task_id, ref, r, SEED) for r in range(2)]
    agent = Agent(actions, completing)
    ep = FakeEndpoint(responder=agent)
    try:
        cfg = CollectConfig.model_validate(
            {
                "memory_dir": str(small_memory),
                "output_dir": str(tmp_path / "out"),
                "split": "train",
                "policy": "mllm",
                "abstraction": "mllm",
                "mllm": {"base_url": ep.url, "model": "fake-vlm", "api_key_env": None, "success_detection": "mllm"},
                "ray": {"num_actors": 1, "actor_num_cpus": 0.5},
                "mlflow": {"enabled": False},
                "max_in_flight_per_actor": 1,
                "episode": {"horizon_per_subtask": 200},
            }
        )
        rows, _ = RolloutPool(rollout_spec(cfg)).run(plan, cfg.output_dir)
    finally:
        ep.close()
    assert [r.status for r in rows] == ["success", "success"]
    assert agent.kinds.count("abstraction") == 1  # both repeats share one abstraction
    assert len(list((tmp_path / "out" / "abstractions").glob("*.json"))) == 1
    planning = next(r["body"] for r in ep.requests if r["body"]["messages"][0]["content"][0]["text"].startswith("[planning]"))
    assert "1. Start; feedback:" in planning["messages"][0]["content"][0]["text"]  # the MLLM's milestones reach the agent
    totals = usage_totals(rows)
    assert totals["mllm_requests"] == len(ep.requests) and totals["mllm_prompt_tokens"] == 11 * len(ep.requests)
    assert totals["judge_calls"] == agent.kinds.count("success") == sum(r.steps for r in rows)
    assert totals["judge_false_positives"] == totals["judge_false_negatives"] == 0
    assert not any("complete." in t for t in agent.judged)  # the environment did not announce sub-tasks to the judge
    table = pq.read_table(next((tmp_path / "out" / "episodes").glob("*.parquet")))
    assert table.schema.field("mllm").type.num_fields == 7


def test_episodes_v2_files_read_as_v3_with_null_usage(tmp_path):
    row = {
        "episode_id": "e",
        "task_id": "t",
        "subtask_index": None,
        "reference_id": None,
        "repeat": 0,
        "seed": 1,
        "status": "success",
        "success": True,
        "subtask_successes": [True],
        "steps": 3,
        "subtask_steps": [3],
        "actions": ["a"],
        "feedback": ["f"],
        "start_image": None,
        "images": None,
        "policy": "explorer",
        "env": "babyai",
        "attempts": 1,
        "error": None,
        "wall_time_s": 0.1,
        "worker_id": "w",
        "mllm": None,
    }
    table = schemas.to_arrow("episodes", [row]).drop_columns(["mllm"])
    meta = {**schemas.spec("episodes").with_metadata().metadata, b"mart_dist.version": b"2"}
    pq.write_table(table.replace_schema_metadata(meta), tmp_path / "old.parquet")
    read = schemas.read_table("episodes", tmp_path / "old.parquet").to_pylist()
    assert read[0]["mllm"] is None and read[0]["steps"] == 3


def test_summary_reports_spend_and_judge_disagreement():
    from mart_dist.jobs.collect import CollectSummary, format_summary

    s = CollectSummary(
        10,
        0,
        10,
        10,
        0.5,
        0.5,
        0.0,
        3,
        2,
        1.0,
        1.0,
        10.0,
        0,
        mllm_requests=40,
        mllm_prompt_tokens=9000,
        mllm_completion_tokens=800,
        judge_calls=20,
        judge_false_positives=1,
        judge_false_negatives=3,
    )
    text = format_summary(s)
    assert s.judge_disagreement_rate == pytest.approx(0.2)
    assert "MLLM requests          40 (9,000 input, 800 output tokens)" in text
    assert "0.200 of 20 judgements disagree (1 said done too early, 3 missed a done sub-task)" in text
    assert "judge" not in format_summary(CollectSummary(1, 0, 1, 1, 0.5, 0.5, 0.0, 0, 1, 0.0, 1.0, 1.0, 0))


def test_infra_errors_are_counted_by_cause():
    from mart_dist.jobs.collect import infra_causes

    errors = [
        "attempt 1: AbstractionUnparsable: abstraction of t ...",
        "attempt 1: TimeoutError: step; attempt 2: MllmUnavailable: 503",
        "attempt 1: AbstractionUnparsable: again",
        "actor died 3 times: RayActorError",
    ]
    rows = [dataclasses.replace(episode_record("t", None, False, "infra_error"), error=e) for e in errors]
    rows.append(episode_record("t", None, False))
    assert infra_causes(rows) == {"AbstractionUnparsable": 2, "MllmUnavailable": 1, "actor died 3 times": 1}


def test_image_limits_keep_an_evenly_spaced_subset():
    from mart_dist.agents.base import Reference, evenly
    from mart_dist.agents.mllm_abstraction import shown_steps

    assert evenly(list(range(10)), 4) == [0, 3, 6, 9] and evenly([1, 2], 5) == [1, 2] and evenly([1, 2, 3], None) == [1, 2, 3]
    traj = _trajectory(n=6)
    milestones, _ = parse_milestones("\n".join(f"{i + 1}. m{i}: <Image {i}>." for i in range(6)), traj)
    ref = Reference.of(traj, milestones, max_images=3)
    assert [png is not None for png in ref.images] == [True, False, True, False, False, True]
    assert shown_steps(traj, 3) == [0, 2, 5]
    text = abstraction_prompt(traj, _current(), max_images=3)
    assert text.count("(not shown)") == 3 and "<Image 2>, <Feedback 2>" in text and "<Image 1> (not shown)" in text
