import numpy as np
import pytest

from mart_dist.config import BenchmarkConfig
from mart_dist.envs import Environment, make_env
from mart_dist.envs.babyai.benchmark import generate_benchmark, instruction_overlap
from mart_dist.envs.babyai.env import parse_action
from mart_dist.envs.babyai.planner import run_bot


@pytest.mark.parametrize(
    "text, parsed",
    [
        ("MoveAhead", ("forward", ())),
        ("  move ahead. ", ("forward", ())),
        ("RotateLeft_90", ("rotate", ("left", "90"))),
        ("rotate right_90", ("rotate", ("right", "90"))),
        ("RotateRight_45", ("rotate", ("right", "45"))),
        ("Take  Red Ball 1.", ("take", ("red ball 1",))),
        ("Put red ball 1 next to blue box 2", ("put_next", ("red ball 1", "blue box 2"))),
        ("put red ball 1 down", ("put", ("red ball 1",))),
        ("Open grey door 2!", ("open", ("grey door 2",))),
        ("dance", None),
        ("Take the ball", None),
    ],
)
def test_parse_action(text, parsed):
    assert parse_action(text) == parsed


@pytest.fixture
def env():
    e = make_env("babyai")
    yield e
    e.close()


def test_protocol_and_observation(env, smoke_benchmark):
    assert isinstance(env, Environment)
    task = smoke_benchmark["test"][0]
    obs = env.reset(task, seed=1)
    assert obs.image.dtype == np.uint8 and obs.image.shape == (112, 112, 3)  # 2x2 panorama of 56px views
    assert obs.feedback.startswith("You look around") and "You are holding nothing." in obs.feedback
    assert {"agent", "visible", "cells", "carrying"} <= set(obs.metadata)
    assert env.mission_surface() == task.instruction  # BabyAI's own surface form agrees


def test_invalid_actions_are_failed_steps_not_exceptions(env, smoke_benchmark):
    task = smoke_benchmark["test"][0]
    start = dict(env.reset(task, seed=1).metadata["agent"])
    some_object = next(i for i in env._ids.values() if "door" not in i)
    for action, why in [
        ("jump over the wall", "cannot parse action"),
        ("RotateLeft_45", "only rotate by 90"),
        ("Take purple unicorn 1", "no object 'purple unicorn 1'"),
        (f"Put {some_object}", "not holding it"),
    ]:
        obs, info = env.step(action)
        assert not info.valid and why in info.error and why in obs.feedback
        assert obs.metadata["agent"] == start  # nothing moved
    # walk into the wall: MoveAhead until it is refused
    for _ in range(12):
        obs, info = env.step("MoveAhead")
        if not info.valid:
            break
    assert not info.valid and "blocked by" in info.error


def test_take_and_open_need_the_object_in_front(env, smoke_benchmark):
    task = smoke_benchmark["test"][0]
    obs = env.reset(task, seed=3)
    ids = [o["id"] for o in obs.metadata["visible"]]
    door = next(i for i in ids if "door" in i)
    thing = next((i for i in ids if "door" not in i), None)
    obs, info = env.step(f"Take {door}")
    assert not info.valid and ("doors cannot be picked up" in info.error or "not directly in front" in info.error)
    if thing:
        front = env.level.grid.get(*env.level.front_pos)
        if front is None or env._ids.get(front) != thing:
            _, info = env.step(f"Take {thing}")
            assert not info.valid and "not directly in front" in info.error
    _, info = env.step(f"Open {thing or door}") if thing else env.step(f"Close {door}")
    assert not info.valid


def test_benchmark_is_deterministic_and_seed_dependent():
    cfg = BenchmarkConfig(train_scenes=3, test_scenes=2, tasks_per_scene=3)
    a, b = generate_benchmark(cfg), generate_benchmark(cfg)
    assert a == b
    c = generate_benchmark(cfg.model_copy(update={"seed": 1}))
    assert [t.spec for t in c["train"]] != [t.spec for t in a["train"]]
    train_scenes = {t.scene_id for t in a["train"]}
    assert not train_scenes & {t.scene_id for t in a["test"]}
    assert len({t.spec for t in a["test"]}) == len(a["test"])


def test_instructions_repeat_across_scenes():
    tasks = generate_benchmark(BenchmarkConfig(train_scenes=30, test_scenes=1))["train"]
    assert instruction_overlap([t.instruction for t in tasks], [t.scene_id for t in tasks]) > 0.3
    per_scene = {}
    for t in tasks:
        per_scene.setdefault(t.scene_id, []).append(t)
    assert all(len(v) > 1 for v in per_scene.values())


def test_episodes_are_deterministic_given_seed(env, smoke_benchmark):
    task = smoke_benchmark["train"][2]
    o1, a1, s1 = run_bot(env, task, 11, 256)
    o2, a2, s2 = run_bot(env, task, 11, 256)
    assert a1 == a2 and [o.feedback for o in o1] == [o.feedback for o in o2]
    assert all(np.array_equal(x.image, y.image) for x, y in zip(o1, o2))
    starts = {tuple(env.reset(task, s).metadata["agent"].values()) for s in range(8)}
    assert len(starts) > 1  # the start pose is random per episode seed


def test_a_planner_move_no_text_action_says_drops_the_task(env, smoke_benchmark, monkeypatch):
    """The bot picking up while facing nothing (a no-op in minigrid, seen in a 8,000-task build):
    the planner gives up on that task (dropped with its reason), not a bug that stops the build."""
    from mart_dist.envs.babyai import planner
    from mart_dist.errors import PlannerGaveUp

    class FacingNothingBot:
        def __init__(self, level):
            self.level = level

        def replan(self):
            lv = self.level
            return lv.actions.left if lv.grid.get(*lv.front_pos) is not None else lv.actions.pickup

    task = smoke_benchmark["train"][0]
    monkeypatch.setattr(planner, "BabyAIBot", FacingNothingBot)
    with pytest.raises(PlannerGaveUp, match=f"{task.task_id}: the planner chose 'pickup'"):
        run_bot(env, task, 3, 256)


def test_planner_trajectory_replays_to_verifier_success(env, smoke_benchmark):
    """A recorded planner trajectory, replayed as text in a fresh env, succeeds by BabyAI's verifier
    at exactly its last action and not before."""
    for task in smoke_benchmark["test"]:
        _, actions, success = run_bot(env, task, 5, 256)
        assert success
        fresh = make_env("babyai")
        fresh.reset(task, 5)
        for i, a in enumerate(actions):
            _, info = fresh.step(a)
            assert info.valid, (task.task_id, a, info.error)
            assert info.success == (i == len(actions) - 1)
        assert all(info.subtasks_done) and len(info.subtasks_done) == len(task.subtasks)


def test_ids_are_stable_within_a_scene(env, smoke_benchmark):
    task = smoke_benchmark["test"][0]
    env.reset(task, 1)
    first = {o.cur_pos: i for o, i in env._ids.items()}
    env.reset(task, 2)
    assert {o.cur_pos: i for o, i in env._ids.items()} == first


def test_room_colours_tint_the_floor_and_leave_the_layout_alone():
    """Homes with a visual identity (the default): each room's floor colour is fixed by the scene
    seed; the grey variant (room_colours: false) has the same layouts."""
    import json

    from mart_dist.config import BenchmarkConfig
    from mart_dist.envs.babyai.benchmark import generate_benchmark
    from mart_dist.envs.babyai.env import BabyAIEnv

    coloured = generate_benchmark(BenchmarkConfig(train_scenes=3, test_scenes=1))["train"]
    grey = generate_benchmark(BenchmarkConfig(train_scenes=3, test_scenes=1, room_colours=False))["train"]
    for a, b in zip(coloured, grey):
        spec_a, spec_b = json.loads(a.spec), json.loads(b.spec)
        assert {k: v for k, v in spec_a.items() if k != "floors"} == spec_b and "floors" not in spec_b
    floors = {t.scene_id: json.dumps(json.loads(t.spec)["floors"]) for t in coloured}
    assert len(set(floors.values())) == 3  # one palette per scene, shared by its tasks
    env = BabyAIEnv()
    task = coloured[0]
    spec = json.loads(task.spec)
    i, j = spec["start_room"]
    start_colour = spec["floors"][j][i]
    tinted = env.reset(task, 5).image
    assert (tinted.reshape(-1, 3) == start_colour).all(axis=1).sum() > 50  # the start room's floor shows its colour
    plain = BabyAIEnv().reset(grey[0], 5).image
    assert not (plain.reshape(-1, 3) == start_colour).all(axis=1).any()
    changed = (tinted != plain).any(axis=-1)
    assert changed.any() and (plain[changed] == 76).all()  # only lit floor pixels change; objects, walls, lines stay


def _seen_by_view_coords(lv) -> list[tuple[int, int]]:
    """What the agent sees, the slow and obvious way: every world cell near the agent asked for its
    view coordinates (minigrid's get_view_coords) and kept when they are in view and visible."""
    _, vis = lv.gen_obs_grid()
    n, (ax, ay), out = lv.agent_view_size, lv.agent_pos, []
    for y in range(max(0, ay - n), min(lv.grid.height, ay + n + 1)):
        for x in range(max(0, ax - n), min(lv.grid.width, ax + n + 1)):
            v = lv.get_view_coords(x, y)
            if 0 <= v[0] < n and 0 <= v[1] < n and vis[v[0], v[1]]:
                out.append((x, y))
    return out


@pytest.mark.parametrize("room_colours", [True, False])
def test_what_the_agent_sees_and_its_render_are_minigrids_own(room_colours):
    """The observation is built from one gen_obs_grid per view: the cells it lists are those
    minigrid's get_view_coords finds, in row order, and the render is get_pov_render's (then
    tinted), at every step of random walks through coloured and grey homes."""
    from mart_dist.envs.babyai.env import BabyAIEnv

    tasks = generate_benchmark(BenchmarkConfig(train_scenes=3, test_scenes=1, room_colours=room_colours))["train"]
    rng = np.random.default_rng(0)
    env = BabyAIEnv()
    for task in tasks[:4]:
        env.reset(task, int(rng.integers(1000)))
        for _ in range(40):
            lv = env.level
            view = lv.gen_obs_grid()
            assert env._view_cells(view[1]) == _seen_by_view_coords(lv)
            if not room_colours:
                assert np.array_equal(env._pov(view), lv.get_pov_render(env.tile_size))
            obs, _ = env.step(str(rng.choice(["MoveAhead", "RotateLeft_90", "RotateRight_90"])))
            assert [c[:2] for c in obs.metadata["cells"]] == [list(c) for c in _seen_by_view_coords(lv)]


@pytest.mark.parametrize("room_colours", [True, False])
def test_a_step_image_drawn_late_is_the_one_seen_then(room_colours):
    """A step's image is drawn on first use: drawn after the episode (doors opened, objects
    carried and dropped, the agent elsewhere) it equals the render made at the step itself."""
    from mart_dist.envs.babyai.env import BabyAIEnv

    tasks = generate_benchmark(BenchmarkConfig(train_scenes=3, test_scenes=1, room_colours=room_colours))["train"]
    env, checked = BabyAIEnv(), 0
    for task in tasks[:6]:
        _, actions, _ = run_bot(make_env("babyai"), task, 3, 256)
        env.reset(task, 3)
        seen = []
        for a in actions:
            obs, _ = env.step(a)
            seen.append((obs, env._pov(env.level.gen_obs_grid())))
        checked += sum(a.startswith(("Open", "Pick", "Put")) for a in actions)
        assert all(np.array_equal(obs.image, now) for obs, now in seen), task.task_id
    assert checked > 0  # the episodes changed the world after some of their views
