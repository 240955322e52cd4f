"""The ai2thor backend on recorded metadata (ai2thor's documented ``event.metadata`` fields).

The Unity build cannot be downloaded on CI machines, so the live test is marked ``ai2thor`` and
runs only where a build is present (``MART_AI2THOR_LIVE=1``). The controller in the other tests
is a recording stand-in: it replays metadata and records the calls it receives; it says so.
"""

import copy
import os

import numpy as np
import pytest

from mart_dist.envs.ai2thor.env import (
    ThorBuildMissing,
    ThorEnv,
    Tracked,
    assign_ids,
    feedback_text,
    parse_action,
    subtask_done,
    to_thor,
)
from mart_dist.envs.ai2thor.planner import facing, interaction_script, plan_path
from mart_dist.envs.ai2thor.tasks import TaskFileError, load_tasks


def _obj(oid, otype, **kw):
    base = {
        "objectId": oid,
        "objectType": otype,
        "visible": False,
        "distance": 3.0,
        "position": {"x": 0.0, "y": 0.9, "z": 0.0},
        "isPickedUp": False,
        "isOpen": False,
        "openable": False,
        "isToggled": False,
        "isSliced": False,
        "isDirty": False,
        "dirtyable": False,
        "isCooked": False,
        "temperature": "RoomTemp",
        "parentReceptacles": None,
        "receptacleObjectIds": None,
    }
    base.update(kw)
    return base


META = {
    "sceneName": "FloorPlan1",
    "lastActionSuccess": True,
    "errorMessage": "",
    "agent": {"position": {"x": 0.0, "y": 0.9, "z": 0.0}, "rotation": {"x": 0, "y": 0, "z": 0}, "cameraHorizon": 0},
    "inventoryObjects": [],
    "objects": [
        _obj(
            "Mug|+01.00|+00.90|-01.50",
            "Mug",
            visible=True,
            distance=0.8,
            position={"x": 1.0, "y": 0.9, "z": -1.5},
            dirtyable=True,
            isDirty=True,
            parentReceptacles=["CounterTop|+01.00|+00.90|-01.50"],
        ),
        _obj("Mug|-02.00|+00.90|+01.00", "Mug", distance=2.5),
        _obj("CounterTop|+01.00|+00.90|-01.50", "CounterTop", visible=True, distance=0.9),
        _obj("Fridge|-02.10|+00.00|+01.00", "Fridge", openable=True),
        _obj("Microwave|-01.50|+01.10|-01.00", "Microwave", openable=True),
        _obj("SinkBasin|+02.00|+00.80|+00.50", "SinkBasin"),
        _obj("Faucet|+02.10|+01.00|+00.50", "Faucet"),
        _obj("CoffeeMachine|+01.50|+00.90|+00.50", "CoffeeMachine", visible=True, distance=1.4),
        _obj("Apple|+00.50|+00.95|+00.50", "Apple"),
    ],
}


def test_parse_action_is_robust_to_case_spacing_and_punctuation():
    assert parse_action("  moveahead. ") == ("MoveAhead", ())
    assert parse_action("Rotate Left_90") == ("Rotate", ("left", "90"))
    assert parse_action("RotateRight") == ("Rotate", ("right",))
    assert parse_action("LookDown") == ("Look", ("down",))
    assert parse_action("Take Mug 1!") == ("Take", ("mug 1",))
    assert parse_action("Put  Mug 1 in CoffeeMachine 1") == ("Put", ("mug 1", "coffeemachine 1"))
    assert parse_action("put mug 2 on countertop 1") == ("Put", ("mug 2", "countertop 1"))
    assert parse_action("Toggle On Faucet 1") == ("ToggleOn", ("faucet 1",))
    assert parse_action("fly away") is None


def test_ids_are_numbered_per_type_in_object_id_order():
    ids = assign_ids(META["objects"])
    assert ids["mug 1"] == "Mug|+01.00|+00.90|-01.50" and ids["mug 2"] == "Mug|-02.00|+00.90|+01.00"
    assert ids["coffeemachine 1"].startswith("CoffeeMachine")
    shuffled = assign_ids(list(reversed(META["objects"])))
    assert shuffled == ids  # stable whatever order the simulator lists objects in


@pytest.mark.parametrize(
    "text,call",
    [
        ("MoveAhead", {"action": "MoveAhead"}),
        ("RotateLeft_90", {"action": "RotateLeft", "degrees": 90}),
        ("RotateRight", {"action": "RotateRight", "degrees": 90}),
        ("LookUp", {"action": "LookUp", "degrees": 30}),
        ("LookDown_15", {"action": "LookDown", "degrees": 15}),
        ("Take Mug 1", {"action": "PickupObject", "objectId": "Mug|+01.00|+00.90|-01.50"}),
        ("Put Mug 1 in Fridge 1", {"action": "PutObject", "objectId": "Fridge|-02.10|+00.00|+01.00"}),
        ("Open Fridge 1", {"action": "OpenObject", "objectId": "Fridge|-02.10|+00.00|+01.00"}),
        ("Close Microwave 1", {"action": "CloseObject", "objectId": "Microwave|-01.50|+01.10|-01.00"}),
        ("ToggleOn Faucet 1", {"action": "ToggleObjectOn", "objectId": "Faucet|+02.10|+01.00|+00.50"}),
        ("ToggleOff Microwave 1", {"action": "ToggleObjectOff", "objectId": "Microwave|-01.50|+01.10|-01.00"}),
        ("Slice Apple 1", {"action": "SliceObject", "objectId": "Apple|+00.50|+00.95|+00.50"}),
    ],
)
def test_every_action_maps_to_its_thor_call(text, call):
    assert to_thor(*parse_action(text), assign_ids(META["objects"]), rotate_step=90) == call


def test_unknown_object_id_is_named():
    with pytest.raises(KeyError, match="no object 'mug 9'"):
        to_thor(*parse_action("Take Mug 9"), assign_ids(META["objects"]), 90)


def test_feedback_lists_visible_objects_with_ids_and_the_last_result():
    ids = assign_ids(META["objects"])
    text = feedback_text(META, ids, "Take Mug 1")
    assert text.startswith("Take Mug 1: done.")
    assert "Mug 1 (0.8 m, dirty)" in text and "Countertop 1 (0.9 m)" in text and "Coffeemachine 1 (1.4 m)" in text
    assert "Mug 2" not in text and "You hold nothing." in text
    failed = dict(META, lastActionSuccess=False, errorMessage="Object is too far away")
    failed["inventoryObjects"] = [{"objectId": "Apple|+00.50|+00.95|+00.50", "objectType": "Apple"}]
    text = feedback_text(failed, ids, "Take Mug 2")
    assert "Take Mug 2: failed (Object is too far away)." in text and "You hold Apple 1." in text


def _with(meta, oid, **kw):
    m = copy.deepcopy(meta)
    for o in m["objects"]:
        if o["objectId"] == oid:
            o.update(kw)
    return m


MUG, FRIDGE, MICRO, SINK = (
    META["objects"][0]["objectId"],
    META["objects"][3]["objectId"],
    META["objects"][4]["objectId"],
    META["objects"][5]["objectId"],
)


def test_success_rules_true_and_false():
    t = Tracked()
    nav = {"kind": "navigate", "object": "Mug"}
    assert subtask_done(nav, META, t, nav_distance=1.0)
    assert not subtask_done(nav, _with(META, MUG, distance=1.2), t, nav_distance=1.0)
    assert not subtask_done(nav, _with(META, MUG, visible=False), t)
    pick = {"kind": "pickup", "object": "Mug"}
    assert not subtask_done(pick, META, t)
    assert subtask_done(pick, dict(META, inventoryObjects=[{"objectId": MUG, "objectType": "Mug"}]), t)
    put = {"kind": "put", "object": "Mug", "receptacle": "CoffeeMachine"}
    assert not subtask_done(put, META, t)
    assert subtask_done(put, _with(META, MUG, parentReceptacles=["CoffeeMachine|+01.50|+00.90|+00.50"]), t)
    clean = {"kind": "clean", "object": "Mug"}
    assert not subtask_done(clean, META, t)
    assert subtask_done(clean, _with(META, MUG, isDirty=False), t)
    cool = {"kind": "cool", "object": "Mug"}
    assert not subtask_done(cool, META, t)
    assert subtask_done(cool, _with(META, MUG, temperature="Cold"), t)
    heat = {"kind": "heat", "object": "Mug"}
    assert not subtask_done(heat, META, t)
    assert subtask_done(heat, _with(META, MUG, temperature="Hot"), t)
    with pytest.raises(ValueError, match="unknown ai2thor sub-task kind"):
        subtask_done({"kind": "dance", "object": "Mug"}, META, t)


def test_tracked_appliances_count_for_objects_without_the_state():
    apple = "Apple|+00.50|+00.95|+00.50"
    t = Tracked()
    in_open_fridge = _with(_with(META, apple, parentReceptacles=[FRIDGE]), FRIDGE, isOpen=True)
    t.update(in_open_fridge)
    assert not subtask_done({"kind": "cool", "object": "Apple"}, in_open_fridge, t)  # the door is open
    closed = _with(in_open_fridge, FRIDGE, isOpen=False)
    t.update(closed)
    assert subtask_done({"kind": "cool", "object": "Apple"}, closed, t)
    in_sink = _with(_with(META, apple, parentReceptacles=[SINK]), "Faucet|+02.10|+01.00|+00.50", isToggled=True)
    t.update(in_sink)
    assert subtask_done({"kind": "clean", "object": "Apple"}, in_sink, t)
    running = _with(_with(META, apple, parentReceptacles=[MICRO]), MICRO, isToggled=True)
    t.update(running)
    assert subtask_done({"kind": "heat", "object": "Apple"}, running, t)


class RecordingController:
    """A stand-in for ai2thor's Controller (the Unity build cannot run here): it replays recorded
    metadata and records every call, to test ThorEnv's control flow. Not a simulator."""

    def __init__(self, meta):
        self.meta, self.calls, self.stopped = meta, [], False
        self.last_event = self._event(meta)

    def _event(self, meta):
        class Event:
            pass

        e = Event()
        e.metadata, e.frame = meta, np.zeros((4, 4, 3), np.uint8)
        return e

    def step(self, **call):
        self.calls.append(call)
        meta = copy.deepcopy(self.meta)
        if call["action"] == "GetReachablePositions":
            meta["actionReturn"] = [{"x": 0.0, "y": 0.9, "z": 0.0}, {"x": 0.25, "y": 0.9, "z": 0.0}]
        if call["action"] == "PickupObject":
            meta["inventoryObjects"] = [{"objectId": call["objectId"], "objectType": "Mug"}]
            self.meta = meta
        self.last_event = self._event(meta)
        return self.last_event

    def reset(self, scene):
        self.calls.append({"action": "reset", "scene": scene})

    def stop(self):
        self.stopped = True


def _env_with(controller):
    env = ThorEnv()
    env.controller = controller
    return env


def test_env_runs_subtasks_in_order_with_text_actions(tmp_path):
    path = tmp_path / "tasks.yaml"
    path.write_text("tasks:\n  - {id: t1, scene: FloorPlan1, type: pick_and_place, object: Mug, receptacle: CoffeeMachine}\n")
    task = load_tasks(path)[0]
    ctrl = RecordingController(META)
    env = _env_with(ctrl)
    obs = env.reset(task, seed=3)
    assert ctrl.calls[0] == {"action": "reset", "scene": "FloorPlan1"} and ctrl.calls[2]["action"] == "Teleport"
    assert "Mug 1" in obs.feedback and obs.image.shape == (4, 4, 3)
    bad, info = env.step("Dance wildly")
    assert not info.valid and "not an action" in bad.feedback and ctrl.calls[-1]["action"] == "Teleport"  # nothing sent
    _, info = env.step("Take Mug 1")
    assert ctrl.calls[-1] == {"action": "PickupObject", "objectId": MUG}
    assert info.subtask_done and info.subtask_index == 0 and info.subtasks_done == [True, False] and not info.success
    env.close()
    assert ctrl.stopped and env.controller is None


def test_missing_build_is_a_clear_error():
    """The real ai2thor package, with no Unity build on this machine (none can be downloaded here)."""
    pytest.importorskip("ai2thor")
    if os.environ.get("MART_AI2THOR_LIVE") == "1":
        pytest.skip("a build is installed here")
    with pytest.raises(ThorBuildMissing) as err:
        ThorEnv()._start("FloorPlan1")
    msg = str(err.value)
    assert "local_executable_path" in msg and "~/.ai2thor" in msg and "CloudRendering" in msg and "no build exists" in msg


def test_task_file_default_decompositions_and_errors(tmp_path):
    path = tmp_path / "tasks.yaml"
    path.write_text(
        "tasks:\n"
        "  - {id: a, scene: FloorPlan1, type: pick_heat_then_place, object: Mug, receptacle: CoffeeMachine}\n"
        "  - {id: b, scene: FloorPlan2, type: navigate, object: Apple, split: test}\n"
    )
    a, b = load_tasks(path)
    assert [s["kind"] for s in a.spec_dict["subtasks"]] == ["pickup", "heat", "pickup", "put"]
    assert a.subtasks[-1] == "put the mug in the coffee machine" and a.env == "ai2thor"
    assert b.subtasks == ["go to the apple"] and b.split == "test"
    path.write_text("tasks:\n  - {id: a, scene: FloorPlan1, type: pick_and_fly, object: Mug}\n")
    with pytest.raises(TaskFileError, match=r"tasks\[0\]\.type: 'pick_and_fly'"):
        load_tasks(path)
    path.write_text("tasks:\n  - {id: a, scene: FloorPlan1, type: pick_and_place, object: Mug}\n")
    with pytest.raises(TaskFileError, match=r"tasks\[0\]\.receptacle: missing"):
        load_tasks(path)


def test_example_task_file_loads():
    tasks = load_tasks("jobs/ai2thor_tasks.yaml")
    assert {t.family for t in tasks} >= {
        "pick_and_place",
        "pick_clean_then_place",
        "pick_cool_then_place",
        "pick_heat_then_place",
    }


def test_planner_path_reaches_and_faces_the_target():
    grid = 0.25
    reachable = [{"x": x * grid, "y": 0.9, "z": z * grid} for x in range(5) for z in range(3) if not (x == 2 and z < 2)]
    path = plan_path(reachable, {"x": 0.0, "z": 0.0}, 0, {"x": 1.0, "z": 0.0}, grid, reach=0.3)
    assert path is not None
    # replay: the wall at x = 0.5 (z < 0.5) forces a detour through z = 0.5
    cells = {(round(p["x"] / grid), round(p["z"] / grid)) for p in reachable}
    pos, h = (0, 0), 0
    step = {0: (0, 1), 90: (1, 0), 180: (0, -1), 270: (-1, 0)}
    for a in path:
        if a == "MoveAhead":
            pos = (pos[0] + step[h][0], pos[1] + step[h][1])
            assert pos in cells
        else:
            h = (h + (90 if a == "RotateRight_90" else -90)) % 360
    assert abs(pos[0] * grid - 1.0) + abs(pos[1] * grid) <= 0.3 + 1e-9
    assert h == facing((pos[0] * grid, pos[1] * grid), (1.0, 0.0)) or pos == (4, 0)
    assert plan_path(reachable, {"x": 0.0, "z": 0.0}, 0, {"x": 9.0, "z": 9.0}, grid, reach=0.3) is None


def test_interaction_scripts():
    assert interaction_script({"kind": "put"}, "mug 1", "fridge 1", {"openable": True, "isOpen": False}) == [
        "Open fridge 1",
        "Put mug 1 in fridge 1",
        "Close fridge 1",
    ]
    assert interaction_script({"kind": "clean"}, "mug 1", "sinkbasin 1", {"faucet": "faucet 1"})[1] == "ToggleOn faucet 1"
    assert all(parse_action(a) for a in interaction_script({"kind": "heat"}, "mug 1", "microwave 1", {}))


@pytest.mark.ai2thor
@pytest.mark.skipif(os.environ.get("MART_AI2THOR_LIVE") != "1", reason="needs an AI2-THOR build (set MART_AI2THOR_LIVE=1)")
def test_live_planner_solves_an_example_task():
    from mart_dist.envs.ai2thor.planner import run_planner

    task = next(t for t in load_tasks("jobs/ai2thor_tasks.yaml") if t.family == "pick_and_place")
    env = ThorEnv(platform=os.environ.get("MART_AI2THOR_PLATFORM", "CloudRendering"))
    try:
        _, actions, success = run_planner(env, task, seed=0, max_steps=200)
    finally:
        env.close()
    assert success, actions


@pytest.mark.slow
def test_build_memory_without_a_build_stops_with_the_message(tmp_path):
    """The whole job, not just the backend: no per-task 'dropped' noise, exit status 1."""
    pytest.importorskip("ai2thor")
    if os.environ.get("MART_AI2THOR_LIVE") == "1":
        pytest.skip("a build is installed here")
    import subprocess
    import sys

    cfg = tmp_path / "m.yaml"
    cfg.write_text(
        f"output_dir: {tmp_path / 'out'}\nenv: ai2thor\nai2thor: {{tasks_file: jobs/ai2thor_tasks.yaml}}\n"
        "ray: {num_cpus: 2, num_actors: 1}\n"
    )
    out = subprocess.run(
        [sys.executable, "-m", "mart_dist", "build-memory", "--config", str(cfg)], capture_output=True, text=True, timeout=300
    )
    assert out.returncode == 1, out.stderr[-2000:]
    assert "no AI2-THOR Unity build" in out.stderr and "local_executable_path" in out.stderr
    assert "dropped" not in out.stdout


def test_controller_settings_come_from_config(monkeypatch):
    from mart_dist.config import Ai2ThorConfig

    cfg = Ai2ThorConfig(tasks_file="jobs/ai2thor_tasks.yaml", width=224, grid_size=0.5, local_executable_path="/opt/thor/thor")
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "3,5")  # what Ray sets for an actor given GPU 3
    kw = ThorEnv(**cfg.env_kwargs()).controller_kwargs
    assert kw["width"] == 224 and kw["gridSize"] == 0.5 and kw["rotateStepDegrees"] == 90 and kw["snapToGrid"] is True
    assert kw["local_executable_path"] == "/opt/thor/thor" and kw["platform"] == "CloudRendering" and kw["gpu_device"] == 3
    assert kw["server_start_timeout"] == 300.0
    monkeypatch.delenv("CUDA_VISIBLE_DEVICES")
    assert "gpu_device" not in ThorEnv(platform="Linux64", x_display=":0").controller_kwargs


def test_the_metadata_planner_failing_drops_the_task_and_an_error_in_the_env_stops_the_job(tmp_path):
    """The rule of every backend, on recorded metadata: a KeyError raised in the metadata
    planner's own search (a coffee machine recorded without its position) drops the task with
    that frame, and the simulator is rebuilt; the same KeyError raised in ThorEnv (an object
    recorded without its type) is a bug, which propagates."""
    from mart_dist.config import PlannerConfig
    from mart_dist.rollout.plan import expert_plan
    from mart_dist.rollout.spec import RolloutSpec
    from mart_dist.rollout.worker import EpisodeRunner

    path = tmp_path / "tasks.yaml"
    path.write_text("tasks:\n  - {id: t1, scene: FloorPlan1, type: pick_and_place, object: Mug, receptacle: CoffeeMachine}\n")
    task = load_tasks(path)[0]
    (ep,) = expert_plan([task.task_id])
    spec = RolloutSpec(memory_dir=tmp_path, split=task.split, form="expert", planner=PlannerConfig())
    runner = EpisodeRunner(spec, "ai2thor", {}, [], 0)
    no_position = copy.deepcopy(META)
    next(o for o in no_position["objects"] if o["objectType"] == "CoffeeMachine").pop("position")
    runner.env.env.controller = RecordingController(no_position)
    record, traj = runner.run_expert(ep, task)
    assert traj is None and record.status.value == "failure" and runner.env.restarts == 1
    assert record.error.startswith("planner error: KeyError: 'position' at mart_dist.envs.ai2thor.planner:")
    no_type = copy.deepcopy(META)
    no_type["objects"][-1].pop("objectType")
    runner.env.env.controller = RecordingController(no_type)
    with pytest.raises(KeyError, match="objectType"):
        runner.run_expert(ep, task)
