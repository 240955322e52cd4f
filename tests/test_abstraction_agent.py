import numpy as np
import pytest

from mart_dist.abstraction import MilestoneAbstractor, compress_actions, mentions
from mart_dist.agents.base import Reference
from mart_dist.agents.explorer import ReferenceFollowingExplorer, parse_instruction
from mart_dist.config import BenchmarkConfig, EpisodeConfig, ExplorerConfig
from mart_dist.envs import make_env
from mart_dist.envs.babyai.benchmark import generate_benchmark
from mart_dist.envs.babyai.planner import run_bot
from mart_dist.envs.capabilities import capabilities
from mart_dist.episode import run_episode
from mart_dist.jobs.reference_effect import same_scene_reference, similar_text_reference
from mart_dist.records import Step, Trajectory

BABYAI = capabilities("babyai")


def test_compress_actions():
    assert compress_actions(["MoveAhead"] * 3 + ["RotateLeft_90", "MoveAhead"]) == "MoveAhead x3, RotateLeft_90, MoveAhead"
    assert compress_actions([]) == ""


def test_mentions_needs_an_instance_id():
    assert mentions("You see: red ball 2 (1 ahead).", "red ball")
    assert not mentions("You see: red box 1.", "red ball") and not mentions("the red ball", "red ball")


def _memory(tasks, env, seed=1):
    out = []
    for t in tasks:
        obs, actions, ok = run_bot(env, t, seed, 256)
        assert ok
        steps = [Step(i, o.feedback, actions[i] if i < len(actions) else "", o.metadata_json()) for i, o in enumerate(obs)]
        out.append(Trajectory(f"{t.task_id}-bot", t.task_id, t.split, t.scene_id, t.instruction, "bot", steps))
    return out


@pytest.fixture(scope="module")
def bench():
    return generate_benchmark(BenchmarkConfig(train_scenes=1, test_scenes=8))


@pytest.fixture(scope="module")
def memory(bench):
    env = make_env("babyai")
    return _memory(bench["test"], env)


def test_milestones_keep_interactions_subtasks_target_and_ends(bench, memory):
    ab = MilestoneAbstractor()
    long = [(task, traj) for task, traj in zip(bench["test"], memory) if traj.n_steps > 10]
    assert len(long) >= 3  # the benchmark has long expert trajectories to abstract
    assert all(len(ab(traj, task)) < traj.n_steps / 2 for task, traj in long)  # it abstracts
    for task, traj in zip(bench["test"], memory):
        ms = ab(traj, task)
        idx = [m.step_index for m in ms]
        assert idx == sorted(set(idx)) and idx[0] == 0 and idx[-1] == traj.n_steps
        interactions = [s.index for s in traj.steps if s.action.split(" ")[0] in ("Take", "Put", "Open", "Close")]
        assert set(interactions) <= set(idx)
        assert sum("subtask" in m.kind for m in ms) == len(task.subtasks)
        assert any("target_seen" in m.kind for m in ms)  # the expert saw its own target
        # overarching actions cover the trajectory exactly once
        total = sum(int(p.split(" x")[1]) if " x" in p else 1 for m in ms for p in m.actions.split(", ") if p)
        assert total == traj.n_steps


def test_abstraction_depends_on_the_current_task(bench, memory):
    ab = MilestoneAbstractor()
    traj, own = memory[0], bench["test"][0]
    other = next(t for t in bench["test"] if not set(t.targets) & set(own.targets) and t.scene_id == own.scene_id)
    own_seen = [m.description for m in ab(traj, own) if "target_seen" in m.kind]
    other_seen = [m.description for m in ab(traj, other) if "target_seen" in m.kind]
    assert own_seen != other_seen


def test_parse_instruction():
    g = parse_instruction("put the red ball next to the blue box", BABYAI)
    assert (g.kind, g.target, g.fixed) == ("put_next", "red ball", "blue box")
    assert parse_instruction("open the grey door", BABYAI).target == "grey door"
    with pytest.raises(ValueError, match="cannot read"):
        parse_instruction("make me a sandwich", BABYAI)


def test_the_explorer_refuses_a_backend_without_a_grid_map():
    from mart_dist.errors import InputError

    with pytest.raises(InputError, match="'ai2thor' has neither"):
        ReferenceFollowingExplorer(ExplorerConfig(), capabilities("ai2thor"))


def test_explorer_is_seeded():
    bench = generate_benchmark(BenchmarkConfig(train_scenes=1, test_scenes=2))
    env, pol = make_env("babyai"), ReferenceFollowingExplorer(ExplorerConfig(epsilon=0.2), BABYAI)
    runs = [run_episode(env, pol, bench["test"][1], s, 40).actions for s in (4, 4, 5)]
    assert runs[0] == runs[1] and runs[0] != runs[2]


@pytest.mark.slow
def test_reference_changes_success_the_right_way():
    """Same-scene reference that saw the target > no reference > similar text from another scene,
    in mean steps (failures counted at the limit) over a fixed sample of test tasks."""
    bench = generate_benchmark(BenchmarkConfig(train_scenes=1, test_scenes=10))
    env = make_env("babyai")
    memory = _memory(bench["test"], env)
    explorer = ReferenceFollowingExplorer(ExplorerConfig(), BABYAI)
    horizon = EpisodeConfig().horizon_per_subtask
    ab = MilestoneAbstractor()
    steps = {"none": [], "same": [], "other": []}
    for task in bench["test"]:
        refs = {"none": None, "same": same_scene_reference(task, memory), "other": similar_text_reference(task, memory)}
        for name, traj in refs.items():
            ref = Reference(traj.traj_id, traj.instruction, ab(traj, task)) if traj else None
            for seed in range(3):
                r = run_episode(env, explorer, task, 100 + seed, horizon, (lambda t, k, o, ref=ref: ref) if ref else None)
                steps[name].append(r.steps if r.success else horizon * len(task.subtasks))
    mean = {k: float(np.mean(v)) for k, v in steps.items()}
    assert mean["same"] < mean["none"] < mean["other"], mean
